"""Loaders for real mesh data: DFAUST registrations (HDF5), OBJ/PLY/OFF sequences (:mod:`aniformer.meshio`), and
SMPL-posed bodies (through the optional ``smplx`` package and the user's own SMPL model file).

Every loader checks what it reads and raises ``FileNotFoundError`` / ``ValueError`` naming the file and what was
expected, instead of failing later with a shape error inside training.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Dict, Iterable, Sequence, Tuple, Union

import numpy as np

from ..meshio import MESH_SUFFIXES, check_faces, load_mesh, natural_key, save_mesh  # noqa: F401 (re-exported)
from .synthetic import MotionLibrary

PathLike = Union[str, os.PathLike]
_DFAUST_LAYOUT = ("DFAUST registrations layout: one float dataset per '<subject>_<sequence>' key of shape "
                  "(V, 3, T) and an integer 'faces' dataset of shape (F, 3)")


#: Largest dataset :func:`load_dfaust_registrations` reads (a DFAUST sequence of 6,890 vertices and 1,000 frames
#: takes 83 MB as float32).
MAX_DATASET_BYTES = 4 << 30


def _checked_size(path, name, d, max_bytes: int) -> int:
    """The bytes dataset ``d`` declares, refused before anything is allocated when over ``max_bytes`` or more than
    the file stores for it (unfiltered data occupies its full size; filtered data is allowed a 1,000-fold
    compression, far beyond what gzip does to coordinates)."""
    nbytes = int(np.prod(d.shape, dtype=np.int64)) * d.dtype.itemsize
    if nbytes > max_bytes:
        raise ValueError(f"{path}: dataset {name!r} declares shape {d.shape} ({nbytes / 2**30:.1f} GiB), over the "
                         f"limit of {max_bytes / 2**30:.1f} GiB (max_bytes)")
    stored = d.id.get_storage_size()
    filtered = d.id.get_create_plist().get_nfilters() > 0
    if nbytes and stored * (1000 if filtered else 1) < nbytes:
        raise ValueError(f"{path}: dataset {name!r} declares shape {d.shape} ({nbytes} bytes) but the file stores "
                         f"{stored} bytes for it")
    return nbytes


def load_dfaust_registrations(path: PathLike, keys: Iterable[str] = None, *, max_bytes: int = MAX_DATASET_BYTES
                              ) -> Tuple[Dict[str, np.ndarray], np.ndarray]:
    """Read a DFAUST ``registrations_{m,f}.hdf5``: returns ({"<subject>_<sequence>": float32 (T, V, 3)}, faces (F, 3)
    int64). The file stores each sequence as (V, 3, T); ``keys`` selects sequences (default: all). Every declared
    size is checked against the file and ``max_bytes`` before it is read, and non-finite coordinates are refused,
    naming the sequence, the vertex and the frame."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"DFAUST registrations file not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path} is not a readable HDF5 file ({e}); expected the {_DFAUST_LAYOUT}") from None
    with f:
        if "faces" not in f:
            raise ValueError(f"{path}: no 'faces' dataset; expected the {_DFAUST_LAYOUT}")
        names = [k for k in f.keys() if k != "faces"]
        if keys is not None:
            keys = list(keys)
            missing = [k for k in keys if k not in f]
            if missing:
                raise KeyError(f"{path}: no sequence(s) {missing}; the file has {sorted(names)}")
            names = keys
        if not names:
            raise ValueError(f"{path}: no sequences besides 'faces'; expected the {_DFAUST_LAYOUT}")
        out, n_vertices = {}, None
        for k in names:
            d = f[k]
            if not hasattr(d, "shape") or len(d.shape) != 3 or d.shape[1] != 3:
                raise ValueError(f"{path}: sequence {k!r} has shape {getattr(d, 'shape', None)}, expected (V, 3, T)")
            if n_vertices is None:
                n_vertices = d.shape[0]
            elif d.shape[0] != n_vertices:
                raise ValueError(f"{path}: sequence {k!r} has {d.shape[0]} vertices, the others {n_vertices}")
            if d.dtype.kind != "f":
                raise ValueError(f"{path}: sequence {k!r} holds {d.dtype}, expected floating-point coordinates")
            _checked_size(path, k, d, max_bytes)
            seq = np.ascontiguousarray(np.asarray(d[()], dtype=np.float32).transpose(2, 0, 1))   # (T, V, 3)
            bad = np.argwhere(~np.isfinite(seq).all(axis=2))
            if bad.size:
                t, v = (int(x) for x in bad[0])
                raise ValueError(f"{path}: sequence {k!r} has a non-finite coordinate at vertex {v} of frame {t} "
                                 f"{tuple(seq[t, v].tolist())}")
            out[k] = seq
        if not isinstance(f["faces"], h5py.Dataset):
            raise ValueError(f"{path}: 'faces' is not a dataset; expected the {_DFAUST_LAYOUT}")
        _checked_size(path, "faces", f["faces"], max_bytes)
        faces = check_faces(f["faces"][()], n_vertices, f"{path} 'faces'")
    return out, faces


def load_mesh_sequence(paths_or_dir: Union[PathLike, Sequence[PathLike]]) -> Tuple[np.ndarray, np.ndarray]:
    """A mesh sequence from a directory of OBJ/PLY/OFF files (natural sort: frame2 before frame10) or a list of paths:
    returns (vertices (T, V, 3) float32, faces (F, 3) int64). Every frame must have the first frame's topology."""
    if isinstance(paths_or_dir, (str, os.PathLike)):
        root = Path(paths_or_dir)
        if root.is_dir():
            paths = sorted((p for p in root.iterdir() if p.suffix.lower() in MESH_SUFFIXES), key=natural_key)
            if not paths:
                raise FileNotFoundError(f"no .obj, .ply or .off files in directory {root}")
        elif root.exists():
            paths = [root]
        else:
            raise FileNotFoundError(f"mesh sequence path not found: {root}")
    else:
        paths = [Path(p) for p in paths_or_dir]
        if not paths:
            raise ValueError("load_mesh_sequence got an empty list of paths")
    frames, faces0 = [], None
    for p in paths:
        v, f = load_mesh(p)
        if faces0 is None:
            faces0 = f
        elif v.shape[0] != frames[0].shape[0]:
            raise ValueError(f"{p}: has {v.shape[0]} vertices, expected {frames[0].shape[0]} as in {paths[0]}")
        elif f.shape != faces0.shape or not np.array_equal(f, faces0):
            raise ValueError(f"{p}: faces differ from those of {paths[0]}; a sequence must share one topology")
        frames.append(v)
    return np.stack(frames), faces0


# ---------------------------------------------------------------------------------------------------------------
def _matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations → (..., 3) axis-angle, via the unit quaternion (stable at 0 and near π)."""
    m = R
    w = np.sqrt(np.maximum(0.0, 1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2])) / 2
    x = np.sqrt(np.maximum(0.0, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2])) / 2
    y = np.sqrt(np.maximum(0.0, 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2])) / 2
    z = np.sqrt(np.maximum(0.0, 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2])) / 2
    x = np.copysign(x, m[..., 2, 1] - m[..., 1, 2])
    y = np.copysign(y, m[..., 0, 2] - m[..., 2, 0])
    z = np.copysign(z, m[..., 1, 0] - m[..., 0, 1])
    v = np.stack([x, y, z], -1)
    s = np.linalg.norm(v, axis=-1)
    angle = 2 * np.arctan2(s, w)
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return v * scale[..., None]


def _find_smpl_model(model_dir: Path, gender: str) -> Path:
    if model_dir.is_file():
        return model_dir
    name = f"SMPL_{gender.upper()}"
    for d in (model_dir, model_dir / "smpl"):
        for ext in (".pkl", ".npz"):
            if (d / (name + ext)).is_file():
                return d / (name + ext)
    raise FileNotFoundError(f"no SMPL model file {name}.pkl or {name}.npz in {model_dir} or {model_dir / 'smpl'} "
                            f"(download SMPL from its website; it cannot be shipped)")


class SMPLBodies:
    """SMPL identities (random shape coefficients β) posed by the procedural humanoid motions.

    Same protocol as :class:`SyntheticBodies` (``faces``, ``n_vertices``, ``n_frames``, splits, ``rest``,
    ``posed``, ``sequence``, ``motion_name``), so :class:`PairDataset` draws SMPL pairs from it unchanged. The
    humanoid skeleton uses SMPL's joint order and rest-frame conventions, so a motion's local rotations are SMPL's
    pose vector (joint 0 = global orientation); β of identity i ~ N(0, beta_std²) from
    ``default_rng([seed, 2, 0, i])``. Root translation: the motion's (in leg lengths) × the body's pelvis height.
    """

    def __init__(self, model, n_frames=30, seed=0, n_train_identities=16, n_test_identities=8, n_seen_motions=80,
                 n_unseen_motions=20, beta_std=1.5):
        import torch

        self._torch, self.model, self.seed, self.n_frames = torch, model, int(seed), int(n_frames)
        self.faces = np.asarray(model.faces, dtype=np.int64)
        self.n_vertices = int(model.v_template.shape[0])
        self.n_betas = int(model.betas.shape[-1]) if hasattr(model, "betas") else 10
        self.beta_std = float(beta_std)
        self.train_identities = list(range(n_train_identities))
        self.test_identities = list(range(n_train_identities, n_train_identities + n_test_identities))
        self.motions = MotionLibrary("humanoid", self.n_frames, self.seed, n_seen_motions, n_unseen_motions)
        self.seen_motions, self.unseen_motions = self.motions.seen, self.motions.unseen
        self._sequences: "OrderedDict[Tuple[int, int], np.ndarray]" = OrderedDict()

    def betas(self, identity: int) -> np.ndarray:
        n = len(self.train_identities) + len(self.test_identities)
        if not 0 <= identity < n:
            raise IndexError(f"identity {identity} out of range [0, {n})")
        rng = np.random.default_rng([self.seed, 2, 0, identity])
        return (rng.standard_normal(self.n_betas) * self.beta_std).astype(np.float32)

    def motion_name(self, motion: int) -> str:
        return self.motions.name(motion)

    def _run(self, identity, pose_aa, transl):
        torch = self._torch
        F = pose_aa.shape[0]
        betas = torch.from_numpy(self.betas(identity))[None].expand(F, -1)
        pose = torch.from_numpy(pose_aa.reshape(F, -1).astype(np.float32))
        with torch.no_grad():
            out = self.model(betas=betas, global_orient=pose[:, :3], body_pose=pose[:, 3:72],
                             transl=torch.from_numpy(transl.astype(np.float32)))
        return out.vertices.detach().cpu().numpy().astype(np.float32)

    def rest(self, identity: int) -> np.ndarray:
        return self._run(identity, np.zeros((1, 24, 3)), np.zeros((1, 3)))[0]

    def posed(self, identity: int, motion: int, frames: Sequence[int]) -> np.ndarray:
        frames = np.asarray(frames, dtype=np.int64)
        rot, trans = self.motions.local(motion, frames)
        rest = self.rest(identity)
        leg = float(np.median(rest[:, 1]) - rest[:, 1].min())   # ≈ pelvis height above the soles
        return self._run(identity, _matrix_to_axis_angle(rot), trans * leg)

    def sequence(self, identity: int, motion: int) -> np.ndarray:
        key = (identity, motion)
        if key not in self._sequences:
            self._sequences[key] = self.posed(identity, motion, np.arange(self.n_frames))
            if len(self._sequences) > 64:
                self._sequences.popitem(last=False)
        return self._sequences[key]


def load_smpl_pairs(model_dir: PathLike, gender: str = "neutral", **kwargs) -> SMPLBodies:
    """SMPL bodies posed by the procedural motions, as a pair source for :class:`PairDataset`.

    ``model_dir`` is the SMPL model file or a folder holding ``SMPL_<GENDER>.pkl|npz`` (or its ``smpl/``
    subfolder); needs the optional ``smplx`` package (``pip install smplx``, or the ``smpl`` extra). ``kwargs`` go
    to :class:`SMPLBodies` (n_frames, seed, split sizes, beta_std).
    """
    if gender not in ("neutral", "male", "female"):
        raise ValueError(f"gender must be 'neutral', 'male' or 'female', got {gender!r}")
    path = Path(model_dir)
    if not path.exists():
        raise FileNotFoundError(f"SMPL model path not found: {path}")
    model_file = _find_smpl_model(path, gender)
    try:
        import smplx
    except ImportError:
        raise ImportError("load_smpl_pairs needs the optional 'smplx' package: pip install smplx "
                          "(or pip install 'aniformer-kernels[smpl]')") from None
    try:
        model = smplx.SMPL(model_path=str(model_file), gender=gender)
    except Exception as e:
        raise ValueError(f"{model_file}: could not be loaded as an SMPL model ({type(e).__name__}: {e})") from None
    return SMPLBodies(model, **kwargs)
