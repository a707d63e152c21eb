"""The chunked attention's forward kernels (see :mod:`._chunked` for the math, the schedule and the layouts).

* :func:`_softmax_fwd`: the GEMM path's row softmax of a float32 score block into P and lse.
* :func:`_scores_fwd`: the fused path's score tiles, P' = exp(S - tile max) and each key tile's (max, sum).
* :func:`_pv_fwd`: lse from those statistics and out = v (P' * exp(tile max - lse))^T, or float32 partials of a
  key-range split that :func:`_pv_reduce` adds up.

Tile sizes come from :mod:`.heuristics` (its autotune candidates and constants); the launches are in the drivers.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from . import _flash
from ._host import cdiv
from .heuristics import LSE_TILES, PRUNE_BY_DTYPE, PV_CONFIGS, ROW_BLOCK, SCORES_FWD_CONFIGS


@triton.jit
def _softmax_fwd(S, P, LSE, V, Vp, n_rows, rows, rows_valid, i0, stride_sb, stride_sr, stride_pb, stride_pr, scale,
                 ROWS: tl.constexpr, BLOCK: tl.constexpr, ONE_PASS: tl.constexpr):
    """Rows of a (g, rows, Vp) score block, ROWS rows per program (grid cdiv(g*rows, ROWS)):
    x = scale*S, lse = max(x) + log sum_{j<V} exp(x - max(x)) in float32, P = exp(x - lse) for j < V and 0 for the
    padded columns V <= j < Vp (S's columns j >= V are never read: on the channels-last path they are never written).
    Query rows i >= rows_valid (padding) get P but no lse. ONE_PASS (BLOCK >= Vp): each
    row is read once and held in registers; otherwise an online max/sum over BLOCK-wide steps and a second read.
    Differences are taken in natural units before the exp2 conversion, so logits in the hundreds lose no more than
    the rounding of scale*S itself (as in torch.softmax)."""
    r = tl.program_id(0) * ROWS + tl.arange(0, ROWS)
    r_ok = r < n_rows
    bl = (r // rows).to(tl.int64)
    i = r % rows
    s_row = S + bl * stride_sb + i.to(tl.int64) * stride_sr
    p_row = P + bl * stride_pb + i.to(tl.int64) * stride_pr
    if ONE_PASS:
        offs = tl.arange(0, BLOCK)
        live = r_ok[:, None] & (offs[None, :] < V)
        x = tl.load(s_row[:, None] + offs[None, :], mask=live, other=0.0).to(tl.float32) * scale
        x = tl.where(live, x, float("-inf"))
        m = tl.where(r_ok, tl.max(x, axis=1), 0.0)  # rows past the end: keep them finite (nothing is stored)
        e = tl.exp2((x - m[:, None]) * 1.4426950408889634)
        l = tl.sum(e, axis=1)
        lse = m + tl.log(l)
        tl.store(p_row[:, None] + offs[None, :], (e * (1.0 / l)[:, None]).to(P.dtype.element_ty),
                 mask=r_ok[:, None] & (offs[None, :] < Vp))
    else:
        m = tl.full((ROWS,), float("-inf"), tl.float32)
        l = tl.zeros((ROWS,), tl.float32)
        for j0 in range(0, V, BLOCK):
            offs = j0 + tl.arange(0, BLOCK)
            live = r_ok[:, None] & (offs[None, :] < V)
            x = tl.load(s_row[:, None] + offs[None, :], mask=live, other=0.0).to(tl.float32) * scale
            x = tl.where(live, x, float("-inf"))
            m_new = tl.where(r_ok, tl.maximum(m, tl.max(x, axis=1)), 0.0)
            l = l * tl.exp2((m - m_new) * 1.4426950408889634) + \
                tl.sum(tl.exp2((x - m_new[:, None]) * 1.4426950408889634), axis=1)
            m = m_new
        lse = m + tl.log(l)
        for j0 in range(0, Vp, BLOCK):
            offs = j0 + tl.arange(0, BLOCK)
            live = r_ok[:, None] & (offs[None, :] < V)
            x = tl.load(s_row[:, None] + offs[None, :], mask=live, other=0.0).to(tl.float32) * scale
            p = tl.where(live, tl.exp2((x - lse[:, None]) * 1.4426950408889634), 0.0)
            tl.store(p_row[:, None] + offs[None, :], p.to(P.dtype.element_ty),
                     mask=r_ok[:, None] & (offs[None, :] < Vp))
    tl.store(LSE + bl * V + i0 + i, lse, mask=r_ok & (i < rows_valid))


@triton.jit
def _channel_dot_tma(acc, X, sx_v, x0, Vx, Y, sy_v, y0, Vy, C: tl.constexpr, BLOCK_X: tl.constexpr,
                     BLOCK_Y: tl.constexpr, BLOCK_C: tl.constexpr, PREC: tl.constexpr):
    """acc[a, b] += sum_c x[c, x0 + a] * y[c, y0 + b] over C channels BLOCK_C at a time, x (C, Vx) and y (C, Vy)
    channels-last (rows of C channels, row strides s*_v) read through tensor descriptors (zero past Vx, Vy)."""
    xd = tl.make_tensor_descriptor(X, shape=[Vx, C], strides=[sx_v, 1], block_shape=[BLOCK_X, BLOCK_C])
    yd = tl.make_tensor_descriptor(Y, shape=[Vy, C], strides=[sy_v, 1], block_shape=[BLOCK_Y, BLOCK_C])
    for c0 in range(0, C, BLOCK_C):
        acc = tl.dot(xd.load([x0, c0]), yd.load([y0, c0]).T, acc, input_precision=PREC)
    return acc


@triton.jit
def _packed_block(f0, r0, R, BLOCK_M: tl.constexpr):
    """(b, i) of the row block starting at a chunk's packed row r0: batch element b (int64) and its first query
    row i, for a chunk starting at packed row f0 of a group packed R rows per element (see :func:`_scores_fwd`).
    BLOCK_M divides ROW_BLOCK, which divides f0 and R, so the block lies in one element."""
    tl.static_assert(ROW_BLOCK % BLOCK_M == 0)
    return ((f0 + r0) // R).to(tl.int64), (f0 + r0) % R


@triton.autotune(configs=SCORES_FWD_CONFIGS, key=["C", "VP_BUCKET", "PREC", "sk_v", "TMA_OK"], **PRUNE_BY_DTYPE)
@triton.jit
def _scores_fwd(Q, K, P, MT, LT, V, Vp, rows, f0, R, sq_b, sq_c, sq_v, sk_b, sk_c, sk_v, sp_r, st_r, scale,
                C: tl.constexpr, VP_BUCKET: tl.constexpr, PREC: tl.constexpr, TILE: tl.constexpr,
                TMA_OK: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr,
                KEY_TILES: tl.constexpr, TMA: tl.constexpr):
    """The forward's score tiles of one chunk, fused. A chunk is ``rows`` consecutive *packed rows* f0 ..
    f0 + rows of its batch group: packed row f is query row i = f % R of batch element b = f // R, where R is V
    rounded up to ROW_BLOCK, so a block of BLOCK_M rows (BLOCK_M divides ROW_BLOCK, f0 is a multiple of it) never
    straddles two elements, and a chunk may span several (see :func:`forward_chunks`). For the chunk's rows r and
    key tile t (keys t*TILE + j, j < TILE; grid (cdiv(rows, BLOCK_M), cdiv(n_tiles, KEY_TILES)): each program
    computes KEY_TILES consecutive key tiles as one BLOCK_M x KEY_TILES*TILE MMA tile, whose q tile then serves
    KEY_TILES times the keys per byte brought in, and reduces each tile's keys separately):

        S = scale * q[:, i]^T k[:, keys]   (tensor-core tile, float32 in registers; keys >= V masked to -inf)
        m[r, t] = max_j S                  P'[r, keys] = exp(S - m[r, t])  (input dtype; exactly 0 for keys >= V)
        l[r, t] = sum_j exp(S - m[r, t])   (float32, from the unrounded exponentials)

    Shapes and strides: Q (g, C, V) with strides (sq_b, sq_c, sq_v), K (g, C, V) likewise, channels-last (sq_c =
    sk_c = 1, which Triton specialises; sq_v, sk_v the row strides: inputs in place or the drivers' copies). Key
    loads are masked by j < V, query loads by i < V (the rows V..R of an element are computed from zeros and never
    stored by :func:`_pv_fwd`). P (rows, Vp) with row stride sp_r; MT, LT
    (rows, cdiv(Vp, TILE)) float32 with row stride st_r: our own buffers, all Vp columns written.
    :func:`_pv_fwd` turns the per-tile statistics into lse and P' into P on the fly, so the scores are never
    stored in float32 and no separate softmax pass reads them. TMA (only where the launcher found TMA_OK, see
    :func:`use_tma`) loads the q and k tiles through tensor descriptors of the batch element (V rows of C channels
    each), whose zero fill replaces the masks, and stores the P' tile through one of P (clipped at rows and Vp): a bulk
    copy from shared memory that drains without the threads, where plain stores hold them in the epilogue."""
    KEYS: tl.constexpr = KEY_TILES * TILE
    r0 = tl.program_id(0) * BLOCK_M
    b, i = _packed_block(f0, r0, R, BLOCK_M)          # the block's batch element and first query row in it
    t0 = tl.program_id(1) * KEY_TILES                 # the program's first key tile
    offs_r = r0 + tl.arange(0, BLOCK_M)
    offs_i = i + tl.arange(0, BLOCK_M)
    offs_j = t0 * TILE + tl.arange(0, KEYS)
    m_r, m_j = offs_r < rows, offs_j < Vp
    if TMA:
        x = _channel_dot_tma(tl.zeros((BLOCK_M, KEYS), tl.float32), Q + b * sq_b, sq_v, i, V,
                             K + b * sk_b, sk_v, t0 * TILE, V, C, BLOCK_M, KEYS, BLOCK_C, PREC) * scale
    else:
        x = _flash._channel_dot(tl.zeros((BLOCK_M, KEYS), tl.float32), Q + b * sq_b, sq_c, sq_v, offs_i,
                                offs_i < V, K + b * sk_b, sk_c, sk_v, offs_j, offs_j < V, C, BLOCK_C, PREC) * scale
    x = tl.where((offs_j < V)[None, :], x, float("-inf"))
    # Each key tile's max, broadcast back over its keys with selects on the MMA tile itself (a reshape to
    # (BLOCK_M, KEY_TILES, TILE) would move the float32 tile through shared memory); -inf for a tile without live
    # keys (past V, or past Vp in a last program with a tile too few): it then adds nothing.
    tile_of = (tl.arange(0, KEYS) // TILE)[None, :]
    so = offs_r.to(tl.int64) * st_r + t0               # the rows' statistics of the program's first tile
    mb = tl.zeros((BLOCK_M, KEYS), tl.float32)
    for h in tl.static_range(KEY_TILES):
        m = tl.max(tl.where(tile_of == h, x, float("-inf")), axis=1)
        mb = tl.where(tile_of == h, tl.where(m == float("-inf"), 0.0, m)[:, None], mb)
        # the statistics have cdiv(Vp, TILE) columns (a last program may have a tile too many)
        tl.store(MT + so + h, m, mask=m_r & ((t0 + h) * TILE + 0 * offs_r < Vp))
    e = tl.exp2((x - mb) * 1.4426950408889634)
    if TMA:     # one bulk copy from shared memory, issued and left to drain (rows and keys past the end clipped)
        pd = tl.make_tensor_descriptor(P, shape=[rows, Vp], strides=[sp_r, 1], block_shape=[BLOCK_M, KEYS])
        pd.store([r0, t0 * TILE], e.to(P.dtype.element_ty))
    else:
        po = offs_r[:, None].to(tl.int64) * sp_r + offs_j[None, :]
        tl.store(P + po, e.to(P.dtype.element_ty), mask=m_r[:, None] & m_j[None, :])
    for h in tl.static_range(KEY_TILES):
        tl.store(LT + so + h, tl.sum(tl.where(tile_of == h, e, 0.0), axis=1),
                 mask=m_r & ((t0 + h) * TILE + 0 * offs_r < Vp))


@triton.jit
def _row_lse(st, lt, live, n_tiles, BLOCK: tl.constexpr):
    """lse = M + log sum_t l[r, t] exp(m[r, t] - M), M = max_t m[r, t], per row r of the block from its n_tiles
    statistics (st, lt point at the rows' m and l); 0 where not ``live``. Every PV program forms its rows' lse
    before its first MMA, and with one tile per iteration that was a chain of dependent L2 round trips (~28 at
    V = 6,890 after ptxas's 4-way unroll: 54 tiles per row, two passes): each iteration of the main loops now
    issues LSE_TILES independent loads first (~8 round trips), the remaining n_tiles % LSE_TILES tiles one by one.
    Unrolled 1-D loads keep the rows' layout, which the PV loop's alpha uses (a (BLOCK, LSE_TILES) tile reduced
    along the tiles spilled the register-operand PV configs)."""
    whole = n_tiles - n_tiles % LSE_TILES
    big = tl.full((BLOCK,), float("-inf"), tl.float32)
    for t0 in range(0, whole, LSE_TILES):
        for u in tl.static_range(LSE_TILES):
            big = tl.maximum(big, tl.load(st + t0 + u, mask=live, other=0.0))
    for t in range(whole, n_tiles):
        big = tl.maximum(big, tl.load(st + t, mask=live, other=0.0))
    tot = tl.zeros((BLOCK,), tl.float32)
    for t0 in range(0, whole, LSE_TILES):
        for u in tl.static_range(LSE_TILES):
            tot += _tile_sum(st, lt, t0 + u, live, big)
    for t in range(whole, n_tiles):
        tot += _tile_sum(st, lt, t, live, big)
    return big + tl.log(tl.where(live, tot, 1.0))


@triton.jit
def _tile_sum(st, lt, t, live, big):
    """l[r, t] exp(m[r, t] - big[r]): tile t's share of the rows' sum in :func:`_row_lse` (0 where not live)."""
    return tl.load(lt + t, mask=live, other=0.0) * tl.exp2((tl.load(st + t, mask=live, other=0.0) - big)
                                                           * 1.4426950408889634)


@triton.jit
def _tile_alpha(st, t, live, lse):
    """exp(m[r, t] - lse[r]) per row r of the block (st points at the rows' statistics), 0 where not ``live``
    (its max read as -inf)."""
    return tl.exp2((tl.load(st + t, mask=live, other=float("-inf")) - lse) * 1.4426950408889634)


# The chunk's row count is in the key: the grid is (Cv / BLOCK_CV) x (rows / BLOCK_M) x SPLIT, independent of V,
# so a config tuned on V = 6,890's chunks would be reused for V = 27,554's 1,152-row chunks (same VP_BUCKET), 36
# programs for 132 SMs. SPLIT (pv_split) is in the key too: a split kernel's programs each walk 1 / SPLIT of the
# keys, so other tiles may win.
@triton.autotune(configs=PV_CONFIGS, key=["CV", "VP_BUCKET", "PREC", "sv_v", "rows", "SPLIT", "TMA_OK"],
                 **PRUNE_BY_DTYPE)
@triton.jit
def _pv_fwd(VV, P, MT, LT, OUT, LSE, PART, V, Vp, rows, f0, R, sv_b, sv_c, sv_v, sp_r, st_r, so_b, so_c, so_v,
            n_tiles, CV: tl.constexpr, VP_BUCKET: tl.constexpr, PREC: tl.constexpr,
            TILE: tl.constexpr, SPLIT: tl.constexpr, TMA_OK: tl.constexpr,
            BLOCK_M: tl.constexpr, BLOCK_CV: tl.constexpr, BLOCK_K: tl.constexpr, SCALE_P: tl.constexpr,
            P_IN_A: tl.constexpr, TMA: tl.constexpr):
    """out[b, :, i] = sum_t exp(m[r, t] - lse[r]) * v[b, :, tile t] P'[r, tile t]^T for the chunk's packed rows r
    (query row i of element b, as in :func:`_scores_fwd`; i < V only), with lse[r] = M + log sum_t l[r, t]
    exp(m[r, t] - M), M = max_t m[r, t] (grid (cdiv(CV, BLOCK_CV), cdiv(rows, BLOCK_M), SPLIT): the channel blocks
    of one row block run side by side, so their P' rows come from L2 rather than once per channel block from
    memory). SPLIT = 1: the BLOCK_CV x BLOCK_M output block is written straight into out (g, CV, V) (strides so_b,
    so_c, so_v: so_v = 1 channels-first, so_c = 1 channels-last; rows i >= V are padding and are not written).
    SPLIT > 1 (:func:`pv_split`: a chunk with too few row x channel blocks to fill the GPU): program (c, r, s) sums
    the s-th of SPLIT contiguous runs of statistics tiles only and stores its float32 block in PART (SPLIT, rows,
    CV) contiguous, which :func:`_pv_reduce` adds up into out (one rounding to the output dtype, as without the
    split). The programs of the first channel block (and split) write lse (g, V). VV (g, CV, V) with strides
    (sv_b, sv_c, sv_v), channels-last as in :func:`_scores_fwd` (sv_c = 1), loads masked to 0 for keys >= V. P'
    (rows, Vp) is exactly 0 for keys V..Vp, so those columns add 0 either way.

    Three ways to run the product (the autotuner picks per shape): P_IN_A computes the transposed block
    out^T = (P' * alpha) v^T with the scaled P tile as the MMA's first operand, which Hopper's wgmma reads from
    registers (FlashAttention's PV step), so the scaled tile never goes back to shared memory and the accumulator
    is (BLOCK_M, BLOCK_CV), rows by channels: channels-last stores are then contiguous along the channels (two key
    steps per loop iteration, each with its own P registers: see the loop). Otherwise
    the accumulator is (BLOCK_CV, BLOCK_M) = v P'^T, with P' scaled in registers before the MMA (SCALE_P, P as the
    second operand must return to shared memory for wgmma) or the float32 product scaled after it. TMA (with
    P_IN_A; only where the launcher found TMA_OK, see :func:`use_tma`) loads the P' and v tiles through tensor
    descriptors (the chunk's P' (rows, Vp); v (V, CV) of element b), whose zero fill past rows and V replaces the
    masks."""
    r0 = tl.program_id(1) * BLOCK_M
    b, i = _packed_block(f0, r0, R, BLOCK_M)          # the block's batch element and first query row in it
    split = tl.program_id(2)
    offs_c = tl.program_id(0) * BLOCK_CV + tl.arange(0, BLOCK_CV)
    offs_r = r0 + tl.arange(0, BLOCK_M)               # rows of P' and of the statistics
    offs_i = i + tl.arange(0, BLOCK_M)                # query rows of element b
    m_i, m_c = offs_r < rows, offs_c < CV
    st = MT + offs_r.to(tl.int64) * st_r
    lse = _row_lse(st, LT + offs_r.to(tl.int64) * st_r, m_i, n_tiles, BLOCK_M)
    if P_IN_A:
        acc = tl.zeros((BLOCK_M, BLOCK_CV), tl.float32)
    else:
        acc = tl.zeros((BLOCK_CV, BLOCK_M), tl.float32)
    # Keys BLOCK_K at a time; BLOCK_K divides the statistics tile, so each step's keys share one tile's max.
    tl.static_assert(TILE % BLOCK_K == 0)
    offs_k = tl.arange(0, BLOCK_K)
    if TMA:
        pd = tl.make_tensor_descriptor(P, shape=[rows, Vp], strides=[sp_r, 1], block_shape=[BLOCK_M, BLOCK_K])
        vd = tl.make_tensor_descriptor(VV + b * sv_b, shape=[V, CV], strides=[sv_v, 1],
                                       block_shape=[BLOCK_K, BLOCK_CV])
    # Split s sums the statistics tiles [s * per, (s + 1) * per): with SPLIT = 1 the loop is the whole key range.
    per = tl.cdiv(n_tiles, SPLIT)
    hi = tl.minimum(n_tiles, (split + 1) * per) * TILE
    # P_IN_A: two MMAs per iteration, each with its own P registers. Triton (3.6, sm_90) leaves the last wgmma
    # groups of an iteration in flight across the loop's back edge while the next iteration writes the same
    # registers (P's A fragments); with two MMAs the next iteration's first one rewrites the registers of an MMA
    # that the previous wait has retired (tests/sass_hazards.py checks the SASS for such races).
    UNROLL: tl.constexpr = 2 if P_IN_A else 1
    # An iteration within one statistics tile (the range starts and ends on tile boundaries) has one alpha for all
    # its steps: computed once, since each computation moves it through shared memory into the MMA operand's row
    # layout between two block-wide barriers (sm_90 SASS).
    ONE_TILE: tl.constexpr = TILE % (BLOCK_K * UNROLL) == 0
    for j00 in range(split * per * TILE, hi, BLOCK_K * UNROLL):
        if ONE_TILE:
            alpha = _tile_alpha(st, j00 // TILE, m_i, lse)
        for h in tl.static_range(UNROLL):
            j0 = j00 + h * BLOCK_K
            offs_j = j0 + offs_k
            m_j = offs_j < Vp
            if not ONE_TILE:
                # Rows past the chunk, and every row of a second step past an odd tile count, get alpha 0, so
                # such a step's keys add nothing.
                alpha = _tile_alpha(st, j0 // TILE, m_i & (j0 + 0 * offs_r < hi), lse)
            if P_IN_A:
                # P = P' * alpha rounded to the input dtype (as the GEMM path rounds P), kept in registers for
                # the MMA.
                if TMA:
                    pa = pd.load([r0, j0])
                    vb = vd.load([j0, tl.program_id(0) * BLOCK_CV])
                else:
                    pa = tl.load(P + offs_r[:, None].to(tl.int64) * sp_r + offs_j[None, :],
                                 mask=m_i[:, None] & m_j[None, :], other=0.0)      # (BLOCK_M, BLOCK_K): P'
                    vb = tl.load(VV + b * sv_b + offs_j[:, None] * sv_v + offs_c[None, :] * sv_c,
                                 mask=(offs_j < V)[:, None] & m_c[None, :], other=0.0)   # (BLOCK_K, BLOCK_CV): v^T
                pa = (pa.to(tl.float32) * alpha[:, None]).to(VV.dtype.element_ty)
                acc = tl.dot(pa, vb, acc, input_precision=PREC)
            else:
                vt = tl.load(VV + b * sv_b + offs_c[:, None] * sv_c + offs_j[None, :] * sv_v,
                             mask=m_c[:, None] & (offs_j < V)[None, :], other=0.0)
                pt = tl.load(P + offs_r[None, :].to(tl.int64) * sp_r + offs_j[:, None],
                             mask=m_j[:, None] & m_i[None, :], other=0.0)      # (BLOCK_K, BLOCK_M): P'^T
                if SCALE_P:
                    # P = P' * alpha rounded to the input dtype before the MMA: the product accumulates inside the
                    # tensor-core instruction, but the P' tile passes through registers.
                    pt = (pt.to(tl.float32) * alpha[None, :]).to(VV.dtype.element_ty)
                    acc = tl.dot(vt, pt, acc, input_precision=PREC)
                else:
                    # The float32 product scaled instead: P' goes from shared memory straight into the MMA, at
                    # the cost of a second accumulator-sized tile of registers.
                    acc += tl.dot(vt, pt, input_precision=PREC) * alpha[None, :]
    valid = m_i & (offs_i < V)
    if SPLIT > 1:   # the float32 block into PART[split]: (rows, CV) rows of CV floats
        dst = PART + (split * rows).to(tl.int64) * CV
        row, s_r, s_c = offs_r.to(tl.int64), CV, 1
    else:           # straight into element b's rows i of out
        dst = OUT + b * so_b
        row, s_r, s_c = offs_i.to(tl.int64), so_v, so_c
    if P_IN_A:
        tl.store(dst + row[:, None] * s_r + offs_c[None, :] * s_c, acc.to(dst.dtype.element_ty),
                 mask=valid[:, None] & m_c[None, :])
    else:
        tl.store(dst + offs_c[:, None] * s_c + row[None, :] * s_r, acc.to(dst.dtype.element_ty),
                 mask=m_c[:, None] & valid[None, :])
    if tl.program_id(0) == 0 and split == 0:
        tl.store(LSE + b * V + offs_i, lse, mask=valid)


@triton.jit
def _pv_reduce(PART, OUT, rows, f0, R, V, so_b, so_c, so_v, CV: tl.constexpr, SPLIT: tl.constexpr,
               BLOCK_R: tl.constexpr, BLOCK_CV: tl.constexpr):
    """out[b, :, i] = sum_s PART[s, r, :] in out's dtype for the chunk's packed rows r (query row i = (f0 + r) % R
    of element b = (f0 + r) // R, i < V only; grid (cdiv(rows, BLOCK_R), cdiv(CV, BLOCK_CV))). PART (SPLIT, rows,
    CV) float32 contiguous; the splits are added in order (deterministic)."""
    offs_r = tl.program_id(0) * BLOCK_R + tl.arange(0, BLOCK_R)
    offs_c = tl.program_id(1) * BLOCK_CV + tl.arange(0, BLOCK_CV)
    b = ((f0 + offs_r) // R).to(tl.int64)
    i = (f0 + offs_r) % R
    m = ((offs_r < rows) & (i < V))[:, None] & (offs_c < CV)[None, :]
    tot = tl.zeros((BLOCK_R, BLOCK_CV), tl.float32)
    for s in tl.static_range(SPLIT):
        src = PART + (s * rows + offs_r)[:, None].to(tl.int64) * CV + offs_c[None, :]
        tot += tl.load(src, mask=m, other=0.0)
    dst = OUT + b[:, None] * so_b + i[:, None].to(tl.int64) * so_v + offs_c[None, :] * so_c
    tl.store(dst, tot.to(OUT.dtype.element_ty), mask=m)


def pv_reduce(part: torch.Tensor, out: torch.Tensor, rows: int, f0: int, R: int, V: int, split: int) -> None:
    """:func:`_pv_reduce` of a chunk's ``split`` float32 partials ``part`` (at least split * rows * Cv elements)
    into ``out`` (g, Cv, V), any strides: 32-row x 128-channel programs (4 warps)."""
    Cv = out.shape[1]
    _pv_reduce[(cdiv(rows, 32), cdiv(Cv, 128))](
        part, out, rows, f0, R, V, *out.stride(), CV=Cv, SPLIT=split, BLOCK_R=32, BLOCK_CV=128, num_warps=4)

