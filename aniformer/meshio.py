"""Mesh files read as stored and written so that they read back exactly: OBJ, PLY and OFF triangle meshes.

:func:`load_mesh` returns the file's vertex list in its order, with nothing merged, split or dropped (a vertex no
face uses stays; a UV seam adds no vertex, as texture coordinates are not vertices), and refuses non-finite
coordinates, naming the file and the vertex. OBJ and OFF are parsed here; PLY through ``trimesh``
(``process=False``), its vertex count checked against the header's, and the header's counts checked against the
file's size before anything is read. :func:`save_mesh` writes float32 values with 9 significant digits, which read
back bit for bit.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Tuple, Union

import numpy as np

PathLike = Union[str, os.PathLike]
MESH_SUFFIXES = (".obj", ".ply", ".off")


def check_faces(faces, n_vertices, where):
    """``faces`` as an int64 (F, 3) array indexing ``n_vertices`` vertices; else a ``ValueError`` naming ``where``."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{where}: faces must be an integer (F, 3) array, got {faces.dtype} {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise ValueError(f"{where}: face indices must lie in [0, {n_vertices}), got [{faces.min()}, {faces.max()}]")
    return faces.astype(np.int64)


def natural_key(path: PathLike):
    """Sort key of a file name with its digit runs compared as numbers: frame2 before frame10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", Path(path).name)]


def _check_vertices(verts: np.ndarray, where) -> np.ndarray:
    bad = np.flatnonzero(~np.isfinite(verts).all(axis=1))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{where}: vertex {i} (0-based) has a non-finite coordinate {tuple(verts[i].tolist())}"
                         + (f", and {bad.size - 1} more vertices too" if bad.size > 1 else ""))
    return verts


def _read_obj(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """The ``v`` lines in file order and the ``f`` lines fan-triangulated (``a/b/c`` tokens read as their vertex
    index, negative indices counted back from the last vertex read). Texture coordinates and normals are ignored,
    so a UV seam shares its vertices as the ``v`` list does."""
    verts, faces = [], []
    with open(path, "r", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            tokens = line.split()
            if not tokens or tokens[0] not in ("v", "f"):
                continue
            try:
                if tokens[0] == "v":
                    if len(tokens) < 4:
                        raise ValueError
                    verts.append((float(tokens[1]), float(tokens[2]), float(tokens[3])))
                else:
                    idx = [int(t.split("/")[0]) for t in tokens[1:]]
                    if len(idx) < 3 or 0 in idx:
                        raise ValueError
                    idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                    faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
            except ValueError:
                raise ValueError(f"{path}: line {lineno} is not a valid OBJ {tokens[0]!r} line: "
                                 f"{line.strip()[:80]!r}") from None
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def _read_off(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """An (C)OFF file: the declared vertex and face counts, checked against the lines present."""
    with open(path, "r", errors="replace") as f:
        lines = [ln.split("#")[0].split() for ln in f]
    lines = [t for t in lines if t]
    if not lines or lines[0][0] not in ("OFF", "COFF"):
        raise ValueError(f"{path}: not an OFF file (the first line must be OFF)")
    head = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    body = lines[1:] if lines[0][1:] else lines[2:]
    try:
        nv, nf = int(head[0]), int(head[1])
    except (IndexError, ValueError):
        raise ValueError(f"{path}: no vertex and face counts after the OFF header") from None
    if nv < 0 or nf < 0 or nv + nf > len(body):
        raise ValueError(f"{path}: declares {nv} vertices and {nf} faces but holds {len(body)} data lines")
    try:
        verts = np.array([[float(x) for x in t[:3]] for t in body[:nv]], dtype=np.float64).reshape(nv, 3)
        faces = []
        for t in body[nv:nv + nf]:
            n = int(t[0])
            idx = [int(x) for x in t[1:1 + n]]
            if n < 3 or len(idx) != n:
                raise ValueError
            faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, n - 1))
    except ValueError:
        raise ValueError(f"{path}: a vertex or face line is malformed") from None
    return verts, np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def _ply_vertex_count(path: Path) -> int:
    """The vertex count a PLY header declares, checked against the file's size (no reader allocates for a count the
    file cannot hold)."""
    with open(path, "rb") as f:
        header = f.read(64 * 1024)
    end = header.find(b"end_header")
    if not header.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    counts = dict(re.findall(rb"element\s+(\w+)\s+(\d+)", header[:end]))
    nv, nf = int(counts.get(b"vertex", 0)), int(counts.get(b"face", 0))
    binary = b"binary" in header[:end].split(b"\n", 2)[1]
    least = nv * (12 if binary else 6) + nf * (13 if binary else 8)   # 3 floats / "x y z\n"; "3 i j k\n"
    if least > os.path.getsize(path):
        raise ValueError(f"{path}: the header declares {nv} vertices and {nf} faces, more than its "
                         f"{os.path.getsize(path)} bytes can hold")
    return nv


def load_mesh(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """One OBJ, PLY or OFF triangle mesh, read as stored: (vertices (V, 3) float32 in the file's order, faces (F, 3)
    int64); polygons are fan-triangulated. No vertex is merged, split or dropped (one an OBJ face never uses
    included). Non-finite coordinates are refused, naming the file and the vertex."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: expected an OBJ, PLY or OFF triangle mesh, got suffix {path.suffix!r}"
                         + (" (STL stores no shared vertices)" if suffix == ".stl" else ""))
    if suffix == ".obj":
        verts, faces = _read_obj(path)
    elif suffix == ".off":
        verts, faces = _read_off(path)
    else:
        import trimesh
        declared = _ply_vertex_count(path)
        try:
            mesh = trimesh.load(path, process=False, force="mesh")
        except Exception as e:  # trimesh raises many types for malformed files
            raise ValueError(f"{path}: could not be read as a triangle mesh ({type(e).__name__}: {e})") from None
        verts = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))))
        faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))))
        if len(verts) != declared:
            raise ValueError(f"{path}: the header declares {declared} vertices but {len(verts)} were read")
    if len(verts) == 0 or len(faces) == 0:
        raise ValueError(f"{path}: expected a triangle mesh with vertices and faces, found {len(verts)} vertices "
                         f"and {len(faces)} faces")
    verts = _check_vertices(np.asarray(verts, dtype=np.float32), path)
    return verts, check_faces(faces, len(verts), str(path))


def save_mesh(path: PathLike, vertices, faces):
    """Write a triangle mesh as OBJ, PLY or OFF (by suffix), vertices in their order as float32 values that
    :func:`load_mesh` reads back exactly (9 significant digits in the text formats)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: expected an .obj, .ply or .off file name")
    verts = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    faces = check_faces(faces, len(verts), str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".ply":
        import trimesh
        trimesh.Trimesh(verts.astype(np.float64), faces, process=False).export(path)
        return
    with open(path, "w") as f:
        if suffix == ".off":
            f.write(f"OFF\n{len(verts)} {len(faces)} 0\n")
            np.savetxt(f, verts, fmt="%.9g")
            np.savetxt(f, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")
        else:
            np.savetxt(f, verts, fmt="v %.9g %.9g %.9g")
            np.savetxt(f, faces + 1, fmt="f %d %d %d")
