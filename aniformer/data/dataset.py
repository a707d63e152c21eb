"""Pose-transfer pairs for training and evaluation, with vertex shuffling done right.

A pair (all tensors channels-first, float32)::

    driving (T, 3, V)  identity A posed by frames s .. s+T-1 of motion m
    target  (3, V)     identity B (B != A) in its target pose
    gt      (T, 3, V)  identity B posed by the same frames s .. s+T-1 of motion m
    faces   (F, 3)     the target's (= gt's) faces, int64
    driving_faces (F, 3)

Target pose: ``target_pose="random"`` (default) is a random frame of a random *seen* motion of the body source,
so the network must undo the target's own pose and cannot use a fixed rest pose as a shortcut (as NPT and
AniFormer train); ``"rest"`` is the rest pose (what ``animate`` feeds an unposed user mesh).

Shuffling: with ``shuffle_vertices`` the target and its ground truth share one random permutation (their faces
remapped), and the driving sequence gets its own, independent one; so nothing can be learnt from vertex order
and the loss still compares each output vertex with its own ground truth. The public code shuffled the target
only, which also scrambled the target↔gt correspondence.

Determinism: pair i of epoch e is drawn from ``numpy.random.default_rng([seed, e, i])`` alone (identities,
motion, window start, target pose and both permutations), so it does not depend on worker count, order of
access or earlier pairs. ``set_epoch(e)`` selects the epoch.
"""

from __future__ import annotations

from typing import Dict, Sequence

import numpy as np
import torch


def _permute(x, perm):
    """Vertices are the last axis: new[..., k] = old[..., perm[k]]."""
    return x[..., perm]


def _remap_faces(faces, perm):
    """Faces of a mesh whose vertices were reordered by ``perm`` (new k = old perm[k]): inv[old] = new."""
    if isinstance(faces, torch.Tensor):
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(perm.numel(), device=perm.device)
        return inv[faces]
    inv = np.empty_like(perm)
    inv[perm] = np.arange(perm.size)
    return inv[faces]


def shuffle_pair(sample: Dict, rng: np.random.Generator, return_permutations: bool = False):
    """Shuffle one pair's vertices: ``target`` and ``gt`` by one permutation (``faces`` remapped with it),
    ``driving`` by another (``driving_faces`` remapped). Works on torch tensors or numpy arrays laid out as in
    the module docstring (vertices last, faces (F, 3)); other keys are passed through. Returns the new dict, and
    with ``return_permutations`` also (target_perm, driving_perm) such that new[..., k] = old[..., perm[k]].
    """
    Vt, Vd = sample["target"].shape[-1], sample["driving"].shape[-1]
    if sample["gt"].shape[-1] != Vt:
        raise ValueError(f"target has {Vt} vertices but gt has {sample['gt'].shape[-1]}")
    pt, pd = rng.permutation(Vt), rng.permutation(Vd)
    if isinstance(sample["target"], torch.Tensor):
        pt = torch.from_numpy(pt).to(sample["target"].device)
        pd = torch.from_numpy(pd).to(sample["driving"].device)
    out = dict(sample)
    out["target"], out["gt"] = _permute(sample["target"], pt), _permute(sample["gt"], pt)
    out["faces"] = _remap_faces(sample["faces"], pt)
    out["driving"] = _permute(sample["driving"], pd)
    out["driving_faces"] = _remap_faces(sample["driving_faces"], pd)
    return (out, (pt, pd)) if return_permutations else out


class PairDataset(torch.utils.data.Dataset):
    """``pairs_per_epoch`` random (A, B, motion window, target pose) pairs from ``bodies``.

    ``bodies`` is a :class:`SyntheticBodies` or any source with the same protocol: ``faces``, ``n_frames``,
    ``seen_motions``, ``rest(i)`` and ``posed(i, m, frames)``. ``identities`` (at least two) and ``motions``
    are the split to draw from; ``frames`` = T, the window length. ``device`` is where the returned tensors go
    (keep "cpu" when a DataLoader with worker processes does the loading, and move batches in the training loop).
    """

    def __init__(self, bodies, identities: Sequence[int], motions: Sequence[int], frames: int = 3,
                 pairs_per_epoch: int = 8000, shuffle_vertices: bool = True, seed: int = 0, device="cpu",
                 target_pose: str = "random"):
        if len(identities) < 2:
            raise ValueError(f"a pair needs two different identities, got identities={list(identities)}")
        if not motions:
            raise ValueError("motions is empty")
        if not 1 <= frames <= bodies.n_frames:
            raise ValueError(f"frames={frames} must lie in [1, n_frames={bodies.n_frames}]")
        if target_pose not in ("random", "rest"):
            raise ValueError(f"target_pose must be 'random' or 'rest', got {target_pose!r}")
        self.bodies = bodies
        self.identities, self.motions = list(identities), list(motions)
        self.frames, self.pairs_per_epoch = int(frames), int(pairs_per_epoch)
        self.shuffle_vertices, self.seed, self.device = shuffle_vertices, int(seed), torch.device(device)
        self.target_pose = target_pose
        self.epoch = 0
        self._faces = np.asarray(bodies.faces, dtype=np.int64)

    def set_epoch(self, epoch: int):
        self.epoch = int(epoch)

    def __len__(self):
        return self.pairs_per_epoch

    def _rng(self, i):
        return np.random.default_rng([self.seed, self.epoch, i])

    def plan(self, i: int) -> Dict[str, int]:
        """What pair ``i`` of the current epoch is made of (source, target, motion, window start, target pose)."""
        if not 0 <= i < self.pairs_per_epoch:
            raise IndexError(f"pair {i} out of range [0, {self.pairs_per_epoch})")
        return self._plan(self._rng(i))

    def _plan(self, rng):
        a, b = rng.choice(len(self.identities), size=2, replace=False)
        m = self.motions[rng.integers(len(self.motions))]
        start = int(rng.integers(self.bodies.n_frames - self.frames + 1))
        seen = self.bodies.seen_motions
        tm, tf = int(seen[rng.integers(len(seen))]), int(rng.integers(self.bodies.n_frames))
        return dict(source=self.identities[a], target=self.identities[b], motion=int(m), start=start,
                    target_motion=tm if self.target_pose == "random" else -1,
                    target_frame=tf if self.target_pose == "random" else -1)

    def __getitem__(self, i):
        if not 0 <= i < self.pairs_per_epoch:
            raise IndexError(f"pair {i} out of range [0, {self.pairs_per_epoch})")
        rng = self._rng(i)
        p = self._plan(rng)
        window = np.arange(p["start"], p["start"] + self.frames)
        driving = self.bodies.posed(p["source"], p["motion"], window)
        gt = self.bodies.posed(p["target"], p["motion"], window)
        if self.target_pose == "random":
            target = self.bodies.posed(p["target"], p["target_motion"], [p["target_frame"]])[0]
        else:
            target = self.bodies.rest(p["target"])
        # assembled and shuffled in numpy, then handed to torch without copies (fresh torch allocations are the
        # slow part on small CPUs)
        sample = dict(driving=driving.transpose(0, 2, 1), target=target.T, gt=gt.transpose(0, 2, 1),
                      faces=self._faces, driving_faces=self._faces)
        if self.shuffle_vertices:
            sample = shuffle_pair(sample, rng)
        else:
            sample["faces"], sample["driving_faces"] = self._faces.copy(), self._faces.copy()
        return {k: torch.from_numpy(np.ascontiguousarray(v)).to(self.device) for k, v in sample.items()}
