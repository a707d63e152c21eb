"""Procedural articulated bodies and motions: the built-in, licence-free stand-in for SMPL/DFAUST (humanoid) and SMAL
(quadruped) that poses the same pose-transfer problem.

Template mesh
    A body is a set of swept tubes (generalised cylinders with elliptical cross-sections and rounded caps), one per
    body region: humanoid = torso+neck+head, 2 arms with hands, 2 legs, 2 feet; quadruped = trunk, neck, head, tail,
    4 legs. Each tube is a closed genus-0 surface (rings × segments grid plus two poles), so the whole mesh is
    *closed*: every edge is shared by exactly two faces, with consistent outward winding. The tubes overlap where
    they meet (limb tops sit inside the trunk): the mesh is a union of closed components, not one connected surface
    (a boolean union is not needed for pose transfer and would cost a mesh-boolean dependency). The ring/segment
    counts are chosen from a target edge length so that the vertex count is just below ``n_vertices``; the remaining
    vertices are added by splitting the longest edges one by one (each split of an edge shared by two faces adds
    one vertex and two faces and keeps the mesh closed). The template topology (faces and the list of splits)
    depends only on (kind, n_vertices), so every identity has the same faces and vertex order.

Identities
    Identity parameters (height, leg/arm/torso ratios, shoulder and hip width, overall girth, belly, chest, limb
    girth, head size; for the quadruped body length, leg length, girth, neck, head and tail) are drawn uniformly per
    identity from ``numpy.random.default_rng([seed, kind, 0, identity])``. They set the skeleton's joint positions
    and the tubes' radius profiles; the rest mesh is rebuilt from them on the fixed topology (the split vertices are
    replayed as edge midpoints). Identities 0..n_train-1 are the training split, the next n_test the test split.

Skeleton and skinning
    The humanoid uses SMPL's 24-joint layout and conventions (y up, facing +z, the body's left at +x, T-pose rest,
    local rotations relative to the parent in the world-aligned rest frame), so the same motions drive SMPL through
    ``loaders.load_smpl_pairs``. The quadruped has 25 joints (spine, neck, head, 3 tail joints, 4 legs × 4).
    Skinning weights: each vertex's distance d_j to the bone segments its body region may follow (a tube only sees
    its own chain and the joints it attaches to, so the inner thigh never follows the other leg), weights
    exp(-(d_j - min_j d_j) / τ) with τ = 1.5 cm × height, top 4, those below 0.01 dropped, normalised to sum 1.

Motions
    A motion is F local joint rotations and a root translation in units of the body's leg length (so a squat lowers
    every body by the right amount). Humanoid types: seen ``walk run jump jumping_jacks wave kick squat punch``;
    quadruped: seen ``walk trot gallop pronk sit look_around tail_wag play_bow``. Each sequence draws its own speed
    (cycles per sequence), amplitude, phase, leading side, lean and arm/tail amplitude from
    ``default_rng([seed, kind, 1, motion])``. Seen motions cycle over the seen types (motion m has type
    ``seen[m % 8]``). Unseen motions differ in type or in parameters: they cycle over 8 families, 4 types never
    seen in training (humanoid ``turn bow lunge arm_circles``, quadruped ``turn rear_up shake dig``) and 4 seen
    types with amplitude ×1.3–1.5 and speed 1.9–2.4 cycles (the seen ranges are 0.7–1.15 and 0.8–1.6).
    Names are ``<type>_<k:02d>`` numbered per type, so with the default 80/20 split ``walk_00``…``walk_09`` are seen
    and ``walk_10``, ``walk_11`` unseen (faster, larger).

Posing: forward kinematics in numpy (F × J 3×3 products, negligible), linear blend skinning in the warp kernel of
``skinning.py``; full sequences are kept in a small LRU cache.
"""

from __future__ import annotations

import heapq
from collections import OrderedDict, defaultdict
from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np

from .skinning import linear_blend_skinning

_KIND_CODE = {"humanoid": 0, "quadruped": 1}
_DEFAULT_VERTICES = {"humanoid": 6890, "quadruped": 3889}
_TOP_K = 4
_CACHE_SEQUENCES = 64


# ---------------------------------------------------------------------------------------------------------------
# rotations
def _axis_rot(axis: str, deg) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about a world axis by ``deg`` degrees (array-like)."""
    a = np.deg2rad(np.asarray(deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    if axis == "x":
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "y":
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


class _Pose:
    """Accumulates per-frame local rotations of J joints; ``turn`` composes a rotation after the current one.

    ``side`` mirrors a left-side call onto the right (x → -x): the joint maps to its mirror and rotations about y
    and z change sign (rotations about x are unchanged by the mirror).
    """

    def __init__(self, n_frames: int, n_joints: int, mirror: Dict[int, int]):
        self.rot = np.tile(np.eye(3), (n_frames, n_joints, 1, 1))
        self.trans = np.zeros((n_frames, 3))
        self.mirror = mirror

    def turn(self, joint: int, axis: str, deg, side: int = 1):
        if side < 0:
            joint = self.mirror.get(joint, joint)
            if axis != "x":
                deg = -np.asarray(deg)
        R = _axis_rot(axis, np.broadcast_to(np.asarray(deg, dtype=np.float64), self.rot.shape[:1]))
        self.rot[:, joint] = R @ self.rot[:, joint]


def _forward_kinematics(joints: np.ndarray, parents: Sequence[int], local_rot: np.ndarray, root_trans: np.ndarray):
    """Skinning transforms (R (F, J, 3, 3), t (F, J, 3)) with posed = R · rest + t, from local rotations.

    G_0 = (R_0, j_0 + root), G_j = G_parent ∘ (R_j, j_j - j_parent); skinning transform = G_j ∘ (I, -j_j).
    """
    F, J = local_rot.shape[:2]
    Rg = np.empty((F, J, 3, 3))
    tg = np.empty((F, J, 3))
    for j in range(J):
        p = parents[j]
        if p < 0:
            Rg[:, j] = local_rot[:, j]
            tg[:, j] = joints[j] + root_trans
        else:
            Rg[:, j] = Rg[:, p] @ local_rot[:, j]
            tg[:, j] = tg[:, p] + Rg[:, p] @ (joints[j] - joints[p])
    t = tg - np.einsum("fjab,jb->fja", Rg, joints)
    return Rg, t


# ---------------------------------------------------------------------------------------------------------------
# tubes
@dataclass
class _Tube:
    start: np.ndarray       # pole at s = 0
    end: np.ndarray         # pole at s = L
    e1: np.ndarray          # cross-section axes (unit, perpendicular to the tube axis)
    knots: np.ndarray       # (n,) positions along the axis, as fractions of L in [0, 1], increasing
    r1: np.ndarray          # (n,) semi-axis along e1 at the knots
    r2: np.ndarray          # (n,) semi-axis along e2
    c2: np.ndarray          # (n,) offset of the section centre along e2
    bones: Tuple[int, ...]  # joints whose bone segments this region's vertices may follow


def _tube(start, end, up, knots, r1, r2, c2=None, bones=()):
    """A tube from ``start`` to ``end``; e2 is ``up`` made perpendicular to the axis, e1 = e2 × axis."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = (end - start) / np.linalg.norm(end - start)
    e2 = np.asarray(up, float) - np.dot(up, axis) * axis
    e2 /= np.linalg.norm(e2)
    e1 = np.cross(e2, axis)
    n = len(knots)
    return _Tube(start, end, e1, np.asarray(knots, float), np.asarray(r1, float), np.asarray(r2, float),
                 np.zeros(n) if c2 is None else np.asarray(c2, float), tuple(bones))


def _smooth_interp(x, xp, fp):
    """Piecewise cosine interpolation: C1 through the knots (zero slope there), monotone between them."""
    x = np.clip(x, xp[0], xp[-1])
    i = np.clip(np.searchsorted(xp, x, side="right") - 1, 0, len(xp) - 2)
    u = (x - xp[i]) / np.maximum(xp[i + 1] - xp[i], 1e-12)
    w = 0.5 - 0.5 * np.cos(np.pi * u)
    return fp[i] * (1 - w) + fp[i + 1] * w


def _ring_params(n_ring: int) -> np.ndarray:
    """Ring positions in (0, 1): half uniform, half Chebyshev, so the rounded caps get denser rings."""
    x = np.arange(1, n_ring + 1) / (n_ring + 1)
    return 0.5 * x + 0.5 * (1 - np.cos(np.pi * x)) / 2


def _tube_vertices(t: _Tube, n_ring: int, n_seg: int) -> np.ndarray:
    L = float(np.linalg.norm(t.end - t.start))
    axis = (t.end - t.start) / L
    e2 = np.cross(axis, t.e1)
    u = _ring_params(n_ring)
    r1 = _smooth_interp(u, t.knots, t.r1)
    r2 = _smooth_interp(u, t.knots, t.r2)
    c2 = _smooth_interp(u, t.knots, t.c2)
    # rounded caps: within one end radius of a pole the section shrinks like a quarter ellipse
    s = u * L
    cap0 = min(t.r1[0], t.r2[0], 0.45 * L)
    cap1 = min(t.r1[-1], t.r2[-1], 0.45 * L)
    shrink = np.ones_like(s)
    m0, m1 = s < cap0, (L - s) < cap1
    shrink[m0] = np.sqrt(1 - (1 - s[m0] / cap0) ** 2)
    shrink[m1] = np.minimum(shrink[m1], np.sqrt(1 - (1 - (L - s[m1]) / cap1) ** 2))
    theta = 2 * np.pi * np.arange(n_seg) / n_seg
    centre = t.start + s[:, None] * axis + c2[:, None] * e2
    ring = (centre[:, None, :]
            + (shrink * r1)[:, None, None] * np.cos(theta)[None, :, None] * t.e1
            + (shrink * r2)[:, None, None] * np.sin(theta)[None, :, None] * e2)
    poles = np.stack([t.start + _smooth_interp(0.0, t.knots, t.c2) * e2,
                      t.end + _smooth_interp(1.0, t.knots, t.c2) * e2])
    return np.concatenate([ring.reshape(-1, 3), poles])


def _tube_faces(n_ring: int, n_seg: int) -> np.ndarray:
    """Triangles of a rings × segments grid closed by two pole fans (vertex n_ring*n_seg: start, +1: end)."""
    k = np.arange(n_ring - 1)[:, None]
    j = np.arange(n_seg)[None, :]
    a, b = k * n_seg + j, k * n_seg + (j + 1) % n_seg
    c, d = a + n_seg, b + n_seg
    quads = np.stack([np.stack([a, b, d], -1), np.stack([a, d, c], -1)], 2).reshape(-1, 3)
    p0, p1 = n_ring * n_seg, n_ring * n_seg + 1
    jj = np.arange(n_seg)
    fan0 = np.stack([np.full(n_seg, p0), (jj + 1) % n_seg, jj], -1)
    last = (n_ring - 1) * n_seg
    fan1 = np.stack([np.full(n_seg, p1), last + jj, last + (jj + 1) % n_seg], -1)
    return np.concatenate([quads, fan0, fan1])


def _signed_volume(v, f) -> float:
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)


# ---------------------------------------------------------------------------------------------------------------
# template topology
@dataclass
class _Topology:
    rings: List[Tuple[int, int]]     # (n_ring, n_seg) per tube
    flip: List[bool]                 # reverse the winding of this tube (to make it outward)
    splits: List[Tuple[int, int]]    # edge midpoints appended after the tube vertices, in order
    faces: np.ndarray                # (F, 3) int64
    region: np.ndarray               # (V,) tube index of every vertex


def _tube_counts(tubes: List[_Tube], h: float) -> List[Tuple[int, int]]:
    out = []
    for t in tubes:
        L = float(np.linalg.norm(t.end - t.start))
        r = float(np.mean(np.sqrt((t.r1 ** 2 + t.r2 ** 2) / 2)))
        out.append((max(3, int(round(L / h))), max(6, int(round(2 * np.pi * r / h)))))
    return out


def _split_longest_edges(verts: np.ndarray, faces: np.ndarray, n_extra: int):
    """Split the longest edge ``n_extra`` times (midpoint, both adjacent faces halved, winding kept)."""
    pts = [p for p in verts]
    faces = [list(f) for f in faces]
    edge_faces = defaultdict(list)
    for fi, f in enumerate(faces):
        for i in range(3):
            a, b = f[i], f[(i + 1) % 3]
            edge_faces[(min(a, b), max(a, b))].append(fi)

    def key_len(a, b):
        # rounded so that ties break on the vertex ids, not on the last bits of a platform's arithmetic
        return -round(float(np.linalg.norm(pts[a] - pts[b])), 6)

    heap = [(key_len(*e), e[0], e[1]) for e in edge_faces]
    heapq.heapify(heap)
    splits = []
    while len(splits) < n_extra:
        _, a, b = heapq.heappop(heap)
        fs = edge_faces.pop((a, b), None)
        if fs is None:      # stale entry: this edge was split already
            continue
        m = len(pts)
        pts.append((pts[a] + pts[b]) / 2)
        splits.append((a, b))
        new_edges = [(a, m), (m, b)]
        for fi in fs:
            f = faces[fi]
            i = next(i for i in range(3) if {f[i], f[(i + 1) % 3]} == {a, b})
            p, q, r = f[i], f[(i + 1) % 3], f[(i + 2) % 3]
            nf = len(faces)
            faces[fi] = [p, m, r]
            faces.append([m, q, r])
            qr = (min(q, r), max(q, r))
            edge_faces[qr] = [nf if x == fi else x for x in edge_faces[qr]]
            edge_faces[(min(p, m), max(p, m))].append(fi)
            edge_faces[(min(m, q), max(m, q))].append(nf)
            edge_faces[(min(m, r), max(m, r))].extend([fi, nf])
            new_edges.append((m, r))
        for e in new_edges:
            e = (min(e), max(e))
            heapq.heappush(heap, (key_len(*e), e[0], e[1]))
    return splits, np.asarray(faces, dtype=np.int64)


def _build_topology(tubes: List[_Tube], n_vertices: int) -> _Topology:
    def total(h):
        return sum(r * s + 2 for r, s in _tube_counts(tubes, h))

    lo, hi = 1e-4, 10.0           # total(h) decreases with h: find the smallest h whose count still fits
    minimum = total(hi)
    if n_vertices < minimum:
        raise ValueError(f"n_vertices={n_vertices} is below this body's minimum of {minimum}")
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if total(mid) > n_vertices else (lo, mid)
    rings = _tube_counts(tubes, hi)
    verts, faces, region, flip, off = [], [], [], [], 0
    for ti, (t, (nr, ns)) in enumerate(zip(tubes, rings)):
        v, f = _tube_vertices(t, nr, ns), _tube_faces(nr, ns)
        flip.append(_signed_volume(v, f) < 0)
        faces.append((f[:, ::-1] if flip[-1] else f) + off)
        verts.append(v)
        region.append(np.full(len(v), ti))
        off += len(v)
    verts = np.concatenate(verts)
    splits, faces = _split_longest_edges(verts, np.concatenate(faces), n_vertices - len(verts))
    region = np.concatenate(region + [np.zeros(len(splits), dtype=np.int64)])
    for k, (a, _) in enumerate(splits):
        region[off + k] = region[a]
    return _Topology(rings, flip, splits, faces, region)


def _assemble(tubes: List[_Tube], topo: _Topology) -> np.ndarray:
    v = [_tube_vertices(t, nr, ns) for t, (nr, ns) in zip(tubes, topo.rings)]
    pts = list(np.concatenate(v))
    for a, b in topo.splits:
        pts.append((pts[a] + pts[b]) / 2)
    return np.asarray(pts)


def _skinning_weights(verts, region, tubes, seg_start, seg_end, tau):
    """Top-K normalised weights exp(-(d - d_min)/τ) over the bone segments each vertex's region may follow."""
    ab = seg_end - seg_start
    t = np.einsum("vjc,jc->vj", verts[:, None, :] - seg_start[None], ab) / np.maximum((ab ** 2).sum(-1), 1e-12)
    closest = seg_start[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    d = np.linalg.norm(verts[:, None, :] - closest, axis=-1)
    allowed = np.zeros((len(tubes), len(seg_start)), bool)
    for i, tb in enumerate(tubes):
        allowed[i, list(tb.bones)] = True
    d = np.where(allowed[region], d, np.inf)
    idx = np.argsort(d, axis=1, kind="stable")[:, :_TOP_K]
    dk = np.take_along_axis(d, idx, 1)
    w = np.exp(-(dk - dk[:, :1]) / tau)      # the nearest bone has weight 1 before normalising
    w[~np.isfinite(dk) | (w < 1e-2)] = 0.0  # cut the tails: mid-bone vertices then follow their bone rigidly
    w /= w.sum(1, keepdims=True)
    return idx.astype(np.int32), w.astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------
# humanoid
_H_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
_H_MIRROR = {1: 2, 4: 5, 7: 8, 10: 11, 13: 14, 16: 17, 18: 19, 20: 21, 22: 23}
_H_MIRROR.update({v: k for k, v in list(_H_MIRROR.items())})
# joints: 0 pelvis, 1/2 hips, 3 spine1, 4/5 knees, 6 spine2, 7/8 ankles, 9 spine3, 10/11 feet (balls), 12 neck,
# 13/14 collars, 15 head, 16/17 shoulders, 18/19 elbows, 20/21 wrists, 22/23 hands (SMPL's order; left first)
_H_SEEN = ("walk", "run", "jump", "jumping_jacks", "wave", "kick", "squat", "punch")
_H_NEW = ("turn", "bow", "lunge", "arm_circles")
_H_FAST = ("walk", "run", "kick", "wave")

_H_RANGES = dict(height=(0.85, 1.15), leg=(0.9, 1.1), arm=(0.9, 1.1), torso=(0.9, 1.1), shoulder=(0.85, 1.15),
                 hip=(0.85, 1.2), girth=(0.8, 1.35), belly=(0.85, 1.4), chest=(0.9, 1.2), limb=(0.85, 1.25),
                 head=(0.9, 1.1), neck=(0.8, 1.2))


def _humanoid(p: Dict[str, float]):
    """Joints (24, 3), bone segments (24, 2, 3), leg length and tubes of a humanoid with parameters ``p``."""
    h, g = p["height"], p["girth"]
    lg, ar, to = p["leg"] * h, p["arm"] * h, p["torso"] * h
    sw, limb = p["shoulder"] * h, p["limb"] * g ** 0.5 * h
    hx, thigh, shin, ank = 0.09 * p["hip"] * h, 0.42 * lg, 0.42 * lg, 0.08 * h
    J = np.zeros((24, 3))
    J[7], J[8] = (hx * 0.95, ank, 0), (-hx * 0.95, ank, 0)
    J[4], J[5] = J[7] + (0.05 * hx, shin, 0), J[8] + (-0.05 * hx, shin, 0)
    J[1], J[2] = (hx, J[4, 1] + thigh, 0), (-hx, J[5, 1] + thigh, 0)
    J[0] = (0, J[1, 1] + 0.05 * h, -0.01 * h)
    J[3] = J[0] + (0, 0.11 * to, 0.0)
    J[6] = J[3] + (0, 0.13 * to, 0.0)
    J[9] = J[6] + (0, 0.13 * to, 0.0)
    sy = J[9, 1] + 0.11 * to
    J[12] = (0, sy + 0.03 * h, -0.01 * h)
    J[15] = J[12] + (0, 0.09 * p["neck"] * h, 0.01 * h)
    for s, (c, sh, el, wr, ha) in ((1, (13, 16, 18, 20, 22)), (-1, (14, 17, 19, 21, 23))):
        J[c] = (s * 0.07 * sw, sy - 0.01 * h, -0.01 * h)
        J[sh] = (s * 0.18 * sw, sy, -0.01 * h)
        J[el] = J[sh] + (s * 0.28 * ar, 0, 0)
        J[wr] = J[el] + (s * 0.25 * ar, 0, 0)
        J[ha] = J[wr] + (s * 0.09 * ar, 0, 0)
    J[10], J[11] = J[7] + (0, -0.05 * h, 0.13 * h), J[8] + (0, -0.05 * h, 0.13 * h)
    head_top = J[15] + (0, 0.21 * p["head"] * h, 0)
    tips = {10: J[10] + (0, -0.005 * h, 0.07 * h), 11: J[11] + (0, -0.005 * h, 0.07 * h), 15: head_top,
            22: J[22] + (0.09 * ar, 0, 0), 23: J[23] + (-0.09 * ar, 0, 0)}
    child = {0: 3, 1: 4, 2: 5, 3: 6, 4: 7, 5: 8, 6: 9, 7: 10, 8: 11, 9: 12, 12: 15, 13: 16, 14: 17, 16: 18,
             17: 19, 18: 20, 19: 21, 20: 22, 21: 23}
    seg = np.stack([np.stack([J[j], J[child[j]] if j in child else tips[j]]) for j in range(24)])

    tubes = []
    # torso + neck + head, vertical; knots at absolute heights, radii (x: width, z: depth)
    y0, y1 = J[1, 1] - 0.07 * h, head_top[1]
    be, ch, hd = g * p["belly"], g * p["chest"], p["head"] * h
    ky = [y0, J[1, 1] + 0.03 * h, J[3, 1], J[6, 1], J[9, 1], sy - 0.01 * h, J[12, 1], J[15, 1],
          J[15, 1] + 0.06 * hd / h, J[15, 1] + 0.13 * hd / h, y1]
    rx = [0.14 * g * p["hip"], 0.17 * g * p["hip"], 0.14 * be, 0.15 * (be + ch) / 2, 0.16 * ch, 0.16 * sw / h * ch,
          0.055 * p["neck"] ** -0.3, 0.06, 0.085 * p["head"], 0.09 * p["head"], 0.07 * p["head"]]
    rz = [0.10 * g, 0.115 * g, 0.10 * be, 0.11 * (be + ch) / 2, 0.12 * ch, 0.10 * ch,
          0.055 * p["neck"] ** -0.3, 0.065, 0.10 * p["head"], 0.10 * p["head"], 0.08 * p["head"]]
    cz = [-0.01, -0.015 * g, 0.01 * (be - 1) * 4, 0.0, 0.0, -0.01, 0.0, 0.01, 0.015, 0.01, 0.0]
    kn = (np.asarray(ky) - y0) / (y1 - y0)
    tubes.append(_tube((0, y0, -0.01 * h), (0, y1, 0.0), (0, 0, 1), kn, np.multiply(rx, h), np.multiply(rz, h),
                       np.multiply(cz, h), bones=(0, 3, 6, 9, 12, 15, 13, 14, 1, 2)))
    for s, (hp, kn_, an, ft, c, sh, el, wr, ha) in ((1, (1, 4, 7, 10, 13, 16, 18, 20, 22)),
                                                   (-1, (2, 5, 8, 11, 14, 17, 19, 21, 23))):
        # leg: from inside the pelvis down to just below the ankle
        top, bot = J[hp] + (0, 0.07 * h, 0), J[an] + (0, -0.02 * h, 0)
        Ll = top[1] - bot[1]
        ky = np.array([top[1], J[hp, 1] - 0.05 * h, J[kn_, 1] + 0.05 * h, J[kn_, 1], J[kn_, 1] - 0.12 * h,
                       J[an, 1] + 0.03 * h, bot[1]])
        r = np.array([0.085, 0.085, 0.058, 0.052, 0.058, 0.038, 0.04]) * limb * p["hip"] ** 0.3
        cz = np.array([0, 0, 0, 0, -0.012, 0, 0]) * h
        tubes.append(_tube(top, bot, (0, 0, 1), (top[1] - ky) / Ll, r, r * np.array([1, 1, 1, 1, 1.1, 1.1, 1.1]),
                           cz, bones=(0, hp, kn_, an)))
        # foot: heel to toe tip
        heel = J[an] + (0, -0.035 * h, -0.06 * h)
        tip = tips[ft]
        tubes.append(_tube(heel, tip, (0, 1, 0), [0, 0.3, 0.7, 1.0],
                           np.array([0.035, 0.045, 0.05, 0.045]) * h, np.array([0.04, 0.05, 0.025, 0.02]) * h,
                           bones=(an, ft)))
        # arm: from inside the chest to the finger tips; e1 = depth, e2 = up
        st = np.array([s * 0.07 * sw, sy - 0.015 * h, -0.01 * h])
        tip = seg[ha, 1]
        La = abs(tip[0] - st[0])
        kx = np.abs(np.array([st[0], J[sh, 0], J[el, 0] - s * 0.1 * ar, J[el, 0], J[el, 0] + s * 0.08 * ar,
                              J[wr, 0], J[ha, 0], tip[0]]) - st[0]) / La
        rz_ = np.array([0.05, 0.055, 0.045, 0.037, 0.04, 0.028, 0.045, 0.04]) * limb
        ry_ = np.array([0.06, 0.06, 0.045, 0.037, 0.04, 0.024, 0.016, 0.012]) * limb
        tubes.append(_tube(st, tip, (0, 1, 0), kx, rz_, ry_, bones=(9, c, sh, el, wr, ha)))
    return J, seg, J[1, 1], tubes


def _humanoid_motion(mtype: str, q: Dict[str, float], tau: np.ndarray) -> _Pose:
    """Local rotations and root translation (in leg lengths) of one humanoid motion at times ``tau`` in [0, 1)."""
    P = _Pose(len(tau), 24, _H_MIRROR)
    a, side = q["amp"], q["side"]
    th = 2 * np.pi * q["speed"] * tau + q["phase"]
    c = np.sin(th)
    arms_down = 75.0

    def arms_at_sides(deg=arms_down):
        P.turn(16, "z", -deg), P.turn(16, "z", -deg, side=-1)

    if mtype in ("walk", "run"):
        run = mtype == "run"
        hip, knee, arm = (40 if run else 25) * a, (80 if run else 40) * a, (35 if run else 20) * a * q["arm"]
        for s, ph in ((1, 0.0), (-1, np.pi)):
            cs = np.sin(th + ph)
            P.turn(1, "x", -hip * cs, side=s)
            P.turn(4, "x", 5 + knee * (0.5 + 0.5 * np.sin(th + ph + 1.2)) ** 2, side=s)
            P.turn(7, "x", 10 * a * np.sin(th + ph - 0.5), side=s)
            P.turn(16, "z", -arms_down, side=s)
            P.turn(16, "x", arm * cs, side=s)        # arms swing against the legs
            P.turn(18, "y", -(80 if run else 15), side=s)
        P.turn(3, "x", q["lean"] + (8 if run else 0))
        P.turn(6, "y", 6 * a * c)
        P.trans[:, 1] = (0.04 if run else 0.012) * a * np.cos(2 * th)
    elif mtype == "jump":
        p = (q["speed"] * tau + q["phase"] / (2 * np.pi)) % 1.0
        air = np.clip((p - 0.35) / 0.5, 0, 1)
        lift = np.sin(np.pi * air) * (air > 0) * (air < 1)
        crouch = sum(np.exp(-((p - m) / 0.09) ** 2) for m in (-0.05, 0.2, 0.95, 1.2))
        for s in (1, -1):
            P.turn(1, "x", -50 * a * crouch, side=s)
            P.turn(4, "x", 75 * a * crouch, side=s)
            P.turn(7, "x", -25 * a * crouch, side=s)
            P.turn(16, "z", -(arms_down - 150 * lift * q["arm"]), side=s)
            P.turn(16, "x", 40 * crouch, side=s)
        P.turn(3, "x", 20 * a * crouch)
        P.trans[:, 1] = 0.35 * a * lift - 0.18 * a * crouch
    elif mtype == "jumping_jacks":
        s01 = 0.5 - 0.5 * np.cos(th)
        for s in (1, -1):
            P.turn(16, "z", -arms_down + (145 * q["arm"]) * s01, side=s)
            P.turn(1, "z", 16 * a * s01, side=s)
            P.turn(7, "z", -12 * a * s01, side=s)
        P.trans[:, 1] = 0.05 * a * np.abs(np.sin(th))
    elif mtype == "wave":
        P.turn(16, "z", -arms_down, side=-side)
        P.turn(16, "z", 30 + 20 * a, side=side)
        P.turn(18, "z", 70 + 25 * a * np.sin(2 * th), side=side)
        P.turn(20, "z", 15 * a * np.sin(2 * th + 0.6), side=side)
        P.turn(6, "z", 3 * a * c * side)
    elif mtype == "kick":
        p = (q["speed"] * tau + q["phase"] / (2 * np.pi)) % 1.0
        k = np.sin(np.pi * p) ** 2
        P.turn(1, "x", -(55 + 30 * a) * k, side=side)
        P.turn(4, "x", 70 * np.sin(np.pi * p) ** 2 * (1 - k ** 2) + 5, side=side)
        P.turn(4, "x", 10 * k, side=-side)
        arms_at_sides(50 + 20 * (1 - a))
        P.turn(3, "x", -12 * k)
    elif mtype == "squat":
        d = (0.5 - 0.5 * np.cos(th)) * a
        hf, kf = 95 * d, 115 * d
        for s in (1, -1):
            P.turn(1, "x", -hf, side=s)
            P.turn(4, "x", kf, side=s)
            P.turn(7, "x", -(kf - hf), side=s)
            P.turn(16, "y", -75 * d * q["arm"], side=s)
        P.turn(3, "x", 25 * d)
        hr, kr = np.deg2rad(hf), np.deg2rad(kf)
        P.trans[:, 1] = (np.cos(hr) + np.cos(kr - hr)) / 2 - 1       # legs of two equal halves fold
        P.trans[:, 2] = -0.25 * d
    elif mtype == "punch":
        p = (q["speed"] * tau + q["phase"] / (2 * np.pi)) % 1.0
        for s, centre in ((side, 0.25), (-side, 0.75)):
            pk = a * sum(np.exp(-((p - centre + k) / 0.09) ** 2) for k in (-1, 0, 1))   # periodic bump
            P.turn(16, "z", -60 * (1 - pk), side=s)
            P.turn(16, "y", -(30 + 60 * pk), side=s)
            P.turn(18, "y", -(110 * (1 - pk) + 5), side=s)
            P.turn(6, "y", 18 * pk * s)
        P.turn(1, "x", -10), P.turn(4, "x", 15), P.turn(4, "x", 15, side=-1)
    elif mtype == "turn":
        total = (90 + 120 * a) * side
        P.turn(0, "y", total * (tau - np.sin(2 * np.pi * tau) / (2 * np.pi)))
        for s, ph in ((1, 0.0), (-1, np.pi)):
            st = np.maximum(0, np.sin(2 * th + ph))
            P.turn(1, "x", -20 * a * st, side=s)
            P.turn(4, "x", 35 * a * st, side=s)
        arms_at_sides()
    elif mtype == "bow":
        b = np.sin(np.pi * ((q["speed"] * tau) % 1.0)) ** 2 * a
        # the pelvis tips forward about the hips and the hips extend by as much, so the legs stay upright
        P.turn(0, "x", 25 * b)
        P.turn(1, "x", -25 * b), P.turn(1, "x", -25 * b, side=-1)
        for j in (3, 6, 9):
            P.turn(j, "x", 15 * b)
        P.turn(15, "x", 15 * b)
        arms_at_sides(85)
        P.turn(16, "x", -20 * b), P.turn(16, "x", -20 * b, side=-1)
    elif mtype == "lunge":
        d = (0.5 - 0.5 * np.cos(th)) * a
        P.turn(1, "x", -70 * d, side=side), P.turn(4, "x", 90 * d, side=side), P.turn(7, "x", -20 * d, side=side)
        P.turn(1, "x", 30 * d, side=-side), P.turn(4, "x", 60 * d, side=-side)
        arms_at_sides(80)
        P.trans[:, 1] = -0.28 * d
    elif mtype == "arm_circles":
        for s in (1, -1):
            P.turn(16, "z", -10 + 30 * a * np.sin(th), side=s)
            P.turn(16, "y", 30 * a * np.cos(th), side=s)
    else:  # pragma: no cover - the tables above only name the types handled here
        raise ValueError(mtype)
    return P


# ---------------------------------------------------------------------------------------------------------------
# quadruped
# joints: 0 pelvis, 1 spine1, 2 spine2, 3 chest, 4 neck, 5 head, 6-8 tail, front legs L 9-12 / R 13-16
# (shoulder, elbow, wrist, paw), hind legs L 17-20 / R 21-24 (hip, knee, hock, paw); facing +z, y up
_Q_PARENTS = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 3, 9, 10, 11, 3, 13, 14, 15, 0, 17, 18, 19, 0, 21, 22, 23]
_Q_MIRROR = {9 + i: 13 + i for i in range(4)}
_Q_MIRROR.update({17 + i: 21 + i for i in range(4)})
_Q_MIRROR.update({v: k for k, v in list(_Q_MIRROR.items())})
_Q_SEEN = ("walk", "trot", "gallop", "pronk", "sit", "look_around", "tail_wag", "play_bow")
_Q_NEW = ("turn", "rear_up", "shake", "dig")
_Q_FAST = ("walk", "trot", "gallop", "tail_wag")
_Q_RANGES = dict(size=(0.8, 1.2), body=(0.85, 1.2), leg=(0.8, 1.2), girth=(0.8, 1.3), neck=(0.8, 1.25),
                 head=(0.85, 1.2), tail=(0.6, 1.4))


def _quadruped(p: Dict[str, float]):
    h, g = p["size"], p["girth"]
    bl, Hl = 0.75 * p["body"] * h, 0.42 * p["leg"] * h
    J = np.zeros((25, 3))
    zb, zf = -bl / 2, bl / 2
    J[0] = (0, Hl + 0.05 * h, zb)
    J[1] = (0, Hl + 0.06 * h, zb + bl / 3)
    J[2] = (0, Hl + 0.065 * h, zb + 2 * bl / 3)
    J[3] = (0, Hl + 0.06 * h, zf)
    nd = np.array([0, 0.7, 0.7]) * 0.22 * p["neck"] * h
    J[4] = J[3] + (0, 0.04 * h, 0.04 * h)
    J[5] = J[4] + nd
    J[6] = J[0] + (0, 0.02 * h, -0.06 * h)
    td = np.array([0, 0.5, -0.85]) * 0.12 * p["tail"] * h
    J[7], J[8] = J[6] + td, J[6] + 2 * td
    tail_tip = J[6] + 3 * td
    for base, z, top in ((9, zf - 0.02 * h, Hl), (13, zf - 0.02 * h, Hl), (17, zb + 0.04 * h, Hl),
                         (21, zb + 0.04 * h, Hl)):
        x = (0.08 if base in (9, 17) else -0.08) * g ** 0.5 * h
        for i, frac in enumerate((1.0, 0.6, 0.25, 0.06)):
            J[base + i] = (x, top * frac, z)
    head_dir = np.array([0, -0.25, 1.0]) / np.linalg.norm([0, -0.25, 1.0])
    nose = J[5] + head_dir * 0.2 * p["head"] * h
    child = {0: 1, 1: 2, 2: 3, 3: 4, 4: 5, 6: 7, 7: 8}
    tips = {5: nose, 8: tail_tip}
    for b in (9, 13, 17, 21):
        child.update({b: b + 1, b + 1: b + 2, b + 2: b + 3})
        tips[b + 3] = J[b + 3] + (0, -0.05 * h, 0.02 * h)
    seg = np.stack([np.stack([J[j], J[child[j]] if j in child else tips[j]]) for j in range(25)])
    tubes = []
    st, en = (0, J[0, 1], zb - 0.12 * h), (0, J[3, 1], zf + 0.1 * h)
    Lb = en[2] - st[2]
    kz = (np.array([st[2], zb, J[1, 2], J[2, 2], zf, en[2]]) - st[2]) / Lb
    tubes.append(_tube(st, en, (0, 1, 0), kz, np.array([0.09, 0.11, 0.10, 0.11, 0.12, 0.10]) * g * h,
                       np.array([0.10, 0.12, 0.11, 0.13, 0.15, 0.12]) * g * h,
                       np.array([0.0, 0.0, 0.0, -0.01, -0.02, -0.01]) * g * h,
                       bones=(0, 1, 2, 3, 6, 9, 13, 17, 21, 4)))
    nst, nen = J[3] + (0, -0.02 * h, -0.04 * h), J[5] + nd / np.linalg.norm(nd) * 0.03 * h
    tubes.append(_tube(nst, nen, (0, 0, 1), [0, 0.4, 1.0], np.array([0.08, 0.065, 0.055]) * g ** 0.5 * h,
                       np.array([0.09, 0.07, 0.055]) * g ** 0.5 * h, bones=(3, 4, 5)))
    hst = J[5] - head_dir * 0.07 * p["head"] * h
    tubes.append(_tube(hst, nose, (0, 1, 0), [0, 0.35, 0.6, 1.0], np.array([0.07, 0.075, 0.045, 0.035]) * p["head"] * h,
                       np.array([0.07, 0.08, 0.045, 0.035]) * p["head"] * h, bones=(4, 5)))
    tubes.append(_tube(J[6] - td * 0.3, tail_tip, (0, 0, 1), [0, 0.5, 1.0],
                       np.array([0.03, 0.025, 0.012]) * g ** 0.5 * h, np.array([0.03, 0.025, 0.012]) * g ** 0.5 * h,
                       bones=(0, 6, 7, 8)))
    for b, body_joint in ((9, 3), (13, 3), (17, 0), (21, 0)):
        top, bot = J[b] + (0, 0.08 * h, 0), tips[b + 3]
        kn = (top[1] - np.array([top[1], J[b, 1], J[b + 1, 1], J[b + 2, 1], J[b + 3, 1], bot[1]])) / (top[1] - bot[1])
        r = np.array([0.06, 0.055, 0.04, 0.03, 0.035, 0.03]) * g ** 0.5 * h
        if b >= 17:
            r = r * np.array([1.25, 1.2, 1.05, 1.0, 1.0, 1.0])
        tubes.append(_tube(top, bot, (0, 0, 1), kn, r, r * 1.1, bones=(body_joint, b, b + 1, b + 2, b + 3)))
    return J, seg, Hl, tubes


def _quadruped_motion(mtype: str, q: Dict[str, float], tau: np.ndarray) -> _Pose:
    P = _Pose(len(tau), 25, _Q_MIRROR)
    a, side = q["amp"], q["side"]
    th = 2 * np.pi * q["speed"] * tau + q["phase"]
    gaits = {"walk": (0.25, 0.75, 0.0, 0.5, 20), "trot": (0.0, 0.5, 0.5, 0.0, 28),
             "gallop": (0.0, 0.1, 0.5, 0.6, 40), "pronk": (0.0, 0.0, 0.0, 0.0, 0)}

    def legs(phases, amp):
        for (b, s), ph in zip(((9, 1), (9, -1), (17, 1), (17, -1)), phases):
            x = th + 2 * np.pi * ph
            P.turn(b, "x", -amp * np.sin(x), side=s)
            P.turn(b + 1, "x", (1 if b == 9 else -1) * 0.8 * amp * np.maximum(0, np.sin(x + 1.0)), side=s)
            P.turn(b + 2, "x", (-1 if b == 9 else 1) * 0.5 * amp * np.maximum(0, np.sin(x + 1.5)), side=s)

    if mtype in gaits:
        lf, rf, lh, rh, amp = gaits[mtype]
        if mtype == "pronk":
            crouch = np.maximum(0, -np.sin(th)) * a
            for b in (9, 17):
                for s in (1, -1):
                    P.turn(b + 1, "x", (35 if b == 9 else -35) * crouch, side=s)
                    P.turn(b + 2, "x", (-30 if b == 9 else 30) * crouch, side=s)
            P.trans[:, 1] = 0.3 * a * np.maximum(0, np.sin(th)) - 0.1 * crouch
        else:
            legs((lf, rf, lh, rh), amp * a)
            P.turn(6, "x", -10 + 15 * q["tail"] * np.sin(2 * th))
            if mtype == "gallop":
                for j in (1, 2):
                    P.turn(j, "x", 8 * a * np.sin(th))
                P.trans[:, 1] = 0.08 * a * np.sin(th) ** 2
            P.turn(4, "x", 5 * a * np.sin(2 * th))
    elif mtype == "sit":
        d = (0.5 - 0.5 * np.cos(th)) * a
        P.turn(0, "x", -35 * d)
        P.turn(3, "x", 20 * d)
        for s in (1, -1):
            P.turn(17, "x", -70 * d, side=s), P.turn(18, "x", -50 * d, side=s), P.turn(19, "x", 100 * d, side=s)
            P.turn(9, "x", 30 * d, side=s)
        P.trans[:, 1] = -0.35 * d
    elif mtype == "look_around":
        P.turn(4, "y", 45 * a * np.sin(th))
        P.turn(5, "x", 20 * a * np.sin(2 * th + 0.5))
    elif mtype == "tail_wag":
        for j in (6, 7, 8):
            P.turn(j, "y", 25 * a * q["tail"] * np.sin(2 * th + 0.5 * (j - 6)))
        P.turn(1, "y", 5 * a * np.sin(2 * th))
    elif mtype == "play_bow":
        d = (0.5 - 0.5 * np.cos(th)) * a
        for s in (1, -1):
            P.turn(9, "x", -45 * d, side=s), P.turn(10, "x", 60 * d, side=s)
        P.turn(3, "x", 25 * d), P.turn(4, "x", -25 * d)
        P.turn(6, "x", -30 * d)
    elif mtype == "turn":
        P.turn(0, "y", (90 + 120 * a) * side * (tau - np.sin(2 * np.pi * tau) / (2 * np.pi)))
        legs(gaits["walk"][:4], 15 * a)
    elif mtype == "rear_up":
        d = np.sin(np.pi * ((q["speed"] * tau) % 1.0)) ** 2 * a
        P.turn(0, "x", -45 * d)
        for s in (1, -1):
            P.turn(9, "x", -60 * d, side=s), P.turn(10, "x", 70 * d, side=s)
            P.turn(17, "x", 45 * d, side=s)
        P.turn(4, "x", 30 * d)
    elif mtype == "shake":
        w = np.sin(4 * th) * a
        for j, amp in ((1, 12), (2, 12), (3, 10), (4, 15), (6, 25)):
            P.turn(j, "z", amp * w)
    elif mtype == "dig":
        P.turn(3, "x", 15 * a)
        for s, ph in ((1, 0.0), (-1, np.pi)):
            P.turn(9, "x", -50 * a * np.maximum(0, np.sin(2 * th + ph)), side=s)
            P.turn(10, "x", 60 * a * np.maximum(0, np.sin(2 * th + ph + 0.8)), side=s)
    else:  # pragma: no cover
        raise ValueError(mtype)
    return P


_KINDS = {
    "humanoid": dict(parents=_H_PARENTS, ranges=_H_RANGES, build=_humanoid, motion=_humanoid_motion,
                     seen=_H_SEEN, new=_H_NEW, fast=_H_FAST, scale="height"),
    "quadruped": dict(parents=_Q_PARENTS, ranges=_Q_RANGES, build=_quadruped, motion=_quadruped_motion,
                      seen=_Q_SEEN, new=_Q_NEW, fast=_Q_FAST, scale="size"),
}


class MotionLibrary:
    """The procedural motions of one kind: names, per-sequence parameters, and per-frame local joint rotations.

    Motion ``m`` < n_seen is seen (type ``seen[m % 8]``); the next n_unseen cycle over the unseen families (see the
    module docstring). Shared by :class:`SyntheticBodies` and the SMPL source in ``loaders``.
    """

    def __init__(self, kind: str, n_frames: int, seed: int, n_seen: int = 80, n_unseen: int = 20):
        self.kind, self.n_frames, self.seed = kind, int(n_frames), int(seed)
        spec = _KINDS[kind]
        self._build = spec["motion"]
        self.seen = list(range(n_seen))
        self.unseen = list(range(n_seen, n_seen + n_unseen))
        families = [(t, False) for t in spec["new"]] + [(t, True) for t in spec["fast"]]
        table = [(spec["seen"][m % len(spec["seen"])], False) for m in range(n_seen)]
        table += [families[u % len(families)] for u in range(n_unseen)]
        count: Dict[str, int] = defaultdict(int)
        self._table = []
        for t, out_of_range in table:
            self._table.append((t, out_of_range, count[t]))
            count[t] += 1
        self._cache: Dict[int, _Pose] = {}

    def __len__(self):
        return len(self._table)

    def _check(self, motion):
        if not 0 <= motion < len(self._table):
            raise IndexError(f"motion {motion} out of range [0, {len(self._table)})")

    def name(self, motion: int) -> str:
        self._check(motion)
        t, _, k = self._table[motion]
        return f"{t}_{k:02d}"

    def type(self, motion: int) -> str:
        self._check(motion)
        return self._table[motion][0]

    def parameters(self, motion: int) -> Dict[str, float]:
        """Per-sequence variation: speed (cycles per sequence), amp, phase, side, lean (deg), arm, tail."""
        self._check(motion)
        _, out_of_range, _ = self._table[motion]
        rng = np.random.default_rng([self.seed, _KIND_CODE[self.kind], 1, motion])
        q = dict(speed=rng.uniform(0.8, 1.6), amp=rng.uniform(0.7, 1.15), phase=rng.uniform(0, 2 * np.pi),
                 side=float(rng.choice([-1, 1])), lean=rng.uniform(-3, 8), arm=rng.uniform(0.6, 1.2),
                 tail=rng.uniform(0.5, 1.5))
        if out_of_range:
            q["speed"], q["amp"] = rng.uniform(1.9, 2.4), rng.uniform(1.3, 1.5)
        return q

    def local(self, motion: int, frames=None):
        """(local rotations (F, J, 3, 3), root translation in leg lengths (F, 3)) at ``frames`` (all if None)."""
        self._check(motion)
        if motion not in self._cache:
            tau = np.arange(self.n_frames) / self.n_frames
            self._cache[motion] = self._build(self._table[motion][0], self.parameters(motion), tau)
        P = self._cache[motion]
        sel = slice(None) if frames is None else np.asarray(frames)
        return P.rot[sel], P.trans[sel]


# ---------------------------------------------------------------------------------------------------------------
class SyntheticBodies:
    """Procedural bodies of one kind, their splits, and their motions (see the module docstring for the model).

    ``rest(i)`` (V, 3) and ``sequence(i, m)`` (n_frames, V, 3) are float32 numpy; ``posed(i, m, frames)`` poses
    only the listed frames. Everything is a deterministic function of (kind, n_vertices, n_frames, seed) and the
    split sizes; ``device`` is the warp device the skinning kernel runs on.
    """

    def __init__(self, kind: str = "humanoid", n_vertices: int = None, n_frames: int = 30, seed: int = 0,
                 n_train_identities: int = 16, n_test_identities: int = 8, n_seen_motions: int = 80,
                 n_unseen_motions: int = 20, device: str = "cpu"):
        if kind not in _KINDS:
            raise ValueError(f"kind must be one of {sorted(_KINDS)}, got {kind!r}")
        if n_frames < 1:
            raise ValueError(f"n_frames must be positive, got {n_frames}")
        self.kind, self.seed, self.n_frames, self.device = kind, int(seed), int(n_frames), device
        self._spec = _KINDS[kind]
        self.n_vertices = int(_DEFAULT_VERTICES[kind] if n_vertices is None else n_vertices)
        self.train_identities = list(range(n_train_identities))
        self.test_identities = list(range(n_train_identities, n_train_identities + n_test_identities))
        self.seen_motions = list(range(n_seen_motions))
        self.unseen_motions = list(range(n_seen_motions, n_seen_motions + n_unseen_motions))
        self.motions = MotionLibrary(kind, self.n_frames, self.seed, n_seen_motions, n_unseen_motions)
        mean = {k: 1.0 for k in self._spec["ranges"]}
        _, _, _, tubes = self._spec["build"](mean)
        self._topology = _build_topology(tubes, self.n_vertices)
        self.faces = self._topology.faces
        self._identities: Dict[int, tuple] = {}
        self._sequences: "OrderedDict[Tuple[int, int], np.ndarray]" = OrderedDict()

    # --- identities ----------------------------------------------------------------------------------------------
    def identity_parameters(self, identity: int) -> Dict[str, float]:
        n = len(self.train_identities) + len(self.test_identities)
        if not 0 <= identity < n:
            raise IndexError(f"identity {identity} out of range [0, {n})")
        rng = np.random.default_rng([self.seed, _KIND_CODE[self.kind], 0, identity])
        return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in self._spec["ranges"].items()}

    def _identity(self, identity: int):
        if identity not in self._identities:
            p = self.identity_parameters(identity)
            joints, seg, leg, tubes = self._spec["build"](p)
            verts = _assemble(tubes, self._topology)
            idx, w = _skinning_weights(verts, self._topology.region, tubes, seg[:, 0], seg[:, 1],
                                       0.015 * p[self._spec["scale"]])
            self._identities[identity] = (verts.astype(np.float32), joints, leg, idx, w)
        return self._identities[identity]

    def rest(self, identity: int) -> np.ndarray:
        return self._identity(identity)[0].copy()

    def skinning_weights(self, identity: int) -> Tuple[np.ndarray, np.ndarray]:
        """(joint indices (V, 4) int32, weights (V, 4) float32) of ``identity``."""
        _, _, _, idx, w = self._identity(identity)
        return idx.copy(), w.copy()

    def joints(self, identity: int) -> np.ndarray:
        """Rest-pose joint positions (J, 3) of ``identity``."""
        return self._identity(identity)[1].copy()

    # --- posing --------------------------------------------------------------------------------------------------
    def skinning_transforms(self, identity: int, motion: int, frames=None):
        """(R (F, J, 3, 3), t (F, J, 3)) posing ``identity``'s rest mesh by ``motion`` at ``frames`` (all if None)."""
        _, joints, leg, _, _ = self._identity(identity)
        rot, trans = self.motions.local(motion, frames)
        return _forward_kinematics(joints, self._spec["parents"], rot, trans * leg)

    def posed(self, identity: int, motion: int, frames: Sequence[int]) -> np.ndarray:
        """``identity`` posed by ``motion`` at the listed frames: (len(frames), V, 3) float32."""
        frames = np.asarray(frames, dtype=np.int64)
        if frames.size and (frames.min() < 0 or frames.max() >= self.n_frames):
            raise IndexError(f"frames must lie in [0, {self.n_frames}), got {frames.tolist()}")
        key = (identity, motion)
        if key in self._sequences:
            self._sequences.move_to_end(key)
            return self._sequences[key][frames]
        verts, _, _, idx, w = self._identity(identity)
        R, t = self.skinning_transforms(identity, motion, frames)
        return linear_blend_skinning(verts, idx, w, R, t, device=self.device)

    def sequence(self, identity: int, motion: int) -> np.ndarray:
        """``identity`` posed by every frame of ``motion``: (n_frames, V, 3) float32, a fresh copy of an LRU-cached
        array (so callers may modify it, and torch.from_numpy gets a writable array)."""
        key = (identity, motion)
        if key not in self._sequences:
            self._sequences[key] = self.posed(identity, motion, np.arange(self.n_frames))
            if len(self._sequences) > _CACHE_SEQUENCES:
                self._sequences.popitem(last=False)
        self._sequences.move_to_end(key)
        return self._sequences[key].copy()

    def motion_name(self, motion: int) -> str:
        return self.motions.name(motion)

    def __repr__(self):
        return (f"SyntheticBodies(kind={self.kind!r}, n_vertices={self.n_vertices}, n_frames={self.n_frames}, "
                f"seed={self.seed}, identities={len(self.train_identities)}+{len(self.test_identities)}, "
                f"motions={len(self.seen_motions)}+{len(self.unseen_motions)})")
