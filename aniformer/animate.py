"""Animation: pose a target mesh with every frame of a driving sequence, write the frames and a preview sheet.

``animate(model, driving (T, Vd, 3), target (Vt, 3), window=W)`` runs the model on consecutive windows of W frames
(the T the model was trained with, each window using temporal embeddings 0..W-1); a last partial window is taken
as the final W frames of the sequence and only its new frames are kept, so every frame is predicted in a full
window whenever the sequence has at least W frames. Vertices are (V, 3) here, as mesh files store them; the model's
channels-first layout stays inside :func:`animate`.

Meshes are read in world coordinates and must be in the frame of the training data (for the built-in synthetic
bodies: y up, feet on y = 0, 1.5 to 2.1 units tall); the shift to the model's frame (the checkpoint's ``origin``,
see :func:`aniformer.train.data_origin`) is applied inside. With a model trained without ``pool="max"`` the driving
and target meshes must be in the vertex order of the template it was trained on; :func:`animate_files` refuses
others (:func:`check_template`).
"""

from __future__ import annotations

import glob
import os
import re
import sys
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from . import meshio
from .meshio import MESH_SUFFIXES
from .errors import DivergedError, RunDirectoryError, refuse_unowned_outputs

#: What ``animate`` writes into its output folder; ``--overwrite`` deletes exactly these.
OUTPUT_FILES = re.compile(r"(frame_\d{4,}\.(obj|ply)|preview\.png)")


def load_mesh(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32, faces (F, 3) int64) of an OBJ/PLY/OFF triangle mesh, read as stored
    (:func:`aniformer.meshio.load_mesh`)."""
    return meshio.load_mesh(path)


def sequence_files(driving: Union[str, Sequence[str]]) -> List[str]:
    """The mesh files of a sequence: a directory (its mesh files in natural order: frame2 before frame10) or an
    explicit list of files, in the order given."""
    if isinstance(driving, str) and os.path.isdir(driving):
        files = sorted((p for p in glob.glob(os.path.join(driving, "*")) if p.lower().endswith(MESH_SUFFIXES)),
                       key=meshio.natural_key)
        if not files:
            raise FileNotFoundError(f"directory {driving!r} holds no mesh files ({', '.join(MESH_SUFFIXES)})")
        return files
    files = [driving] if isinstance(driving, str) else list(driving)
    if not files:
        raise ValueError("the driving sequence is empty: give a directory or at least one mesh file")
    return files


def load_sequence(driving: Union[str, Sequence[str]]) -> Tuple[np.ndarray, np.ndarray, List[str]]:
    """(frames (T, V, 3) float32, faces of the first frame, the files) of a driving sequence."""
    files = sequence_files(driving)
    frames, faces = [], None
    for p in files:
        v, f = load_mesh(p)
        if frames and v.shape != frames[0].shape:
            raise ValueError(f"{p!r} has {len(v)} vertices but {files[0]!r} has {len(frames[0])}; every frame of a "
                             f"sequence must have the same vertices")
        frames.append(v)
        faces = f if faces is None else faces
    return np.stack(frames), faces, files


def windows(n_frames: int, window: int) -> List[Tuple[int, int, int]]:
    """``(start, stop, keep_from)`` per model call: frames start..stop-1 run together, keep those >= keep_from."""
    if n_frames < 1 or window < 1:
        raise ValueError(f"need at least one frame and a window of at least one, got {n_frames} and {window}")
    out = []
    for start in range(0, n_frames, window):
        stop = min(start + window, n_frames)
        if stop - start < window and n_frames >= window:
            out.append((n_frames - window, n_frames, start))
        else:
            out.append((start, stop, start))
    return out


@torch.no_grad()
def animate(model, driving: np.ndarray, target: np.ndarray, *, window: int, device="cpu", origin=None,
            precision="fp32", cuda_graph: bool = False) -> np.ndarray:
    """The target posed like each driving frame: driving (T, Vd, 3), target (Vt, 3) -> (T, Vt, 3) float32.
    ``origin``: the model frame's origin of the checkpoint (:func:`aniformer.train.predict`). ``precision``: a policy
    of :mod:`aniformer.inference` (``fp32``, ``tf32``, ``bf16``); ``cuda_graph``: replay each window from a CUDA graph
    (:class:`aniformer.inference.GraphedModel`; CUDA only, one capture per window length)."""
    from .inference import GraphedModel, PolicyForward
    from .train import predict
    device = torch.device(device)
    if cuda_graph and device.type != "cuda":
        raise ValueError(f"cuda_graph=True needs a CUDA device, got {device}")
    run = GraphedModel(model, precision) if cuda_graph else PolicyForward(model, precision)
    d = torch.as_tensor(np.asarray(driving, dtype=np.float32), device=device).transpose(1, 2)   # (T, 3, Vd)
    t = torch.as_tensor(np.asarray(target, dtype=np.float32), device=device).T[None]          # (1, 3, Vt)
    out = torch.empty((d.shape[0], 3, t.shape[2]), device=device)
    for start, stop, keep in windows(d.shape[0], window):
        pred = predict(run, d[None, start:stop].contiguous(), t, origin)[0].float()          # (w, 3, Vt)
        out[keep:stop] = pred[keep - start:]
    return out.transpose(1, 2).cpu().numpy()


def write_meshes(out_dir: str, frames: np.ndarray, faces: np.ndarray, fmt: str = "obj",
                 prefix: str = "frame") -> List[str]:
    """One mesh file per frame, ``<prefix>_0000.<fmt>``...; returns the paths."""
    if fmt not in ("obj", "ply"):
        raise ValueError(f"fmt must be 'obj' or 'ply', got {fmt!r}")
    os.makedirs(out_dir, exist_ok=True)
    paths = [os.path.join(out_dir, f"{prefix}_{i:04d}.{fmt}") for i in range(len(frames))]
    for path, v in zip(paths, frames):
        write_mesh(path, v, faces)
    return paths


def write_mesh(path: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    """One mesh file, format from the suffix, vertex order kept (:func:`aniformer.meshio.save_mesh`)."""
    meshio.save_mesh(path, vertices, faces)


def preview(path: str, driving: np.ndarray, driving_faces: np.ndarray, target: np.ndarray,
            target_faces: np.ndarray, result: np.ndarray, *, max_rows: int = 6, size: int = 256) -> List[int]:
    """Contact sheet with one row per shown frame: driving | target | result, each column framed by one box (so
    the motion over the frames stays visible). Returns the frame indices shown (at most ``max_rows``, evenly spread
    over the sequence)."""
    from .render import contact_sheet
    T = len(result)
    shown = sorted(set(np.linspace(0, T - 1, min(T, max_rows)).round().astype(int).tolist()))
    rows = [[(driving[i], driving_faces), (target, target_faces), (result[i], target_faces)] for i in shown]
    contact_sheet(rows, path, titles=["driving", "target", "result"], row_labels=[f"frame {i}" for i in shown],
                  width=size, height=size)
    return shown


def earlier_output(out: str, overwrite: bool) -> List[str]:
    """The files of an earlier animation in ``out``, which :func:`animate_files` deletes before writing (so frames of
    two runs never mix). A folder holding anything else is refused, and so is an earlier animation without
    ``overwrite``."""
    if not os.path.exists(out):
        return []
    if not os.path.isdir(out):
        raise RunDirectoryError(f"--out {out} exists and is not a folder")
    entries = sorted(os.listdir(out))
    refuse_unowned_outputs(out, entries, OUTPUT_FILES.fullmatch, "animate",
                           f"an earlier animation ({len(entries)} files)", overwrite)
    return [os.path.join(out, e) for e in entries]


def _triangles(faces: np.ndarray) -> np.ndarray:
    """The faces as a set: each triangle's indices sorted, the triangles sorted (winding and order ignored)."""
    t = np.sort(np.asarray(faces, dtype=np.int64).reshape(-1, 3), axis=1)
    return t[np.lexsort(t.T[::-1])]


def check_template(cfg, checkpoint: str, meshes) -> None:
    """Refuse meshes that are not in the vertex order of the template a ``pool=None`` checkpoint was trained on:
    such a model reads vertex v as the template's vertex v, so another mesh comes out distorted without a word.
    ``meshes``: (path, vertices, faces) triples; a mesh with faces must have the template's (in any order)."""
    from .train import make_bodies
    template = make_bodies(cfg)
    faces = _triangles(template.faces)
    what = f"the {cfg.vertices}-vertex synthetic {cfg.kind} template that {checkpoint} was trained on (pool=None)"
    for path, vertices, mesh_faces in meshes:
        if len(vertices) != cfg.vertices:
            raise ValueError(f"{path} has {len(vertices)} vertices but {what} has {cfg.vertices}: animate meshes "
                             f"of that template, or train with --pool max for meshes of any vertex order")
        if mesh_faces is not None and len(mesh_faces) and not np.array_equal(_triangles(mesh_faces), faces):
            raise ValueError(f"{path} has {len(vertices)} vertices but not the faces of {what}: its vertices are "
                             f"not in the template's order (train with --pool max for meshes of any vertex order)")


def animate_files(target: str, driving: Union[str, Sequence[str]], checkpoint: str, out: str, *,
                  fmt: str = "obj", device: str = "auto", backend: Optional[str] = None,
                  max_rows: int = 6, precision: str = "fp32", cuda_graph: bool = False,
                  overwrite: bool = False) -> dict:
    """The ``aniformer animate`` command: files in, one mesh per frame and ``preview.png`` out, into a new or empty
    folder ``out``, or one holding an earlier animation, which ``overwrite`` replaces (:func:`earlier_output`)."""
    from .train import load_model, resolve_device
    stale = earlier_output(out, overwrite)
    dev = resolve_device(device)
    model, cfg, _ = load_model(checkpoint, dev, backend=backend)
    tv, tf = load_mesh(target)
    frames, dfaces, files = load_sequence(driving)
    if cfg.pool is None:
        if frames.shape[1] != len(tv):
            raise ValueError(f"target {target!r} has {len(tv)} vertices but the driving frames ({files[0]!r}, ...) "
                             f"have {frames.shape[1]}: this checkpoint's model (pool=None) reads driving vertex v as "
                             f"target vertex v, so both meshes need one vertex order")
        check_template(cfg, checkpoint, [(target, tv, tf), (files[0], frames[0], dfaces)])
    result = animate(model, frames, tv, window=cfg.frames, device=dev, origin=cfg.origin, precision=precision,
                     cuda_graph=cuda_graph)
    if not np.isfinite(result).all():
        raise DivergedError(f"{checkpoint}: the model's predictions for {target!r} are not finite; nothing written")
    for path in stale:
        os.remove(path)
    if stale:
        print(f"--overwrite: deleted the earlier animation's {len(stale)} files in {out}", file=sys.stderr)
    paths = write_meshes(out, result, tf, fmt)
    sheet = os.path.join(out, "preview.png")
    shown = preview(sheet, frames, dfaces, tv, tf, result, max_rows=max_rows)
    return {"meshes": paths, "preview": sheet, "preview_frames": shown, "driving": files, "result": result}
