"""The fused forward's PV step written in Gluon for Hopper (``pv="gluon"`` of :func:`chunked_forward`).

Why a second PV kernel: Triton (3.6, sm_90) cannot keep a register-operand wgmma in flight while the next P tile is
scaled. A one-MMA loop rewrites the P registers of a wgmma still in flight (a race tests/sass_hazards.py detects),
and the race-free two-MMA loop of :func:`_pv_fwd` is serialised by ptxas in its TMA configs.
Gluon places the waits by hand. On one H200 chunk (V = 6,890, C = 1,024, bf16) this loop runs at 499 TFLOP/s
against the Triton kernel's 334, with the same error against float64. Its configs and per-chunk plan are
:data:`.heuristics.GLUON_PV_CONFIGS` and :func:`.heuristics.gluon_pv_plan`.

Math (as :func:`_pv_fwd`, channels-last): for the chunk's packed rows r (query row
i = (f0 + r) % R of element b = (f0 + r) // R) and output channels c,

    lse[r] = M + log sum_t l[r, t] exp(m[r, t] - M),  M = max_t m[r, t]
    out[b, c, i] = sum_t exp(m[r, t] - lse[r]) * sum_{j in tile t} P'[r, j] v[b, c, j]

from P' (rows, Vp) and the tile statistics m, l (rows, n_tiles) that ``_scores_fwd`` wrote. Grid
(CV / BLOCK_CV, cdiv(rows, BLOCK_M), SPLIT); BLOCK_M divides the packed row block, so a program's rows belong to
one element. SPLIT > 1 (a chunk with too few output blocks for the GPU, :func:`plan`): program (c, r, s) sums the
statistics tiles s * per .. (s + 1) * per only and stores its float32 block in PART (SPLIT, rows, CV), which
``_chunked_fwd_kernels._pv_reduce`` adds up into out, as for the Triton kernel's split. Numerics: P = P' * exp(m - lse) in float32, rounded to the input dtype (the Triton kernel's and the GEMM
path's rounding), accumulated in float32 by wgmma with P from registers and v from shared memory, one rounding to
the output dtype; lse in float32.

Pipeline: BLOCK_K-key steps through a ring of NUM_BUF TMA buffers (descriptors made on the device: the chunk's P'
and element b's v rows, zero fill past Vp and past element b's V keys). UNROLL steps per loop iteration, each with
its own P registers: step u's P is scaled while step u - 1's MMA runs, and each iteration ends with no MMA in
flight, so no register tensor an MMA reads crosses the loop's back edge (a loop-carried copy would let ptxas reuse
such registers while the MMA reads them; tests/sass_hazards.py checks the SASS for that).
"""

from __future__ import annotations

import functools
import torch

from ._host import cdiv
from .heuristics import HAS_GLUON, LSE_TILES, STAT_TILE

if HAS_GLUON:
    from triton.experimental import gluon
    from triton.experimental.gluon import language as gl
    from triton.experimental.gluon.language.nvidia.hopper import mbarrier, tma, warpgroup_mma, warpgroup_mma_wait
else:              # a Triton without Gluon for Hopper: pv="gluon" is then unavailable (heuristics.gluon_pv_supported)
    gluon = None

if gluon is not None:
    # Renamed after triton 3.6 (the lent GPUs have 3.6, CI a later one).
    _barrier = gl.barrier if hasattr(gl, "barrier") else gl.thread_barrier
    _tma_load = getattr(tma, "async_load", None) or tma.async_copy_global_to_shared

    @gluon.jit
    def _load_step(pd, vd, p_s, v_s, bars, r0, c0, k0, s, n_steps, BLOCK_K: gl.constexpr, NUM_BUF: gl.constexpr):
        """Step s's P' and v tiles (keys k0 + s * BLOCK_K ..) into buffer s % NUM_BUF, if s < n_steps."""
        if s < n_steps:
            nb = s % NUM_BUF
            mbarrier.expect(bars.index(nb), pd.block_type.nbytes + vd.block_type.nbytes)
            _tma_load(pd, [r0, k0 + s * BLOCK_K], bars.index(nb), p_s.index(nb))
            _tma_load(vd, [k0 + s * BLOCK_K, c0], bars.index(nb), v_s.index(nb))

    @gluon.jit
    def _tile_sum(st, lt, t, live, big):
        """l[r, t] exp(m[r, t] - big[r]), tile t's share of the rows' lse sum (0 where not live): the Gluon twin
        of ``_chunked_fwd_kernels._tile_sum``, which a Gluon kernel cannot call."""
        return gl.load(lt + t, mask=live, other=0.0) * gl.exp2((gl.load(st + t, mask=live, other=0.0) - big)
                                                               * 1.4426950408889634)

    @gluon.jit
    def _refill(pd, vd, p_s, v_s, bars, r0, c0, k0, s, n_steps, BLOCK_K: gl.constexpr, NUM_BUF: gl.constexpr):
        """:func:`_load_step` into a buffer whose step s - NUM_BUF's MMA has been waited for, once every warp is
        past its register loads of that buffer."""
        _barrier()
        _load_step(pd, vd, p_s, v_s, bars, r0, c0, k0, s, n_steps, BLOCK_K, NUM_BUF)

    @gluon.jit
    def _pv_fwd_gluon(VV, P, MT, LT, OUT, LSE, PART, V, Vp, rows, f0, R, sv_b, sv_v, sp_r, st_r, so_b, so_v,
                      n_tiles, per, CV: gl.constexpr, TILE: gl.constexpr, BLOCK_M: gl.constexpr,
                      BLOCK_K: gl.constexpr, BLOCK_CV: gl.constexpr, NUM_BUF: gl.constexpr,
                      UNROLL: gl.constexpr, SPLIT: gl.constexpr, LSE_TILES: gl.constexpr,
                      P_LAYOUT: gl.constexpr, V_LAYOUT: gl.constexpr, num_warps: gl.constexpr):
        # VV: v channels-last, element b's (V, CV) rows at VV + b * sv_b, row stride sv_v; P: P' (rows, Vp), row
        # stride sp_r; MT, LT: (rows, n_tiles) float32, row stride st_r; OUT: out channels-last, element b's rows at
        # OUT + b * so_b, row stride so_v; LSE (g, V) float32; PART (SPLIT, rows, CV) float32 (read only when
        # SPLIT > 1). per: statistics tiles per split; each split's tile count times TILE / BLOCK_K is a multiple
        # of UNROLL (launch_args).
        gl.static_assert(TILE % BLOCK_K == 0)   # a step's keys share one statistics tile
        dtype: gl.constexpr = P.dtype.element_ty
        r0 = gl.program_id(1) * BLOCK_M
        c0 = gl.program_id(0) * BLOCK_CV
        split = gl.program_id(2)
        b = (f0 + r0) // R                      # the block's element and its first query row
        i = f0 + r0 - b * R
        # The split's statistics tiles t_lo .. t_lo + n_my, as whole tiles of TILE // BLOCK_K steps: where Vp is
        # an odd number of BLOCK_K steps the last tile's second step lies past Vp, and its tiles load as zeros
        # (outside both descriptors), adding 0.
        t_lo = split * per
        n_steps = gl.minimum(gl.maximum(n_tiles - t_lo, 0), per) * (TILE // BLOCK_K)
        k0 = t_lo * TILE
        pd = tma.make_tensor_descriptor(P, shape=[rows, Vp], strides=[sp_r, 1], block_shape=[BLOCK_M, BLOCK_K],
                                        layout=P_LAYOUT)
        vd = tma.make_tensor_descriptor(VV + b.to(gl.int64) * sv_b, shape=[V, CV], strides=[sv_v, 1],
                                        block_shape=[BLOCK_K, BLOCK_CV], layout=V_LAYOUT)
        mma: gl.constexpr = gl.NVMMADistributedLayout(version=[3, 0], warps_per_cta=[num_warps, 1],
                                                       instr_shape=[16, BLOCK_CV, 16])
        a_l: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=mma, k_width=2)
        row_l: gl.constexpr = gl.SliceLayout(1, a_l)
        p_s = gl.allocate_shared_memory(dtype, [NUM_BUF, BLOCK_M, BLOCK_K], P_LAYOUT)
        v_s = gl.allocate_shared_memory(dtype, [NUM_BUF, BLOCK_K, BLOCK_CV], V_LAYOUT)
        bars = gl.allocate_shared_memory(gl.int64, [NUM_BUF, 1], mbarrier.MBarrierLayout())
        for s in gl.static_range(NUM_BUF):
            mbarrier.init(bars.index(s), count=1)
        for s in gl.static_range(NUM_BUF):   # steps 0 .. NUM_BUF - 1 in flight while lse forms
            _load_step(pd, vd, p_s, v_s, bars, r0, c0, k0, s, n_steps, BLOCK_K, NUM_BUF)
        offs_r = r0 + gl.arange(0, BLOCK_M, layout=row_l)
        m_r = offs_r < rows
        st = MT + offs_r.to(gl.int64) * st_r
        lt = LT + offs_r.to(gl.int64) * st_r
        # lse from all the statistics (every split needs the row's whole sum), straight in P's row layout, as
        # _chunked_fwd_kernels._row_lse forms it (a Triton helper, which a Gluon kernel cannot call): LSE_TILES independent
        # loads per iteration of the main loops, so that the prologue is a few L2 round trips, not one per tile;
        # rows past the chunk get 0 (their alpha is then 0)
        whole = n_tiles - n_tiles % LSE_TILES
        big = gl.full([BLOCK_M], float("-inf"), gl.float32, layout=row_l)
        for t0 in range(0, whole, LSE_TILES):
            for u in gl.static_range(LSE_TILES):
                big = gl.maximum(big, gl.load(st + t0 + u, mask=m_r, other=0.0))
        for t in range(whole, n_tiles):
            big = gl.maximum(big, gl.load(st + t, mask=m_r, other=0.0))
        tot = gl.zeros([BLOCK_M], gl.float32, layout=row_l)
        for t0 in range(0, whole, LSE_TILES):
            for u in gl.static_range(LSE_TILES):
                tot += _tile_sum(st, lt, t0 + u, m_r, big)
        for t in range(whole, n_tiles):
            tot += _tile_sum(st, lt, t, m_r, big)
        lse = big + gl.log(gl.where(m_r, tot, 1.0))
        m_next = gl.load(st + t_lo, mask=m_r & (n_steps > 0), other=float("-inf"))
        acc = gl.zeros([BLOCK_M, BLOCK_CV], gl.float32, layout=mma)
        for jj in range(0, n_steps, UNROLL):
            for u in gl.static_range(UNROLL):
                j = jj + u
                buf = j % NUM_BUF
                alpha = gl.exp2((m_next - lse) * 1.4426950408889634)
                m_next = gl.load(st + t_lo + ((j + 1) * BLOCK_K) // TILE, mask=m_r & (j + 1 < n_steps),
                                 other=float("-inf"))
                mbarrier.wait(bars.index(buf), (j // NUM_BUF) & 1)
                p = p_s.index(buf).load(a_l)
                p = (p.to(gl.float32) * alpha[:, None]).to(dtype)
                acc = warpgroup_mma(p, v_s.index(buf), acc, is_async=True)
                if u > 0:   # retire step j - 1's MMA (its P registers and buffer); step j's stays in flight
                    acc, p_last = warpgroup_mma_wait(num_outstanding=1, deps=(acc, p_last))
                    _refill(pd, vd, p_s, v_s, bars, r0, c0, k0, j - 1 + NUM_BUF, n_steps, BLOCK_K, NUM_BUF)
                p_last = p
            acc, p_last = warpgroup_mma_wait(num_outstanding=0, deps=(acc, p_last))
            _refill(pd, vd, p_s, v_s, bars, r0, c0, k0, jj + UNROLL - 1 + NUM_BUF, n_steps, BLOCK_K, NUM_BUF)
        for s in gl.static_range(NUM_BUF):
            mbarrier.invalidate(bars.index(s))
        offs_o = i + gl.arange(0, BLOCK_M, layout=gl.SliceLayout(1, mma))
        offs_p = r0 + gl.arange(0, BLOCK_M, layout=gl.SliceLayout(1, mma))
        offs_c = c0 + gl.arange(0, BLOCK_CV, layout=gl.SliceLayout(0, mma))
        valid = (offs_p < rows) & (offs_o < V)   # rows i >= V are the element's padding rows
        if SPLIT > 1:   # the float32 block into PART[split]: (rows, CV) rows of CV floats
            gl.store(PART + (split * rows + offs_p).to(gl.int64)[:, None] * CV + offs_c[None, :], acc,
                     mask=valid[:, None])
        else:
            gl.store(OUT + b.to(gl.int64) * so_b + offs_o.to(gl.int64)[:, None] * so_v + offs_c[None, :],
                     acc.to(OUT.dtype.element_ty), mask=valid[:, None])
        if (gl.program_id(0) == 0) & (split == 0):
            offs_i = i + gl.arange(0, BLOCK_M, layout=row_l)
            gl.store(LSE + b.to(gl.int64) * V + offs_i, lse, mask=m_r & (offs_i < V))


@functools.lru_cache(maxsize=1024)
def _launch_meta(config, Cv: int, nt: int, split: int, dtype: torch.dtype, lse_tiles: int):
    """``(per, kwargs)`` of :func:`launch_args` that depend on no tensor: cached, because the host work per chunk
    is what the eager forward waits on: uncached, each of a C = 512 forward's 10 chunks spends ~85 us in the plan and
    here (the shared layouts, the UNROLL search) against ~0.16 ms of GPU time (H100)."""
    bm, bk, bcv, nb, unroll, warps = config
    per = cdiv(nt, split)
    tiles = {t for t in (min(per, nt - s * per) for s in range(split)) if t > 0}   # the splits' tile counts
    steps_per_tile = STAT_TILE // bk
    while unroll > 1 and any(t * steps_per_tile % unroll for t in tiles):
        unroll //= 2
    el = gl.bfloat16 if dtype == torch.bfloat16 else gl.float16
    kwargs = dict(CV=Cv, TILE=STAT_TILE, BLOCK_M=bm, BLOCK_K=bk, BLOCK_CV=bcv, NUM_BUF=nb, UNROLL=unroll,
                  SPLIT=split, LSE_TILES=lse_tiles, P_LAYOUT=gl.NVMMASharedLayout.get_default_for([bm, bk], el),
                  V_LAYOUT=gl.NVMMASharedLayout.get_default_for([bk, bcv], el), num_warps=warps)
    return per, kwargs


def launch_args(vg, p, mt, lt, ob, lb, part, V: int, f0: int, R: int, config, split: int = 1):
    """(grid, args, kwargs) of one :func:`_pv_fwd_gluon` launch: v ``vg`` (g, Cv, V) and out ``ob`` (g, Cv, V)
    channels-last (unit channel stride), the chunk's P' ``p`` (rows, Vp) and statistics ``mt``, ``lt``
    (rows, n_tiles), lse ``lb`` (g, V), ``part`` (split, rows, Cv) float32 when ``split`` > 1 (else any tensor:
    not read). UNROLL drops to the largest of its value, halved, that divides every split's step count."""
    rows, Vp = p.shape
    Cv, nt = vg.shape[1], mt.shape[1]
    per, kwargs = _launch_meta(tuple(config), Cv, nt, split, p.dtype, LSE_TILES.value)
    grid = (Cv // config[2], cdiv(rows, config[0]), split)
    args = (vg, p, mt, lt, ob, lb, part, V, Vp, rows, f0, R, vg.stride(0), vg.stride(2), p.stride(0),
            mt.stride(0), ob.stride(0), ob.stride(2), nt, per)
    return grid, args, dict(kwargs)


def pv_gluon(vg, p, mt, lt, ob, lb, part, V: int, f0: int, R: int, config, split: int = 1) -> None:
    """One chunk's out rows (or, with ``split`` > 1, its float32 partials in ``part``, for ``_pv_reduce``) and lse
    by :func:`_pv_fwd_gluon` (arguments as :func:`launch_args`); the caller has checked :func:`supported`."""
    grid, args, kwargs = launch_args(vg, p, mt, lt, ob, lb, part, V, f0, R, config, split)
    _pv_fwd_gluon[grid](*args, **kwargs)
