"""TF32 attention as float16 tensor-core attention on power-of-two-scaled operands (forward and backward).

Why: TF32 keeps 10 explicit mantissa bits of each float32 operand and accumulates in float32; float16 keeps the same
10 bits (rounded to nearest, where TF32 conversion may truncate) in a narrower exponent range. So float16 MMAs with
float32 accumulation compute the same products to the same precision as TF32 ones, at twice the tensor-core rate
(H100: 787 TFLOP/s measured in bf16/fp16 GEMMs against 433 in TF32), and they run the fused score kernels that
float16 inputs take (:func:`.heuristics.fused_scores`), where float32 inputs under TF32 had only the GEMM path
(123 TFLOP/s at C = 1,024, V = 6,890 on the H100). What is left is the range, which exact
power-of-two scales restore (a multiplication by 2^n changes no mantissa bit):

* q and k are scaled by 2^a and 2^-a, a chosen so that their largest magnitudes meet: q'^T k' = q^T k exactly, so
  the kernels' ``scale`` and the softmax statistics (lse) are those of the unscaled problem. Both maxima are then
  sqrt(max|q| max|k|), inside float16's range while max|q| max|k| < 2^30; beyond that the logits themselves exceed
  TF32's resolution by far (an error of ~2^-11 |S|), and the overflow shows as inf/NaN in the output, never as a
  finite wrong value.
* v is scaled so that its largest column norm max_j ||v[:, j]|| lies in [2^6, 2^7); the output (a convex
  combination of v's columns, accumulated in float32) is written in float32 and scaled back.
* dO is scaled likewise, with |scale| folded in: then |dP - delta| <= 2 max_i ||dO'[:, i]|| max_j ||v'[:, j]|| |scale|
  < 2^15 (Cauchy-Schwarz; out's columns are convex combinations of v's), so dS' = scale P (dP' - delta') cannot
  overflow float16. dq, dk, dv come out of float32 accumulation in float32 and are scaled back.

Elements far below a tensor's maximum fall into float16's subnormals (below 2^-14), where the absolute rounding is
2^-25 in scaled units instead of TF32's relative 2^-11: their products are then off by at most 2^-25 times the other
factor, far below the error TF32 makes on the large products of the same dot product.

Every scale is a device tensor (frexp of an on-device reduction): no host synchronisation, so the path runs under
CUDA-graph capture. The backward recomputes the forward's scales from the same q, k, v (the same reductions, the
same result). Cost beyond the float16 attention (B = 6, V = 6,890, C = Cv = 1,024): the reductions read q, k, v
once (4 bytes per element), the conversions read them again and write float16 copies (6), the output's rescale
reads and writes it (8); ~0.5 ms of the ~3 ms forward at the H100's copy rate. Memory: the float16 copies, (2C + Cv)
x B x V x 2 bytes forward (half the inputs' size) and dO's as well backward, beyond the float16 path's own.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from . import _chunked, _chunked_bwd_kernels
from ._host import cdiv

#: Largest column norm of the scaled v and dO: in [2^(TOP-1), 2^TOP).
TOP = 7


def _pow2_scale(x: torch.Tensor, top: int) -> torch.Tensor:
    """The power of two s (a float32 device scalar) with x * s in [2^(top-1), 2^top) for a non-negative float32
    device scalar x (s = 2^top for x = 0; inf and NaN leave s finite, so they propagate)."""
    e = torch.frexp(x)[1]                                # x = m 2^e, m in [0.5, 1)
    return torch.ldexp(torch.ones_like(x), top - e)


def _column_norm_max(x: torch.Tensor) -> torch.Tensor:
    """max over (b, i) of ||x[b, :, i]|| (float32 scalar): the vector norm over the channel axis, in any layout."""
    return torch.linalg.vector_norm(x, 2, dim=1).amax()


def _qk_scales(q: torch.Tensor, k: torch.Tensor):
    """(2^a, 2^-a) with a = floor((e_k - e_q) / 2), e_x the binary exponent of max|x|: the scaled maxima meet."""
    eq = torch.frexp(torch.linalg.vector_norm(q, float("inf")))[1]
    ek = torch.frexp(torch.linalg.vector_norm(k, float("inf")))[1]
    a = torch.div(ek - eq, 2, rounding_mode="floor")
    one = torch.ones((), dtype=torch.float32, device=q.device)
    return torch.ldexp(one, a), torch.ldexp(one, -a)


@triton.jit
def _scale_half(X, S, Y, C, V, sx_b, sx_c, sx_v, sy_b, sy_c, sy_v, BLOCK_C: tl.constexpr, BLOCK_V: tl.constexpr):
    """Y[b, c, i] = float16(X[b, c, i] * S) for X (B, C, V) float32 and Y (B, C, V) float16, any strides (the unit
    one is specialised, so the tile's loads and stores are vectorised along it), S a float32 device scalar;
    grid (cdiv(C, BLOCK_C), cdiv(V, BLOCK_V), B). The product is rounded once, from float32."""
    offs_c = tl.program_id(0) * BLOCK_C + tl.arange(0, BLOCK_C)
    offs_v = tl.program_id(1) * BLOCK_V + tl.arange(0, BLOCK_V)
    b = tl.program_id(2).to(tl.int64)
    m = (offs_c < C)[:, None] & (offs_v < V)[None, :]
    x = tl.load(X + b * sx_b + offs_c[:, None] * sx_c + offs_v[None, :] * sx_v, mask=m)
    tl.store(Y + b * sy_b + offs_c[:, None] * sy_c + offs_v[None, :] * sy_v, (x * tl.load(S)).to(tl.float16), mask=m)


def _half(x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """float16 x * s in one pass (float32 product, rounded once), channels-last whatever x's layout (the layout the
    fused kernels read in place, so the pass is also their copy). A Triton pass: ``torch.mul(x, s, out=y)`` into
    float16 takes TensorIterator's casting path, which is not vectorised (``elementwise_kernel<128, 4>``: 1.05 ms
    of the TF32 model's 13.4 ms of device time per forward, B·T = 6, V = 6,890, H200; ~1.6 TB/s if it is all these
    casts)."""
    B, C, V = x.shape
    y = torch.empty((B, V, C), dtype=torch.float16, device=x.device).transpose(1, 2)
    _scale_half[(cdiv(C, 64), cdiv(V, 64), B)](x, s, y, C, V, *x.stride(), *y.stride(), BLOCK_C=64,
                                                           BLOCK_V=64, num_warps=4)
    return y


def _operands(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor):
    sq, sk = _qk_scales(q, k)
    sv = _pow2_scale(_column_norm_max(v), TOP)
    return _half(q, sq), _half(k, sk), _half(v, sv), sq, sk, sv


def forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, **kw):
    """float32 q, k, v -> (out float32, lse float32) as :func:`._chunked.chunked_forward` (``kw``: its ``chunk``,
    ``split``, ``fused``), computed on the scaled float16 operands: on CUDA by the fused score kernels."""
    q16, k16, v16, _, _, sv = _operands(q, k, v)
    out, lse = _chunked.chunked_forward(q16, k16, v16, scale, out_dtype=torch.float32, **kw)
    return out.div_(sv), lse


def backward(grad_out: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, out: torch.Tensor,
             lse: torch.Tensor, scale: float, **kw):
    """(dq, dk, dv) float32 for the forward of :func:`forward` (same q, k, v: the same scales; ``kw`` as there)."""
    q16, k16, v16, sq, sk, sv = _operands(q, k, v)
    sd = _pow2_scale(_column_norm_max(grad_out) * (abs(scale) or 1.0), TOP)
    do16 = _half(grad_out, sd)
    # delta' = sum dO' out = sd delta, times sv: the units of dP' = dO'^T v' = sd sv dP.
    delta = _chunked_bwd_kernels.delta_rows(do16, out).mul_(sv)
    dq, dk, dv = _chunked.chunked_backward(do16, q16, k16, v16, out, lse, scale, grad_dtype=torch.float32,
                                           delta=delta, **kw)
    # dS' = sd sv dS; dq' = dS' k' = sd sv sk dq, dk' = dS'^T q' = sd sv sq dk, dv' = P^T dO' = sd dv.
    g = sd * sv
    return dq.div_(g * sk), dk.div_(g * sq), dv.div_(sd)
