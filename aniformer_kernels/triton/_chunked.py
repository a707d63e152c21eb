"""Query-chunked GEMM attention (Rabe & Staats) for head dims 512 and 1024: the forward and backward drivers.

The drivers allocate the buffers, walk the chunks and launch the kernels; every per-shape choice (chunk sizes, score
path, PV step and split, TMA, tiles) is :mod:`.heuristics`' (``plan``, ``forward_rows``, ``forward_chunks``,
``fused_scores``, ``pv_split``, ``gluon_pv_plan``, ``use_tma``, ``workspace_bytes``), the kernels are in
:mod:`._chunked_fwd_kernels` (``_softmax_fwd``, ``_scores_fwd``, ``_pv_fwd``, ``_pv_reduce``),
:mod:`._chunked_bwd_kernels` (``_softmax_bwd``, ``_scores_bwd``, ``_delta_kernel``) and :mod:`._pv_gluon`.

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
(columns V..Vp hold P = dS = 0, or are never written nor read). For the operands:

* channels-last (all of q, k, v, :func:`channels_last`: logical (B, C, V) views of (B, V, C') memory with a row stride
  that is a multiple of 8): read in place at any V, no copy (dO in the backward too; a dO in another layout is copied
  channels-last, see below). Their leading dimension is the row stride, so every GEMM is aligned as it is; the fused
  kernels take each operand's V stride and mask keys >= V and query rows >= V on load (exactly what zero padding did).
  A chunk holds only valid query rows; the GEMMs' key dimension is V (views ``P[:, :, :V]``). out, dq, dk, dv are
  allocated channels-last (contiguous (B, V, C) memory, returned as the (B, C, V) transpose) and written in place (the
  GEMMs are computed transposed, e.g. out^T = P v^T, straight into the rows of out).
* otherwise (channels-first, or mixed layouts), on the fused path: q, k, v are copied channels-last (one copy
  kernel each, any strides; the forward copies all three, the backward only the operands, dO included, that are
  not channels-last) and the groups then run as above. The copies are made for as many whole elements at once as
  ``COPY_BYTES`` holds (:func:`.heuristics.forward_rows`, :func:`.heuristics.copy_group`), so at V = 6,890 one
  launch per operand serves several groups. Channels-first operand tiles cost the fused kernels their TMA and
  Gluon paths: on the H100 at C = 1,024, V = 6,890 a channels-first forward ran at 325 TFLOP/s in place against
  475 channels-last, while the copy moves 2 * (2C + Cv) * V bytes per element.
* otherwise, on the GEMM path: when ``V % 64 != 0`` or V is not the dense innermost axis each group's q, k, v (and
  dO) are copied, zero-padded, into channels-first (g, C, Vp) buffers; padded keys are masked to -inf in the
  softmax (their probability is exactly 0) and padded query rows are computed and dropped. Every GEMM has aligned
  leading dimensions; chunk outputs are (C, n) blocks with n % 64 == 0, copied into the contiguous (B, C, V)
  results (dq, dk, dv ``empty_like`` the inputs). Inputs of any strides are accepted (they are read by the padding
  copy, or used in place when V % 64 == 0 and V is the dense innermost axis).

Memory (:func:`workspace_bytes` is the exact upper bound, checked by the tests): the chunk buffers (P and S or the
tile statistics; P, dS and, on the GEMM path, S and dP in the backward; the chunk's output or dq rows) take at most
``WORKSPACE_BYTES`` = 64 MiB, which fixes ``n``; on top of that come O((C + Cv) * V) buffers of one group: the operand
copies (inputs that are not all channels-last; on the GEMM path only when V % 64 != 0) and, in the backward with
several chunks, the float32 dk/dv accumulators; and in the fused forward, when a chunk has too few output blocks to
fill the GPU (:func:`pv_split`, V = 27,554), at most ``PV_SPLIT_BYTES`` = 32 MiB of float32 partial outputs of the PV
kernel's key-range splits. At B = 6, V = 27,554, C = 1024, bfloat16 (fused path) that is 242 MiB (forward) and 493 MiB
(backward) beyond inputs and outputs channels-first, 81 MiB and 278 MiB channels-last. Nothing of size V x V ever
exists.

Numerics: scores, softmax statistics, dP and the dk/dv accumulation are float32. The fused kernels keep S and dP in
float32 registers and round P' and P = P' * exp(m - lse) to the input dtype (one rounding more than the GEMM path,
~2^-9 relative in bfloat16); the backward's score kernel forms dS from the float32 P. On the GEMM path with
float16/bfloat16 inputs the GEMMs run on the tensor cores with float32 accumulation and float32 output for S and dP,
and P and dS are rounded to the input dtype before the GEMMs that consume them, as in FlashAttention. The softmax
subtracts the row max (forward) or lse (backward) in natural units before converting to base 2, so the exponent's
rounding is that of the difference, not of the logit. float32 inputs: the GEMMs follow
``torch.backends.cuda.matmul.allow_tf32`` (torch's default False: true fp32; set it True for TF32). On CPU tensors
(tests, under ``TRITON_INTERPRET=1``) the GEMMs are torch matmuls in float32 (float64 stays float64). """

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from . import _flash, _pv_gluon
from ._chunked_bwd_kernels import _scores_bwd, _softmax_bwd, delta_rows
from ._chunked_fwd_kernels import _pv_fwd, _scores_fwd, _softmax_fwd, pv_reduce
from ._host import cdiv, next_power_of_2
from ._layout_copy import dense_copy
from .heuristics import (PAD, PV_STEPS, ROW_BLOCK, STAT_TILE, acc_dtype, default_pv, forward_chunks, forward_rows,
                         copy_group, fused_scores, gluon_pv_plan, plan, pv_split, pv_unmet, round_up, sm_count,
                         softmax_bwd_tiles, softmax_fwd_tiles, stat_tiles, use_tma)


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


def chunked_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, *,
                    chunk: Optional[int] = None, fused: Optional[bool] = None, split: Optional[int] = None,
                    out_dtype: Optional[torch.dtype] = None, pv: Optional[str] = None):
    """Forward: ``(q (B,C,V), k (B,C,V), v (B,Cv,V), scale) -> (out (B,Cv,V) in q.dtype, lse (B,V) float32)``.

    ``chunk`` forces the query rows per chunk (rounded up to a multiple of ``PAD``, on the fused path to packed
    rows in multiples of ``ROW_BLOCK``, see :func:`forward_rows`; tests use it to run several chunks).
    ``fused`` (default :func:`fused_scores`): per chunk one Triton
    kernel writes P' = exp(S - per-tile max) and the tiles' statistics, and a second one computes lse and
    out = v P^T from them, writing out directly (scores in registers, no float32 score block, no output copy).
    ``split`` forces the PV step's key-range splits per chunk (default :func:`pv_split`, or :func:`gluon_pv_plan` for
    ``pv="gluon"``; 1 on the CPU; tests).
    ``out_dtype`` (default q's): the output's dtype, written from the float32 accumulation without passing through
    q's (float32 from float16 operands: the TF32 path of :mod:`._scaled_half`). ``pv``, the fused path's PV step:
    ``"kernel"``: :func:`_pv_fwd` scales each P' tile in registers on its way into the MMA; ``"gluon"`` runs
    :mod:`._pv_gluon`'s kernel (the same math with the wgmma waits placed by hand; Hopper, half dtypes, Cv a
    multiple of 128, the fused path and out in q's dtype; a request that cannot be met raises ValueError).
    ``None``: :func:`default_pv` (Gluon where it can run, else the kernel).

    Layout: when q, k and v are all :func:`channels_last` they are read in place (no copy at any V); otherwise
    (channels-first or mixed) the fused path reads channels-last copies of each batch group, and the GEMM path the
    zero-padded channels-first copies. ``out`` is channels-last (a contiguous (B, V, Cv) tensor returned as its
    (B, Cv, V) transpose) on the fused path and for channels-last inputs, else a contiguous (B, Cv, V) tensor."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = round_up(V, PAD)
    sd = acc_dtype(q.dtype)
    fused = fused_scores(q.dtype, q.device) if fused is None else fused
    cl = all(channels_last(t) for t in (q, k, v))
    od = out_dtype or q.dtype
    if pv is None:
        pv = default_pv(q, v, fused, cl, od)
    if pv not in PV_STEPS:
        raise ValueError(f"pv must be 'kernel' or 'gluon', got {pv!r}")
    why = pv_unmet(pv, q, v, fused, cl, od)
    if why is not None:
        raise ValueError(why)
    if cl or fused:
        out = _empty_channels_last(B, Cv, V, q, od)      # (B, Cv, V), strides (V*Cv, 1, Cv)
    else:
        out = torch.empty((B, Cv, V), dtype=od, device=q.device)
    lse = torch.empty((B, V), dtype=torch.float32, device=q.device)
    if fused:
        _fused_forward(q, k, v, out, lse, scale, cl, chunk, split, pv)
        return out, lse
    g, n = plan(B, C, Cv, V, q.dtype, False, chunk)
    rows_t, block, one_pass, warps = softmax_fwd_tiles(Vp)
    p_buf = torch.empty((g, n, Vp), dtype=q.dtype, device=q.device)   # P of one chunk, reused
    # Buffers are freed (del) as soon as they are dead: the caching allocator's peak is what workspace_bytes bounds.
    for b0, b1, qg, kg, vg in _grouped_operands((q, k, v), g, None if cl else Vp):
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


def _channels_last_copy(x: torch.Tensor) -> torch.Tensor:
    """x (g, C, V) copied into channels-last memory by the tile copy (:func:`._layout_copy.dense_copy`)."""
    return dense_copy(x, channels_last=True)


def _grouped_operands(ts, g: int, pad_to: Optional[int] = None, copy_all: bool = False):
    """Per group of ``g`` batch elements ``(b0, b1, *operands)``: the operands ``ts`` (logical (B, C, V) tensors:
    q, k, v and, in the backward, dO) as the kernels read them. ``pad_to`` None (the fused path, or every operand
    channels-last): each operand in place where it is :func:`channels_last`, else a channels-last copy made once
    per copy group (:func:`.heuristics.copy_group`: as many whole elements as ``COPY_BYTES`` holds, so one copy
    launch serves several groups) and viewed per group; ``copy_all`` (the fused forward): every operand is copied
    when any is not channels-last. ``pad_to`` = Vp: the GEMM path's zero-padded channels-first copies
    (:func:`_padded`: the inputs themselves when aligned and dense), per group. A copy group's copies die when the
    caller moves on to the next."""
    B, V = ts[0].shape[0], ts[0].shape[2]
    if pad_to is not None:
        for b0 in range(0, B, g):
            b1 = min(B, b0 + g)
            yield (b0, b1, *(_padded(t[b0:b1], pad_to) for t in ts))
        return
    copied = [not channels_last(t) for t in ts]
    if copy_all and any(copied):
        copied = [True] * len(ts)
    gc = copy_group(B, sum(t.shape[1] for t, c in zip(ts, copied) if c), V, ts[0].dtype, g)
    for c0 in range(0, B, gc):
        c1 = min(B, c0 + gc)
        group = [_channels_last_copy(t[c0:c1]) if c else t[c0:c1] for t, c in zip(ts, copied)]
        for b0 in range(c0, c1, g):
            b1 = min(c1, b0 + g)
            yield (b0, b1, *(x[b0 - c0:b1 - c0] for x in group))
        del group


def _fused_forward(q, k, v, out, lse, scale: float, cl: bool, chunk: Optional[int], split: Optional[int],
                   pv: str = "kernel") -> None:
    """The fused forward into ``out`` (B, Cv, V) and ``lse`` (B, V): per chunk of packed rows
    (:func:`forward_rows`, :func:`forward_chunks`) :func:`_scores_fwd` writes P' and its tile statistics and
    :func:`_pv_fwd` (with :func:`_pv_reduce` when the key range is split) writes out and lse, or with
    ``pv="gluon"`` :mod:`._pv_gluon`'s kernel (see
    :func:`chunked_forward`). Channels-last inputs are read in place as one group of the whole batch; otherwise
    each group's channels-last copies. ``out`` is channels-last."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = round_up(V, PAD)
    R = round_up(V, ROW_BLOCK.value)
    g, n = forward_rows(B, C, Cv, V, q.dtype, chunk, cl)
    nt = stat_tiles(Vp)
    sms = sm_count(q.device)
    sms_plan = 0 if chunk else sms                       # forced chunks: n rows each
    # The buffers hold the longest chunk of any group (full groups and a smaller last one), at most n rows.
    longest = max(r for gb in {min(g, B), B % g or g} for _, r in forward_chunks(gb * R, n, Cv, sms_plan))
    p_buf = torch.empty((longest, Vp), dtype=q.dtype, device=q.device)   # P' of one chunk's packed rows, reused
    m_buf = torch.empty((longest, nt), dtype=torch.float32, device=q.device)
    l_buf = torch.empty_like(m_buf)
    bucket, prec = min(next_power_of_2(Vp), 8192), _flash.precision(q.dtype)
    part = None   # the PV split partials (float32), allocated when a chunk splits
    for b0, b1, qg, kg, vg in _grouped_operands((q, k, v), g, copy_all=True):
        gb = b1 - b0
        ob, lb = out[b0:b1], lse[b0:b1]
        tma = use_tma(qg, kg, vg, p_buf)   # the group's tensors; each chunk's P' starts p_buf
        for f0, rows in forward_chunks(gb * R, n, Cv, sms_plan):
            p, mt, lt = p_buf[:rows], m_buf[:rows], l_buf[:rows]
            _scores_fwd[_grid_2d(rows, nt, 1, "BLOCK_M", "KEY_TILES")](
                qg, kg, p, mt, lt, V, Vp, rows, f0, R, *qg.stride(), *kg.stride(), p.stride(0), mt.stride(0),
                float(scale), C=C, VP_BUCKET=bucket, PREC=prec, TILE=STAT_TILE, TMA_OK=tma)
            if pv == "gluon":    # Hopper, TMA-ready (checked by the caller)
                config, sp = gluon_pv_plan(rows, Cv, sms)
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
                    vg, p, mt, lt, ob, lb, dst, V, Vp, rows, f0, R, *vg.stride(), p.stride(0), mt.stride(0),
                    *ob.stride(), nt, CV=Cv, VP_BUCKET=bucket, PREC=prec, TILE=STAT_TILE, SPLIT=sp, TMA_OK=tma)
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
    copy of it when it is not); otherwise the fused path reads each operand in place where it is channels-last and
    a channels-last copy where it is not, and the GEMM path zero-padded channels-first copies
    (:func:`_grouped_operands`: the channels-last copies per copy group of whole elements, the padded ones per
    group). dq, dk, dv are channels-last (contiguous (B, V, C) memory, returned as (B, C, V) transposes), written in
    place, on the fused path and for channels-last inputs, else ``empty_like`` the inputs. ``out``
    is only read by the delta reduction, in any layout; ``delta`` (B, V) float32, when given, is that reduction's
    result (``sum_c dO[c, i] out[c, i]`` in the units of ``grad_out`` and ``v``) and ``out`` is not read."""
    B, C, V = q.shape
    Cv = v.shape[1]
    Vp = round_up(V, PAD)
    sd = acc_dtype(q.dtype)
    fused = fused_scores(q.dtype, q.device) if fused is None else fused
    g, n = plan(B, C, Cv, V, q.dtype, True, chunk, fused)
    acc = acc_dtype(q.dtype)
    dev = q.device
    # With q, k, v channels-last (the forward ran in place) a gradient in another layout is copied channels-last per
    # group rather than sending everything down the padded path: the chunks then have the forward's shapes (the
    # float32 recompute rule of plan()), and one (g, Cv, V) copy replaces four padded ones.
    cl = all(channels_last(t) for t in (q, k, v))
    rows_cl = cl or fused                                # the operands read are channels-last: in place or copies
    if delta is None:
        delta = delta_rows(grad_out, out)
    gd = grad_dtype or q.dtype
    if rows_cl:    # (B, C, V) with strides (V*C, 1, C)
        dq, dk, dv = (_empty_channels_last(B, t.shape[1], V, t, gd) for t in (q, k, v))
    else:
        dq, dk, dv = (torch.empty_like(t, dtype=gd) for t in (q, k, v))
    single = n >= Vp
    rows_t, block = softmax_bwd_tiles(Vp)
    p_buf = torch.empty((g, n, Vp), dtype=q.dtype, device=dev)        # P and dS of one chunk, reused
    ds_buf = torch.empty_like(p_buf)
    if fused and not single:
        return _key_chunked_backward(q, k, v, grad_out, lse, delta, dq, dk, dv, p_buf, ds_buf, n, scale)
    if not single:    # float32 dk, dv accumulators: (g, C, Vp) channels-first, or (g, V, C) channels-last
        dk_acc = torch.empty((g, V, C) if rows_cl else (g, C, Vp), dtype=acc, device=dev)
        dv_acc = torch.empty((g, V, Cv) if rows_cl else (g, Cv, Vp), dtype=acc, device=dev)
    for b0, b1, qg, kg, vg, dog in _grouped_operands((q, k, v, grad_out), g, None if rows_cl else Vp):
        gb = b1 - b0
        tma = fused and use_tma(qg, kg, dog, vg, p_buf, ds_buf)   # read and written by every chunk's _scores_bwd
        if not single:
            dk_acc[:gb].zero_()
            dv_acc[:gb].zero_()
        for i0 in range(0, V, n):
            valid = min(n, V - i0)
            rows = valid if rows_cl else min(n, Vp - i0)
            q_c, do_c = qg[:, :, i0:i0 + rows], dog[:, :, i0:i0 + rows]      # (gb, C, rows), (gb, Cv, rows)
            p, ds = p_buf[:gb, :rows], ds_buf[:gb, :rows]                     # (gb, rows, Vp)
            if fused:
                _scores_bwd[_grid_2d(rows, Vp, gb, "BLOCK_M", "BLOCK_N")](
                    qg, kg, dog, vg, p, ds, lse[b0:], delta[b0:], V, Vp, V, rows, valid, i0,
                    *qg.stride(), *kg.stride(), *dog.stride(), *vg.stride(), p.stride(0), p.stride(1), float(scale),
                    C=C, CV=Cv, VP_BUCKET=min(next_power_of_2(Vp), 8192), PREC=_flash.precision(q.dtype),
                    TMA_OK=tma)
            else:
                if rows_cl:    # (gb, rows, Vp) buffers, columns V..Vp never written or read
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
            if rows_cl:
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
            if rows_cl:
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
        dq^T += dS k[keys]^T     (a float32 (V, C) accumulator, written by the first chunk's GEMM, added to by
                                  the others', copied into dq after the last chunk).

    Against query chunks (dk and dv accumulated in float32 across chunks, dq complete per chunk) one float32
    accumulator is read and written per chunk instead of two, and two of the three GEMMs per chunk write the
    input dtype (cuBLAS's sm90 kernels; its float32-output ones are sm80's: 293 TFLOP/s at 6,890 on the H100).
    Same FLOPs; same roundings (every product accumulates in float32 and is rounded to the dtype once). One
    batch element per group (``heuristics.plan`` gives g = 1 whenever several chunks are needed); operands that
    are not channels-last are copied channels-last per copy group of whole elements (:func:`_grouped_operands`).

    The short chunk (V not a multiple of n) comes first, and its GEMMs run over its keys rounded up to ``PAD``:
    the dv and dk GEMMs' extra output rows land on the next chunk's first rows, which that chunk's GEMMs then
    overwrite (stream order); its dq GEMM's extra depth multiplies the next chunk's first k rows by the columns
    that :func:`_scores_bwd` writes as 0 past the chunk's keys, so it adds nothing, in one aligned GEMM instead
    of two (:func:`_bmm_keys_into`). A row count that is not a multiple of 8 takes cuBLAS off its aligned path:
    in an H100 profile (bf16, V = 6,890) a short last chunk's GEMMs, 2,282 rows, ran on cuBLAS's sm80 kernels at
    90 µs per call against 64 µs for the 2,304-row ones on its sm90 kernels."""
    B, C, V = q.shape
    Cv = v.shape[1]
    dq_acc = torch.empty((1, V, C), dtype=acc_dtype(q.dtype), device=q.device)
    prec = _flash.precision(q.dtype)
    for b, _, qg, kg, vg, dog in _grouped_operands((q, k, v, grad_out), 1):
        # Once per element: a key chunk's k and v start j0 rows on, and their row strides passed the check already;
        # the P and dS views start at their buffers with rows of n_p (a multiple of PAD) elements.
        tma = use_tma(qg, kg, dog, vg, p_buf, ds_buf)
        first = V - (-(-V // n) - 1) * n                  # the short chunk's keys (n if V divides)
        for j0 in (0, *range(first, V, n)):
            nk = first if j0 == 0 else n
            n_p = round_up(nk, PAD)
            m = n_p if j0 == 0 and first < V else nk       # the GEMMs' keys (see above)
            # (1, V, n_p) views of the chunk buffers (n x Vp elements each, >= V x n_p)
            p = p_buf.view(-1)[:V * n_p].view(1, V, n_p)
            ds = ds_buf.view(-1)[:V * n_p].view(1, V, n_p)
            kc, vc = kg[:, :, j0:], vg[:, :, j0:]     # keys from j0 on, in place; loads masked to the chunk's nk
            _scores_bwd[_grid_2d(V, n_p, 1, "BLOCK_M", "BLOCK_N")](
                qg, kc, dog, vc, p, ds, lse[b:], delta[b:], V, n_p, nk, V, V, 0,
                *qg.stride(), *kc.stride(), *dog.stride(), *vc.stride(), p.stride(0), p.stride(1), float(scale),
                C=C, CV=Cv, VP_BUCKET=min(next_power_of_2(n_p), 8192), PREC=prec, TMA_OK=tma)
            pm, dsm = p[:, :, :m].transpose(1, 2), ds[:, :, :m].transpose(1, 2)     # (1, m, V)
            _bmm_into(pm, dog.transpose(1, 2), _rows(dv, b, b + 1, j0, m))          # dv^T = P^T dO^T
            _bmm_into(dsm, qg.transpose(1, 2), _rows(dk, b, b + 1, j0, m))          # dk^T = dS^T q^T
            # dq^T (+)= dS k^T over the chunk's m keys (dS is 0 past its nk)
            _bmm_keys_into(ds[:, :, :m], kg[:, :, j0:j0 + m].transpose(1, 2), dq_acc, accumulate=j0 > 0)
        _rows(dq, b, b + 1, 0, V).copy_(dq_acc)
        del qg, kg, vg, dog, kc, vc    # kc, vc are views of kg, vg: they would keep an element's copies alive
    return dq, dk, dv

