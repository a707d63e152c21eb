"""The chunked attention's backward kernels (see :mod:`._chunked` for the math, the schedule and the layouts).

* :func:`_softmax_bwd`: the GEMM path's elementwise P and dS from float32 S and dP blocks.
* :func:`_scores_bwd`: the fused path's S and dP tiles in registers, written out as P and dS.
* :func:`_delta_kernel`: the row term delta = sum_c dO O.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from . import _flash
from ._chunked_fwd_kernels import _channel_dot_tma
from ._host import cdiv
from .heuristics import PRUNE_BY_DTYPE, SCORES_BWD_CONFIGS


@triton.jit
def _softmax_bwd(S, DP, P, DS, LSE, DELTA, V, Vp, n_rows, rows, rows_valid, i0, stride_sb, stride_sr, stride_pb,
                 stride_pr, scale, ROWS: tl.constexpr, BLOCK: tl.constexpr):
    """Tiles of ROWS x BLOCK of a (g, rows, Vp) block (grid (cdiv(g*rows, ROWS), cdiv(Vp, BLOCK))):
    P = exp(scale*S - lse), dS = scale*P*(dP - delta), both 0 for padded columns (j >= V) and padded query rows
    (i >= rows_valid), written in the GEMM input dtype; S and dP are read only for j < V. S and dP share strides, as
    do P and dS. The scale of dq = scale*k*dS^T and dk = scale*q*dS is folded in here."""
    r = tl.program_id(0) * ROWS + tl.arange(0, ROWS)
    r_ok = r < n_rows
    bl = (r // rows).to(tl.int64)
    i = r % rows
    valid = r_ok & (i < rows_valid)
    stat = bl * V + i0 + i
    lse = tl.load(LSE + stat, mask=valid, other=0.0)
    delta = tl.load(DELTA + stat, mask=valid, other=0.0)
    offs = tl.program_id(1) * BLOCK + tl.arange(0, BLOCK)
    live = valid[:, None] & (offs[None, :] < V)       # padded query rows: every column is dead
    store = r_ok[:, None] & (offs[None, :] < Vp)
    so = (bl * stride_sb + i.to(tl.int64) * stride_sr)[:, None] + offs[None, :]
    po = (bl * stride_pb + i.to(tl.int64) * stride_pr)[:, None] + offs[None, :]
    x = tl.load(S + so, mask=live, other=0.0).to(tl.float32) * scale
    dp = tl.load(DP + so, mask=live, other=0.0).to(tl.float32)
    p = tl.where(live, tl.exp2((x - lse[:, None]) * 1.4426950408889634), 0.0)
    ds = p * (dp - delta[:, None]) * scale
    tl.store(P + po, p.to(P.dtype.element_ty), mask=store)
    tl.store(DS + po, ds.to(DS.dtype.element_ty), mask=store)


@triton.autotune(configs=SCORES_BWD_CONFIGS, key=["C", "CV", "VP_BUCKET", "PREC", "sk_v", "TMA_OK"], **PRUNE_BY_DTYPE)
@triton.jit
def _scores_bwd(Q, K, DO, VV, P, DS, LSE, DELTA, V, Vp, Vl, rows, rows_valid, i0,
                sq_b, sq_c, sq_v, sk_b, sk_c, sk_v, sdo_b, sdo_c, sdo_v, sv_b, sv_c, sv_v, sp_b, sp_r, scale,
                C: tl.constexpr, CV: tl.constexpr, VP_BUCKET: tl.constexpr, PREC: tl.constexpr,
                TMA_OK: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
                BLOCK_C: tl.constexpr, TMA: tl.constexpr):
    """The backward's score tiles of one chunk, fused: for query rows i0 + i (i < rows) and keys j < Vp of batch
    element b (grid (cdiv(rows, BLOCK_M), cdiv(Vp, BLOCK_N), g)),

        S = q[:, i0+i]^T k[:, j]    dP = dO[:, i0+i]^T v[:, j]     (two tensor-core GEMM tiles, float32 in registers)
        P = exp(scale*S - lse)       dS = scale * P * (dP - delta)   written in the input dtype; 0 where j >= Vl
                                                                      (V, or the keys of a key chunk) or the query
                                                                      row is padding (i >= rows_valid).

    Shapes and strides: Q, K (g, C, Vl) with strides (s*_b, s*_c, s*_v); DO, VV (g, CV, Vl) likewise,
    channels-last as in :func:`_scores_fwd` (s*_c = 1; rows = the chunk's valid rows); key loads masked by
    j < Vl, query loads by i < rows. P, DS (g, rows, Vp) with row stride sp_r, all Vp columns written; LSE, DELTA (g, V) float32 at the
    group's first element. :func:`_key_chunked_backward` passes K and VV from a key chunk's first key, all V
    query rows (i0 = 0) and Vp, Vl of the chunk. Against the GEMM path this skips writing and re-reading S and
    dP in float32 (16 of its 26 bytes per score), and the smaller chunk buffers let a chunk hold over twice the
    rows (1,728 against 768 at C = 1024, V = 6,890, bf16), so the float32 accumulators are read and written fewer
    times. TMA (only where the launcher found TMA_OK): the four operand tiles through tensor descriptors, as in
    :func:`_scores_fwd`, and the P and dS tiles stored through two (clipped at rows and Vp).

    Order: S first, then P is formed and stored, then the dP tile is accumulated, so that the P stores drain while
    the dP loop runs; P stays float32 in registers for dS."""
    b = tl.program_id(2).to(tl.int64)
    m0, j0 = tl.program_id(0) * BLOCK_M, tl.program_id(1) * BLOCK_N   # the tile's first chunk row and key
    offs_i = m0 + tl.arange(0, BLOCK_M)
    offs_j = j0 + tl.arange(0, BLOCK_N)
    m_i, m_j = offs_i < rows, offs_j < Vp
    m_k = offs_j < Vl                                 # keys present in memory
    zero = tl.zeros((BLOCK_M, BLOCK_N), tl.float32)
    r0 = i0 + m0                                      # its first query row
    if TMA:
        s = _channel_dot_tma(zero, Q + b * sq_b, sq_v, r0, i0 + rows, K + b * sk_b, sk_v, j0, Vl, C,
                             BLOCK_M, BLOCK_N, BLOCK_C, PREC)
    else:
        s = _flash._channel_dot(zero, Q + b * sq_b + i0 * sq_v, sq_c, sq_v, offs_i, m_i, K + b * sk_b, sk_c, sk_v,
                                offs_j, m_k, C, BLOCK_C, PREC)
    valid = m_i & (offs_i < rows_valid)
    stat = b * V + i0 + offs_i
    lse = tl.load(LSE + stat, mask=valid, other=0.0)
    live = valid[:, None] & (offs_j[None, :] < Vl)
    p = tl.where(live, tl.exp2((s * scale - lse[:, None]) * 1.4426950408889634), 0.0)
    if TMA:     # P and dS as bulk copies from shared memory (rows and keys past the end clipped): the P copy
        # drains while the dP loop runs, without the threads that issued it. Both descriptors are made here and the
        # stores stay inline: a store helper shared with _scores_fwd (dS's descriptor made after the loop, the
        # offsets formed per store) compiles to 2-4 more registers per thread in every backward TMA config
        # (sm_90, triton 3.6).
        pd = tl.make_tensor_descriptor(P + b * sp_b, shape=[rows, Vp], strides=[sp_r, 1],
                                       block_shape=[BLOCK_M, BLOCK_N])
        dsd = tl.make_tensor_descriptor(DS + b * sp_b, shape=[rows, Vp], strides=[sp_r, 1],
                                        block_shape=[BLOCK_M, BLOCK_N])
        pd.store([m0, j0], p.to(P.dtype.element_ty))
    else:
        po = b * sp_b + offs_i[:, None].to(tl.int64) * sp_r + offs_j[None, :]
        store = m_i[:, None] & m_j[None, :]
        tl.store(P + po, p.to(P.dtype.element_ty), mask=store)
    if TMA:
        dp = _channel_dot_tma(zero, DO + b * sdo_b, sdo_v, r0, i0 + rows, VV + b * sv_b, sv_v, j0, Vl,
                              CV, BLOCK_M, BLOCK_N, BLOCK_C, PREC)
    else:
        dp = _flash._channel_dot(zero, DO + b * sdo_b + i0 * sdo_v, sdo_c, sdo_v, offs_i, m_i, VV + b * sv_b, sv_c,
                                 sv_v, offs_j, m_k, CV, BLOCK_C, PREC)
    delta = tl.load(DELTA + stat, mask=valid, other=0.0)
    ds = p * (dp - delta[:, None]) * scale
    if TMA:
        dsd.store([m0, j0], ds.to(DS.dtype.element_ty))
    else:
        tl.store(DS + po, ds.to(DS.dtype.element_ty), mask=store)


@triton.jit
def _delta_kernel(DO, O, DELTA, C, V, s_db, s_dc, s_dv, s_ob, s_oc, s_ov, BLOCK_V: tl.constexpr,
                  BLOCK_C: tl.constexpr):
    """delta[b, i] = sum_c dO[b, c, i] * O[b, c, i] in float32 (any strides); grid (B, cdiv(V, BLOCK_V))."""
    b = tl.program_id(0).to(tl.int64)
    offs_v = tl.program_id(1) * BLOCK_V + tl.arange(0, BLOCK_V)
    acc = tl.zeros((BLOCK_V,), tl.float32)
    for c0 in range(0, C, BLOCK_C):
        offs_c = c0 + tl.arange(0, BLOCK_C)
        mask = (offs_c[:, None] < C) & (offs_v[None, :] < V)
        do = tl.load(DO + b * s_db + offs_c[:, None] * s_dc + offs_v[None, :] * s_dv, mask=mask, other=0.0)
        o = tl.load(O + b * s_ob + offs_c[:, None] * s_oc + offs_v[None, :] * s_ov, mask=mask, other=0.0)
        acc += tl.sum(do.to(tl.float32) * o.to(tl.float32), axis=0)
    tl.store(DELTA + b * V + offs_v, acc, mask=offs_v < V)


def delta_rows(grad_out: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """delta (B, V) float32 = sum_c dO[:, c, :] * O[:, c, :], the backward's row term (:func:`_delta_kernel`)."""
    B, Cv, V = out.shape
    delta = torch.empty((B, V), dtype=torch.float32, device=out.device)
    _delta_kernel[(B, cdiv(V, 128))](grad_out, out, delta, Cv, V, *grad_out.stride(), *out.stride(),
                                            BLOCK_V=128, BLOCK_C=32, num_warps=4)
    return delta

