"""Query-chunked GEMM attention (Rabe & Staats) for large head dims (C = 512, 1024): forward and backward.

Math (channels-first, one head, ``scale`` multiplies the logits; AniFormer uses ``scale = 1``)::

    S[i, j] = scale * sum_c q[c, i] k[c, j]           lse[i] = log sum_j exp(S[i, j])   (natural log, float32)
    P[i, j] = exp(S[i, j] - lse[i])                   out[:, i] = sum_j P[i, j] v[:, j]

    backward (recomputes S from q, k and lse; nothing V x V is saved):
    delta[i] = sum_c dO[c, i] O[c, i]                 dP[i, j] = sum_c dO[c, i] v[c, j]
    dS = P * (dP - delta)                             dq[:, i] = scale sum_j dS[i, j] k[:, j]
    dk[:, j] = scale sum_i dS[i, j] q[:, i]           dv[:, j] = sum_i P[i, j] dO[:, i]

Schedule: for each batch element, the queries are processed in chunks of ``n`` rows. Per chunk the score block
``S`` (n x Vp) is one GEMM with float32 output, a fused Triton row kernel turns it into ``P`` (input dtype) and ``lse``,
and ``out`` is one more GEMM. The backward per chunk runs two GEMMs (S, dP; float32 output), one fused Triton kernel
(P and dS, input dtype) and three GEMMs (dv, dk accumulated in float32; dq complete per chunk).

Padding: cuBLAS leaves its fast path when a leading dimension is not a multiple of 8 elements (measured on the H100:
the QK^T GEMM runs at 260 TFLOP/s at V = 6890 and at 728 at V = 6912). So V is padded to ``Vp``, a multiple of 64:
when ``V % 64 != 0`` each batch element's q, k, v (and dO in the backward) are copied, zero-padded, into aligned
buffers; padded keys are masked to -inf in the softmax (their probability is exactly 0) and padded query rows are
computed and dropped. No GEMM ever sees an odd V.

Memory (see :func:`workspace_bytes`): the chunk buffers (S and P, plus dP and dS in the backward, plus the chunk's
output rows) are bounded by ``WORKSPACE_BYTES`` = 64 MiB, which fixes ``n``; on top of that come the per-batch-element
O((C + Cv) * V) buffers: the padded copies (only when V % 64 != 0) and, in the backward, the float32 dk/dv
accumulators of one batch element. Nothing of size V x V ever exists.

Numerics: scores, softmax statistics, dP and the dk/dv accumulation are float32. With float16/bfloat16 inputs the
GEMMs run on the tensor cores with float32 accumulation and float32 output for S and dP (so logits in the hundreds
keep ~7 significant digits before the exponential), and P and dS are rounded to the input dtype before the GEMMs that
consume them, as in FlashAttention. float32 inputs: the GEMMs follow ``torch.backends.cuda.matmul.allow_tf32``
(False by default: true fp32; set it True for TF32). On CPU tensors (tests, under ``TRITON_INTERPRET=1``) the GEMMs are
torch matmuls in float32 (float64 stays float64).
"""

from __future__ import annotations

from typing import Optional

import torch
import triton
import triton.language as tl

#: Bound on the per-chunk buffers (S, P; dP, dS in the backward; the chunk's output rows).
WORKSPACE_BYTES = 64 * 2**20
#: V is padded to a multiple of this (a multiple of 8 keeps cuBLAS on its fast path; 64 matches the kernels' tiles).
PAD = 64
#: Row block of the fused softmax kernels (elements of one row handled per loop step).
_BLOCK = 1024


def _round_up(x: int, m: int) -> int:
    return (x + m - 1) // m * m


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _per_row_bytes(Vp: int, C: int, Cv: int, dtype: torch.dtype, backward: bool) -> int:
    e = torch.empty((), dtype=dtype).element_size()
    a = torch.empty((), dtype=_acc_dtype(dtype)).element_size()
    if backward:
        return Vp * (2 * a + 2 * e) + C * e          # S, dP (acc) + P, dS (input dtype) + dq rows
    return Vp * (a + e) + Cv * e                      # S (acc) + P (input dtype) + output rows


def chunk_rows(V: int, C: int, Cv: int, dtype: torch.dtype, backward: bool = False) -> int:
    """Query rows per chunk: the largest multiple of ``PAD`` whose buffers fit ``WORKSPACE_BYTES`` (at least PAD)."""
    Vp = _round_up(V, PAD)
    n = WORKSPACE_BYTES // _per_row_bytes(Vp, C, Cv, dtype, backward) // PAD * PAD
    return max(PAD, min(Vp, n))


def workspace_bytes(V: int, C: int, Cv: int, dtype: torch.dtype, backward: bool = False,
                    chunk: Optional[int] = None) -> int:
    """Upper bound of the device memory the launcher allocates beyond its inputs, outputs and (B, V) statistics."""
    Vp = _round_up(V, PAD)
    n = chunk_rows(V, C, Cv, dtype, backward) if chunk is None else chunk
    e = torch.empty((), dtype=dtype).element_size()
    a = torch.empty((), dtype=_acc_dtype(dtype)).element_size()
    total = n * _per_row_bytes(Vp, C, Cv, dtype, backward)
    if Vp != V:                                       # padded copies of one batch element
        total += Vp * e * ((2 * C + 2 * Cv) if backward else (2 * C + Cv))
    if backward:
        total += Vp * a * (C + Cv) + Vp * 4           # dk, dv accumulators of one batch element; delta row
    return total


@triton.jit
def _softmax_fwd(S, P, LSE, V, Vp, rows_valid, stride_s, stride_p, scale,
                 BLOCK: tl.constexpr):
    """One program per score row: lse = log sum_{j<V} exp(scale*S) in float32 (online max/sum over BLOCK-wide steps),
    then P = exp(scale*S - lse) for j < V and 0 for the padded columns V <= j < Vp. Rows >= rows_valid (padded
    queries) get P but no lse."""
    r = tl.program_id(0).to(tl.int64)
    s_row = S + r * stride_s
    p_row = P + r * stride_p
    c = scale * 1.4426950408889634                    # work in base 2: exp(x) = exp2(x * log2(e))
    m = tl.full((), float("-inf"), tl.float32)
    l = tl.zeros((), tl.float32)
    for j0 in range(0, V, BLOCK):
        offs = j0 + tl.arange(0, BLOCK)
        x = tl.load(s_row + offs, mask=offs < V, other=float("-inf")).to(tl.float32) * c
        m_new = tl.maximum(m, tl.max(x, axis=0))
        l = l * tl.exp2(m - m_new) + tl.sum(tl.exp2(x - m_new), axis=0)
        m = m_new
    lse2 = m + tl.log2(l)
    for j0 in range(0, Vp, BLOCK):
        offs = j0 + tl.arange(0, BLOCK)
        x = tl.load(s_row + offs, mask=offs < V, other=float("-inf")).to(tl.float32) * c
        tl.store(p_row + offs, tl.exp2(x - lse2).to(P.dtype.element_ty), mask=offs < Vp)
    if r < rows_valid:
        tl.store(LSE + r, lse2 * 0.6931471805599453)


@triton.jit
def _softmax_bwd(S, DP, P, DS, LSE, DELTA, V, Vp, rows_valid, stride_s, stride_dp, stride_p, stride_ds, scale,
                 BLOCK: tl.constexpr):
    """One program per score row: P = exp(scale*S - lse), dS = scale * P * (dP - delta), both 0 for padded columns
    (j >= V) and padded query rows (r >= rows_valid); written in the GEMM input dtype. The scale of dq = scale*k*dS^T
    and dk = scale*q*dS is folded into dS here."""
    r = tl.program_id(0).to(tl.int64)
    valid = r < rows_valid
    lse2 = tl.load(LSE + r, mask=valid, other=0.0) * 1.4426950408889634
    delta = tl.load(DELTA + r, mask=valid, other=0.0)
    c = scale * 1.4426950408889634
    v_live = tl.where(valid, V, 0)                    # padded query rows: every column is dead
    for j0 in range(0, Vp, BLOCK):
        offs = j0 + tl.arange(0, BLOCK)
        live = offs < v_live
        x = tl.load(S + r * stride_s + offs, mask=live, other=float("-inf")).to(tl.float32)
        dp = tl.load(DP + r * stride_dp + offs, mask=live, other=0.0).to(tl.float32)
        p = tl.exp2(x * c - lse2)
        p = tl.where(live, p, 0.0)
        ds = p * (dp - delta) * scale
        tl.store(P + r * stride_p + offs, p.to(P.dtype.element_ty), mask=offs < Vp)
        tl.store(DS + r * stride_ds + offs, ds.to(DS.dtype.element_ty), mask=offs < Vp)


@triton.jit
def _delta_kernel(DO, O, DELTA, C, V, stride_b, stride_c, stride_ob, stride_oc, BLOCK_V: tl.constexpr,
                  BLOCK_C: tl.constexpr):
    """delta[b, i] = sum_c dO[b, c, i] * O[b, c, i] in float32; grid (B, cdiv(V, BLOCK_V))."""
    b = tl.program_id(0).to(tl.int64)
    offs_v = tl.program_id(1) * BLOCK_V + tl.arange(0, BLOCK_V)
    acc = tl.zeros((BLOCK_V,), tl.float32)
    for c0 in range(0, C, BLOCK_C):
        offs_c = c0 + tl.arange(0, BLOCK_C)
        mask = (offs_c[:, None] < C) & (offs_v[None, :] < V)
        do = tl.load(DO + b * stride_b + offs_c[:, None] * stride_c + offs_v[None, :], mask=mask, other=0.0)
        o = tl.load(O + b * stride_ob + offs_c[:, None] * stride_oc + offs_v[None, :], mask=mask, other=0.0)
        acc += tl.sum(do.to(tl.float32) * o.to(tl.float32), axis=0)
    tl.store(DELTA + b * V + offs_v, acc, mask=offs_v < V)


def _mm_acc(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b with float32 (float64 for float64) output; half inputs stay on the tensor cores on CUDA."""
    acc = _acc_dtype(a.dtype)
    if a.dtype == acc:
        return a @ b
    if a.is_cuda:
        return torch.mm(a, b, out_dtype=acc)
    return a.to(acc) @ b.to(acc)


def _addmm_acc_(acc: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """acc += a @ b, accumulated in acc's dtype (float32 for half inputs) inside the GEMM."""
    if a.dtype == acc.dtype:
        acc.addmm_(a, b)
    elif a.is_cuda:
        torch.addmm(acc, a, b, out_dtype=acc.dtype, out=acc)
    else:
        acc.addmm_(a.to(acc.dtype), b.to(acc.dtype))


def _padded(x: torch.Tensor, Vp: int) -> torch.Tensor:
    """(C, V) -> (C, Vp) with zero columns V..Vp (the input itself when already aligned)."""
    C, V = x.shape
    if V == Vp and x.is_contiguous():
        return x
    out = x.new_zeros((C, Vp))
    out[:, :V] = x
    return out


def chunked_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, *,
                    chunk: Optional[int] = None):
    """Forward: ``(q (B,C,V), k (B,C,V), v (B,Cv,V), scale) -> (out (B,Cv,V) in q.dtype, lse (B,V) float32)``.

    ``chunk`` overrides the query rows per chunk (a multiple of ``PAD``; tests use it to force several chunks)."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = _round_up(V, PAD)
    n = chunk_rows(V, C, Cv, q.dtype) if chunk is None else min(_round_up(chunk, PAD), Vp)
    out = torch.empty((B, Cv, V), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, V), dtype=torch.float32, device=q.device)
    p = torch.empty((n, Vp), dtype=q.dtype, device=q.device)
    for b in range(B):
        qb, kb, vb = _padded(q[b], Vp), _padded(k[b], Vp), _padded(v[b], Vp)
        for i0 in range(0, V, n):
            rows = min(n, Vp - i0)
            valid = min(n, V - i0)
            s = _mm_acc(qb[:, i0:i0 + rows].t(), kb)                      # (rows, Vp), float32
            _softmax_fwd[(rows,)](s, p, lse[b, i0:], V, Vp, valid, s.stride(0), p.stride(0), float(scale),
                                  BLOCK=_BLOCK, num_warps=4)
            o_t = p[:rows] @ vb.t()                                       # (rows, Cv), input dtype
            out[b, :, i0:i0 + valid] = o_t[:valid].t()
    return out, lse


def chunked_backward(grad_out: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                     out: torch.Tensor, lse: torch.Tensor, scale: float, *, chunk: Optional[int] = None):
    """Backward: ``(grad_out, q, k, v, out, lse, scale) -> (dq, dk, dv)`` in the inputs' dtypes.

    ``chunk`` overrides the query rows per chunk (a multiple of ``PAD``)."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = _round_up(V, PAD)
    n = chunk_rows(V, C, Cv, q.dtype, backward=True) if chunk is None else min(_round_up(chunk, PAD), Vp)
    acc = _acc_dtype(q.dtype)
    dev = q.device
    grad_out = grad_out.contiguous()
    out = out.contiguous()
    delta = torch.empty((B, V), dtype=torch.float32, device=dev)
    _delta_kernel[(B, triton.cdiv(V, 128))](grad_out, out, delta, Cv, V, grad_out.stride(0), grad_out.stride(1),
                                            out.stride(0), out.stride(1), BLOCK_V=128, BLOCK_C=32, num_warps=4)
    dq = torch.empty_like(q)
    dk = torch.empty_like(k)
    dv = torch.empty_like(v)
    p = torch.empty((n, Vp), dtype=q.dtype, device=dev)
    ds = torch.empty((n, Vp), dtype=q.dtype, device=dev)
    dk_acc = torch.empty((C, Vp), dtype=acc, device=dev)
    dv_acc = torch.empty((Cv, Vp), dtype=acc, device=dev)
    for b in range(B):
        qb, kb, vb = _padded(q[b], Vp), _padded(k[b], Vp), _padded(v[b], Vp)
        dob = _padded(grad_out[b], Vp)
        dk_acc.zero_()
        dv_acc.zero_()
        for i0 in range(0, V, n):
            rows = min(n, Vp - i0)
            valid = min(n, V - i0)
            q_c, do_c = qb[:, i0:i0 + rows], dob[:, i0:i0 + rows]
            s = _mm_acc(q_c.t(), kb)                                      # (rows, Vp)
            dp = _mm_acc(do_c.t(), vb)                                    # (rows, Vp)
            _softmax_bwd[(rows,)](s, dp, p, ds, lse[b, i0:], delta[b, i0:], V, Vp, valid,
                                  s.stride(0), dp.stride(0), p.stride(0), ds.stride(0), float(scale),
                                  BLOCK=_BLOCK, num_warps=4)
            _addmm_acc_(dv_acc, do_c, p[:rows])                           # dv += dO_c P_c
            _addmm_acc_(dk_acc, q_c, ds[:rows])                           # dk += scale q_c dS_c
            dq_t = ds[:rows] @ kb.t()                                     # (rows, C) = scale dS_c k^T
            dq[b, :, i0:i0 + valid] = dq_t[:valid].t()
        dk[b] = dk_acc[:, :V]
        dv[b] = dv_acc[:, :V]
    return dq, dk, dv
