"""The fused SPAdaIN kernels: ``_fwd_kernel``, ``_bwd_kernel``, ``_dcond_kernel`` and their helpers.

Math, grids, the ONE_TILE / two-pass / split-V structure and the numerics: see :mod:`.spadain`, whose launchers
choose every tile size and call these.
"""

import triton
import triton.language as tl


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
