"""Evaluation: PMD (:mod:`aniformer.metrics`) of a trained model on held-out pairs, against the trivial baseline.

Splits of the synthetic bodies (identities x motions the pairs are drawn from):

* ``seen_motions``       -- training identities, seen (training) motions: fresh random pairs of the training
                            distribution;
* ``unseen_motions``     -- training identities, the 20 motions never trained on;
* ``unseen_identities``  -- the 8 test identities, seen motions;
* ``unseen_both``        -- test identities and unseen motions (the demo's animation).

Each split draws ``pairs`` random (driving, target, window) pairs with its own fixed seed, so every model is scored
on the same pairs; vertex shuffling and the target's pose (a random frame of a seen motion, or the rest pose) follow
the model's training config. PMD is averaged over every frame of every pair. The baseline outputs the target mesh
as given (not posed by the driving motion) for every frame: a model that has learnt nothing about the motion scores
about that. Values are reported raw and in the papers' units of 1e-4.
"""

from __future__ import annotations

import json
import math
import os
from typing import Dict, Optional, Sequence, Tuple

import torch
from torch.utils.data import DataLoader

from .errors import DivergedError
from .metrics import in_paper_units, pmd

SPLITS = ("seen_motions", "unseen_motions", "unseen_identities", "unseen_both")
#: Added to the split's index to seed its pairs, far from training seeds.
EVAL_SEED = 10_000


def split_members(bodies, split: str) -> Tuple[Sequence[int], Sequence[int]]:
    """(identities, motions) of a split."""
    table = {
        "seen_motions": (bodies.train_identities, bodies.seen_motions),
        "unseen_motions": (bodies.train_identities, bodies.unseen_motions),
        "unseen_identities": (bodies.test_identities, bodies.seen_motions),
        "unseen_both": (bodies.test_identities, bodies.unseen_motions),
    }
    if split not in table:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    return table[split]


@torch.no_grad()
def evaluate(model, bodies, *, frames: int, pairs: int = 256, batch_size: int = 8, device="cpu",
             splits: Sequence[str] = SPLITS, precision="fp32", shuffle_vertices: bool = True,
             target_pose: str = "random", origin=None) -> Dict[str, dict]:
    """PMD of ``model`` (run in the frame centred on ``origin``, see :func:`aniformer.train.predict`, under the
    precision policy ``precision`` of :mod:`aniformer.inference`) and of the baseline on each split:
    ``{split: {pmd, baseline_pmd, pmd_x1e-4, baseline_pmd_x1e-4, pairs, meshes}}``."""
    from .data import PairDataset
    from .inference import as_precision
    from .train import predict
    device = torch.device(device)
    policy = as_precision(precision)
    was_training = model.training
    model.eval()
    report = {}
    for i, split in enumerate(splits):
        identities, motions = split_members(bodies, split)
        ds = PairDataset(bodies, list(identities), list(motions), frames=frames, pairs_per_epoch=pairs,
                         shuffle_vertices=shuffle_vertices, seed=EVAL_SEED + i, target_pose=target_pose)
        ds.set_epoch(0)
        total, base, meshes = 0.0, 0.0, 0
        for batch in DataLoader(ds, batch_size=batch_size, shuffle=False):
            driving = batch["driving"].to(device).float()
            target = batch["target"].to(device).float()
            gt = batch["gt"].to(device).float()
            with policy.apply(device.type):
                pred = predict(model, driving, target, origin)
            total += pmd(pred.float(), gt).sum().item()
            base += pmd(target[:, None].expand_as(gt), gt).sum().item()
            meshes += gt.shape[0] * gt.shape[1]
        report[split] = {
            "pmd": total / meshes, "baseline_pmd": base / meshes,
            "pmd_x1e-4": in_paper_units(total / meshes), "baseline_pmd_x1e-4": in_paper_units(base / meshes),
            "pairs": len(ds), "meshes": meshes,
        }
    model.train(was_training)
    return report


def evaluate_checkpoint(checkpoint: str, *, out: Optional[str] = None, pairs: int = 256, batch_size: int = 8,
                        device: str = "auto", backend: Optional[str] = None, precision: str = "fp32") -> dict:
    """Load a training checkpoint, rebuild its synthetic bodies, evaluate, and write the JSON report to ``out``.
    Non-finite predictions are a :class:`aniformer.errors.DivergedError`, never a reported PMD."""
    from .train import atomic_write, load_model, make_bodies, resolve_device, shuffles
    dev = resolve_device(device)
    model, cfg, ckpt = load_model(checkpoint, dev, backend=backend)
    results = evaluate(model, make_bodies(cfg), frames=cfg.frames, pairs=pairs, batch_size=batch_size,
                       device=dev, precision=precision, shuffle_vertices=shuffles(cfg),
                       target_pose=cfg.target_pose, origin=cfg.origin)
    bad = [split for split, r in results.items() if not math.isfinite(r["pmd"])]
    if bad:
        raise DivergedError(f"{checkpoint}: the model's predictions are not finite on {', '.join(bad)} (PMD "
                            f"{results[bad[0]]['pmd']}); no report written")
    report = {"checkpoint": os.path.abspath(checkpoint), "step": int(ckpt["step"]), "device": str(dev),
              "backend": backend or cfg.backend, "precision": precision, "pmd_unit_note":
              "pmd is the raw mean squared error per coordinate after bounding-box centring; *_x1e-4 is it / 1e-4",
              "splits": results, "config": ckpt["config"]}
    if out is not None:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with atomic_write(out) as f:
            f.write(json.dumps(report, indent=2).encode())
    return report


def format_report(splits: Dict[str, dict]) -> str:
    """A small table: split, model PMD, baseline PMD (units of 1e-4)."""
    lines = [f"{'split':<20}{'PMD x1e-4':>12}{'baseline':>12}"]
    for name, r in splits.items():
        lines.append(f"{name:<20}{r['pmd_x1e-4']:>12.3f}{r['baseline_pmd_x1e-4']:>12.3f}")
    return "\n".join(lines)
