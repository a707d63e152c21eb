"""FlashAttention-style fused vertex attention in Triton: forward and backward kernels and their launchers.

Math (channels-first, one head; ``scale`` multiplies the logits, AniFormer uses 1.0)::

    S[b, i, j]   = scale * sum_c q[b, c, i] k[b, c, j]
    lse[b, i]    = log sum_j exp(S[b, i, j])                       (natural log, float32)
    out[b, :, i] = sum_j exp(S[b, i, j] - lse[b, i]) v[b, :, j]

Forward (``_fwd_kernel``), grid ``(cdiv(Cv, BLOCK_CV), cdiv(V, BLOCK_M), B)``: one program owns BLOCK_M queries and
BLOCK_CV value channels. It walks the keys BLOCK_N at a time with an online softmax (running max and sum in float32,
base-2 exponentials with log2(e) folded into the scale). An output accumulator of BLOCK_M x Cv float32 does not fit
in registers once Cv > ~256 (64 x 1024 x 4 B = 256 KB, the whole register file), so the value dimension is split
across programs (the fastest grid axis, so the programs that share a query block run together and share it in L2) and
every split recomputes the scores: the forward costs ``cdiv(Cv, BLOCK_CV) * 2*V*V*C + 2*V*V*Cv`` FLOPs per batch
instead of ``2*V*V*(C + Cv)``. The QK^T dot loops over C, BLOCK_C channels at a time; when BLOCK_C == C the query
tile is loaded once and stays resident for the whole key loop.

Backward (FA2-style; nothing of size V x V is ever stored, the scores are recomputed from q, k and ``lse``)::

    P = exp(S - lse);  D_i = sum_c dO[c, i] O[c, i];  dS = P * (dO^T V - D)
    dV = dO P;  dK = scale * Q dS;  dQ = scale * K dS^T

* ``_bwd_delta_kernel``, grid ``(cdiv(V, BLOCK_V), B)``: D = rowsum(dO * O) in float32.
* ``_bwd_dkdv_kernel``, grid ``(cdiv(max(C, Cv), BLOCK_D), cdiv(V, BLOCK_N), B)``: one program owns BLOCK_N keys and
  channel chunk ``d`` of both dK (channels of C) and dV (channels of Cv); it iterates over all query blocks,
  recomputing P^T and dP^T (full C and Cv reductions) and accumulating dV and dK in float32 registers.
* ``_bwd_dq_kernel``, grid ``(cdiv(C, BLOCK_D), cdiv(V, BLOCK_M), B)``: one program owns BLOCK_M queries and channel
  chunk ``d`` of dQ; it iterates over all key blocks.

Every output element is written exactly once by plain stores (no atomics, no zero-initialised buffers), so the
kernels are deterministic. Extra memory: ``delta`` (B x V float32) in the backward, plus the aligned copies of the
inputs that :func:`_aligned` makes when their rows are not 16-element aligned (q, k, v; and dO in the backward).

Numerics: products are accumulated in float32; softmax statistics are float32; P (and dS) are cast to the input
dtype before their tensor-core dots, as in FlashAttention. float32 inputs use TF32 tensor cores when
``torch.backends.cuda.matmul.allow_tf32`` is true (torch's flag decides, default false: true float32, ``"ieee"``),
read at each call. Masked tails: any V >= 1 (out-of-range keys get probability 0, out-of-range queries are not
stored) and any C, Cv (channel masks). Offsets are 32-bit: every tensor must have fewer than 2**31 elements.
The kernels take every stride as an argument; inputs whose rows are 16-element aligned are read in place, others are
copied once into aligned buffers first (see :func:`_aligned` for why).

Autotuning: one small config under ``TRITON_INTERPRET=1``; on a GPU a short measured list per kernel, keyed on
(C, Cv, V bucket = next power of two of V up to 8192, dtypes).
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from .. import config
from ._host import cdiv, next_power_of_2

_INTERPRET = config.interpret()
_LOG2E = 1.4426950408889634


def precision(dtype: torch.dtype) -> str:
    """The ``tl.dot`` input precision for ``dtype``: TF32 for float32 only when torch's matmul flag allows it."""
    if dtype == torch.float32 and not torch.backends.cuda.matmul.allow_tf32:
        return "ieee"
    return "tf32"


def _v_bucket(V: int) -> int:
    # Beyond a few thousand vertices every config is in its steady state: one tuning serves all long sequences.
    return min(next_power_of_2(V), 8192)


def _cfg(num_warps, num_stages, **blocks):
    return triton.Config(blocks, num_warps=num_warps, num_stages=num_stages)


if _INTERPRET:
    # The interpreter runs every config, serially, in numpy: one small config that still exercises the channel loop
    # (C > BLOCK_C), the resident query tile (C == BLOCK_C), the value split and the masked tails.
    _FWD_CONFIGS = [_cfg(4, 1, BLOCK_M=32, BLOCK_N=32, BLOCK_C=16, BLOCK_CV=32)]
    _DKDV_CONFIGS = [_cfg(4, 1, BLOCK_M=32, BLOCK_N=32, BLOCK_C=16, BLOCK_D=32)]
    _DQ_CONFIGS = [_cfg(4, 1, BLOCK_M=32, BLOCK_N=32, BLOCK_C=16, BLOCK_D=32)]
    _DELTA_CONFIG = dict(BLOCK_V=32, BLOCK_C=16)
else:
    # The measured best of a wider sweep (H100, bf16, V = 6890; the table in :mod:`.attention`), plus one small
    # config (last) that also fits float32 tiles in shared memory.
    _FWD_CONFIGS = [
        _cfg(8, 2, BLOCK_M=128, BLOCK_N=128, BLOCK_C=256, BLOCK_CV=128),  # best at C = 256
        _cfg(8, 2, BLOCK_M=128, BLOCK_N=64, BLOCK_C=256, BLOCK_CV=256),
        _cfg(8, 2, BLOCK_M=128, BLOCK_N=64, BLOCK_C=128, BLOCK_CV=256),   # best at C = 512, 1024
        _cfg(4, 2, BLOCK_M=64, BLOCK_N=64, BLOCK_C=64, BLOCK_CV=128),
    ]
    _DKDV_CONFIGS = [
        _cfg(8, 2, BLOCK_M=64, BLOCK_N=64, BLOCK_C=64, BLOCK_D=256),      # best at C = 256, 512, 1024
        _cfg(8, 3, BLOCK_M=64, BLOCK_N=128, BLOCK_C=128, BLOCK_D=128),
        _cfg(4, 2, BLOCK_M=64, BLOCK_N=64, BLOCK_C=64, BLOCK_D=128),
    ]
    _DQ_CONFIGS = [
        _cfg(8, 2, BLOCK_M=64, BLOCK_N=64, BLOCK_C=64, BLOCK_D=256),      # best at C = 256, 512, 1024
        _cfg(8, 3, BLOCK_M=128, BLOCK_N=64, BLOCK_C=128, BLOCK_D=128),
        _cfg(4, 2, BLOCK_M=64, BLOCK_N=64, BLOCK_C=64, BLOCK_D=128),
    ]
    _DELTA_CONFIG = dict(BLOCK_V=128, BLOCK_C=32)


def _prune(configs, named_args, **kwargs):
    """Drop configs that waste work on this problem or cannot fit it, keeping at least one (the last, smallest).

    * a channel block that does not divide C (a ragged, masked last chunk on every key block);
    * a value/channel block wider than the (power-of-two rounded) channel count;
    * for float32 inputs all but the last config: with 4-byte elements their pipelined tiles need 256 KB of shared
      memory or more (counted), beyond the H100's 227 KB per block.
    """
    args = {**named_args, **kwargs}  # constexpr arguments arrive as keywords
    C, CV = args["C"], args["CV"]
    if args["q_ptr"].dtype == torch.float32:
        return configs[-1:]
    ch = max(C, CV)
    keep = []
    for cfg in configs:
        kw = cfg.kwargs
        if C % kw["BLOCK_C"]:
            continue
        width, span = (kw["BLOCK_CV"], CV) if "BLOCK_CV" in kw else (kw["BLOCK_D"], ch)
        if width > max(16, next_power_of_2(span)):
            continue
        keep.append(cfg)
    return keep or configs[-1:]


_AUTOTUNE = dict(key=["C", "CV", "V_BUCKET"], prune_configs_by={"early_config_prune": _prune})


@triton.jit
def _channel_dot(acc, x_ptr, sx_c, sx_v, offs_x, mask_x, y_ptr, sy_c, sy_v, offs_y, mask_y,
                 C: tl.constexpr, BLOCK_C: tl.constexpr, PREC: tl.constexpr):
    """acc[a, b] += sum_c x[c, offs_x[a]] * y[c, offs_y[b]], reducing over C channels BLOCK_C at a time."""
    offs_c = tl.arange(0, BLOCK_C)
    for c0 in range(0, C, BLOCK_C):
        cc = c0 + offs_c
        x = tl.load(x_ptr + offs_x[:, None] * sx_v + cc[None, :] * sx_c,
                    mask=mask_x[:, None] & (cc[None, :] < C), other=0.0)
        y = tl.load(y_ptr + cc[:, None] * sy_c + offs_y[None, :] * sy_v,
                    mask=(cc[:, None] < C) & mask_y[None, :], other=0.0)
        acc = tl.dot(x, y, acc, input_precision=PREC)
    return acc


@triton.autotune(configs=_FWD_CONFIGS, **_AUTOTUNE)
@triton.jit
def _fwd_kernel(q_ptr, k_ptr, v_ptr, o_ptr, lse_ptr,
                sqb, sqc, sqv, skb, skc, skv, svb, svc, svv, sob, soc, sov, slb, slv,
                V, scale_log2, V_BUCKET,
                C: tl.constexpr, CV: tl.constexpr, PREC: tl.constexpr,
                BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_CV: tl.constexpr):
    # V_BUCKET is only an autotune key: one tuning per power-of-two range of V, not one per V.
    pid_cv = tl.program_id(0)
    pid_m = tl.program_id(1)
    b = tl.program_id(2)
    q_ptr += b * sqb
    k_ptr += b * skb
    v_ptr += b * svb
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    mask_m = offs_m < V
    offs_cv = pid_cv * BLOCK_CV + tl.arange(0, BLOCK_CV)
    mask_cv = offs_cv < CV
    arange_n = tl.arange(0, BLOCK_N)

    m_i = tl.full((BLOCK_M,), float("-inf"), tl.float32)
    l_i = tl.zeros((BLOCK_M,), tl.float32)
    acc = tl.zeros((BLOCK_M, BLOCK_CV), tl.float32)
    if BLOCK_C == C:
        offs_c = tl.arange(0, BLOCK_C)
        q_res = tl.load(q_ptr + offs_m[:, None] * sqv + offs_c[None, :] * sqc, mask=mask_m[:, None], other=0.0)
    for start_n in range(0, V, BLOCK_N):
        offs_n = start_n + arange_n
        mask_n = offs_n < V
        if BLOCK_C == C:
            kt = tl.load(k_ptr + offs_c[:, None] * skc + offs_n[None, :] * skv, mask=mask_n[None, :], other=0.0)
            s = tl.dot(q_res, kt, input_precision=PREC)
        else:
            s = _channel_dot(tl.zeros((BLOCK_M, BLOCK_N), tl.float32), q_ptr, sqc, sqv, offs_m, mask_m,
                             k_ptr, skc, skv, offs_n, mask_n, C, BLOCK_C, PREC)
        s = tl.where(mask_n[None, :], s * scale_log2, float("-inf"))
        # The first key block always holds a valid key, so m_new is finite and alpha = exp2(-inf) = 0 at start.
        m_new = tl.maximum(m_i, tl.max(s, 1))
        p = tl.math.exp2(s - m_new[:, None])
        alpha = tl.math.exp2(m_i - m_new)
        l_i = l_i * alpha + tl.sum(p, 1)
        vt = tl.load(v_ptr + offs_n[:, None] * svv + offs_cv[None, :] * svc,
                     mask=mask_n[:, None] & mask_cv[None, :], other=0.0)
        acc = tl.dot(p.to(vt.dtype), vt, acc * alpha[:, None], input_precision=PREC)
        m_i = m_new
    acc = acc / l_i[:, None]
    tl.store(o_ptr + b * sob + offs_cv[None, :] * soc + offs_m[:, None] * sov, acc.to(o_ptr.dtype.element_ty),
             mask=mask_m[:, None] & mask_cv[None, :])
    # lse in natural log: (m + log2 l) / log2(e). Every value split computes it; the first one stores it.
    lse = (m_i + tl.math.log2(l_i)) / 1.4426950408889634
    if pid_cv == 0:
        tl.store(lse_ptr + b * slb + offs_m * slv, lse, mask=mask_m)


@triton.jit
def _bwd_delta_kernel(o_ptr, do_ptr, delta_ptr, sob, soc, sov, sdb, sdc, sdv, V, CV,
                      BLOCK_V: tl.constexpr, BLOCK_C: tl.constexpr):
    pid_v = tl.program_id(0)
    b = tl.program_id(1)
    offs_v = pid_v * BLOCK_V + tl.arange(0, BLOCK_V)
    mask_v = offs_v < V
    offs_c = tl.arange(0, BLOCK_C)
    acc = tl.zeros((BLOCK_V,), tl.float32)
    for c0 in range(0, CV, BLOCK_C):
        cc = c0 + offs_c
        m = (cc[:, None] < CV) & mask_v[None, :]
        o = tl.load(o_ptr + b * sob + cc[:, None] * soc + offs_v[None, :] * sov, mask=m, other=0.0)
        do = tl.load(do_ptr + b * sdb + cc[:, None] * sdc + offs_v[None, :] * sdv, mask=m, other=0.0)
        acc += tl.sum(o.to(tl.float32) * do.to(tl.float32), 0)
    tl.store(delta_ptr + b * V + offs_v, acc, mask=mask_v)


@triton.autotune(configs=_DKDV_CONFIGS, **_AUTOTUNE)
@triton.jit
def _bwd_dkdv_kernel(q_ptr, k_ptr, v_ptr, do_ptr, lse_ptr, delta_ptr, dk_ptr, dv_ptr,
                     sqb, sqc, sqv, skb, skc, skv, svb, svc, svv, sdb, sdc, sdv, slb, slv,
                     sdkb, sdkc, sdkv, sdvb, sdvc, sdvv,
                     V, scale, scale_log2, V_BUCKET,
                     C: tl.constexpr, CV: tl.constexpr, PREC: tl.constexpr,
                     BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_D: tl.constexpr):
    pid_d = tl.program_id(0)
    pid_n = tl.program_id(1)
    b = tl.program_id(2)
    q_ptr += b * sqb
    k_ptr += b * skb
    v_ptr += b * svb
    do_ptr += b * sdb
    offs_n = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    mask_n = offs_n < V
    offs_d = pid_d * BLOCK_D + tl.arange(0, BLOCK_D)
    mask_dk = offs_d < C
    mask_dv = offs_d < CV
    arange_m = tl.arange(0, BLOCK_M)
    dk = tl.zeros((BLOCK_N, BLOCK_D), tl.float32)
    dv = tl.zeros((BLOCK_N, BLOCK_D), tl.float32)
    for start_m in range(0, V, BLOCK_M):
        offs_m = start_m + arange_m
        mask_m = offs_m < V
        # Transposed tiles (keys x queries), so that dV and dK come out of plain dots with no transposes.
        st = _channel_dot(tl.zeros((BLOCK_N, BLOCK_M), tl.float32), k_ptr, skc, skv, offs_n, mask_n,
                          q_ptr, sqc, sqv, offs_m, mask_m, C, BLOCK_C, PREC)
        lse = tl.load(lse_ptr + b * slb + offs_m * slv, mask=mask_m, other=0.0)
        pt = tl.math.exp2(st * scale_log2 - lse[None, :] * 1.4426950408889634)
        pt = tl.where(mask_m[None, :], pt, 0.0)
        do = tl.load(do_ptr + offs_m[:, None] * sdv + offs_d[None, :] * sdc,
                     mask=mask_m[:, None] & mask_dv[None, :], other=0.0)
        dv = tl.dot(pt.to(do.dtype), do, dv, input_precision=PREC)
        dpt = _channel_dot(tl.zeros((BLOCK_N, BLOCK_M), tl.float32), v_ptr, svc, svv, offs_n, mask_n,
                           do_ptr, sdc, sdv, offs_m, mask_m, CV, BLOCK_C, PREC)
        delta = tl.load(delta_ptr + b * V + offs_m, mask=mask_m, other=0.0)
        dst = pt * (dpt - delta[None, :])
        qd = tl.load(q_ptr + offs_m[:, None] * sqv + offs_d[None, :] * sqc,
                     mask=mask_m[:, None] & mask_dk[None, :], other=0.0)
        dk = tl.dot(dst.to(qd.dtype), qd, dk, input_precision=PREC)
    dk = dk * scale
    tl.store(dk_ptr + b * sdkb + offs_d[None, :] * sdkc + offs_n[:, None] * sdkv, dk.to(dk_ptr.dtype.element_ty),
             mask=mask_n[:, None] & mask_dk[None, :])
    tl.store(dv_ptr + b * sdvb + offs_d[None, :] * sdvc + offs_n[:, None] * sdvv, dv.to(dv_ptr.dtype.element_ty),
             mask=mask_n[:, None] & mask_dv[None, :])


@triton.autotune(configs=_DQ_CONFIGS, **_AUTOTUNE)
@triton.jit
def _bwd_dq_kernel(q_ptr, k_ptr, v_ptr, do_ptr, lse_ptr, delta_ptr, dq_ptr,
                   sqb, sqc, sqv, skb, skc, skv, svb, svc, svv, sdb, sdc, sdv, slb, slv,
                   sdqb, sdqc, sdqv,
                   V, scale, scale_log2, V_BUCKET,
                   C: tl.constexpr, CV: tl.constexpr, PREC: tl.constexpr,
                   BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_D: tl.constexpr):
    pid_d = tl.program_id(0)
    pid_m = tl.program_id(1)
    b = tl.program_id(2)
    q_ptr += b * sqb
    k_ptr += b * skb
    v_ptr += b * svb
    do_ptr += b * sdb
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    mask_m = offs_m < V
    offs_d = pid_d * BLOCK_D + tl.arange(0, BLOCK_D)
    mask_d = offs_d < C
    arange_n = tl.arange(0, BLOCK_N)
    lse2 = tl.load(lse_ptr + b * slb + offs_m * slv, mask=mask_m, other=0.0) * 1.4426950408889634
    delta = tl.load(delta_ptr + b * V + offs_m, mask=mask_m, other=0.0)
    dq = tl.zeros((BLOCK_M, BLOCK_D), tl.float32)
    for start_n in range(0, V, BLOCK_N):
        offs_n = start_n + arange_n
        mask_n = offs_n < V
        s = _channel_dot(tl.zeros((BLOCK_M, BLOCK_N), tl.float32), q_ptr, sqc, sqv, offs_m, mask_m,
                         k_ptr, skc, skv, offs_n, mask_n, C, BLOCK_C, PREC)
        p = tl.math.exp2(s * scale_log2 - lse2[:, None])
        p = tl.where(mask_n[None, :], p, 0.0)
        dp = _channel_dot(tl.zeros((BLOCK_M, BLOCK_N), tl.float32), do_ptr, sdc, sdv, offs_m, mask_m,
                          v_ptr, svc, svv, offs_n, mask_n, CV, BLOCK_C, PREC)
        ds = p * (dp - delta[:, None])
        kd = tl.load(k_ptr + offs_n[:, None] * skv + offs_d[None, :] * skc,
                     mask=mask_n[:, None] & mask_d[None, :], other=0.0)
        dq = tl.dot(ds.to(kd.dtype), kd, dq, input_precision=PREC)
    dq = dq * scale
    tl.store(dq_ptr + b * sdqb + offs_d[None, :] * sdqc + offs_m[:, None] * sdqv, dq.to(dq_ptr.dtype.element_ty),
             mask=mask_m[:, None] & mask_d[None, :])


_ALIGN = 16  # elements: Triton specialises integer arguments divisible by 16, and wide loads need aligned rows


def _aligned(x: torch.Tensor) -> torch.Tensor:
    """``x`` itself when its tiles can be read with wide (16-byte) loads: one of the channel/vertex strides is 1,
    the other strides are multiples of 16 elements and the base is 16-byte aligned. Otherwise a copy into a
    ``(B, C, round_up(V, 16))`` buffer, returned as its ``(B, C, V)`` view.

    Why copy: a contiguous ``(B, C, V)`` tensor with V % 16 != 0 (V = 6890, 3889, 27554) starts every channel row
    at an address Triton cannot prove aligned, so it cannot use wide, asynchronous tile loads (our reading; the SASS
    was not inspected). Measured on the H100, bf16, C = 256, V = 6890, B = 6, one config (128, 64, 256, 128): 83
    TFLOP/s on the raw inputs, 113 on aligned ones. The copy costs one read and write of the tensor and memory of
    its size; the padding columns are never read."""
    B, C, V = x.shape
    s0, s1, s2 = x.stride()
    inner = (s2 == 1 and s1 % _ALIGN == 0) or (s1 == 1 and s2 % _ALIGN == 0)
    if inner and (B == 1 or s0 % _ALIGN == 0) and x.data_ptr() % 16 == 0:
        return x
    buf = torch.empty((B, C, cdiv(V, _ALIGN) * _ALIGN), dtype=x.dtype, device=x.device)[:, :, :V]
    buf.copy_(x)
    return buf


def flash_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float):
    """``(out (B, Cv, V) in q.dtype, lse (B, V) float32)``; q, k (B, C, V), v (B, Cv, V), any strides."""
    B, C, V = q.shape
    Cv = v.shape[1]
    q, k, v = _aligned(q), _aligned(k), _aligned(v)
    out = torch.empty((B, Cv, V), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, V), dtype=torch.float32, device=q.device)

    def grid(meta):
        return (cdiv(Cv, meta["BLOCK_CV"]), cdiv(V, meta["BLOCK_M"]), B)

    _fwd_kernel[grid](q, k, v, out, lse, *q.stride(), *k.stride(), *v.stride(), *out.stride(), *lse.stride(),
                      V, scale * _LOG2E, _v_bucket(V), C=C, CV=Cv, PREC=precision(q.dtype))
    return out, lse


def flash_backward(grad_out: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                   out: torch.Tensor, lse: torch.Tensor, scale: float):
    """``(dq, dk, dv)`` in the dtypes of q, k, v, from the forward's ``out`` and ``lse``; any strides."""
    B, C, V = q.shape
    Cv = v.shape[1]
    q, k, v, grad_out = _aligned(q), _aligned(k), _aligned(v), _aligned(grad_out)
    delta = torch.empty((B, V), dtype=torch.float32, device=q.device)
    _bwd_delta_kernel[(cdiv(V, _DELTA_CONFIG["BLOCK_V"]), B)](
        out, grad_out, delta, *out.stride(), *grad_out.stride(), V, Cv, **_DELTA_CONFIG)
    dq = torch.empty((B, C, V), dtype=q.dtype, device=q.device)
    dk = torch.empty((B, C, V), dtype=k.dtype, device=q.device)
    dv = torch.empty((B, Cv, V), dtype=v.dtype, device=q.device)
    common = (*q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *lse.stride())
    meta = dict(C=C, CV=Cv, PREC=precision(q.dtype))
    tail = (V, scale, scale * _LOG2E, _v_bucket(V))

    def grid_kv(m):
        return (cdiv(max(C, Cv), m["BLOCK_D"]), cdiv(V, m["BLOCK_N"]), B)

    _bwd_dkdv_kernel[grid_kv](q, k, v, grad_out, lse, delta, dk, dv, *common, *dk.stride(), *dv.stride(),
                              *tail, **meta)

    def grid_q(m):
        return (cdiv(C, m["BLOCK_D"]), cdiv(V, m["BLOCK_M"]), B)

    _bwd_dq_kernel[grid_q](q, k, v, grad_out, lse, delta, dq, *common, *dq.stride(), *tail, **meta)
    return dq, dk, dv
