"""Fused SPAdaIN (+ReLU) in Triton: forward and backward kernels and their launchers.

Math (per batch b, channel c, vertex v; see ``reference/spadain.py`` for the oracle)::

    mean, var = mean_v x, mean_v (x - mean)^2          (biased)      rstd = 1 / sqrt(var + eps)
    xhat  = (x - mean) * rstd
    gamma = bg[c] + sum_k wg[c, k] cond[b, k, v]        beta = bb[c] + sum_k wb[c, k] cond[b, k, v]
    y     = xhat * gamma + beta                         (then max(y, 0) if relu)

gamma and beta are never materialised: each program recomputes them from the Cc condition values of its vertices
(Cc FMAs each), so the forward moves x in and y out and nothing else of size (B, C, V).

Forward, ``_fwd_kernel``, grid ``(cdiv(C, BLOCK_C), B, NS)``: one program owns BLOCK_C channels of one batch item
(the rows share the condition tile it loads) and the whole vertex axis (NS = 1) or one of NS slices of it.

* ``ONE_TILE`` (V <= BLOCK_V): the rows are loaded once into registers; exact two-pass statistics from registers,
  then y from the same registers: one read of x, one write of y.
* otherwise: pass 1 walks V in BLOCK_V chunks and merges per-chunk (mean, M2) pairs (Chan et al.'s parallel
  Welford update: the chunk's own two-pass M2 plus ``delta^2 * n_a n_b / n``), which stays exact for large means
  (mean 1e3, std 1e-2); pass 2 re-reads the chunks (from L2 when the program's rows fit there) and writes y.
* split V (``_split_v``; channels-last x whose grid would have fewer than two programs per SM): the grid gets a
  third axis of NS vertex slices (whole chunks each) and the kernel runs twice: PHASE 1 writes each slice's
  (n, mean, M2) to a (B, NS, 3, C) buffer, PHASE 2 merges them in slice order (the same update) and writes its
  slice of y. The backward likewise: PHASE 1 the slice's two dx sums (B, NS, 2, C) and its parameter partials,
  PHASE 2 the summed dx sums and its slice of dx. PHASE 0 is the one-launch kernel above.

Backward (g = dL/dy, masked by the recomputed ``y > 0`` when relu; dxhat = g * gamma)::

    dx   = rstd * (dxhat - mean_v dxhat - xhat * mean_v(dxhat * xhat))
    dwg  = sum_{b,v} (g xhat) cond^T    dbg = sum_{b,v} g xhat    dwb = sum_{b,v} g cond^T    dbb = sum_{b,v} g
    dcond[b, k, v] = sum_c wg[c, k] g xhat + wb[c, k] g

* ``_bwd_kernel``, same grid and the same ONE_TILE / two-pass / split structure as the forward: per row the two
  sums for dx, then dx; the parameter gradients as per-(b, slice, c) partials (B NS, 2 Cc + 2, C) float32 written
  by plain stores, which the launcher sums (tiny): no atomics, deterministic.
* ``_dcond_kernel``, grid ``(cdiv(V, BLOCK_V), B)``, only when cond needs a gradient: one program owns BLOCK_V
  vertices and walks all C channels (a reduction over C), re-reading x and g.

Numerics: everything is computed in float32 (statistics, gamma/beta, sums); y and dx are stored in x's dtype, the
parameter gradients in the parameters' dtype, dcond in cond's dtype. V = 1 (any constant row) gives var = 0, so
xhat = 0, y = beta and dx = 0, as in the reference. x, cond and grad_y are read through their strides, and y and dx
are written in x's layout (``empty_like``, e.g. channels-last), so no layout copy is made either way;
offsets are 32-bit except for the batch offset, which is 64-bit.
"""

from __future__ import annotations

import contextlib
import os
from typing import Optional

import torch
import triton
import triton.language as tl

from .. import _dispatch
from ._host import cdiv, next_power_of_2
from .._ops import define_spadain_op, like_fake, param_grads

_INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"
_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
# Condition channels are unrolled at compile time (one specialisation per Cc); more than this is not a "small" Cc.
MAX_COND_CHANNELS = 16
# Largest tile (channels x vertices) held in registers by one program; past it the vertex axis is walked in chunks.
_MAX_TILE = 1024 if _INTERPRET else 8192
# Channels-last tiles (channels x vertices) are smaller than channels-first rows: 2,048 elements at 8 warps, with the
# sums over V kept as tiles across the chunks (_ACC_TILES). Measured (H200, `bench/spadain_gpu.py --variants`,
# bf16, B = 6, V = 6,890, CUDA-graph device time, fwd / bwd ms, C = 256 and C = 1,024): eighth session, 2,048 with
# ACC_TILES 0.060 / 0.145 and 0.150 / 0.392 (the dual 0.102 / 0.329 and 0.312 / 0.818); 4,096 without it (the
# seventh session's default) 0.072 / 0.217 and 0.229 / 0.595 (dual 0.132 / 0.393 and 0.371 / 1.225); 1,024 with it
# 0.081 / 0.144 and 0.230 / 0.443 (dual 0.112 / 0.278 and 0.338 / 1.018). Seventh session: 2,048 without it 0.086 /
# 0.273 and 0.307 / 0.805; 8,192 at 16 warps (the channels-first tile) 0.083 / 0.286 and 0.243 / 0.853.
_CL_TILE = 2048
_CL_WARPS = 8
# Channels-last x walking V in chunks: keep the sums as element-wise tiles across the chunks and reduce over V once
# (ACC_TILES), instead of cross-thread reductions in every chunk: in the backward 2 (Cc + 2) of them (560 shuffles
# and 46 barriers in the chunk loop of the channels-last PTX, bf16 16 x 256, seventh session) for 2 (CCP + 2) live
# tiles; in the forward's statistics pass the chunk's (mean, M2) (112 shuffles) for per-position Welford tiles merged
# with Chan's formula at the end. The live tiles cost registers: one set is spill-free at 2,048-element tiles and
# spills at 4,096 (sm_90 ptxas). Channels-first rows walk V in 8,192-element chunks, too large for 2 (CCP + 2)
# live tiles, and keep the per-chunk sums.
_ACC_TILES = True
# Software-pipelined chunk loops of the forward: (statistics loop, apply loop) num_stages per PHASE (tl.range: each
# load of the loop goes through cp.async into shared memory, issued num_stages - 1 chunks ahead; 1: plain loads).
# With plain loads a program has one chunk in flight: at the model's channels-last tiles (16 x 128, 8 warps, two
# programs per SM) 8 KB per SM, which at ~0.8 us of memory latency caps the GPU near 1.4 TB/s (Little's law), about
# the 1.7 TB/s the forward ran at (H200, C = 1,024, 0.150 ms; sm_90 PTX of its statistics loop: one 16-byte load per
# thread per chunk, nothing ahead). The depths are the deepest at which triton 3.6's sm_90 build of each phase keeps
# its programs per SM and does not spill (float32 weights, as the model holds them; registers before -> after:
# phase 0 99 -> 128, dual 174 -> 168; phase 2 76 -> 80, dual 128 -> 128; apply at 3 stages spilled at phase 0).
# On an H100 (twenty-fifth session, B = 6, V = 6,890, bf16, ms plain -> pipelined): one set 0.059 -> 0.057,
# 0.093 -> 0.084, 0.233 -> 0.199 at C = 256 / 512 / 1,024; the dual within 4 % (0.113 -> 0.117, 0.193 -> 0.182,
# 0.408 -> 0.418), less than the latency bound above predicted (~0.08-0.10 at C = 1,024 on the H200).
_FWD_STAGES = {0: (4, 2), 1: (4, 1), 2: (1, 3)}
# The backward's dx pass (x, grad_y, the condition rows and the weights again, dx out) likewise, one chunk ahead
# (DX_STAGES 2), per (PHASE, DUAL) where that was measured faster. At 2 stages triton 3.6 builds it with no more
# registers than plain (phase 0 255 with 8 bytes of stack -> 255 with none, the dual 254 -> 254; phase 2
# 128 -> 118, dual 128 -> 121), but on an H100 (twenty-fifth session, B = 6, V = 6,890, bf16, ms pipelined / plain)
# only one set with V split gained: 0.149 / 0.155 at C = 256, 0.214 / 0.229 at 512 (PHASE 2); whole rows lost
# (C = 1,024, PHASE 0: 0.429 / 0.397) and the dual lost at every C (0.268 / 0.230, 0.395 / 0.329, 0.803 / 0.647).
# PHASE 1 has no dx pass. The statistics pass stays plain: with ACC_TILES it holds 2 (CCP + 2) sum tiles at
# 240-255 registers, and a stage spilled 560-3,300 bytes.
_BWD_DX_STAGES = {(phase, dual): 2 if phase == 2 and not dual else 1
                  for phase in (0, 1, 2) for dual in (False, True)}


@triton.jit
def _gamma_beta(cond_ptrs, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C, CC: tl.constexpr,
                BLOCK_C: tl.constexpr, BLOCK_V: tl.constexpr):
    """gamma, beta (BLOCK_C, BLOCK_V) float32 from the CC condition rows at ``cond_ptrs`` (vertex pointers).
    WG, WB are (CC, C) (:func:`_launch_params`): each k reads BLOCK_C consecutive floats."""
    gamma = tl.zeros([BLOCK_C, BLOCK_V], tl.float32) + tl.load(BG + offs_c, mask=cmask, other=0.0).to(tl.float32)[:, None]
    beta = tl.zeros([BLOCK_C, BLOCK_V], tl.float32) + tl.load(BB + offs_c, mask=cmask, other=0.0).to(tl.float32)[:, None]
    for k in tl.static_range(CC):
        ck = tl.load(cond_ptrs + k * scc, mask=vmask, other=0.0).to(tl.float32)[None, :]
        gamma += tl.load(WG + k * C + offs_c, mask=cmask, other=0.0).to(tl.float32)[:, None] * ck
        beta += tl.load(WB + k * C + offs_c, mask=cmask, other=0.0).to(tl.float32)[:, None] * ck
    return gamma, beta


@triton.jit
def _modulate(x, mean, rstd, gamma, beta, RELU: tl.constexpr):
    y = (x - mean[:, None]) * rstd[:, None] * gamma + beta
    if RELU:
        y = tl.maximum(y, 0.0)
    return y


@triton.jit
def _modulate_store(x, mean, rstd, cond_ptrs, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C, out_ptrs, mask,
                    CC: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_V: tl.constexpr, RELU: tl.constexpr):
    """One parameter set's output tile: gamma, beta recomputed from cond, the modulated (relu'd) x stored at
    ``out_ptrs`` in the output's dtype."""
    gamma, beta = _gamma_beta(cond_ptrs, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V)
    y = _modulate(x, mean, rstd, gamma, beta, RELU)
    tl.store(out_ptrs, y.to(out_ptrs.dtype.element_ty), mask=mask)


@triton.jit
def _chunk_stats(x, mask, n):
    """Mean and M2 (sum of squared deviations) of the masked rows of x, two-pass in registers; n = valid count."""
    mean = tl.sum(x, axis=1) / n
    d = tl.where(mask, x - mean[:, None], 0.0)
    return mean, tl.sum(d * d, axis=1)


@triton.jit
def _chan_update(n_a, mean_a, m2_a, n_b, mean_b, m2_b, n):
    """(mean, M2) of two (count, mean, M2) summaries merged (Chan et al.), ``n`` their merged count: the one update
    of the chunk loop, the slice merge and the ACC_TILES reduction."""
    delta = mean_b - mean_a
    return mean_a + delta * (n_b / n), m2_a + (m2_b + delta * delta * (n_a * n_b / n))


@triton.jit
def _chan_combine(n_a, mean_a, m2_a, n_b, mean_b, m2_b):
    """:func:`_chan_update` as a ``tl.reduce`` combine over tile positions, where two empty ones (count 0) can
    meet: their merged count stands in as 1 (counts are whole numbers, so nothing else changes). Only there: the
    ``maximum`` costs the chunk loop 4 more barriers per chunk (sm_90 PTX)."""
    n = n_a + n_b
    mean, m2 = _chan_update(n_a, mean_a, m2_a, n_b, mean_b, m2_b, tl.maximum(n, 1.0))
    return n, mean, m2


@triton.jit
def _merge_stats(PSTAT, b, NS, C, offs_c, cmask, BLOCK_C: tl.constexpr):
    """(mean, M2) of whole rows from the NS slices' (n, mean, M2) in PSTAT (B, NS, 3, C), merged in slice order
    (Chan et al.'s update, as between the chunks of one slice): deterministic."""
    mean = tl.zeros([BLOCK_C], tl.float32)
    m2 = tl.zeros([BLOCK_C], tl.float32)
    n = tl.zeros([BLOCK_C], tl.float32)
    for s in range(0, NS):
        base = PSTAT + ((b * NS + s) * 3) * C + offs_c
        nb = tl.load(base, mask=cmask, other=1.0)
        mb = tl.load(base + C, mask=cmask, other=0.0)
        m2b = tl.load(base + 2 * C, mask=cmask, other=0.0)
        tot = n + nb
        mean, m2 = _chan_update(n, mean, m2, nb, mb, m2b, tot)
        n = tot
    return mean, m2


@triton.jit
def _fwd_kernel(X, COND, WG, BG, WB, BB, Y, WG2, BG2, WB2, BB2, Y2, MEAN, RSTD, PSTAT, C, V, SLICE, NS,
                sxb, sxc, sxv, scb, scc, scv, syb, syc, syv, eps,
                CC: tl.constexpr, RELU: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_V: tl.constexpr,
                ONE_TILE: tl.constexpr, DUAL: tl.constexpr, PHASE: tl.constexpr, ACC_TILES: tl.constexpr,
                STATS_STAGES: tl.constexpr, APPLY_STAGES: tl.constexpr):
    pid_c = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    # Program (c, b, s) owns vertices [v0, v1) (PHASE 0: all of them; see _split_v).
    pid_s = tl.program_id(2)
    v0 = pid_s * SLICE
    v1 = tl.minimum(v0 + SLICE, V)
    offs_c = pid_c * BLOCK_C + tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    ar = tl.arange(0, BLOCK_V)
    x_rows = X + b * sxb + offs_c[:, None] * sxc
    y_rows = Y + b * syb + offs_c[:, None] * syc
    y2_rows = Y2 + b * syb + offs_c[:, None] * syc     # DUAL: a second output, same layout as the first
    c_base = COND + b * scb
    vf = V * 1.0
    if ONE_TILE:
        vmask = ar < V
        m = cmask[:, None] & vmask[None, :]
        x = tl.load(x_rows + ar[None, :] * sxv, mask=m, other=0.0).to(tl.float32)
        mean, m2 = _chunk_stats(x, m, vf)
        rstd = 1.0 / tl.sqrt(m2 / vf + eps)
        _modulate_store(x, mean, rstd, c_base + ar * scv, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C,
                        y_rows + ar[None, :] * syv, m, CC, BLOCK_C, BLOCK_V, RELU)
        if DUAL:
            _modulate_store(x, mean, rstd, c_base + ar * scv, scc, vmask, WG2, BG2, WB2, BB2, offs_c, cmask, C,
                            y2_rows + ar[None, :] * syv, m, CC, BLOCK_C, BLOCK_V, RELU)
    else:
        if PHASE == 2:   # the statistics of whole rows, from the slices' partials of the PHASE 1 launch
            mean, m2 = _merge_stats(PSTAT, b, NS, C, offs_c, cmask, BLOCK_C)
        elif ACC_TILES:  # Welford per tile position across the chunks, then Chan's merge over the positions once
            t_n = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
            t_mean = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
            t_m2 = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
            for start in tl.range(v0, v1, BLOCK_V, num_stages=STATS_STAGES):
                offs_v = start + ar
                m = cmask[:, None] & (offs_v < v1)[None, :]
                x = tl.load(x_rows + offs_v[None, :] * sxv, mask=m, other=0.0).to(tl.float32)
                # A slice is whole chunks but its last, so a valid position's count is the chunk index + 1.
                inv = 1.0 / ((start - v0) // BLOCK_V + 1.0)
                t_n = tl.where(m, t_n + 1.0, t_n)
                delta = tl.where(m, x - t_mean, 0.0)
                t_mean += delta * inv
                t_m2 += delta * (x - t_mean)
            n, mean, m2 = tl.reduce((t_n, t_mean, t_m2), 1, _chan_combine)
        else:            # the slice's (PHASE 0: the row's) statistics, chunk by chunk
            mean = tl.zeros([BLOCK_C], tl.float32)
            m2 = tl.zeros([BLOCK_C], tl.float32)
            n = tl.zeros([BLOCK_C], tl.float32)
            for start in range(v0, v1, BLOCK_V):
                offs_v = start + ar
                m = cmask[:, None] & (offs_v < v1)[None, :]
                x = tl.load(x_rows + offs_v[None, :] * sxv, mask=m, other=0.0).to(tl.float32)
                nb = tl.minimum(v1 - start, BLOCK_V) * 1.0
                mb, m2b = _chunk_stats(x, m, nb)
                tot = n + nb
                mean, m2 = _chan_update(n, mean, m2, nb, mb, m2b, tot)
                n = tot
        if PHASE == 1:
            base = PSTAT + ((b * NS + pid_s) * 3) * C + offs_c
            tl.store(base, n, mask=cmask)
            tl.store(base + C, mean, mask=cmask)
            tl.store(base + 2 * C, m2, mask=cmask)
        else:
            rstd = 1.0 / tl.sqrt(m2 / vf + eps)
            for start in tl.range(v0, v1, BLOCK_V, num_stages=APPLY_STAGES):
                offs_v = start + ar
                vmask = offs_v < v1
                m = cmask[:, None] & vmask[None, :]
                x = tl.load(x_rows + offs_v[None, :] * sxv, mask=m, other=0.0).to(tl.float32)
                _modulate_store(x, mean, rstd, c_base + offs_v * scv, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C,
                                y_rows + offs_v[None, :] * syv, m, CC, BLOCK_C, BLOCK_V, RELU)
                if DUAL:
                    _modulate_store(x, mean, rstd, c_base + offs_v * scv, scc, vmask, WG2, BG2, WB2, BB2, offs_c,
                                    cmask, C, y2_rows + offs_v[None, :] * syv, m, CC, BLOCK_C, BLOCK_V, RELU)
    if PHASE != 1:
        smask = cmask & ((offs_c * 0 + pid_s) == 0)   # one slice's programs write the (B, C) statistics
        tl.store(MEAN + b * C + offs_c, mean, mask=smask)
        tl.store(RSTD + b * C + offs_c, rstd, mask=smask)


@triton.jit
def _bwd_terms(x, g, mean, rstd, gamma, beta, RELU: tl.constexpr):
    """xhat, the (relu-masked) output gradient and dxhat = g * gamma for one tile."""
    xhat = (x - mean[:, None]) * rstd[:, None]
    if RELU:
        g = tl.where(xhat * gamma + beta > 0, g, 0.0)
    return xhat, g, g * gamma


@triton.jit
def _param_sums(gx, g, cond_ptrs, scc, vmask, acc_w, acc_b, CC: tl.constexpr, CCP: tl.constexpr):
    """acc_w[c, k] += sum_v gx[c, v] cond[k, v], acc_b[c, k] += sum_v g[c, v] cond[k, v] (BLOCK_C x CCP tiles)."""
    kk = tl.arange(0, CCP)[None, :]
    for k in tl.static_range(CC):
        ck = tl.load(cond_ptrs + k * scc, mask=vmask, other=0.0).to(tl.float32)[None, :]
        acc_w += tl.where(kk == k, tl.sum(gx * ck, axis=1)[:, None], 0.0)
        acc_b += tl.where(kk == k, tl.sum(g * ck, axis=1)[:, None], 0.0)
    return acc_w, acc_b


@triton.jit
def _set_tile(x, g_ptrs, m, mean, rstd, cptr, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C, CC: tl.constexpr,
              BLOCK_C: tl.constexpr, BLOCK_V: tl.constexpr, RELU: tl.constexpr):
    """xhat, the masked output gradient (loaded from ``g_ptrs`` under mask ``m``) and dxhat of one parameter set
    on one tile (gamma, beta recomputed)."""
    g = tl.load(g_ptrs, mask=m, other=0.0).to(tl.float32)
    gamma, beta = _gamma_beta(cptr, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V)
    return _bwd_terms(x, g, mean, rstd, gamma, beta, RELU)


@triton.jit
def _row_sums(gx, g, cptr, scc, vmask, s_gx, s_g, acc_w, acc_b, CC: tl.constexpr, CCP: tl.constexpr):
    """One set's parameter sums of one chunk, reduced over V at once: sum_v gx, sum_v g and :func:`_param_sums`."""
    s_gx += tl.sum(gx, axis=1)
    s_g += tl.sum(g, axis=1)
    acc_w, acc_b = _param_sums(gx, g, cptr, scc, vmask, acc_w, acc_b, CC, CCP)
    return s_gx, s_g, acc_w, acc_b


@triton.jit
def _tile_sums(gx, g, c3, t_gx, t_g, t_w, t_b):
    """One set's parameter sums of one chunk kept element-wise (ACC_TILES): t_w[c, v, k] += gx[c, v] cond[k, v],
    t_b likewise with g; ``c3`` is the chunk's condition rows as a (1, BLOCK_V, CCP) tile."""
    return t_gx + gx, t_g + g, t_w + gx[:, :, None] * c3, t_b + g[:, :, None] * c3


@triton.jit
def _tiles_reduced(t_gx, t_g, t_w, t_b):
    """The ACC_TILES tiles of one set reduced over V: (s_gx, s_g, acc_w, acc_b) as :func:`_row_sums` gives them."""
    return tl.sum(t_gx, axis=1), tl.sum(t_g, axis=1), tl.sum(t_w, axis=1), tl.sum(t_b, axis=1)


@triton.jit
def _store_partials(PART, b, C, offs_c, cmask, acc_w, acc_b, s_gx, s_g, CC: tl.constexpr, CCP: tl.constexpr):
    # Partials laid out (B, 2*CC + 2, C): rows 0..CC-1 dwg, CC..2CC-1 dwb, 2CC dbg, 2CC+1 dbb.
    part = PART + b * (2 * CC + 2) * C
    kk = tl.arange(0, CCP)[None, :]
    pmask = cmask[:, None] & (kk < CC)
    tl.store(part + kk * C + offs_c[:, None], acc_w, mask=pmask)
    tl.store(part + (CC + kk) * C + offs_c[:, None], acc_b, mask=pmask)
    tl.store(part + 2 * CC * C + offs_c, s_gx, mask=cmask)
    tl.store(part + (2 * CC + 1) * C + offs_c, s_g, mask=cmask)


@triton.jit
def _bwd_kernel(G, X, COND, WG, BG, WB, BB, G2, WG2, BG2, WB2, BB2, MEAN, RSTD, DX, PART, PART2, PSUM, C, V,
                SLICE, NS, sgb, sgc, sgv, sxb, sxc, sxv, scb, scc, scv, sdb, sdc, sdv, sg2b, sg2c, sg2v,
                CC: tl.constexpr, CCP: tl.constexpr, RELU: tl.constexpr, BLOCK_C: tl.constexpr,
                BLOCK_V: tl.constexpr, ONE_TILE: tl.constexpr, DUAL: tl.constexpr, PHASE: tl.constexpr,
                ACC_TILES: tl.constexpr, DX_STAGES: tl.constexpr):
    pid_c = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    # Program (c, b, s) owns vertices [v0, v1) (PHASE 0: all of them; see _split_v).
    pid_s = tl.program_id(2)
    v0 = pid_s * SLICE
    v1 = tl.minimum(v0 + SLICE, V)
    offs_c = pid_c * BLOCK_C + tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    ar = tl.arange(0, BLOCK_V)
    x_rows = X + b * sxb + offs_c[:, None] * sxc
    g_rows = G + b * sgb + offs_c[:, None] * sgc
    g2_rows = G2 + b * sg2b + offs_c[:, None] * sg2c   # DUAL: the second output's gradient
    dx_rows = DX + b * sdb + offs_c[:, None] * sdc
    c_base = COND + b * scb
    mean = tl.load(MEAN + b * C + offs_c, mask=cmask, other=0.0)
    rstd = tl.load(RSTD + b * C + offs_c, mask=cmask, other=0.0)
    vf = V * 1.0
    s_dxhat = tl.zeros([BLOCK_C], tl.float32)
    s_dxhat_xhat = tl.zeros([BLOCK_C], tl.float32)
    s_gx = tl.zeros([BLOCK_C], tl.float32)
    s_g = tl.zeros([BLOCK_C], tl.float32)
    acc_w = tl.zeros([BLOCK_C, CCP], tl.float32)
    acc_b = tl.zeros([BLOCK_C, CCP], tl.float32)
    if DUAL:   # defined only for DUAL, so a single-set kernel carries no extra loop state (register pressure)
        s_gx2 = tl.zeros([BLOCK_C], tl.float32)
        s_g2 = tl.zeros([BLOCK_C], tl.float32)
        acc_w2 = tl.zeros([BLOCK_C, CCP], tl.float32)
        acc_b2 = tl.zeros([BLOCK_C, CCP], tl.float32)
    if ACC_TILES:   # (never with ONE_TILE) element-wise sums over the chunks, reduced over V once after pass 1
        kk3 = tl.arange(0, CCP)
        t_dxhat = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
        t_dxhat_xhat = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
        t_gx = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
        t_g = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
        t_w = tl.zeros([BLOCK_C, BLOCK_V, CCP], tl.float32)
        t_b = tl.zeros([BLOCK_C, BLOCK_V, CCP], tl.float32)
        if DUAL:
            t_gx2 = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
            t_g2 = tl.zeros([BLOCK_C, BLOCK_V], tl.float32)
            t_w2 = tl.zeros([BLOCK_C, BLOCK_V, CCP], tl.float32)
            t_b2 = tl.zeros([BLOCK_C, BLOCK_V, CCP], tl.float32)
    # Pass 1 (the only one when the rows fit in registers, ONE_TILE): the sums for dx and the parameter partials of
    # each set; the sets' dxhat add up (dx is linear in dxhat). Otherwise pass 2 recomputes dxhat chunk by chunk.
    # PHASE 1 runs pass 1 over its slice and stores the sums; PHASE 2 adds up the slices' sums and runs pass 2.
    if PHASE == 2:
        p1_end = v0
    elif ONE_TILE:
        p1_end = BLOCK_V
    else:
        p1_end = v1
    for start in range(v0, p1_end, BLOCK_V):
        offs_v = start + ar
        vmask = offs_v < v1
        m = cmask[:, None] & vmask[None, :]
        cptr = c_base + offs_v * scv
        x = tl.load(x_rows + offs_v[None, :] * sxv, mask=m, other=0.0).to(tl.float32)
        xhat, g, dxhat = _set_tile(x, g_rows + offs_v[None, :] * sgv, m, mean, rstd, cptr, scc, vmask, WG, BG,
                                   WB, BB, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V, RELU)
        gx = g * xhat
        if ACC_TILES:
            # The condition rows of the chunk as one (BLOCK_V, CCP) tile, shared by the sets.
            c3 = tl.load(cptr[:, None] + kk3[None, :] * scc, mask=vmask[:, None] & (kk3[None, :] < CC),
                         other=0.0).to(tl.float32)[None, :, :]
            t_gx, t_g, t_w, t_b = _tile_sums(gx, g, c3, t_gx, t_g, t_w, t_b)
            if DUAL:
                _, g2, dxhat2 = _set_tile(x, g2_rows + offs_v[None, :] * sg2v, m, mean, rstd, cptr, scc, vmask,
                                          WG2, BG2, WB2, BB2, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V, RELU)
                t_gx2, t_g2, t_w2, t_b2 = _tile_sums(g2 * xhat, g2, c3, t_gx2, t_g2, t_w2, t_b2)
                dxhat += dxhat2
            t_dxhat += dxhat
            t_dxhat_xhat += dxhat * xhat
        elif DUAL:
            # Set 1's parameter sums before set 2's tiles are loaded, so that g is dead by then (fewer live tiles).
            s_gx, s_g, acc_w, acc_b = _row_sums(gx, g, cptr, scc, vmask, s_gx, s_g, acc_w, acc_b, CC, CCP)
            _, g2, dxhat2 = _set_tile(x, g2_rows + offs_v[None, :] * sg2v, m, mean, rstd, cptr, scc, vmask, WG2,
                                      BG2, WB2, BB2, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V, RELU)
            s_gx2, s_g2, acc_w2, acc_b2 = _row_sums(g2 * xhat, g2, cptr, scc, vmask, s_gx2, s_g2, acc_w2, acc_b2,
                                                    CC, CCP)
            dxhat += dxhat2
            s_dxhat += tl.sum(dxhat, axis=1)
            s_dxhat_xhat += tl.sum(dxhat * xhat, axis=1)
        else:
            # One set: the dx sums, then the parameter sums (this order compiles without spills on sm_90).
            s_dxhat += tl.sum(dxhat, axis=1)
            s_dxhat_xhat += tl.sum(dxhat * xhat, axis=1)
            s_gx, s_g, acc_w, acc_b = _row_sums(gx, g, cptr, scc, vmask, s_gx, s_g, acc_w, acc_b, CC, CCP)
        if ONE_TILE:
            dx = rstd[:, None] * (dxhat - (s_dxhat / vf)[:, None] - xhat * (s_dxhat_xhat / vf)[:, None])
            tl.store(dx_rows + offs_v[None, :] * sdv, dx.to(DX.dtype.element_ty), mask=m)
    if ACC_TILES:
        s_dxhat = tl.sum(t_dxhat, axis=1)
        s_dxhat_xhat = tl.sum(t_dxhat_xhat, axis=1)
        s_gx, s_g, acc_w, acc_b = _tiles_reduced(t_gx, t_g, t_w, t_b)
        if DUAL:
            s_gx2, s_g2, acc_w2, acc_b2 = _tiles_reduced(t_gx2, t_g2, t_w2, t_b2)
    if PHASE == 1:
        psum = PSUM + ((b * NS + pid_s) * 2) * C + offs_c
        tl.store(psum, s_dxhat, mask=cmask)
        tl.store(psum + C, s_dxhat_xhat, mask=cmask)
    if PHASE == 2:
        for s in range(0, NS):   # in slice order: deterministic
            psum = PSUM + ((b * NS + s) * 2) * C + offs_c
            s_dxhat += tl.load(psum, mask=cmask, other=0.0)
            s_dxhat_xhat += tl.load(psum + C, mask=cmask, other=0.0)
    if (not ONE_TILE) and PHASE != 1:
        for start in tl.range(v0, v1, BLOCK_V, num_stages=DX_STAGES):
            offs_v = start + ar
            vmask = offs_v < v1
            m = cmask[:, None] & vmask[None, :]
            cptr = c_base + offs_v * scv
            x = tl.load(x_rows + offs_v[None, :] * sxv, mask=m, other=0.0).to(tl.float32)
            xhat, _, dxhat = _set_tile(x, g_rows + offs_v[None, :] * sgv, m, mean, rstd, cptr, scc, vmask, WG, BG,
                                       WB, BB, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V, RELU)
            if DUAL:
                _, _, dxhat2 = _set_tile(x, g2_rows + offs_v[None, :] * sg2v, m, mean, rstd, cptr, scc, vmask,
                                         WG2, BG2, WB2, BB2, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V, RELU)
                dxhat += dxhat2
            dx = rstd[:, None] * (dxhat - (s_dxhat / vf)[:, None] - xhat * (s_dxhat_xhat / vf)[:, None])
            tl.store(dx_rows + offs_v[None, :] * sdv, dx.to(DX.dtype.element_ty), mask=m)
    if PHASE != 2:   # parameter partials per (batch item, slice): rows b * NS + s of PART
        _store_partials(PART, b * NS + pid_s, C, offs_c, cmask, acc_w, acc_b, s_gx, s_g, CC, CCP)
        if DUAL:
            _store_partials(PART2, b * NS + pid_s, C, offs_c, cmask, acc_w2, acc_b2, s_gx2, s_g2, CC, CCP)


@triton.jit
def _dcond_kernel(G, X, COND, WG, BG, WB, BB, MEAN, RSTD, DCOND, C, V,
                  sgb, sgc, sgv, sxb, sxc, sxv, scb, scc, scv,
                  CC: tl.constexpr, CCP: tl.constexpr, RELU: tl.constexpr, BLOCK_C: tl.constexpr,
                  BLOCK_V: tl.constexpr):
    pid_v = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    offs_v = pid_v * BLOCK_V + tl.arange(0, BLOCK_V)
    vmask = offs_v < V
    cptr = COND + b * scb + offs_v * scv
    kk = tl.arange(0, CCP)[:, None]
    acc = tl.zeros([CCP, BLOCK_V], tl.float32)
    for c0 in range(0, C, BLOCK_C):
        offs_c = c0 + tl.arange(0, BLOCK_C)
        cmask = offs_c < C
        m = cmask[:, None] & vmask[None, :]
        x = tl.load(X + b * sxb + offs_c[:, None] * sxc + offs_v[None, :] * sxv, mask=m, other=0.0).to(tl.float32)
        g = tl.load(G + b * sgb + offs_c[:, None] * sgc + offs_v[None, :] * sgv, mask=m, other=0.0).to(tl.float32)
        mean = tl.load(MEAN + b * C + offs_c, mask=cmask, other=0.0)
        rstd = tl.load(RSTD + b * C + offs_c, mask=cmask, other=0.0)
        gamma, beta = _gamma_beta(cptr, scc, vmask, WG, BG, WB, BB, offs_c, cmask, C, CC, BLOCK_C, BLOCK_V)
        xhat, g, _ = _bwd_terms(x, g, mean, rstd, gamma, beta, RELU)
        gx = g * xhat
        for k in tl.static_range(CC):
            wgk = tl.load(WG + k * C + offs_c, mask=cmask, other=0.0).to(tl.float32)[:, None]
            wbk = tl.load(WB + k * C + offs_c, mask=cmask, other=0.0).to(tl.float32)[:, None]
            acc += tl.where(kk == k, tl.sum(wgk * gx + wbk * g, axis=0)[None, :], 0.0)
    tl.store(DCOND + b * CC * V + kk * V + offs_v[None, :], acc.to(DCOND.dtype.element_ty),
             mask=(kk < CC) & vmask[None, :])


def _row_tiling(C: int, V: int, cl_block_c: Optional[int] = None):
    """(BLOCK_C, BLOCK_V, ONE_TILE, num_warps) for the row kernels: whole rows in registers when they fit.

    Channels-first x (V dense, ``cl_block_c`` None): up to 16 rows per program, as long as the rows fit.
    Channels-last x (C dense): a vertex holds one contiguous run of channels, so a program takes ``cl_block_c``
    channels (:func:`_cl_block_c`: whole 32-byte sectors per vertex) and walks V in steps of ``_CL_TILE //
    BLOCK_C`` vertices; one channel per program, as the channels-first rule would give at V = 6,890, would use 2 of
    every 32 bytes it reads."""
    vp = next_power_of_2(V)
    if cl_block_c is not None:
        tile = min(_MAX_TILE, _CL_TILE)
        block_c = max(1, min(next_power_of_2(C), cl_block_c, tile))
        block_v = max(1, min(vp, tile // block_c))
        one_tile = vp <= block_v
        return block_c, block_v, one_tile, max(1, min(_CL_WARPS, block_c * block_v // 256))
    if vp <= _MAX_TILE:
        block_v = vp
        block_c = max(1, min(next_power_of_2(C), _MAX_TILE // vp, 16))
        one_tile = True
    else:
        block_v = min(_MAX_TILE, 2048)
        block_c = max(1, min(next_power_of_2(C), _MAX_TILE // block_v))
        one_tile = False
    num_warps = max(1, min(16, block_c * block_v // 512))
    return block_c, block_v, one_tile, num_warps


def _cl_block_c(B: int, C: int, elt: int, sms: int) -> int:
    """Channels per program on channels-last x: 32 (64 bytes per vertex in half precision) while that still gives
    two programs per SM (the grid is (cdiv(C, BLOCK_C), B): at B = 6, C = 256 it would be 48 programs on an H100's
    132 SMs), else halved down to one 32-byte sector per vertex (16 half / 8 float32 channels)."""
    sector = max(1, 32 // elt)
    block_c = max(32, sector)
    while block_c > sector and B * cdiv(C, block_c) < 2 * sms:
        block_c //= 2
    return block_c


def _sms(x) -> int:
    return torch.cuda.get_device_properties(x.device).multi_processor_count if x.is_cuda else 1


def _channel_dense(x) -> bool:
    """Whether x's channels are its unit-stride axis (channels-last memory), the layout the tiling follows."""
    B, C, V = x.shape
    return C > 1 and V > 1 and x.stride(1) == 1


def _tiling_for(x):
    """:func:`_row_tiling` for x's layout: channels-last (C the dense axis) or not."""
    B, C, V = x.shape
    if _channel_dense(x):
        return _row_tiling(C, V, _cl_block_c(B, C, x.element_size(), _sms(x)))
    return _row_tiling(C, V)


def _split_v(x, block_c: int, block_v: int, one_tile: bool) -> int:
    """Vertex slices per row (the grid's third axis; 1: each program owns whole rows).

    Channels-last x at few channels gives few programs (B = 6, C = 256, bf16: 6 x 16 programs of 16 channels, for
    132 SMs), each walking all of V twice. Then V is cut into slices of whole BLOCK_V chunks, so that the grid
    reaches two programs per SM, and each kernel runs as two launches: PHASE 1 computes per-slice partials (the
    forward's (n, mean, M2), the backward's two dx sums and parameter partials), PHASE 2 merges them and writes its
    slice of y or dx. x (and grad_y) are read once more than with whole rows; at these sizes the second read
    mostly hits L2 (B = 6, C = 256, V = 6,890, bf16: 21 MB). Channels-first rows keep one program per row group
    (their grids are large: B x C / 16 programs)."""
    B, C, V = x.shape
    if one_tile or not _channel_dense(x):
        return 1
    programs = B * cdiv(C, block_c)
    want = cdiv(2 * _sms(x), programs)
    return max(1, min(want, cdiv(V, block_v)))


def _slices(V: int, block_v: int, n: int):
    """(slice length, slice count) for about n slices of whole BLOCK_V chunks."""
    length = cdiv(cdiv(V, n), block_v) * block_v
    return length, cdiv(V, length)


def _launch_plan(x, tile_sets: int = 1):
    """What the forward and backward launchers share: ``(block_c, block_v, one_tile, num_warps, slice length,
    slice count, phases, acc_tiles)``; the phases are (0,) for whole rows, (1, 2) when V is split; ``acc_tiles``
    (the kernels' ACC_TILES) for channels-last x walking V in chunks (see ``_ACC_TILES``).

    ``tile_sets``: how many parameter sets' ACC_TILES sums a program keeps (the dual backward: 2, one set of
    2 (CCP + 2) tiles each; the forward's statistics tiles serve both sets). Its chunks are that many times
    shorter at the same warps, so that each thread holds the registers of one set. At the full 2,048-element
    chunk the dual backward sat at the register limit, and on the model's specialisation (float32 weights and
    condition, PHASE 1) triton 3.6's sm_90 allocation collapsed to 32 registers with 1,976 bytes of stack per
    thread (bf16 weights: 255 and 608 bytes), i.e. every tile in local memory: the training profile's dual
    backward took 3.16 ms per call at C = 512 (H100, ninth session) where the spill-free single set takes ~0.2.
    At 1,024 elements and 8 warps both specialisations compile spill-free (254 / 240 registers, triton 3.6;
    ``tests/ptx_loops.py plan`` prints the table, a test bounds the stack)."""
    block_c, block_v, one_tile, num_warps = _tiling_for(x)
    acc = _ACC_TILES and not one_tile and _channel_dense(x)
    if acc and tile_sets > 1:
        block_v = max(1, block_v // tile_sets)
    length, ns = _slices(x.shape[2], block_v, _split_v(x, block_c, block_v, one_tile))
    return block_c, block_v, one_tile, num_warps, length, ns, ((1, 2) if ns > 1 else (0,)), acc


def _empty_like_fake(x):
    """An output in the layout the fake impl promises (``torch.empty_like(x)``: x's strides when x is dense, e.g.
    channels-last), written directly by the kernels through its strides, so no layout copy follows."""
    return torch.empty_like(x)


def _launch_params(wg, bg, wb, bb):
    # The weights go transposed, (Cc, C) contiguous: a program reads condition channel k's weights for its BLOCK_C
    # consecutive channels, which vectorises. Read as (C, Cc) rows the loads were scalar (stride Cc): on a
    # channels-last tile 8 weight loads per channel per thread in every V chunk (ptxas sm_90, bf16 16 x 256 forward:
    # 99 scalar 32-bit loads per chunk beside 12 vector ones). The copies are tiny (C x Cc floats).
    return wg.t().contiguous(), bg.contiguous(), wb.t().contiguous(), bb.contiguous()


def _on_device(x):
    # Triton launches on torch.cuda.current_device()'s current stream, not on x's device: make x's device current.
    return torch.cuda.device(x.device) if x.is_cuda else contextlib.nullcontext()


def _fwd_sets(x, cond, sets, eps: float, relu: bool):
    """Launch the forward for one or two parameter sets (DUAL): ``(*ys, mean, rstd)``."""
    B, C, V = x.shape
    Cc = cond.shape[1]
    params = [_launch_params(*p) for p in sets]
    ys = [_empty_like_fake(x) for _ in sets]
    mean = torch.empty((B, C), dtype=torch.float32, device=x.device)
    rstd = torch.empty((B, C), dtype=torch.float32, device=x.device)
    block_c, block_v, one_tile, num_warps, length, ns, phases, acc = _launch_plan(x)
    dual = len(sets) == 2
    second = (*params[-1], ys[-1])   # unused by the kernel unless DUAL
    pstat = torch.empty((B, ns, 3, C), dtype=torch.float32, device=x.device) if ns > 1 else mean
    for phase in phases:
        _fwd_kernel[(cdiv(C, block_c), B, ns)](
            x, cond, *params[0], ys[0], *second, mean, rstd, pstat, C, V, length, ns,
            x.stride(0), x.stride(1), x.stride(2), cond.stride(0), cond.stride(1), cond.stride(2), *ys[0].stride(),
            float(eps), CC=Cc, RELU=bool(relu), BLOCK_C=block_c, BLOCK_V=block_v, ONE_TILE=one_tile, DUAL=dual,
            PHASE=phase, ACC_TILES=acc, STATS_STAGES=_FWD_STAGES[phase][0], APPLY_STAGES=_FWD_STAGES[phase][1],
            num_warps=num_warps)
    return (*ys, mean, rstd)


def _bwd_sets(grads, x, cond, sets, mean, rstd, relu: bool, need_cond_grad: bool):
    """Launch the backward for one or two parameter sets: ``(dx, dcond, *per-set parameter gradients)``."""
    B, C, V = x.shape
    Cc = cond.shape[1]
    ccp = next_power_of_2(Cc)
    params = [_launch_params(*p) for p in sets]
    mean, rstd = mean.contiguous(), rstd.contiguous()
    dx = _empty_like_fake(x)
    block_c, block_v, one_tile, num_warps, length, ns, phases, acc = _launch_plan(x, tile_sets=len(sets))
    # Parameter partials per (batch item, slice), summed over both below; the dx sums per slice (PHASE 1 -> 2).
    # PHASE 2 runs no pass 1, so it takes no ACC_TILES (its tiles would only be zeroed and summed).
    parts = [torch.empty((B * ns, 2 * Cc + 2, C), dtype=torch.float32, device=x.device) for _ in sets]
    psum = torch.empty((B, ns, 2, C), dtype=torch.float32, device=x.device) if ns > 1 else mean
    x_cond_strides = (x.stride(0), x.stride(1), x.stride(2), cond.stride(0), cond.stride(1), cond.stride(2))
    g2 = grads[-1]   # unused by the kernel unless DUAL
    dual = len(sets) == 2
    for phase in phases:
        _bwd_kernel[(cdiv(C, block_c), B, ns)](
            grads[0], x, cond, *params[0], g2, *params[-1], mean, rstd, dx, parts[0], parts[-1], psum, C, V,
            length, ns, *grads[0].stride(), *x_cond_strides, *dx.stride(), *g2.stride(),
            CC=Cc, CCP=ccp, RELU=bool(relu), BLOCK_C=block_c, BLOCK_V=block_v, ONE_TILE=one_tile,
            DUAL=dual, PHASE=phase, ACC_TILES=acc and phase != 2, DX_STAGES=_BWD_DX_STAGES[phase, dual],
            num_warps=num_warps)
    out = []
    for part, p in zip(parts, sets):   # part: (B NS, 2 Cc + 2, C)
        out += param_grads(part.sum(dim=0).t(), p)
    if need_cond_grad:
        # One reduction over C per vertex and per set (the sets' dcond add up); AniFormer's cond needs none.
        dcond = torch.zeros((B, Cc, V), dtype=torch.float32, device=x.device)
        block_vc = 64 if _INTERPRET else 128
        for g, p in zip(grads, params):
            part_cond = torch.empty((B, Cc, V), dtype=torch.float32, device=x.device)
            _dcond_kernel[(cdiv(V, block_vc), B)](
                g, x, cond, *p, mean, rstd, part_cond, C, V, *g.stride(), *x_cond_strides,
                CC=Cc, CCP=ccp, RELU=bool(relu), BLOCK_C=32, BLOCK_V=block_vc, num_warps=4)
            dcond += part_cond
        dcond = like_fake(dcond.to(cond.dtype), cond)
    else:
        dcond = cond.new_empty((0,))
    return (dx, dcond, *out)


def _fwd(x, cond, wg, bg, wb, bb, eps: float, relu: bool):
    with _on_device(x):
        return _fwd_sets(x, cond, [(wg, bg, wb, bb)], eps, relu)


def _bwd(grad_y, x, cond, wg, bg, wb, bb, mean, rstd, relu: bool, need_cond_grad: bool):
    with _on_device(x):
        return _bwd_sets([grad_y], x, cond, [(wg, bg, wb, bb)], mean, rstd, relu, need_cond_grad)


def _fwd_dual(x, cond, wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2, eps: float, relu: bool):
    with _on_device(x):
        return _fwd_sets(x, cond, [(wg1, bg1, wb1, bb1), (wg2, bg2, wb2, bb2)], eps, relu)


def _bwd_dual(grad_y1, grad_y2, x, cond, wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2, mean, rstd, relu: bool,
              need_cond_grad: bool):
    with _on_device(x):
        return _bwd_sets([grad_y1, grad_y2], x, cond, [(wg1, bg1, wb1, bb1), (wg2, bg2, wb2, bb2)], mean, rstd,
                         relu, need_cond_grad)


def _available():
    if _INTERPRET:
        return None
    if not torch.cuda.is_available():
        return "no CUDA device (set TRITON_INTERPRET=1 to run the Triton kernels on CPU tensors)"
    return None


def supports(x, cond, *args):
    """None when the Triton kernels can run these inputs, else the reason."""
    if x.dtype not in _DTYPES:
        return f"dtype {x.dtype} not supported (float32, float16, bfloat16)"
    if not _INTERPRET and x.device.type != "cuda":
        return f"x is on {x.device}, not a CUDA device"
    if cond.shape[1] > MAX_COND_CHANNELS:
        return f"cond has {cond.shape[1]} channels; the Triton kernels unroll at most {MAX_COND_CHANNELS}"
    if cond.shape[1] < 1:  # tl.arange(0, next_power_of_2(0)) does not compile
        return "cond has 0 channels; the Triton kernels need at least 1"
    if x.shape[0] > 65535:  # grid axis 1 = B
        return f"batch size {x.shape[0]} exceeds the CUDA grid's y limit of 65535"
    if x.numel() >= 2 ** 31 or x.shape[0] * x.shape[1] * (2 * cond.shape[1] + 2) >= 2 ** 31:
        return "tensors with 2**31 or more elements are not supported (32-bit offsets)"
    return None


spadain_triton = define_spadain_op("triton", _fwd, _bwd)
spadain_dual_triton = define_spadain_op("triton", _fwd_dual, _bwd_dual, sets=2)

_dispatch.register("spadain", "triton", spadain_triton, priority=10, available=_available, supports=supports)
_dispatch.register("spadain_dual", "triton", spadain_dual_triton, priority=10, available=_available,
                   supports=supports)
