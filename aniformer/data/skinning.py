"""Linear blend skinning (LBS) as a warp kernel, plus the numpy reference the tests compare it with.

Math, for rest vertices v (V, 3), K influences per vertex (joint index j[v, k], weight w[v, k], Σ_k w = 1) and per
frame f and joint J a rigid skinning transform (R[f, J] (3, 3), t[f, J] (3,)) that maps the rest pose to the posed
one (``R = R_global``, ``t = t_global - R_global · joint_rest``)::

    out[f, v] = Σ_k w[v, k] · (R[f, j[v, k]] · v + t[f, j[v, k]])

Grid: one warp thread per (frame, vertex), ``dim = (F, V)``; each thread reads K (index, weight) pairs and K
transforms and writes one vec3. Numerics: float32 throughout (rotations are orthonormal and weights sum to one, so
the result's error is a few ulps of the coordinates). The kernel runs on any warp device ("cpu", "cuda:N"); the
module is compiled once per device and cached by warp in its kernel cache (~/.cache/warp).
"""

from __future__ import annotations

import numpy as np
import warp as wp


@wp.kernel
def _lbs_fwd(rest: wp.array(dtype=wp.vec3),
             joint_index: wp.array2d(dtype=wp.int32),
             weight: wp.array2d(dtype=wp.float32),
             rot: wp.array2d(dtype=wp.mat33),
             trans: wp.array2d(dtype=wp.vec3),
             out: wp.array2d(dtype=wp.vec3)):
    f, v = wp.tid()
    p = rest[v]
    acc = wp.vec3(0.0, 0.0, 0.0)
    for k in range(joint_index.shape[1]):
        j = joint_index[v, k]
        acc += weight[v, k] * (rot[f, j] * p + trans[f, j])
    out[f, v] = acc


def _check(rest, joint_index, weight, rot, trans):
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise ValueError(f"rest must be (V, 3), got {rest.shape}")
    V = rest.shape[0]
    if joint_index.shape != weight.shape or joint_index.ndim != 2 or joint_index.shape[0] != V:
        raise ValueError(f"joint_index and weight must both be (V={V}, K), got {joint_index.shape} and {weight.shape}")
    if rot.ndim != 4 or rot.shape[2:] != (3, 3) or trans.shape != rot.shape[:3]:
        raise ValueError(f"rotations must be (F, J, 3, 3) and translations (F, J, 3), got {rot.shape} and {trans.shape}")
    J = rot.shape[1]
    if joint_index.size and (joint_index.min() < 0 or joint_index.max() >= J):
        raise ValueError(f"joint_index must lie in [0, {J}), got [{joint_index.min()}, {joint_index.max()}]")


def linear_blend_skinning(rest, joint_index, weight, rotations, translations, device: str = "cpu") -> np.ndarray:
    """Pose ``rest`` (V, 3) by F frames of per-joint transforms with the warp kernel; returns (F, V, 3) float32.

    ``joint_index`` (V, K) int, ``weight`` (V, K) float, ``rotations`` (F, J, 3, 3), ``translations`` (F, J, 3);
    ``device`` is a warp device string ("cpu", "cuda", "cuda:0").
    """
    rest = np.ascontiguousarray(rest, dtype=np.float32)
    joint_index = np.ascontiguousarray(joint_index, dtype=np.int32)
    weight = np.ascontiguousarray(weight, dtype=np.float32)
    rot = np.ascontiguousarray(rotations, dtype=np.float32)
    trans = np.ascontiguousarray(translations, dtype=np.float32)
    _check(rest, joint_index, weight, rot, trans)
    F, V = rot.shape[0], rest.shape[0]
    out = wp.empty((F, V), dtype=wp.vec3, device=device)
    wp.launch(_lbs_fwd, dim=(F, V), device=device,
              inputs=[wp.array(rest, dtype=wp.vec3, device=device),
                      wp.array(joint_index, dtype=wp.int32, device=device),
                      wp.array(weight, dtype=wp.float32, device=device),
                      wp.array(rot, dtype=wp.mat33, device=device),
                      wp.array(trans, dtype=wp.vec3, device=device)],
              outputs=[out])
    return out.numpy().reshape(F, V, 3)


def linear_blend_skinning_reference(rest, joint_index, weight, rotations, translations) -> np.ndarray:
    """The same math in float64 numpy (the oracle of the tests); returns (F, V, 3) float64."""
    rest = np.asarray(rest, dtype=np.float64)
    joint_index = np.asarray(joint_index)
    weight = np.asarray(weight, dtype=np.float64)
    rot = np.asarray(rotations, dtype=np.float64)
    trans = np.asarray(translations, dtype=np.float64)
    _check(rest, joint_index, weight, rot, trans)
    R = rot[:, joint_index]                                   # (F, V, K, 3, 3)
    t = trans[:, joint_index]                                 # (F, V, K, 3)
    posed = np.einsum("fvkij,vj->fvki", R, rest) + t          # each influence's rigid image of the vertex
    return np.einsum("vk,fvki->fvi", weight, posed)
