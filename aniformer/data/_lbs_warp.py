"""The warp kernel of :mod:`aniformer.data.skinning` (math, grid and numerics there). A module of its own so that
the package imports without warp-lang: skinning.py imports this one and falls back to its reference when that
fails."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..console import init_warp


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


def skin(rest, joint_index, weight, rot, trans, device: str) -> np.ndarray:
    """Contiguous float32/int32 numpy inputs, checked by the caller -> (F, V, 3) float32."""
    init_warp()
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
