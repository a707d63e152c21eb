"""Pointwise mesh distance (PMD), the pose-transfer metric, computed as NPT's ``evaluate.py`` does.

For one mesh with predicted vertices p and ground truth g, both (3, V) and in the same vertex order::

    c(x)   = (max_v x[:, v] + min_v x[:, v]) / 2          (the bounding-box centre, per axis)
    PMD    = mean_{c, v} ((p - c(p)) - (g - c(g)))^2       (mean squared error per coordinate)

Each mesh is centred on its own bounding box, so a global translation of the prediction costs nothing. Papers
(NPT, AniFormer) print PMD in units of 1e-4 ("PMD x 10^-4"); :data:`PMD_UNIT` and :func:`in_paper_units` convert.
Computed in float64 so that averaging millions of small squared errors loses nothing.
"""

from __future__ import annotations

import torch

#: Papers report PMD multiplied by 1e4, i.e. in units of 1e-4.
PMD_UNIT = 1e-4


def bbox_center(x: torch.Tensor) -> torch.Tensor:
    """Bounding-box centre of (..., 3, V) vertices -> (..., 3, 1)."""
    return (x.amax(dim=-1, keepdim=True) + x.amin(dim=-1, keepdim=True)) / 2


def pmd(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """PMD of every mesh: pred and gt (..., 3, V) -> (...) float64 (not yet in paper units)."""
    if pred.shape != gt.shape or pred.dim() < 2 or pred.shape[-2] != 3:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must both be (..., 3, V)")
    p, g = pred.double(), gt.double()
    return ((p - bbox_center(p)) - (g - bbox_center(g))).pow(2).mean(dim=(-2, -1))


def in_paper_units(value: float) -> float:
    """A raw PMD value expressed in units of 1e-4, as papers print it."""
    return float(value) / PMD_UNIT
