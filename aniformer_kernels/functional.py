"""The public functional ops. Each validates its arguments, asks :mod:`._dispatch` for a backend, and calls that
backend's ``torch.library`` op. Nothing else lives here."""

from __future__ import annotations

from typing import Optional

import torch

from . import _dispatch
from ._checks import check_attention_args, check_spadain_args


def vertex_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, scale: float = 1.0,
                     backend: Optional[str] = None) -> torch.Tensor:
    """Single-head softmax attention over the vertex axis, channels-first.

    ``out[b, :, i] = sum_j softmax_j(scale * q[b, :, i] . k[b, :, j]) * v[b, :, j]``

    Args:
        q, k: ``(B, C, V)``. v: ``(B, Cv, V)``; Cv may differ from C. Same dtype and device; any strides.
        scale: multiplies the logits. AniFormer uses 1.0 (no 1/sqrt(C)).
        backend: ``"auto"``, ``"reference"``, ``"triton"`` or ``"cuda"``; ``None`` reads the environment variable
            ``ANIFORMER_KERNELS_BACKEND`` and defaults to ``"auto"``. An explicit backend that cannot run these
            inputs raises :class:`BackendUnavailableError`.

    Returns:
        ``(B, Cv, V)`` in the dtype of q. Differentiable in q, k and v; no V x V tensor is kept for the backward.
    """
    check_attention_args(q, k, v)
    impl = _dispatch.resolve("vertex_attention", backend, q, k, v)
    out, _ = impl.fn(q, k, v, float(scale))
    return out


def spadain(x: torch.Tensor, cond: torch.Tensor, weight_gamma: torch.Tensor, bias_gamma: torch.Tensor,
            weight_beta: torch.Tensor, bias_beta: torch.Tensor, *, eps: float = 1e-5, relu: bool = False,
            backend: Optional[str] = None) -> torch.Tensor:
    """Spatially-adaptive instance norm: ``act(instance_norm(x) * (Wg @ cond + bg) + (Wb @ cond + bb))``.

    Args:
        x: ``(B, C, V)`` features; normalised over V per (b, c) with the biased variance, no affine.
        cond: ``(B, Cc, V)`` per-vertex condition (the target's xyz, Cc = 3).
        weight_gamma, weight_beta: ``(C, Cc)``; bias_gamma, bias_beta: ``(C,)`` -- the two 1x1 convs of cond.
            A Conv1d weight ``(C, Cc, 1)`` is accepted too.
        eps: added to the variance. relu: apply ReLU to the result (fused).
        backend: as for :func:`vertex_attention`.

    Returns:
        ``(B, C, V)`` in the dtype of x.
    """
    if isinstance(weight_gamma, torch.Tensor) and weight_gamma.dim() == 3 and weight_gamma.shape[-1] == 1:
        weight_gamma = weight_gamma.squeeze(-1)
    if isinstance(weight_beta, torch.Tensor) and weight_beta.dim() == 3 and weight_beta.shape[-1] == 1:
        weight_beta = weight_beta.squeeze(-1)
    check_spadain_args(x, cond, weight_gamma, bias_gamma, weight_beta, bias_beta)
    impl = _dispatch.resolve("spadain", backend, x, cond)
    y, _, _ = impl.fn(x, cond, weight_gamma, bias_gamma, weight_beta, bias_beta, float(eps), bool(relu))
    return y
