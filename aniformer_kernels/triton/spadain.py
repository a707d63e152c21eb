"""Fused SPAdaIN (+ReLU) in Triton: the launchers of the kernels in :mod:`._spadain_kernels`, their tiling, and the
backend's registration.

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
from typing import Optional

import torch

from .. import _dispatch, config
from .._ops import define_spadain_op, like_fake, param_grads
from ._host import cdiv, next_power_of_2
from ._spadain_kernels import _bwd_kernel, _dcond_kernel, _fwd_kernel

_INTERPRET = config.interpret()
_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
# Condition channels are unrolled at compile time (one specialisation per Cc); more than this is not a "small" Cc.
MAX_COND_CHANNELS = 16
# Largest tile (channels x vertices) held in registers by one program; past it the vertex axis is walked in chunks.
_MAX_TILE = 1024 if _INTERPRET else 8192
# Channels-last tiles (channels x vertices) are smaller than channels-first rows: 2,048 elements at 8 warps, with the
# sums over V kept as tiles across the chunks (_ACC_TILES). Of 1,024, 2,048 and 4,096 (and the channels-first 8,192 at
# 16 warps) 2,048 with ACC_TILES was the fastest forward and backward at C = 256 and 1,024 (bf16, B = 6, V = 6,890),
# one set and the dual alike; 4,096 spills with ACC_TILES.
_CL_TILE = 2048
_CL_WARPS = 8
# Channels-last x walking V in chunks: keep the sums as element-wise tiles across the chunks and reduce over V once
# (ACC_TILES), instead of cross-thread reductions in every chunk: in the backward 2 (Cc + 2) of them per chunk (560
# shuffles and 46 barriers in the chunk loop at bf16 16 x 256) for 2 (CCP + 2) live tiles; in the forward's
# statistics pass the chunk's (mean, M2) (112 shuffles) for per-position Welford tiles merged with Chan's formula at
# the end. The live tiles cost registers: one set is spill-free at 2,048-element tiles and spills at 4,096 (sm_90
# ptxas). Channels-first rows walk V in 8,192-element chunks, too large for 2 (CCP + 2) live tiles, and keep the
# per-chunk sums.
_ACC_TILES = True
# Software-pipelined chunk loops of the forward: (statistics loop, apply loop) num_stages per PHASE (tl.range: each
# load of the loop goes through cp.async into shared memory, issued num_stages - 1 chunks ahead; 1: plain loads).
# With plain loads a program has one chunk in flight: at the model's channels-last tiles (16 x 128, 8 warps, two
# programs per SM) 8 KB per SM, which at ~0.8 us of memory latency caps the GPU near 1.4 TB/s (Little's law). The
# depths are the deepest at which triton 3.6's sm_90 build of each phase keeps its programs per SM and does not spill
# (float32 weights, as the model holds them; registers plain -> pipelined: phase 0 99 -> 128, dual 174 -> 168;
# phase 2 76 -> 80, dual 128 -> 128; the apply loop at 3 stages spilled at phase 0). Pipelined, one set runs up to
# 15 % faster (C = 1,024) and the dual within 4 % either way.
_FWD_STAGES = {0: (4, 2), 1: (4, 1), 2: (1, 3)}
# The backward's dx pass (x, grad_y, the condition rows and the weights again, dx out) likewise, one chunk ahead
# (DX_STAGES 2), only where that measured faster: one set with V split (PHASE 2, 4-7 % at C = 256 and 512). Whole
# rows (PHASE 0) and the dual ran slower pipelined at every C although 2 stages take no more registers than plain
# (phase 0 255, phase 2 128 -> 118). PHASE 1 has no dx pass. The statistics pass stays plain: with ACC_TILES it holds
# 2 (CCP + 2) sum tiles at 240-255 registers, and a stage spilled 560-3,300 bytes.
_BWD_DX_STAGES = {(phase, dual): 2 if phase == 2 and not dual else 1
                  for phase in (0, 1, 2) for dual in (False, True)}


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
    thread (bf16 weights: 255 and 608 bytes), i.e. every tile in local memory, ~15x slower than the spill-free
    single set. At 1,024 elements and 8 warps both specialisations compile spill-free (254 / 240 registers, triton 3.6;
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
