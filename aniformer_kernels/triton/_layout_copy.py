"""Layout copies of logical (B, C, V) tensors between channels-first and channels-last memory, in tiles.

``torch``'s ``copy_`` between the two layouts reads or writes one side with a stride of C or V elements: on an H200
the attention's channels-first operands and output (B = 6, C = 1,024, V = 6,890, bf16; about 680 MB per forward)
added 0.185 ms per frame to a 0.398 ms forward that way, near 0.6 TB/s. A tile kernel reads and writes both sides
along their unit strides (Triton specialises a stride of 1 and stages the tile through shared memory between the
two).

:func:`relayout` is the differentiable form the 1x1 convs and the modules use to change an activation's layout: its
backward puts the gradient back into the input's layout with the same kernel."""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._host import cdiv

#: dtypes the tile kernel copies; others take torch's copy.
DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


@triton.jit
def _copy_tiles(X, Y, C, V, sx_b, sx_c, sx_v, sy_b, sy_c, sy_v, BLOCK_C: tl.constexpr, BLOCK_V: tl.constexpr):
    """Y[b, c, i] = X[b, c, i] for one BLOCK_C x BLOCK_V tile (grid (cdiv(C, BLOCK_C), cdiv(V, BLOCK_V), B))."""
    offs_c = tl.program_id(0) * BLOCK_C + tl.arange(0, BLOCK_C)
    offs_v = tl.program_id(1) * BLOCK_V + tl.arange(0, BLOCK_V)
    b = tl.program_id(2).to(tl.int64)
    m = (offs_c < C)[:, None] & (offs_v < V)[None, :]
    x = tl.load(X + b * sx_b + offs_c[:, None] * sx_c + offs_v[None, :] * sx_v, mask=m)
    tl.store(Y + b * sy_b + offs_c[:, None] * sy_c + offs_v[None, :] * sy_v, x, mask=m)


def copy_into(dst: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """dst[...] = src for two (B, C, V) tensors of one dtype and device, any strides; returns dst."""
    B, C, V = src.shape
    _copy_tiles[(cdiv(C, 64), cdiv(V, 64), B)](src, dst, C, V, *src.stride(), *dst.stride(), BLOCK_C=64,
                                                BLOCK_V=64, num_warps=4)
    return dst


def _empty(x: torch.Tensor, channels_last: bool) -> torch.Tensor:
    B, C, V = x.shape
    if channels_last:
        return torch.empty((B, V, C), dtype=x.dtype, device=x.device).transpose(1, 2)
    return torch.empty((B, C, V), dtype=x.dtype, device=x.device)


def dense_copy(x: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """x (B, C, V) copied into dense channels-last (a contiguous (B, V, C) tensor returned as its transpose) or
    channels-first memory: always a copy, not differentiable (the attention's operand copies; :func:`relayout`
    for activations)."""
    return copy_into(_empty(x, channels_last), x)


def _is_channels_last(x: torch.Tensor) -> bool:
    return x.transpose(1, 2).is_contiguous()


class _Relayout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, channels_last):
        ctx.back_to_channels_last = _is_channels_last(x) and not x.is_contiguous()
        return dense_copy(x, channels_last)

    @staticmethod
    def backward(ctx, g):
        want_cl = ctx.back_to_channels_last
        if (_is_channels_last(g) if want_cl else g.is_contiguous()) or g.dtype not in DTYPES:
            return g, None
        return _Relayout.apply(g, want_cl), None       # differentiable again (double backward)


def supports(x: torch.Tensor) -> bool:
    """Whether :func:`relayout` copies ``x`` with the tile kernel (a 3-d CUDA tensor of a :data:`DTYPES` dtype)."""
    return x.is_cuda and x.dim() == 3 and x.dtype in DTYPES


def relayout(x: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """``x`` (B, C, V) copied into dense channels-last (memory (B, V, C)) or channels-first memory by the tile kernel,
    differentiable; the caller has checked :func:`supports` and that x is not in that layout already. The gradient
    returns channels-last where x was channels-last, else contiguous."""
    return _Relayout.apply(x, channels_last)
