"""Query-chunked GEMM attention (Rabe & Staats) for large head dims (C = 512, 1024): forward and backward.

Math (channels-first, one head, ``scale`` multiplies the logits; AniFormer uses ``scale = 1``)::

    S[i, j] = scale * sum_c q[c, i] k[c, j]           lse[i] = log sum_j exp(S[i, j])   (natural log, float32)
    P[i, j] = exp(S[i, j] - lse[i])                   out[:, i] = sum_j P[i, j] v[:, j]

    backward (recomputes S from q, k and lse; nothing V x V is saved):
    delta[i] = sum_c dO[c, i] O[c, i]                 dP[i, j] = sum_c dO[c, i] v[c, j]
    dS = P * (dP - delta)                             dq[:, i] = scale sum_j dS[i, j] k[:, j]
    dk[:, j] = scale sum_i dS[i, j] q[:, i]           dv[:, j] = sum_i P[i, j] dO[:, i]

Schedule: the queries of a group of batch elements are processed in chunks of ``n`` rows (see :func:`plan`: one
element per group and equal chunks sized by the workspace; several whole elements per group when they fit). The
fused forward instead packs each element's rows to a multiple of ``ROW_BLOCK`` and cuts its chunks from the
packed rows of the whole group (the whole batch channels-last), sized to whole waves of the PV kernel
(:func:`forward_rows`, :func:`forward_chunks`). Two score paths (:func:`fused_scores` picks one; both honour the
same lse contract):

* fused (half dtypes on CUDA): forward per chunk, :func:`_scores_fwd` writes P' = exp(S - tile max) in
  the input dtype and each 128-key tile's (max, sum), and :func:`_pv_fwd` forms lse from those and accumulates
  out = v (P' * exp(tile max - lse))^T straight into the output (or, split over key ranges where a chunk has few
  output blocks, into float32 partials that :func:`_pv_reduce` adds up); backward per chunk, :func:`_scores_bwd`
  computes the S and dP tiles together and writes P and dS. The scores never leave registers in float32.
* GEMM (float32, and the CPU): the score block S (g x n x Vp) is one batched GEMM with float32 output; a fused
  Triton row kernel turns it into P (input dtype) and lse; out = v P^T is one more GEMM. Backward: two GEMMs (S,
  dP; float32 output) and one fused elementwise Triton kernel (P, dS in the input dtype).

Either way the backward then runs three GEMMs per chunk (dv, dk accumulated in float32 inside the GEMM across
chunks; dq complete per chunk), and delta comes from one Triton reduction over dO * O. The fused path on
channels-last inputs chunks the *keys* instead when a batch element needs several chunks
(:func:`_key_chunked_backward`): dk and dv complete per chunk, dq accumulated in float32, one accumulator instead
of two.

Layouts and padding: cuBLAS leaves its fast path when a leading dimension is not a multiple of 8 elements (measured
on the H100: the QK^T GEMM runs at 260 TFLOP/s at V = 6890 and at 728 at V = 6912). Our own buffers (P, dS, the
score blocks and the fused path's P') are therefore (g, rows, Vp) with ``Vp``, V rounded up to a multiple of 64
(columns V..Vp hold P = dS = 0, or are never written nor read). For the operands there are two paths:

* channels-last (all of q, k, v, :func:`channels_last`: logical (B, C, V) views of (B, V, C') memory with a row
  stride that is a multiple of 8): read in place at any V, no copy (dO in the backward too; a dO in another layout
  is copied channels-last, one group at a time). Their leading dimension is the
  row stride, so every GEMM is aligned as it is; the fused kernels take each operand's V stride and mask keys >= V
  and query rows >= V on load (exactly what zero padding did). A chunk holds only valid query rows; the GEMMs'
  key dimension is V (views ``P[:, :, :V]``). out, dq, dk, dv are allocated channels-last (contiguous (B, V, C)
  memory, returned as the (B, C, V) transpose) and written in place (the GEMMs are computed transposed, e.g.
  out^T = P v^T, straight into the rows of out).
* otherwise (channels-first, or mixed layouts): when ``V % 64 != 0`` or V is not the dense innermost axis each
  group's q, k, v (and dO) are copied, zero-padded, into channels-first (g, C, Vp) buffers; padded keys are masked
  to -inf in the softmax (their probability is exactly 0) and padded query rows are computed and dropped. Every GEMM
  has aligned leading dimensions; chunk outputs are (C, n) blocks with n % 64 == 0, copied into the contiguous
  (B, C, V) results (dq, dk, dv ``empty_like`` the inputs). Inputs of any strides are accepted (they are read by the
  padding copy, or used in place when V % 64 == 0 and V is the dense innermost axis).

Memory (:func:`workspace_bytes` is the exact upper bound, checked by the tests): the chunk buffers (P and S or the
tile statistics; P, dS and, on the GEMM path, S and dP in the backward; the chunk's output or dq rows) take at most
``WORKSPACE_BYTES`` = 64 MiB, which fixes ``n``; on top of that come O((C + Cv) * V) buffers of one group: the
padded copies (channels-first only, when V % 64 != 0) and, in the backward with several chunks, the float32 dk/dv
accumulators; and in the fused forward, when a chunk has too few output blocks to fill the GPU (:func:`pv_split`,
V = 27,554), at most ``PV_SPLIT_BYTES`` = 32 MiB of float32 partial outputs of the PV kernel's key-range splits.
At B = 6, V = 27,554, C = 1024, bfloat16 (fused path) that is 242 MiB (forward) and 493 MiB (backward) beyond
inputs and outputs channels-first, 81 MiB and 278 MiB channels-last. Nothing of size V x V ever exists.

Numerics: scores, softmax statistics, dP and the dk/dv accumulation are float32. The fused kernels keep S and dP in
float32 registers and round P' and P = P' * exp(m - lse) to the input dtype (one rounding more than the GEMM path,
~2^-9 relative in bfloat16); the backward's score kernel forms dS from the float32 P. On the GEMM path with
float16/bfloat16 inputs the GEMMs run on the tensor cores with float32 accumulation and float32 output for S and dP, and P and dS are rounded to the input dtype before the GEMMs that consume them, as in
FlashAttention. The softmax subtracts the row max (forward) or lse (backward) in natural units before converting
to base 2, so the exponent's rounding is that of the difference, not of the logit. float32 inputs: the GEMMs
follow ``torch.backends.cuda.matmul.allow_tf32`` (torch's default False: true fp32; set it True for TF32). On CPU
tensors (tests, under ``TRITON_INTERPRET=1``) the GEMMs are torch matmuls in float32 (float64 stays float64). """

from __future__ import annotations

import functools
from typing import Optional

import torch
import torch.nn.functional as F
import triton
import triton.language as tl

from . import _flash, _pv_gluon
from ._host import cdiv, next_power_of_2

#: Bound on the per-chunk buffers (P, and S or the tile statistics; P, dS and dP, S on the GEMM path in the
#: backward; the chunk's output or dq rows).
WORKSPACE_BYTES = 64 * 2**20
#: V is padded to a multiple of this (a multiple of 8 keeps cuBLAS on its fast path; 64 matches the kernels' tiles).
PAD = 64
#: Longest padded row the forward softmax holds in registers (one read of S); longer rows take two passes.
ONE_PASS_MAX = 32768
#: Row step of the two-pass forward softmax.
TWO_PASS_BLOCK = 4096
#: Key tile of the fused forward: P' and its (max, sum) statistics are kept per tile of this many keys.
STAT_TILE = 128
#: The fused forward packs each batch element's query rows to a multiple of this (its kernels' BLOCK_M divide it,
#: so no row block straddles two elements) and cuts its chunks from the packed rows of a whole group.
ROW_BLOCK = tl.constexpr(128)
#: Output elements one multiprocessor holds per wave of the PV kernel, for :func:`forward_chunks`' wave count: the
#: smallest tile the H100 ran one per SM, 128 x 128 (P_IN_A with 128-key steps: 132 KB of shared memory; its pick
#: at C = 512, V = 6,890 in the eleventh session). Its picks at C = 1,024 (128 x 256 and 64 x 256, also one per SM)
#: hold twice as much, so a whole even number of these waves is whole waves of theirs too.
PV_WAVE_ELEMENTS = 128 * 128


#: The PV kernel's key range is split over at most this many programs per output block (:func:`pv_split`), and
#: their float32 partial blocks take at most PV_SPLIT_BYTES (beyond WORKSPACE_BYTES): 32 MiB lets the Gluon PV step
#: split its 256-channel tile in two at C = 512, V = 6,890 (4,224-row chunks: 17.3 MB), the pick that measured 7 %
#: faster there than the 128-channel tile unsplit (H200, 1e0126e; bench/NOTES.md, thirtieth session).
PV_MAX_SPLIT = 4
PV_SPLIT_BYTES = 32 * 2**20


def wave_fill(programs: int, sms: int) -> float:
    """The share of ``sms`` multiprocessors (one program each) that ``programs`` keep busy over their waves."""
    return programs / (cdiv(programs, sms) * sms)


@functools.lru_cache(maxsize=4096)     # per chunk of every forward (~40 us uncached)
def pv_split(rows: int, Cv: int, g: int, sms: int, block_m: int = 128, block_cv: int = 128) -> int:
    """Key-range splits of the fused forward's PV kernel for a chunk of ``rows`` query rows and ``g`` batch
    elements on ``sms`` multiprocessors. The kernel's output blocks (counted at block_m x block_cv, rows x
    channels, one program per SM; 128 x 128 for the Triton kernel, the smallest tile it ran one per SM) are few when
    the workspace bound leaves few rows per chunk: at V = 27,554, C = 1,024 (1,152 rows) 72 blocks for an H100's
    132 SMs, and `_pv_fwd` ran at ~161 TFLOP/s there against 408 at V = 6,890 (ninth session's profile).
    Splitting each block's keys over s programs fills (blocks * s) / (waves * sms) of the GPU
    (:func:`wave_fill`); the smallest s <= PV_MAX_SPLIT with the best fill is taken when it beats no split by 25 %
    (at V = 6,890, C = 512, 108 blocks fill 82 % at every s: no split), within PV_SPLIT_BYTES of partials."""
    blocks = cdiv(rows, block_m) * cdiv(Cv, block_cv) * g
    cap = max(1, min(PV_MAX_SPLIT, PV_SPLIT_BYTES // (g * rows * Cv * 4)))
    best = max(range(1, cap + 1), key=lambda s: (wave_fill(blocks * s, sms), -s))
    return best if wave_fill(blocks * best, sms) >= 1.25 * wave_fill(blocks, sms) else 1


def _stat_tiles(Vp: int) -> int:
    return -(-Vp // STAT_TILE)


def _round_up(x: int, m: int) -> int:
    return (x + m - 1) // m * m


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _elt(dtype: torch.dtype) -> int:
    return torch.empty((), dtype=dtype).element_size()


def _per_row_bytes(Vp: int, C: int, Cv: int, dtype: torch.dtype, backward: bool, fused: bool = False) -> int:
    """Chunk-buffer bytes per query row (one batch element); S and dP are float32 (float64 for float64 inputs)."""
    e, s = _elt(dtype), _elt(_acc_dtype(dtype))
    if backward and fused:
        return Vp * 2 * e + C * e                     # P, dS (input dtype) + dq rows: S, dP stay in registers
    if fused:
        return Vp * e + 2 * 4 * _stat_tiles(Vp)       # P' (input dtype) + per-tile max / sum: no S, no output rows
    if backward:
        return Vp * (2 * s + 2 * e) + C * e           # S, dP (float32) + P, dS (input dtype) + dq rows
    return Vp * (s + e) + Cv * e                      # S (float32) + P (input dtype) + output rows


def plan(B: int, C: int, Cv: int, V: int, dtype: torch.dtype, backward: bool = False,
         chunk: Optional[int] = None, fused: bool = False):
    """``(g, n)``: batch elements per group and query rows per chunk.

    ``n`` is a multiple of ``PAD`` such that the chunk buffers of ``g`` batch elements fit ``WORKSPACE_BYTES``; the
    rows are split into chunks of equal size (so no GEMM is a thin tail). When a whole batch element fits, ``g > 1``
    elements share each GEMM (``n = Vp``), which keeps small meshes from being launch-bound. ``chunk`` forces ``n``
    (tests) and then ``g = 1``. A chunk has at least ``PAD`` rows, so beyond V ~ 87,000 (bfloat16 backward)
    the chunk buffers exceed ``WORKSPACE_BYTES`` by that floor.

    Full-precision inputs (float32, float64) chunk the forward like the backward: the backward's score GEMMs then
    have the forward's shapes, so cuBLAS picks the same kernel and the recomputed scores are the forward's bit for
    bit. With logits in the hundreds a different summation order alone moves P by ~1e-4 relative, which is the
    size of plain PyTorch's whole error in float32. (On the H100 the float32 large-logit test failed with chunks of
    different sizes, while on the CPU, whose GEMM results do not depend on the chunk shape, errors match plain
    PyTorch; this rule is not yet verified on the GPU.) Half inputs round P to 2^-9 anyway and keep the larger
    forward chunks."""
    Vp = _round_up(V, PAD)
    if chunk is not None:
        return 1, max(PAD, min(Vp, _round_up(chunk, PAD)))
    per_row = _per_row_bytes(Vp, C, Cv, dtype, backward or _acc_dtype(dtype) == dtype, fused)
    n_max = max(PAD, WORKSPACE_BYTES // per_row // PAD * PAD)
    if n_max >= Vp:
        return max(1, min(B, WORKSPACE_BYTES // (per_row * Vp))), Vp
    pieces = -(-Vp // n_max)
    return 1, _round_up(-(-Vp // pieces), PAD)


def workspace_bytes(B: int, C: int, Cv: int, V: int, dtype: torch.dtype, backward: bool = False,
                    chunk: Optional[int] = None, fused: bool = False, channels_last: bool = False) -> int:
    """Upper bound of the memory a launcher allocates beyond its inputs and outputs (lse included), for inputs dense
    along V (``channels_last=False``) or all :func:`channels_last` (``channels_last=True``): the chunk buffers (at
    most ``WORKSPACE_BYTES``) plus, for one group of ``g`` batch elements, the zero-padded copies (channels-first
    only, when ``V % PAD != 0``; inputs not dense along V, or of mixed layouts, are copied at any V) and, in the
    backward, the dk/dv accumulators ((C + Cv) x Vp channels-first, V x (C + Cv) channels-last, per element; only
    with several chunks, but counted always) and the (B, V) delta. (A channels-last backward whose dO is in another
    layout adds its per-group copy, g x Cv x V elements.) ``fused``: the fused score kernels (no float32
    score buffers; see :func:`fused_scores`)."""
    Vp = _round_up(V, PAD)
    e = _elt(dtype)
    per_row = _per_row_bytes(Vp, C, Cv, dtype, backward, fused)
    if fused and not backward:   # n packed rows of all g elements per chunk, and the PV split's float32 partials
        g, n = forward_rows(B, C, Cv, V, dtype, chunk, channels_last)
        total = n * per_row + min(PV_SPLIT_BYTES, PV_MAX_SPLIT * n * Cv * 4)
    else:
        g, n = plan(B, C, Cv, V, dtype, backward, chunk, fused)
        total = g * n * per_row
    if Vp != V and not channels_last:
        total += g * Vp * e * ((2 * C + 2 * Cv) if backward else (2 * C + Cv))
    if backward:
        total += g * (V if channels_last else Vp) * _elt(_acc_dtype(dtype)) * (C + Cv) + B * V * 4
    return total


def forward_rows(B: int, C: int, Cv: int, V: int, dtype: torch.dtype, chunk: Optional[int] = None,
                 channels_last: bool = False):
    """``(g, n)`` of the fused forward: batch elements per group and the most packed rows per chunk.

    Each element's query rows are packed to R = V rounded up to ``ROW_BLOCK`` (see :func:`_scores_fwd`), and the
    chunks are cut from the g * R packed rows of a group (:func:`forward_chunks`), so a chunk may hold the end of
    one element and the start of the next. ``n`` is the multiple of ``ROW_BLOCK`` whose P' rows and tile
    statistics fit ``WORKSPACE_BYTES`` (``chunk``, rounded up to ``ROW_BLOCK``, forces it: tests). Channels-last
    inputs are read in place, so the group is the whole batch (g = B); the channels-first copies are made per group,
    g = the whole elements n rows hold (at least one)."""
    rb = ROW_BLOCK.value
    R = _round_up(V, rb)
    if chunk is not None:
        n = _round_up(max(chunk, 1), rb)
    else:
        per_row = _per_row_bytes(_round_up(V, PAD), C, Cv, dtype, False, fused=True)
        n = max(rb, WORKSPACE_BYTES // per_row // rb * rb)
    g = B if channels_last else max(1, min(B, n // R))
    return g, min(n, g * R)


@functools.lru_cache(maxsize=4096)
def forward_chunks(total: int, n: int, Cv: int, sms: int):
    """The chunks ``((f0, rows), ...)`` of a group's ``total`` packed rows (a multiple of ``ROW_BLOCK``), each at most
    ``n`` rows and a whole number of row blocks. On a GPU (``sms`` > 0) the row blocks per chunk, m, minimise the PV
    kernel's waves, sum over chunks of ceil(rows * Cv / (PV_WAVE_ELEMENTS * sms)) (ties: fewer chunks): each chunk's
    launch ends before the next chunk's scores start, so a chunk of 1.1 waves costs two; then the same number of
    chunks evened out where that costs no wave (fewer distinct chunk shapes to tune, no thin last chunk). At
    V = 6,890, B = 6 on an H100 (132 SMs; the workspace allows 36 blocks of 128 rows) that is m = 33 at C = 1,024
    and 512: ten chunks of 132 or 264 programs (two or one per SM-wave of 128 x 256 or 128 x 128 tiles), where
    whole-element chunks of 27 blocks, 108 or 216 programs, took twelve. ``sms`` = 0 (the CPU, and forced chunks):
    chunks of ``n`` rows."""
    rb = ROW_BLOCK.value
    blocks, m_max = total // rb, max(1, min(n // rb, total // rb))
    m = m_max
    if sms > 0:
        per_wave = PV_WAVE_ELEMENTS * sms

        def waves(m):
            full, rest = divmod(blocks, m)
            return full * -(-m * rb * Cv // per_wave) + (-(-rest * rb * Cv // per_wave) if rest else 0)
        m = min(range(1, m_max + 1), key=lambda m: (waves(m), -m))
        even = -(-blocks // -(-blocks // m))     # as many chunks, of equal size where that costs no wave
        m = even if waves(even) <= waves(m) else m
    step = m * rb
    return tuple((f0, min(step, total - f0)) for f0 in range(0, total, step))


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


def fused_scores(dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the scores stay in registers: the forward as :func:`_scores_fwd` + :func:`_pv_fwd`, the backward as
    :func:`_scores_bwd`, rather than cuBLAS GEMM outputs in float32 and separate softmax kernels. On CUDA for half
    dtypes only. Measured on the H100 (B = 6, V = 6,890, bf16): forward 284 vs 267 TFLOP/s at C = 1024 and 255 vs
    147 at C = 512, backward 376 vs 231 and 290 vs 118. float32 keeps the GEMMs: true float32 because its
    recomputed scores must be the forward's bit for bit (see :func:`plan`), TF32 because the fused kernels measured
    41 against 154 TFLOP/s there (C = 1024) with 2.6x plain TF32's error (the op runs TF32 as scaled float16
    through these kernels instead: :mod:`._scaled_half`). On the CPU the interpreter's bfloat16
    ``tl.dot`` is wrong, so the CPU keeps the GEMMs too (the tests force the fused kernels in float32 and float16)."""
    return device.type == "cuda" and dtype in (torch.float16, torch.bfloat16)


def _cfg(num_warps, num_stages, **blocks):
    return triton.Config(blocks, num_warps=num_warps, num_stages=num_stages)


def _prune_by_dtype(configs, named_args, **kwargs):
    """float32 inputs (only when a caller forces ``fused=True``, as the tests do) get the last config, whose 4-byte
    tiles fit the H100's 227 KB of shared memory per block (the others need up to 384 KB); half inputs all the
    others. Under the interpreter the PV kernel has one config per dtype, so float32 runs SCALE_P=False with
    128-key steps and float16 P_IN_A with 64-key steps there (a test forces each PV variant in turn); the other
    kernels have one config."""
    if len(configs) == 1:
        return configs
    first = next(a for a in named_args.values() if isinstance(a, torch.Tensor))
    kept = configs[-1:] if first.dtype == torch.float32 else configs[:-1]
    if not kwargs.get("TMA_OK", False):   # a constexpr keyword of the launch (see _use_tma)
        kept = [c for c in kept if not c.kwargs.get("TMA", False)]
    return kept


@functools.lru_cache(maxsize=None)
def _has_tma(device_index: Optional[int]) -> bool:
    """Compute capability 9.0 or later (asked once per device: launchers call this per batch group)."""
    return torch.cuda.get_device_capability(device_index) >= (9, 0)


def _use_tma(*tensors: torch.Tensor) -> bool:
    """The TMA_OK argument of a fused kernel's launch: whether the Tensor Memory Accelerator can bring in tiles of
    each tensor (the kernel's TMA configs are pruned otherwise). It needs a CUDA device of compute capability 9.0
    or later, a Triton with device-side tensor descriptors, and per tensor a 16-byte-aligned start, a unit stride in
    one of its last two dimensions and every other stride a multiple of 16 bytes (the descriptor's constraints; a
    batch element's start is then aligned too). When it can, the descriptors' global scratch (128 bytes per
    program) must come from an allocator set in the calling context: Triton keeps it in a ContextVar, and
    autograd's backward runs in threads of its own, so it is set here, in the launching thread, unless the caller
    has set one. Launchers ask once per group of tensors, not per chunk."""
    if _flash._INTERPRET or not hasattr(tl, "make_tensor_descriptor"):
        return False
    for t in tensors:
        if not t.is_cuda or not _has_tma(t.device.index) or t.data_ptr() % 16:
            return False
        strides = list(t.stride())
        unit = next((d for d in (t.dim() - 1, t.dim() - 2) if strides[d] == 1), None)
        if unit is None or any(st * t.element_size() % 16 for d, st in enumerate(strides) if d != unit):
            return False
    from triton.runtime import _allocation
    if isinstance(_allocation._allocator.get(), _allocation.NullAllocator):
        triton.set_allocator(lambda size, alignment, stream: torch.empty(size, dtype=torch.int8, device="cuda"))
    return True


_BY_DTYPE = dict(prune_configs_by={"early_config_prune": _prune_by_dtype})


def _with_tma(configs, wanted, tma_only=()):
    """configs (TMA=False) followed by a TMA=True copy of each half-dtype config that ``wanted`` selects and by
    the ``tma_only`` configs (TMA=True only: tiles that fit their registers only through tensor descriptors), the
    float32 config kept last (see :func:`_prune_by_dtype`)."""
    plain = [_cfg(c.num_warps, c.num_stages, **c.kwargs, TMA=False) for c in configs]
    tma = [_cfg(c.num_warps, c.num_stages, **c.kwargs, TMA=True)
           for c in [*filter(wanted, configs[:-1]), *tma_only]]
    return plain[:-1] + tma + plain[-1:]

if _flash._INTERPRET:
    _SCORES_CONFIGS = [_cfg(4, 1, BLOCK_M=32, BLOCK_N=32, BLOCK_C=16, TMA=False)]
    _SFWD_CONFIGS = [_cfg(4, 1, BLOCK_M=32, BLOCK_C=16, KEY_TILES=1, TMA=False)]
    _PV_CONFIGS = [_cfg(4, 1, BLOCK_M=32, BLOCK_CV=32, BLOCK_K=k, SCALE_P=p, P_IN_A=a, TMA=False)
                   for k, p, a in ((64, True, True), (128, False, False))]
else:
    # Forward: one float32 S tile of BLOCK_M x STAT_TILE (the key tile is fixed: P' and its statistics share it);
    # the PV kernel holds a BLOCK_CV x BLOCK_M accumulator. The last config of each list is the float32 one (see
    # _prune_by_dtype). The half configs are those the autotuner ever chose in the committed GPU logs
    # (`python bench/autotune_choices.py`: 146 tunings of these three kernels, H100 and H200, sessions 4-11) plus
    # the untried ones added since; each config never chosen there was dropped (sixteenth session), since every
    # one costs a compile of ~1 s per tuning key on each fresh machine (12-15 s per cold PV key before). Forward
    # scores: 128 x 64 at 8 warps (24 choices) and 128 x 32 (7); 64-row tiles never.
    # Two key tiles per program (128 x 256 MMA tiles, twenty-third session, unmeasured): a 128 x 128 tile brings
    # in 512 KB of q and k per 33.5 MFLOP at C = 1,024, so at the ~450 TFLOP/s measured the kernel streams ~6.8 TB/s
    # from L2, near Hopper's L2 bandwidth (not measured here); 128 x 256 needs 3/4 of the bytes per FLOP (cuBLAS's
    # nvjet tiles for these GEMMs are 128 x 256 and 256 x 128). One program per SM instead of two (registers).
    _SFWD_CONFIGS = [
        _cfg(8, 3, BLOCK_M=128, BLOCK_C=64, KEY_TILES=1),
        _cfg(8, 4, BLOCK_M=128, BLOCK_C=32, KEY_TILES=1),
        _cfg(8, 3, BLOCK_M=128, BLOCK_C=64, KEY_TILES=2),
        _cfg(8, 4, BLOCK_M=128, BLOCK_C=32, KEY_TILES=2),
        _cfg(16, 3, BLOCK_M=128, BLOCK_C=64, KEY_TILES=2),
        _cfg(4, 3, BLOCK_M=64, BLOCK_C=32, KEY_TILES=1),      # float32: 72 KB
    ]
    # PV (SCALE_P, P_IN_A as in _pv_fwd; the P_IN_A ones also with TMA, below): v P'^T scaled after the MMA with
    # 128-key steps (21 choices; 64 rows x 128 channels at 8 warps: 6), P scaled before it with a 256-channel tile
    # (8), and P as wgmma's register operand (eighth session) at 128 x 256 (24), 64 x 256 at 4 warps with TMA (12)
    # and 128 x 128 with 128-key steps (11), all in 3 stages then. Never chosen, dropped: 128 x 128 and 64 x 128
    # with P scaled before the MMA, 128 x 64 channels, and every 128 x 128 tile with 64-key steps. Since the
    # twentieth session the P_IN_A kernels take two steps per loop iteration (see _pv_fwd) in 2 stages: as many
    # tiles in flight, 148-198 KB of shared memory, no spills (sm_90 compile, triton 3.6; since one alpha per
    # iteration, 8 bytes in one launch of 64 x 256 without TMA). Compiled for sm_90 (tests/ptx_attention.py,
    # triton 3.6 and 3.9) every TMA P_IN_A config comes out with its wgmmas serialised by ptxas (each waited for
    # before the next; note C7513), the plain-load ones keep 4-16 in flight (one launch of 128 x 128: 1); the
    # autotuner still chose 128 x 256 with TMA at C = 1,024 on the H200 (twenty-first session).
    _PV_CONFIGS = [_cfg(w, st, BLOCK_M=m, BLOCK_CV=cv, BLOCK_K=k, SCALE_P=sp, P_IN_A=a) for w, st, m, cv, k, sp, a in (
        (8, 3, 128, 128, 128, False, False),
        (8, 4, 64, 128, 128, False, False),
        (8, 3, 128, 256, 64, True, False),
        (8, 2, 128, 256, 64, True, True),      # P_IN_A at 2 stages: each iteration loads two steps' tiles
        (4, 2, 64, 256, 64, True, True),
        (8, 2, 128, 128, 128, True, True),
        (8, 4, 128, 256, 32, True, True),      # 32-key steps: 4 stages fit (184 KB; 64-key ones need 265 KB)
        (4, 2, 64, 64, 128, True, False),      # float32: 128 KB
    )]
    # Backward scores: the first three are the tiles measured through the eleventh session (~310-340 TFLOP/s at
    # V = 6,890 on the H100; the autotuner chose 64 x 128 at 4 warps in 28 of 29 tunings, 128 x 64 once, 128 x 128
    # never, 64 x 64 never: dropped). 128 x 128 at 8 warps stays for the P-first kernel (fourteenth session), which
    # was to make room for larger tiles. Compiled for sm_90 without a GPU (tests/ptx_attention.py, triton 3.6 and
    # 3.9, bf16, C = 1,024, channels-last) it takes 226 registers per thread (186 with TMA), and 128 x 256 spills
    # at 8 and at 16 warps (272-968 bytes of stack per thread), as does 128 x 128 at 4: the fourteenth session's
    # configs of those shapes are gone, with its option of keeping P in the input dtype during the dP loop (it moved
    # no register count by more than 7). 128 x 128 at 16 warps fits in 115 (103 with TMA): twice the warps per SM,
    # so one warpgroup's exp and P, dS stores can overlap another's MMAs (unmeasured).
    _SCORES_CONFIGS = [
        _cfg(8, 3, BLOCK_M=128, BLOCK_N=128, BLOCK_C=64),
        _cfg(8, 4, BLOCK_M=128, BLOCK_N=64, BLOCK_C=64),
        _cfg(4, 4, BLOCK_M=64, BLOCK_N=128, BLOCK_C=64),
        _cfg(16, 3, BLOCK_M=128, BLOCK_N=128, BLOCK_C=64),
        _cfg(4, 2, BLOCK_M=64, BLOCK_N=64, BLOCK_C=32),       # float32: 64 KB
    ]
    # Each kernel's half tiles also with their operand tiles brought in by the Tensor Memory Accelerator (sm_90+:
    # one descriptor copy per tile instead of per-thread address arithmetic and masks; rows and keys out of range
    # come back as zeros); dropped by _prune_by_dtype where TMA cannot run (see _use_tma). In the PV kernel only
    # with P_IN_A (its other variants read transposed P' tiles). Measured on the H100 (tenth session, V = 6,890,
    # C = 1,024, channels-last, graphed): forward 458 TFLOP/s with them against 427 without; the PV kernel took
    # them for most keys, the score kernels never.
    _SFWD_CONFIGS = _with_tma(_SFWD_CONFIGS, lambda c: True)
    _PV_CONFIGS = _with_tma(_PV_CONFIGS, lambda c: c.kwargs["P_IN_A"])
    # The backward's 64 x 128 tile at 4 warps with TMA takes 140 registers (246 without) since its P and dS go out
    # through descriptors (seventeenth session, compiled for sm_90): three programs per SM fit its registers, and in
    # three stages (72 KB instead of the four stages' 96) their shared memory too; twelve warps per SM instead of
    # eight to overlap one program's exp and stores with another's MMAs (unmeasured).
    _SCORES_CONFIGS = _with_tma(_SCORES_CONFIGS, lambda c: True,
                                tma_only=[_cfg(4, 3, BLOCK_M=64, BLOCK_N=128, BLOCK_C=64)])


@triton.jit
def _channel_dot_tma(acc, X, sx_c, sx_v, x0, Vx, Y, sy_c, sy_v, y0, Vy, C: tl.constexpr, CL: tl.constexpr,
                     BLOCK_X: tl.constexpr, BLOCK_Y: tl.constexpr, BLOCK_C: tl.constexpr, PREC: tl.constexpr):
    """acc[a, b] += sum_c x[c, x0 + a] * y[c, y0 + b] over C channels BLOCK_C at a time, x (C, Vx) and y (C, Vy)
    with strides (s*_c, s*_v) read through tensor descriptors (zero past Vx, Vy): rows of channels when CL
    (s*_c = 1), else channel rows of vertices (s*_v = 1); the MMA takes the transposed tiles from shared memory
    either way."""
    if CL:
        xd = tl.make_tensor_descriptor(X, shape=[Vx, C], strides=[sx_v, 1], block_shape=[BLOCK_X, BLOCK_C])
        yd = tl.make_tensor_descriptor(Y, shape=[Vy, C], strides=[sy_v, 1], block_shape=[BLOCK_Y, BLOCK_C])
    else:
        xd = tl.make_tensor_descriptor(X, shape=[C, Vx], strides=[sx_c, 1], block_shape=[BLOCK_C, BLOCK_X])
        yd = tl.make_tensor_descriptor(Y, shape=[C, Vy], strides=[sy_c, 1], block_shape=[BLOCK_C, BLOCK_Y])
    for c0 in range(0, C, BLOCK_C):
        if CL:
            acc = tl.dot(xd.load([x0, c0]), yd.load([y0, c0]).T, acc, input_precision=PREC)
        else:
            acc = tl.dot(xd.load([c0, x0]).T, yd.load([c0, y0]), acc, input_precision=PREC)
    return acc


@triton.jit
def _packed_block(f0, r0, R, BLOCK_M: tl.constexpr):
    """(b, i) of the row block starting at a chunk's packed row r0: batch element b (int64) and its first query
    row i, for a chunk starting at packed row f0 of a group packed R rows per element (see :func:`_scores_fwd`).
    BLOCK_M divides ROW_BLOCK, which divides f0 and R, so the block lies in one element."""
    tl.static_assert(ROW_BLOCK % BLOCK_M == 0)
    return ((f0 + r0) // R).to(tl.int64), (f0 + r0) % R


@triton.autotune(configs=_SFWD_CONFIGS, key=["C", "VP_BUCKET", "PREC", "sk_v", "TMA_OK"], **_BY_DTYPE)
@triton.jit
def _scores_fwd(Q, K, P, MT, LT, V, Vp, Vk, rows, f0, R, sq_b, sq_c, sq_v, sk_b, sk_c, sk_v, sp_r, st_r, scale,
                C: tl.constexpr, VP_BUCKET: tl.constexpr, PREC: tl.constexpr, TILE: tl.constexpr,
                CL: tl.constexpr, TMA_OK: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr,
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

    Shapes and strides: Q (g, C, Vk) with strides (sq_b, sq_c, sq_v), K (g, C, Vk) likewise; Vk is the number of
    keys in memory: either the zero-padded channels-first copies (Vk = Vp, sq_v = sk_v = 1, which Triton
    specialises: V dense, wide loads along V) or channels-last inputs in place (Vk = V, sq_c = sk_c = 1, sq_v, sk_v
    the row strides). Key loads are masked by j < Vk, query loads by i < V (the rows V..R of an element are
    computed from zeros and never stored by :func:`_pv_fwd`). P (rows, Vp) with row stride sp_r; MT, LT
    (rows, cdiv(Vp, TILE)) float32 with row stride st_r: our own buffers, all Vp columns written.
    :func:`_pv_fwd` turns the per-tile statistics into lse and P' into P on the fly, so the scores are never
    stored in float32 and no separate softmax pass reads them. TMA (only where the launcher found TMA_OK, see
    :func:`_use_tma`) loads the q and k tiles through tensor descriptors of the batch element (q's V and k's Vk
    vertices; rows of channels when CL, the channels-last layout with unit channel strides, else channel rows),
    whose zero fill replaces the masks, and stores the P' tile through one of P (clipped at rows and Vp): a bulk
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
        x = _channel_dot_tma(tl.zeros((BLOCK_M, KEYS), tl.float32), Q + b * sq_b, sq_c, sq_v, i, V,
                             K + b * sk_b, sk_c, sk_v, t0 * TILE, Vk, C, CL, BLOCK_M, KEYS, BLOCK_C, PREC) * scale
    else:
        x = _flash._channel_dot(tl.zeros((BLOCK_M, KEYS), tl.float32), Q + b * sq_b, sq_c, sq_v, offs_i,
                                offs_i < V, K + b * sk_b, sk_c, sk_v, offs_j, offs_j < Vk, C, BLOCK_C, PREC) * scale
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


#: Statistics tiles :func:`_row_lse` loads per loop iteration (and the Gluon kernel's copy of it in ``_pv_gluon``).
LSE_TILES = tl.constexpr(16)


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
@triton.autotune(configs=_PV_CONFIGS, key=["CV", "VP_BUCKET", "PREC", "sv_v", "rows", "SPLIT", "TMA_OK"],
                 **_BY_DTYPE)
@triton.jit
def _pv_fwd(VV, P, MT, LT, OUT, LSE, PART, V, Vp, Vk, rows, f0, R, sv_b, sv_c, sv_v, sp_r, st_r, so_b, so_c, so_v,
            n_tiles, CV: tl.constexpr, VP_BUCKET: tl.constexpr, PREC: tl.constexpr,
            TILE: tl.constexpr, SPLIT: tl.constexpr, CL: tl.constexpr, TMA_OK: tl.constexpr,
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
    split). The programs of the first channel block (and split) write lse (g, V). VV (g, CV, Vk) with strides
    (sv_b, sv_c, sv_v), Vk keys in memory (as in :func:`_scores_fwd`: the padded copy, Vk = Vp and sv_v = 1, with
    zero padded columns; or channels-last in place, Vk = V, loads masked to 0 for keys >= V). P' (rows, Vp) is
    exactly 0 for keys V..Vp, so those columns add 0 either way.

    Three ways to run the product (the autotuner picks per shape): P_IN_A computes the transposed block
    out^T = (P' * alpha) v^T with the scaled P tile as the MMA's first operand, which Hopper's wgmma reads from
    registers (FlashAttention's PV step), so the scaled tile never goes back to shared memory and the accumulator
    is (BLOCK_M, BLOCK_CV), rows by channels: channels-last stores are then contiguous along the channels (two key
    steps per loop iteration, each with its own P registers: see the loop). Otherwise
    the accumulator is (BLOCK_CV, BLOCK_M) = v P'^T, with P' scaled in registers before the MMA (SCALE_P, P as the
    second operand must return to shared memory for wgmma) or the float32 product scaled after it. TMA (with
    P_IN_A; only where the launcher found TMA_OK, see :func:`_use_tma`) loads the P' and v tiles through tensor
    descriptors (the chunk's P' (rows, Vp); v (Vk, CV) of element b when CL, the channels-last layout with unit
    channel strides, else (CV, Vk)), whose zero fill past rows and Vk replaces the masks."""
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
        if CL:
            vd = tl.make_tensor_descriptor(VV + b * sv_b, shape=[Vk, CV], strides=[sv_v, 1],
                                           block_shape=[BLOCK_K, BLOCK_CV])
        else:
            vd = tl.make_tensor_descriptor(VV + b * sv_b, shape=[CV, Vk], strides=[sv_c, 1],
                                           block_shape=[BLOCK_CV, BLOCK_K])
    # Split s sums the statistics tiles [s * per, (s + 1) * per): with SPLIT = 1 the loop is the whole key range.
    per = tl.cdiv(n_tiles, SPLIT)
    hi = tl.minimum(n_tiles, (split + 1) * per) * TILE
    # P_IN_A: two MMAs per iteration, each with its own P registers. Triton (3.6, sm_90) leaves the last wgmma
    # groups of an iteration in flight across the loop's back edge while the next iteration writes the same
    # registers (P's A fragments); with two MMAs the next iteration's first one rewrites the registers of an MMA
    # that the previous wait has retired (tests/sass_hazards.py checks the SASS; bench/NOTES.md, twentieth session).
    UNROLL: tl.constexpr = 2 if P_IN_A else 1
    # An iteration within one statistics tile (the range starts and ends on tile boundaries) has one alpha for all
    # its steps: computed once, since each computation moves it through shared memory into the MMA operand's row
    # layout between two block-wide barriers (sm_90 SASS, twenty-first session).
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
                    if CL:
                        vb = vd.load([j0, tl.program_id(0) * BLOCK_CV])
                    else:
                        vb = vd.load([tl.program_id(0) * BLOCK_CV, j0]).T
                else:
                    pa = tl.load(P + offs_r[:, None].to(tl.int64) * sp_r + offs_j[None, :],
                                 mask=m_i[:, None] & m_j[None, :], other=0.0)      # (BLOCK_M, BLOCK_K): P'
                    vb = tl.load(VV + b * sv_b + offs_j[:, None] * sv_v + offs_c[None, :] * sv_c,
                                 mask=(offs_j < Vk)[:, None] & m_c[None, :], other=0.0)   # (BLOCK_K, BLOCK_CV): v^T
                pa = (pa.to(tl.float32) * alpha[:, None]).to(VV.dtype.element_ty)
                acc = tl.dot(pa, vb, acc, input_precision=PREC)
            else:
                vt = tl.load(VV + b * sv_b + offs_c[:, None] * sv_c + offs_j[None, :] * sv_v,
                             mask=m_c[:, None] & (offs_j < Vk)[None, :], other=0.0)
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


@triton.autotune(configs=_SCORES_CONFIGS, key=["C", "CV", "VP_BUCKET", "PREC", "sk_v", "TMA_OK"], **_BY_DTYPE)
@triton.jit
def _scores_bwd(Q, K, DO, VV, P, DS, LSE, DELTA, V, Vp, Vk, Vl, rows, rows_valid, i0,
                sq_b, sq_c, sq_v, sk_b, sk_c, sk_v, sdo_b, sdo_c, sdo_v, sv_b, sv_c, sv_v, sp_b, sp_r, scale,
                C: tl.constexpr, CV: tl.constexpr, VP_BUCKET: tl.constexpr, PREC: tl.constexpr,
                CL: tl.constexpr, TMA_OK: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
                BLOCK_C: tl.constexpr, TMA: tl.constexpr):
    """The backward's score tiles of one chunk, fused: for query rows i0 + i (i < rows) and keys j < Vp of batch
    element b (grid (cdiv(rows, BLOCK_M), cdiv(Vp, BLOCK_N), g)),

        S = q[:, i0+i]^T k[:, j]    dP = dO[:, i0+i]^T v[:, j]     (two tensor-core GEMM tiles, float32 in registers)
        P = exp(scale*S - lse)       dS = scale * P * (dP - delta)   written in the input dtype; 0 where j >= Vl
                                                                      (V, or the keys of a key chunk) or the query
                                                                      row is padding (i >= rows_valid).

    Shapes and strides: Q, K (g, C, Vk) with strides (s*_b, s*_c, s*_v); DO, VV (g, CV, Vk) likewise; Vk keys in
    memory as in :func:`_scores_fwd` (Vp in the padded channels-first copies, V dense: s*_v = 1; V in place for
    channels-last inputs: s*_c = 1, rows = the chunk's valid rows); key loads masked by j < Vk, query loads by
    i < rows. P, DS (g, rows, Vp) with row stride sp_r, all Vp columns written; LSE, DELTA (g, V) float32 at the
    group's first element. :func:`_key_chunked_backward` passes K and VV from a key chunk's first key, all V
    query rows (i0 = 0) and Vp, Vk, Vl of the chunk. Against the GEMM path this skips writing and re-reading S and
    dP in float32 (16 of its 26 bytes per score), and the smaller chunk buffers let a chunk hold over twice the
    rows (1,728 against 768 at C = 1024, V = 6,890, bf16), so the float32 accumulators are read and written fewer
    times. TMA (only where the launcher found TMA_OK): the four operand tiles through tensor descriptors, as in
    :func:`_scores_fwd` (CL likewise), and the P and dS tiles stored through two (clipped at rows and Vp).

    Order: S first, then P is formed and stored, then the dP tile is accumulated, so that the P stores drain while
    the dP loop runs; P stays float32 in registers for dS."""
    b = tl.program_id(2).to(tl.int64)
    m0, j0 = tl.program_id(0) * BLOCK_M, tl.program_id(1) * BLOCK_N   # the tile's first chunk row and key
    offs_i = m0 + tl.arange(0, BLOCK_M)
    offs_j = j0 + tl.arange(0, BLOCK_N)
    m_i, m_j = offs_i < rows, offs_j < Vp
    m_k = offs_j < Vk                                 # keys present in memory (Vp: padded copy; V: in place)
    zero = tl.zeros((BLOCK_M, BLOCK_N), tl.float32)
    r0 = i0 + m0                                      # its first query row
    if TMA:
        s = _channel_dot_tma(zero, Q + b * sq_b, sq_c, sq_v, r0, i0 + rows, K + b * sk_b, sk_c, sk_v, j0, Vk, C,
                             CL, BLOCK_M, BLOCK_N, BLOCK_C, PREC)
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
        # offsets formed per store) compiled to 2-4 more registers per thread in every backward TMA config
        # (sm_90, triton 3.6, eighteenth session).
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
        dp = _channel_dot_tma(zero, DO + b * sdo_b, sdo_c, sdo_v, r0, i0 + rows, VV + b * sv_b, sv_c, sv_v, j0, Vk,
                              CV, CL, BLOCK_M, BLOCK_N, BLOCK_C, PREC)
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


def _bmm(a: torch.Tensor, b: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """a @ b with ``out_dtype`` output; half inputs stay on the tensor cores (float32 accumulation) on CUDA."""
    if a.dtype == out_dtype:
        return torch.bmm(a, b)
    if a.is_cuda:
        return torch.bmm(a, b, out_dtype=out_dtype)
    return torch.bmm(a.to(out_dtype), b.to(out_dtype))


def _baddbmm_(acc: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """acc += a @ b, accumulated in acc's dtype (float32 for half inputs) inside the GEMM."""
    if a.dtype == acc.dtype:
        acc.baddbmm_(a, b)
    elif a.is_cuda:
        torch.ops.aten.baddbmm.dtype_out(acc, a, b, acc.dtype, out=acc)
    else:
        acc.baddbmm_(a.to(acc.dtype), b.to(acc.dtype))


def _grid_2d(n0: int, n1: int, g: int, block0: str, block1: str):
    """Autotuned launch grid (cdiv(n0, meta[block0]), cdiv(n1, meta[block1]), g)."""
    return lambda meta: (cdiv(n0, meta[block0]), cdiv(n1, meta[block1]), g)


def channels_last(x: torch.Tensor) -> bool:
    """Whether a logical (B, C, V) tensor is *channels-last* and aligned enough to be used in place: its memory is
    (B, V, C') rows (``stride(1) == 1``, row stride ``stride(2) >= C``, e.g. ``t.transpose(1, 2)`` of a contiguous
    (B, V, C) tensor or a ``split`` along C of the transposed (B, V, 2C) output of a fused projection), the row
    stride is a multiple of 8 elements (16 bytes in half precision: aligned rows for wide loads and cuBLAS leading
    dimensions) and the data pointer is 16-byte aligned."""
    return (x.dim() == 3 and x.stride(1) == 1 and x.stride(2) % 8 == 0 and x.stride(2) >= x.shape[1]
            and x.data_ptr() % 16 == 0)


def _empty_channels_last(B: int, C: int, V: int, like: torch.Tensor,
                         dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """A logical (B, C, V) tensor stored as a contiguous (B, V, C) one (strides (V*C, 1, C)), of ``like``'s device
    and ``dtype`` (default ``like``'s)."""
    return torch.empty((B, V, C), dtype=dtype or like.dtype, device=like.device).transpose(1, 2)


def _padded(x: torch.Tensor, Vp: int) -> torch.Tensor:
    """(g, C, V) -> (g, C, Vp) channels-first with zero columns V..Vp (one copy kernel); the input itself when it is
    already aligned and dense along V. The result is always dense along V (the fused score kernels then take the
    stride-1 path). Not used when every operand is :func:`channels_last` (those are read in place)."""
    V = x.shape[2]
    if V == Vp and x.stride(2) == 1 and x.stride(1) == V:
        return x
    return F.pad(x, (0, Vp - V)).contiguous()


def _bmm_into(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> None:
    """out = a @ b in out's dtype, written through out's strides: out may be a view with a unit stride and an aligned
    leading dimension (e.g. the first V columns of a (g, rows, Vp) buffer), which cuBLAS writes in place. Half
    inputs stay on the tensor cores (float32 accumulation) on CUDA."""
    if a.dtype == out.dtype:
        torch.bmm(a, b, out=out)
    elif a.is_cuda:
        torch.bmm(a, b, out_dtype=out.dtype, out=out)
    else:
        torch.bmm(a.to(out.dtype), b.to(out.dtype), out=out)


def _bmm_keys_into(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor, accumulate: bool = False) -> None:
    """out = a @ b (``accumulate``: out += a @ b through :func:`_baddbmm_`, in out's dtype) where the depth K is the
    keys of a channels-last operand in place: a is (g, rows, K) with unit stride along K, b is (g, K, C). When K is
    not a multiple of 8 cuBLAS falls back to a 2-element-aligned kernel for the whole product (H100 profile of a
    channels-last training step at V = 6,890: ``cutlass_80_tensorop_bf16_s16816gemm_bf16_256x128_64x3_nn_align2``,
    the dq GEMM, 5.4 ms per step). So the first K - K % 8 keys go through one aligned GEMM and the last K % 8 are
    added by a second, K % 8 deep."""
    K = a.shape[2]
    k8 = K - K % 8
    parts = [(0, K)] if k8 in (0, K) else [(0, k8), (k8, K)]
    for lo, hi in parts:
        if accumulate or lo:
            _baddbmm_(out, a[:, :, lo:hi], b[:, lo:hi])
        else:
            _bmm_into(a[:, :, lo:hi], b[:, lo:hi], out)


def _fwd_tiles(Vp: int):
    """(ROWS, BLOCK, ONE_PASS, num_warps) of the forward row kernel: one pass while a row fits 32768 float32
    registers of one program; short rows are packed ROWS to a program so that each handles >= 4096 elements."""
    block = next_power_of_2(Vp)
    if block <= ONE_PASS_MAX:
        return max(1, 4096 // block), block, True, max(4, min(16, block // 2048))
    return max(1, 4096 // TWO_PASS_BLOCK), TWO_PASS_BLOCK, False, 8


def _bwd_tiles(Vp: int):
    """(ROWS, BLOCK) of the backward elementwise kernel: 4096-element tiles, at most 1024 columns wide."""
    block = min(1024, next_power_of_2(Vp))
    return 4096 // block, block


#: The fused forward's PV steps (see :func:`chunked_forward`).
PV_STEPS = ("kernel", "gluon")


def _pv_unmet(pv: str, q: torch.Tensor, v: torch.Tensor, fused: bool, cl: bool, od: torch.dtype) -> Optional[str]:
    """Why the PV step ``pv`` cannot run this forward (None: it can)."""
    if pv == "gluon":
        if not (fused and cl and od == q.dtype):
            return (f"pv='gluon' needs the fused path (fused=True), channels-last q, k, v and out_dtype None "
                    f"(got fused={fused}, channels-last={cl}, out_dtype={od})")
        ok, why = _pv_gluon.supported(q, v)
        if not ok:
            return f"pv='gluon': {why}"
    return None


def default_pv(q: torch.Tensor, v: torch.Tensor, fused: bool, cl: bool, od: torch.dtype) -> str:
    """The PV step of a forward whose caller names none: ``"gluon"`` where it can run (the fused path, channels-last
    bf16/fp16 inputs with Cv a multiple of 128, Hopper, a Triton with Gluon), else ``"kernel"``, the Triton PV
    kernel (the fallback for every other forward: channels-first inputs, the TF32 path's float32 output, no
    Hopper)."""
    return "gluon" if _pv_unmet("gluon", q, v, fused, cl, od) is None else "kernel"


def chunked_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, *,
                    chunk: Optional[int] = None, fused: Optional[bool] = None, split: Optional[int] = None,
                    out_dtype: Optional[torch.dtype] = None, pv: Optional[str] = None):
    """Forward: ``(q (B,C,V), k (B,C,V), v (B,Cv,V), scale) -> (out (B,Cv,V) in q.dtype, lse (B,V) float32)``.

    ``chunk`` forces the query rows per chunk (rounded up to a multiple of ``PAD``, on the fused path to packed
    rows in multiples of ``ROW_BLOCK``, see :func:`forward_rows`; tests use it to run several chunks). ``fused`` (default :func:`fused_scores`): per chunk one Triton
    kernel writes P' = exp(S - per-tile max) and the tiles' statistics, and a second one computes lse and
    out = v P^T from them, writing out directly (scores in registers, no float32 score block, no output copy).
    ``split`` forces the PV step's key-range splits per chunk (default :func:`pv_split`, or :func:`._pv_gluon.plan`
    for ``pv="gluon"``; 1 on the CPU; tests).
    ``out_dtype`` (default q's): the output's dtype, written from the float32 accumulation without passing through
    q's (float32 from float16 operands: the TF32 path of :mod:`._scaled_half`). ``pv``, the fused path's PV step:
    ``"kernel"``: :func:`_pv_fwd` scales each P' tile in registers on its way into the MMA; ``"gluon"`` runs
    :mod:`._pv_gluon`'s kernel (the same math with the wgmma waits placed by hand; Hopper, half dtypes, Cv a
    multiple of 128, channels-last inputs and out in q's dtype; a request that cannot be met raises ValueError).
    ``None``: :func:`default_pv` (Gluon where it can run, else the kernel).

    Layout: when q, k and v are all :func:`channels_last` they are read in place (no copy at any V) and ``out`` is
    channels-last too (a contiguous (B, V, Cv) tensor returned as its (B, Cv, V) transpose), written in place;
    otherwise (channels-first or mixed) the inputs go through the zero-padded channels-first copies and ``out`` is a
    contiguous (B, Cv, V) tensor."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = _round_up(V, PAD)
    sd = _acc_dtype(q.dtype)
    fused = fused_scores(q.dtype, q.device) if fused is None else fused
    cl = all(channels_last(t) for t in (q, k, v))
    od = out_dtype or q.dtype
    if pv is None:
        pv = default_pv(q, v, fused, cl, od)
    if pv not in PV_STEPS:
        raise ValueError(f"pv must be 'kernel' or 'gluon', got {pv!r}")
    why = _pv_unmet(pv, q, v, fused, cl, od)
    if why is not None:
        raise ValueError(why)
    if cl:
        out = _empty_channels_last(B, Cv, V, q, od)      # (B, Cv, V), strides (V*Cv, 1, Cv)
    else:
        out = torch.empty((B, Cv, V), dtype=od, device=q.device)
    lse = torch.empty((B, V), dtype=torch.float32, device=q.device)
    if fused:
        _fused_forward(q, k, v, out, lse, scale, cl, chunk, split, pv)
        return out, lse
    g, n = plan(B, C, Cv, V, q.dtype, False, chunk)
    rows_t, block, one_pass, warps = _fwd_tiles(Vp)
    p_buf = torch.empty((g, n, Vp), dtype=q.dtype, device=q.device)   # P of one chunk, reused
    # Buffers are freed (del) as soon as they are dead: the caching allocator's peak is what workspace_bytes bounds.
    for b0, b1, qg, kg, vg in _operand_groups(q, k, v, g, Vp, cl):
        gb = b1 - b0
        for i0 in range(0, V, n):
            # In place a chunk has only its valid query rows; the copies have padded rows up to Vp (computed, dropped).
            valid = min(n, V - i0)
            rows = valid if cl else min(n, Vp - i0)
            p = p_buf[:gb, :rows]
            if cl:
                s = torch.empty((gb, rows, Vp), dtype=sd, device=q.device)   # columns V..Vp never written or read
                _bmm_into(qg[:, :, i0:i0 + rows].transpose(1, 2), kg, s[:, :, :V])
            else:
                s = _bmm(qg[:, :, i0:i0 + rows].transpose(1, 2), kg, sd)    # (gb, rows, Vp)
            _softmax_fwd[(cdiv(gb * rows, rows_t),)](s, p, lse[b0:], V, Vp, gb * rows, rows, valid, i0,
                                                     s.stride(0), s.stride(1), p.stride(0), p.stride(1),
                                                     float(scale), ROWS=rows_t, BLOCK=block,
                                                     ONE_PASS=one_pass, num_warps=warps)
            del s
            if cl:    # out^T rows (gb, valid, Cv) = P[:, :, :V] v^T, straight into out's (B, V, Cv) memory
                _bmm_keys_into(p[:, :, :V], vg.transpose(1, 2), _rows(out, b0, b1, i0, valid))
                continue
            o = _bmm(vg, p.transpose(1, 2), od)                               # (gb, Cv, rows): rows % 64 == 0
            out[b0:b1, :, i0:i0 + valid] = o[:, :, :valid]
            del o
        del qg, kg, vg
    return out, lse


def _operand_groups(q, k, v, g: int, Vp: int, cl: bool):
    """Per group of ``g`` batch elements ``(b0, b1, qg, kg, vg)``: channels-last, (b1 - b0, C, V) views with strides
    (s_b, 1, s_v); otherwise (b1 - b0, C, Vp) zero-padded channels-first copies, strides (C*Vp, Vp, 1) (or the
    inputs themselves when aligned and dense). A group's copies die when the caller moves on to the next."""
    B = q.shape[0]
    for b0 in range(0, B, g):
        b1 = min(B, b0 + g)
        if cl:
            yield b0, b1, q[b0:b1], k[b0:b1], v[b0:b1]
        else:
            yield b0, b1, _padded(q[b0:b1], Vp), _padded(k[b0:b1], Vp), _padded(v[b0:b1], Vp)


def _fused_forward(q, k, v, out, lse, scale: float, cl: bool, chunk: Optional[int], split: Optional[int],
                   pv: str = "kernel") -> None:
    """The fused forward into ``out`` (B, Cv, V) and ``lse`` (B, V): per chunk of packed rows
    (:func:`forward_rows`, :func:`forward_chunks`) :func:`_scores_fwd` writes P' and its tile statistics and
    :func:`_pv_fwd` (with :func:`_pv_reduce` when the key range is split) writes out and lse, or with
    ``pv="gluon"`` :mod:`._pv_gluon`'s kernel (see
    :func:`chunked_forward`). Channels-last inputs are read in place as one group of the whole batch; otherwise
    each group's zero-padded channels-first copies."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = _round_up(V, PAD)
    R = _round_up(V, ROW_BLOCK.value)
    Vk = V if cl else Vp                                 # keys present in memory: V in place, Vp in the copies
    g, n = forward_rows(B, C, Cv, V, q.dtype, chunk, cl)
    nt = _stat_tiles(Vp)
    sms = torch.cuda.get_device_properties(q.device).multi_processor_count if q.is_cuda else 0
    sms_plan = 0 if chunk else sms                       # forced chunks: n rows each
    # The buffers hold the longest chunk of any group (full groups and a smaller last one), at most n rows.
    longest = max(r for gb in {min(g, B), B % g or g} for _, r in forward_chunks(gb * R, n, Cv, sms_plan))
    p_buf = torch.empty((longest, Vp), dtype=q.dtype, device=q.device)   # P' of one chunk's packed rows, reused
    m_buf = torch.empty((longest, nt), dtype=torch.float32, device=q.device)
    l_buf = torch.empty_like(m_buf)
    bucket, prec = min(next_power_of_2(Vp), 8192), _flash.precision(q.dtype)
    part = None   # the PV split partials (float32), allocated when a chunk splits
    for b0, b1, qg, kg, vg in _operand_groups(q, k, v, g, Vp, cl):
        gb = b1 - b0
        ob, lb = out[b0:b1], lse[b0:b1]
        tma = _use_tma(qg, kg, vg, p_buf)   # the group's tensors; each chunk's P' starts p_buf
        for f0, rows in forward_chunks(gb * R, n, Cv, sms_plan):
            p, mt, lt = p_buf[:rows], m_buf[:rows], l_buf[:rows]
            _scores_fwd[_grid_2d(rows, nt, 1, "BLOCK_M", "KEY_TILES")](
                qg, kg, p, mt, lt, V, Vp, Vk, rows, f0, R, *qg.stride(), *kg.stride(), p.stride(0), mt.stride(0),
                float(scale), C=C, VP_BUCKET=bucket, PREC=prec, TILE=STAT_TILE, CL=cl, TMA_OK=tma)
            if pv == "gluon":    # channels-last, Hopper, TMA-ready (checked by the caller)
                config, sp = _pv_gluon.plan(rows, Cv, sms)
                sp = split or sp
            else:
                sp = split or (pv_split(rows, Cv, 1, sms) if sms else 1)
            if sp > 1 and (part is None or part.numel() < sp * rows * Cv):
                del part
                part = torch.empty(sp * rows * Cv, dtype=torch.float32, device=q.device)
            # (PART is not read unless SPLIT > 1: lse stands in for it.)
            dst = lse if sp == 1 else part
            if pv == "gluon":
                _pv_gluon.pv_gluon(vg, p, mt, lt, ob, lb, dst, V, f0, R, config, sp)
            else:
                _pv_fwd[_grid_2d(Cv, rows, sp, "BLOCK_CV", "BLOCK_M")](
                    vg, p, mt, lt, ob, lb, dst, V, Vp, Vk, rows, f0, R, *vg.stride(), p.stride(0), mt.stride(0),
                    *ob.stride(), nt, CV=Cv, VP_BUCKET=bucket, PREC=prec, TILE=STAT_TILE, SPLIT=sp, CL=cl,
                    TMA_OK=tma)
            if sp > 1:
                pv_reduce(part, ob, rows, f0, R, V, sp)
        del qg, kg, vg


def _rows(x: torch.Tensor, b0: int, b1: int, i0: int, rows: int) -> torch.Tensor:
    """Rows i0..i0+rows of batch elements b0..b1 of a channels-last (B, C, V) tensor, as a (b1-b0, rows, C) view of
    its (B, V, C) memory: contiguous, because a group of several elements always covers whole elements (see
    :func:`plan`), so ``torch.bmm(..., out=)`` writes it in place."""
    r = x.transpose(1, 2)[b0:b1, i0:i0 + rows]
    assert r.is_contiguous(), (x.shape, x.stride(), b0, b1, i0, rows)
    return r


def chunked_backward(grad_out: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                     out: torch.Tensor, lse: torch.Tensor, scale: float, *, chunk: Optional[int] = None,
                     fused: Optional[bool] = None, grad_dtype: Optional[torch.dtype] = None,
                     delta: Optional[torch.Tensor] = None):
    """Backward: ``(grad_out, q, k, v, out, lse, scale) -> (dq, dk, dv)`` in the inputs' dtypes (``grad_dtype``:
    in that dtype instead, written from the float32 accumulation, as ``out_dtype`` in :func:`chunked_forward`).

    ``chunk`` as in :func:`chunked_forward`.
    ``fused`` (default :func:`fused_scores`): S, dP, P and dS of a chunk in one Triton kernel instead of two GEMMs
    and an elementwise kernel. With a single chunk per batch element dk and dv are one GEMM each; with several they
    accumulate in float32 inside the GEMMs.

    Layout: when q, k and v are all :func:`channels_last` they are read in place (grad_out too, or a channels-last
    copy of it per group when it is not) and dq, dk, dv are channels-last (contiguous (B, V, C) memory, returned as
    (B, C, V) transposes), written in place; otherwise they are copied (zero-padded, channels-first) as in the
    forward and dq, dk, dv are ``empty_like`` the inputs. ``out``
    is only read by the delta reduction, in any layout; ``delta`` (B, V) float32, when given, is that reduction's
    result (``sum_c dO[c, i] out[c, i]`` in the units of ``grad_out`` and ``v``) and ``out`` is not read."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = _round_up(V, PAD)
    sd = _acc_dtype(q.dtype)
    fused = fused_scores(q.dtype, q.device) if fused is None else fused
    g, n = plan(B, C, Cv, V, q.dtype, True, chunk, fused)
    acc = _acc_dtype(q.dtype)
    dev = q.device
    # With q, k, v channels-last (the forward ran in place) a gradient in another layout is copied channels-last per
    # group rather than sending everything down the padded path: the chunks then have the forward's shapes (the
    # float32 recompute rule of plan()), and one (g, Cv, V) copy replaces four padded ones.
    cl = all(channels_last(t) for t in (q, k, v))
    Vk = V if cl else Vp                                 # keys present in memory: V in place, Vp in the copies
    if delta is None:
        delta = delta_rows(grad_out, out)
    gd = grad_dtype or q.dtype
    if cl:    # (B, C, V) with strides (V*C, 1, C)
        dq, dk, dv = (_empty_channels_last(B, t.shape[1], V, t, gd) for t in (q, k, v))
    else:
        dq, dk, dv = (torch.empty_like(t, dtype=gd) for t in (q, k, v))
    single = n >= Vp
    rows_t, block = _bwd_tiles(Vp)
    p_buf = torch.empty((g, n, Vp), dtype=q.dtype, device=dev)        # P and dS of one chunk, reused
    ds_buf = torch.empty_like(p_buf)
    if fused and cl and not single:
        return _key_chunked_backward(q, k, v, grad_out, lse, delta, dq, dk, dv, p_buf, ds_buf, n, scale)
    if not single:    # float32 dk, dv accumulators: (g, C, Vp) channels-first, or (g, V, C) channels-last
        dk_acc = torch.empty((g, V, C) if cl else (g, C, Vp), dtype=acc, device=dev)
        dv_acc = torch.empty((g, V, Cv) if cl else (g, Cv, Vp), dtype=acc, device=dev)
    for b0, b1, qg, kg, vg in _operand_groups(q, k, v, g, Vp, cl):
        gb = b1 - b0
        if cl:    # dO read in place too, or copied channels-last
            dog = grad_out[b0:b1]
            if not channels_last(dog):
                dog = _empty_channels_last(gb, Cv, V, dog).copy_(dog)
        else:     # (gb, Cv, Vp) zero-padded copy, V dense
            dog = _padded(grad_out[b0:b1], Vp)
        tma = fused and _use_tma(qg, kg, dog, vg, p_buf, ds_buf)   # read and written by every chunk's _scores_bwd
        if not single:
            dk_acc[:gb].zero_()
            dv_acc[:gb].zero_()
        for i0 in range(0, V, n):
            valid = min(n, V - i0)
            rows = valid if cl else min(n, Vp - i0)
            q_c, do_c = qg[:, :, i0:i0 + rows], dog[:, :, i0:i0 + rows]      # (gb, C, rows), (gb, Cv, rows)
            p, ds = p_buf[:gb, :rows], ds_buf[:gb, :rows]                     # (gb, rows, Vp)
            if fused:
                _scores_bwd[_grid_2d(rows, Vp, gb, "BLOCK_M", "BLOCK_N")](
                    qg, kg, dog, vg, p, ds, lse[b0:], delta[b0:], V, Vp, Vk, V, rows, valid, i0,
                    *qg.stride(), *kg.stride(), *dog.stride(), *vg.stride(), p.stride(0), p.stride(1), float(scale),
                    C=C, CV=Cv, VP_BUCKET=min(next_power_of_2(Vp), 8192), PREC=_flash.precision(q.dtype),
                    CL=cl, TMA_OK=tma)
            else:
                if cl:    # (gb, rows, Vp) buffers, columns V..Vp never written or read
                    s = torch.empty((gb, rows, Vp), dtype=sd, device=dev)
                    _bmm_into(q_c.transpose(1, 2), kg, s[:, :, :V])
                    dp = torch.empty_like(s)
                    _bmm_into(do_c.transpose(1, 2), vg, dp[:, :, :V])
                else:
                    s = _bmm(q_c.transpose(1, 2), kg, sd)                     # (gb, rows, Vp)
                    dp = _bmm(do_c.transpose(1, 2), vg, sd)                   # (gb, rows, Vp)
                _softmax_bwd[(cdiv(gb * rows, rows_t), cdiv(Vp, block))](
                    s, dp, p, ds, lse[b0:], delta[b0:], V, Vp, gb * rows, rows, valid, i0, s.stride(0), s.stride(1),
                    p.stride(0), p.stride(1), float(scale), ROWS=rows_t, BLOCK=block, num_warps=4)
                del s, dp
            if cl:
                # Transposed products, so that each lands in (B, V, C) memory: the key dimension is V (P and dS
                # columns :V, leading dimension Vp), the others are channels-last views.
                pt, dst = p[:, :, :V].transpose(1, 2), ds[:, :, :V].transpose(1, 2)   # (gb, V, rows)
                if single:                                                    # the whole of dk, dv at once
                    _bmm_into(pt, do_c.transpose(1, 2), _rows(dv, b0, b1, 0, V))   # dv^T = P^T dO^T
                    _bmm_into(dst, q_c.transpose(1, 2), _rows(dk, b0, b1, 0, V))   # dk^T = dS^T q^T
                else:
                    _baddbmm_(dv_acc[:gb], pt, do_c.transpose(1, 2))
                    _baddbmm_(dk_acc[:gb], dst, q_c.transpose(1, 2))
                # dq^T rows (gb, valid, C) = scale dS_c k^T
                _bmm_keys_into(ds[:, :, :V], kg.transpose(1, 2), _rows(dq, b0, b1, i0, valid))
                continue
            if single:                                                        # the whole of dk, dv at once
                dv[b0:b1] = _bmm(do_c, p, gd)[:, :, :V]
                dk[b0:b1] = _bmm(q_c, ds, gd)[:, :, :V]
            else:
                _baddbmm_(dv_acc[:gb], do_c, p)                               # dv += dO_c P_c
                _baddbmm_(dk_acc[:gb], q_c, ds)                               # dk += scale q_c dS_c
            dq_c = _bmm(kg, ds.transpose(1, 2), gd)                           # (gb, C, rows) = scale k dS_c^T
            dq[b0:b1, :, i0:i0 + valid] = dq_c[:, :, :valid]
            del dq_c
        if not single:
            if cl:
                _rows(dk, b0, b1, 0, V).copy_(dk_acc[:gb])
                _rows(dv, b0, b1, 0, V).copy_(dv_acc[:gb])
            else:
                dk[b0:b1] = dk_acc[:gb, :, :V]
                dv[b0:b1] = dv_acc[:gb, :, :V]
        del qg, kg, vg, dog, q_c, do_c    # q_c, do_c are views of qg, dog: they would keep them alive
    return dq, dk, dv


def _key_chunked_backward(q, k, v, grad_out, lse, delta, dq, dk, dv, p_buf, ds_buf, n: int, scale: float):
    """The fused channels-last backward when a batch element needs several chunks: chunks of ``n`` *keys*, each
    against all V queries. :func:`_scores_bwd` writes the chunk's P and dS as (1, V, n) blocks (the query-chunked
    buffers, the same size, reused), then

        dv^T[keys] = P^T dO^T,   dk^T[keys] = dS^T q^T   (complete: one GEMM over all V queries each, written once
                                                          into dv, dk in the input dtype),
        dq^T += dS k[keys]^T     (a float32 (V, C) accumulator, copied into dq after the last chunk).

    Against query chunks (dk and dv accumulated in float32 across chunks, dq complete per chunk) one float32
    accumulator is read and written per chunk instead of two, and two of the three GEMMs per chunk write the
    input dtype (cuBLAS's sm90 kernels; its float32-output ones are sm80's: 293 TFLOP/s at 6,890 on the H100).
    Same FLOPs; same roundings (every product accumulates in float32 and is rounded to the dtype once). One
    batch element per group (``plan`` gives g = 1 whenever several chunks are needed).

    The short chunk (V not a multiple of n) comes first, and its dv and dk GEMMs run over its keys rounded up to
    ``PAD`` rows: the extra output rows land on the next chunk's first rows, which that chunk's GEMMs then
    overwrite (stream order). In the eleventh session's H100 profile (bf16, V = 6,890) the short last chunk's
    GEMMs, 2,282 rows, ran on cuBLAS's sm80 kernels at 90 µs per call against 64 µs for the 2,304-row ones on
    its sm90 kernels: a row count that is not a multiple of 8 takes cuBLAS off its aligned path."""
    B, C, V = q.shape
    Cv = v.shape[1]
    dq_acc = torch.empty((1, V, C), dtype=_acc_dtype(q.dtype), device=q.device)
    prec = _flash.precision(q.dtype)
    for b in range(B):
        qg, kg, vg, dog = q[b:b + 1], k[b:b + 1], v[b:b + 1], grad_out[b:b + 1]
        if not channels_last(dog):
            dog = _empty_channels_last(1, Cv, V, dog).copy_(dog)
        dq_acc.zero_()
        # Once per element: a key chunk's k and v start j0 rows on, and their row strides passed the check already;
        # the P and dS views start at their buffers with rows of n_p (a multiple of PAD) elements.
        tma = _use_tma(qg, kg, dog, vg, p_buf, ds_buf)
        first = V - (-(-V // n) - 1) * n                  # the short chunk's keys (n if V divides)
        for j0 in (0, *range(first, V, n)):
            nk = first if j0 == 0 else n
            n_p = _round_up(nk, PAD)
            m = n_p if j0 == 0 and first < V else nk       # the dv, dk GEMMs' rows (see above)
            # (1, V, n_p) views of the chunk buffers (n x Vp elements each, >= V x n_p)
            p = p_buf.view(-1)[:V * n_p].view(1, V, n_p)
            ds = ds_buf.view(-1)[:V * n_p].view(1, V, n_p)
            kc, vc = kg[:, :, j0:], vg[:, :, j0:]     # keys from j0 on, in place; loads masked to the chunk's nk
            _scores_bwd[_grid_2d(V, n_p, 1, "BLOCK_M", "BLOCK_N")](
                qg, kc, dog, vc, p, ds, lse[b:], delta[b:], V, n_p, nk, nk, V, V, 0,
                *qg.stride(), *kc.stride(), *dog.stride(), *vc.stride(), p.stride(0), p.stride(1), float(scale),
                C=C, CV=Cv, VP_BUCKET=min(next_power_of_2(n_p), 8192), PREC=prec, CL=True, TMA_OK=tma)
            pm, dsm = p[:, :, :m].transpose(1, 2), ds[:, :, :m].transpose(1, 2)     # (1, m, V)
            _bmm_into(pm, dog.transpose(1, 2), _rows(dv, b, b + 1, j0, m))          # dv^T = P^T dO^T
            _bmm_into(dsm, qg.transpose(1, 2), _rows(dk, b, b + 1, j0, m))          # dk^T = dS^T q^T
            # dq^T += dS k^T over the chunk's nk keys
            _bmm_keys_into(ds[:, :, :nk], kg[:, :, j0:j0 + nk].transpose(1, 2), dq_acc, accumulate=True)
        _rows(dq, b, b + 1, 0, V).copy_(dq_acc)
        del qg, kg, vg, dog
    return dq, dk, dv
