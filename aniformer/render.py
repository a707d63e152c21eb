"""Headless previews: a warp ray caster for triangle meshes (no OpenGL, no display) and a PNG contact sheet.

Camera: orthographic, looking along -z' where (x', y', z') is the world frame turned by ``azimuth`` about y and
then ``elevation`` about x' (azimuth = elevation = 0 looks at the front of a body that faces +z, y up). The image
frames the axis-aligned box ``bounds`` (default: the mesh's own bounding box): the box's projection is centred
and scaled uniformly to fill ``1 - 2·margin`` of the smaller image side. Pass the same ``bounds`` to every frame
of a sequence to keep the framing fixed.

Shading: Lambert, two-sided (|n·l|, so the winding of the input does not matter), with a fixed light from the
upper front-left of the camera, plus ambient: ``colour · (ambient + (1 - ambient)·|n·l|)``; background elsewhere.

Grid: one warp thread per pixel, ``dim = (H, W)``; each casts one ray with ``wp.mesh_query_ray`` against the mesh's
BVH (built by ``wp.Mesh``). Pixel (i, j) samples the point at the pixel centre: x' = (j + 0.5 - W/2)/s,
y' = (H/2 - i - 0.5)/s around the framed centre, with s pixels per world unit. Numerics: float32 rays; the result
is quantised to uint8.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import warp as wp

from .console import init_warp


@wp.kernel
def _raycast_fwd(mesh: wp.uint64, centre: wp.vec3, right: wp.vec3, up: wp.vec3, view: wp.vec3,
                 pixel: float, depth: float, light: wp.vec3, colour: wp.vec3, background: wp.vec3,
                 ambient: float, out: wp.array2d(dtype=wp.vec3)):
    i, j = wp.tid()
    H = out.shape[0]
    W = out.shape[1]
    x = (float(j) + 0.5 - 0.5 * float(W)) * pixel
    y = (0.5 * float(H) - float(i) - 0.5) * pixel
    origin = centre + x * right + y * up - depth * view
    q = wp.mesh_query_ray(mesh, origin, view, 2.0 * depth)
    if q.result:
        lam = wp.abs(wp.dot(q.normal, light))
        out[i, j] = colour * (ambient + (1.0 - ambient) * lam)
    else:
        out[i, j] = background


def _camera(azimuth: float, elevation: float):
    """(right, up, view) unit vectors of the camera for the given angles in degrees."""
    a, e = np.deg2rad(azimuth), np.deg2rad(elevation)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    R = Ry @ Rx
    return R @ np.array([1.0, 0, 0]), R @ np.array([0, 1.0, 0]), R @ np.array([0, 0, -1.0])


def render(vertices, faces, width: int = 256, height: int = 256, azimuth: float = 0.0, elevation: float = 0.0,
           bounds=None, margin: float = 0.05, colour=(0.75, 0.78, 0.85), background=(1.0, 1.0, 1.0),
           ambient: float = 0.25, device: str = "cpu") -> np.ndarray:
    """Ray-cast a triangle mesh (vertices (V, 3), faces (F, 3)) to an (height, width, 3) uint8 image.

    ``bounds`` = (lo (3,), hi (3,)) is the box to frame (default: the mesh's); the rest is in the module docstring.
    Accepts numpy arrays or torch tensors (channels-last vertices).
    """
    init_warp()
    verts = np.ascontiguousarray(_numpy(vertices), dtype=np.float32)
    tri = np.ascontiguousarray(_numpy(faces), dtype=np.int32)
    if verts.ndim != 2 or verts.shape[1] != 3 or tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0:
        raise ValueError(f"render needs vertices (V, 3) and faces (F, 3), got {verts.shape} and {tri.shape}")
    lo, hi = (verts.min(0), verts.max(0)) if bounds is None else (np.asarray(bounds[0]), np.asarray(bounds[1]))
    right, up, view = _camera(azimuth, elevation)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    px, py = corners @ right, corners @ up
    extent = max(px.max() - px.min(), py.max() - py.min(), 1e-9)
    scale = (1 - 2 * margin) * min(width, height) / extent        # pixels per world unit
    centre = ((px.max() + px.min()) / 2) * right + ((py.max() + py.min()) / 2) * up + (corners.mean(0) @ view) * view
    depth = float(np.linalg.norm(hi - lo)) + 1.0 + float(np.abs(verts - centre).max())
    # the light comes from the upper front-left of the camera
    light = -view * 0.8 + up * 0.45 - right * 0.4
    light /= np.linalg.norm(light)
    mesh = wp.Mesh(points=wp.array(verts, dtype=wp.vec3, device=device),
                   indices=wp.array(tri.reshape(-1), dtype=wp.int32, device=device))
    out = wp.empty((height, width), dtype=wp.vec3, device=device)
    wp.launch(_raycast_fwd, dim=(height, width), device=device,
              inputs=[mesh.id, wp.vec3(*centre), wp.vec3(*right), wp.vec3(*up), wp.vec3(*view), 1.0 / scale,
                      depth, wp.vec3(*light), wp.vec3(*colour), wp.vec3(*background), ambient],
              outputs=[out])
    img = out.numpy().reshape(height, width, 3)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def render_mesh(vertices, faces, size: int = 256, **kwargs) -> np.ndarray:
    """``render`` to a square ``size`` × ``size`` image (the preview cell of ``aniformer animate``)."""
    return render(vertices, faces, width=size, height=size, **kwargs)


def _numpy(x):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def contact_sheet(rows: Sequence[Sequence], path, titles: Sequence[str] = None, row_labels: Sequence[str] = None,
                  cell_inches: float = 2.2, dpi: int = 100, framing: str = "column", **render_kwargs) -> Path:
    """Save a PNG grid: one row per frame, one column per item (e.g. driving | target | result).

    Each cell is an (H, W, 3) uint8 image or a (vertices, faces) pair, which is rendered with ``render``
    (``render_kwargs`` passed on). ``framing`` chooses the box that mesh cells frame: ``"column"`` (default) one box
    per column, the union over its rows, so that motion over the frames stays visible (a jump goes up); ``"sheet"``
    one box for all; ``"cell"`` each mesh its own. ``titles`` label the columns, ``row_labels`` the rows.
    Returns the path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = [list(r) for r in rows]
    if not rows or not rows[0]:
        raise ValueError("contact_sheet needs at least one row with one cell")
    n_cols = len(rows[0])
    if any(len(r) != n_cols for r in rows):
        raise ValueError(f"every row needs {n_cols} cells, got {[len(r) for r in rows]}")
    if titles is not None and len(titles) != n_cols:
        raise ValueError(f"{len(titles)} titles for {n_cols} columns")
    if row_labels is not None and len(row_labels) != len(rows):
        raise ValueError(f"{len(row_labels)} row labels for {len(rows)} rows")
    if framing not in ("column", "sheet", "cell"):
        raise ValueError(f"framing must be 'column', 'sheet' or 'cell', got {framing!r}")
    boxes = {}
    for c in range(n_cols):
        meshes = [_numpy(r[c][0]) for r in rows if isinstance(r[c], tuple)]
        if meshes:
            boxes[c] = (np.min([m.min(0) for m in meshes], 0), np.max([m.max(0) for m in meshes], 0))
    if framing == "sheet" and boxes:
        lo, hi = np.min([b[0] for b in boxes.values()], 0), np.max([b[1] for b in boxes.values()], 0)
        boxes = {c: (lo, hi) for c in boxes}
    fig = Figure(figsize=(cell_inches * n_cols, cell_inches * len(rows)), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), n_cols, squeeze=False)
    for r, row in enumerate(rows):
        for c, cell in enumerate(row):
            if isinstance(cell, tuple):
                kw = dict(render_kwargs)
                if framing != "cell":
                    kw.setdefault("bounds", boxes[c])
                img = render(*cell, **kw)
            else:
                img = np.asarray(cell)
            ax = axes[r, c]
            ax.imshow(img)
            ax.set_xticks([]), ax.set_yticks([])
            for s in ax.spines.values():
                s.set_visible(False)
            if r == 0 and titles is not None:
                ax.set_title(titles[c], fontsize=10)
            if c == 0 and row_labels is not None:
                ax.set_ylabel(row_labels[r], fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
