"""Training losses of AniFormer, vectorised over the batch (no Python loop over samples or frames).

Shapes (channels-first, as the model): predictions and ground truth are ``(N, T, 3, V)`` sequences (a single
frame ``(N, 3, V)`` is accepted where it makes sense); ``faces`` is ``(N, F, 3)`` int64, one face list per sample,
because vertex shuffling remaps each sample's faces differently, or ``(F, 3)`` shared by the batch.

Math (p = prediction, g = ground truth; means run over every index not named)::

    rec    = mean_{n,t,c,v} (p - g)^2                                            λ_rec = 1
    edge   = mean_{n,t,f} sum_{(a,b) in {(0,1),(1,2),(2,0)}} | |p_a - p_b| / |g_a - g_b| - 1 |        λ_a = 5e-4
    motion = mean_{n,t<T-1,c,v} ((p_{t+1} - p_t) - (g_{t+1} - g_t))^2            λ_m = 5e-4
    total  = λ_rec rec + λ_a edge + λ_m motion

``edge`` is the public AniFormer/NPT edge-length ratio term, evaluated on every frame of every sample with that
sample's own faces (one ``gather``); ``motion`` averages over all T - 1 frame-to-frame velocities (the public code
skips the first one) and is 0 for T = 1.

Numerics: half-precision inputs (a bf16 autocast forward) are upcast to float32 before any arithmetic; float64 stays
float64 (gradcheck). A ground-truth edge shorter than ``EDGE_EPS`` is clamped to it so a degenerate face cannot divide
by zero. The gradient of a zero-length predicted edge is 0 (``torch.linalg.vector_norm``'s subgradient), not NaN.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

import torch

#: Lower bound on ground-truth edge lengths in the edge loss (same length unit as the meshes).
EDGE_EPS = 1e-8


@dataclass(frozen=True)
class LossWeights:
    """The loss weights; the defaults are the paper's."""
    rec: float = 1.0
    edge: float = 5e-4
    motion: float = 5e-4


def _compute(x: torch.Tensor) -> torch.Tensor:
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _as_sequence(name: str, x: torch.Tensor) -> torch.Tensor:
    if x.dim() == 3:
        x = x.unsqueeze(1)
    if x.dim() != 4 or x.shape[2] != 3:
        raise ValueError(f"{name} must have shape (N, T, 3, V) or (N, 3, V), got {tuple(x.shape)}")
    return _compute(x)


def _check_pair(pred: torch.Tensor, gt: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    p, g = _as_sequence("pred", pred), _as_sequence("gt", gt)
    if p.shape != g.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    return p, g.to(p.dtype)


def reconstruction_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean squared error over every coordinate of every vertex, frame and sample."""
    p, g = _check_pair(pred, gt)
    return (p - g).pow(2).mean()


def edge_lengths(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Lengths of the three edges (0-1, 1-2, 2-0) of every face: x (N, T, 3, V), faces (N, F, 3) -> (N, T, F, 3).

    One ``index_select`` of the batch's vertex rows (vertices of sample n offset by n * V), all frames at once;
    it is several times faster than a per-sample loop or a ``gather`` with an expanded index, forward and backward.
    """
    N, T, _, V = x.shape
    F = faces.shape[1]
    rows = (faces + V * torch.arange(N, device=faces.device).view(N, 1, 1)).reshape(-1)        # (N * F * 3,)
    corners = x.permute(0, 3, 1, 2).reshape(N * V, T * 3).index_select(0, rows).view(N, F, 3, T, 3)
    edges = corners - corners[:, :, [1, 2, 0]]                                                # (n, f, edge, t, xyz)
    return torch.linalg.vector_norm(edges, dim=-1).permute(0, 3, 1, 2)


def _check_faces(faces: torch.Tensor, N: int) -> torch.Tensor:
    if not isinstance(faces, torch.Tensor):
        faces = torch.as_tensor(faces)
    if faces.dim() == 2:
        faces = faces.unsqueeze(0).expand(N, -1, -1)
    if faces.dim() != 3 or faces.shape[0] != N or faces.shape[2] != 3:
        raise ValueError(f"faces must have shape (N, F, 3) with N = {N} or (F, 3), got {tuple(faces.shape)}")
    if faces.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"faces must be an integer tensor, got {faces.dtype}")
    return faces.long()


def edge_loss(pred: torch.Tensor, gt: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Mean over samples, frames and faces of the summed |edge length ratio - 1| of the three edges."""
    p, g = _check_pair(pred, gt)
    faces = _check_faces(faces, p.shape[0]).to(p.device)
    ratio = edge_lengths(p, faces) / edge_lengths(g, faces).clamp_min(EDGE_EPS)
    return (ratio - 1).abs().sum(dim=-1).mean()


def motion_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """MSE between the predicted and the ground-truth frame-to-frame velocities; 0 when T = 1."""
    p, g = _check_pair(pred, gt)
    if p.shape[1] < 2:
        return p.sum() * 0
    return ((p[:, 1:] - p[:, :-1]) - (g[:, 1:] - g[:, :-1])).pow(2).mean()


def aniformer_loss(pred: torch.Tensor, gt: torch.Tensor, faces: torch.Tensor,
                   weights: LossWeights = LossWeights()) -> Dict[str, torch.Tensor]:
    """All three terms and their weighted sum: ``{"loss", "rec", "edge", "motion"}`` (scalars; "loss" has grad)."""
    rec = reconstruction_loss(pred, gt)
    edge = edge_loss(pred, gt, faces)
    motion = motion_loss(pred, gt)
    total = weights.rec * rec + weights.edge * edge + weights.motion * motion
    return {"loss": total, "rec": rec, "edge": edge, "motion": motion}
