"""Reference vertex attention in plain PyTorch: the CPU fallback and the correctness oracle.

Math (channels-first, one head, no 1/sqrt(d) unless ``scale`` says so)::

    S[b, i, j]   = scale * sum_c q[b, c, i] * k[b, c, j]
    lse[b, i]    = log sum_j exp(S[b, i, j])
    out[b, :, i] = sum_j exp(S[b, i, j] - lse[b, i]) * v[b, :, j]

Memory: queries are processed in chunks so that one chunk's score block (B x chunk x V, float32) stays under
``WORKSPACE_BYTES`` (or ``ANIFORMER_KERNELS_WORKSPACE_MIB``); nothing of size V x V is kept, so V = 27,554 runs
on a CPU in a few GiB. The backward recomputes each chunk's probabilities from ``lse``::

    P = exp(S - lse);  dV += dO P;  dP = dO^T V;  D_i = sum_c dO[c,i] O[c,i];  dS = P (dP - D);
    dQ = scale * K dS^T;  dK += scale * Q dS

Numerics: float16/bfloat16 inputs are computed in float32 and the output is cast back; float32 and float64
are computed in their own precision (float32 matmuls follow ``torch.backends.cuda.matmul.allow_tf32`` on GPUs).
"""

from __future__ import annotations

import torch

from .. import _dispatch, config
from .._ops import define_attention_op, stat_dtype

#: Default bound on the float32 score block of one query chunk (all batches together); the environment's
#: ``ANIFORMER_KERNELS_WORKSPACE_MIB`` replaces it.
WORKSPACE_BYTES = 64 * 2**20


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _chunk(B: int, V: int) -> int:
    return max(1, min(V, config.workspace_bytes(WORKSPACE_BYTES) // (4 * B * V)))


def _fwd(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float):
    B, _, V = q.shape
    ct = _compute_dtype(q.dtype)
    qc, kc, vc = q.to(ct), k.to(ct), v.to(ct)
    out = torch.empty((B, v.shape[1], V), dtype=ct, device=q.device)
    lse = torch.empty((B, V), dtype=stat_dtype(q.dtype), device=q.device)
    step = _chunk(B, V)
    for i0 in range(0, V, step):
        i1 = min(V, i0 + step)
        s = torch.bmm(qc[:, :, i0:i1].transpose(1, 2), kc) * scale          # (B, n, V)
        m = s.amax(dim=-1, keepdim=True)
        # A row whose max is -inf or nan stays nan: never silently replaced.
        p = torch.exp(s - m)
        denom = p.sum(dim=-1, keepdim=True)
        out[:, :, i0:i1] = torch.bmm(vc, (p / denom).transpose(1, 2))       # (B, Cv, n)
        lse[:, i0:i1] = (m + torch.log(denom)).squeeze(-1)
    return out.to(q.dtype), lse


def _bwd(grad_out, q, k, v, out, lse, scale: float):
    B, _, V = q.shape
    ct = _compute_dtype(q.dtype)
    qc, kc, vc, do, oc = (t.to(ct) for t in (q, k, v, grad_out, out))
    dq = torch.empty_like(qc)
    dk = torch.zeros_like(kc)
    dv = torch.zeros_like(vc)
    delta = (do * oc).sum(dim=1)                                             # (B, V)
    step = _chunk(B, V)
    for i0 in range(0, V, step):
        i1 = min(V, i0 + step)
        qi, doi = qc[:, :, i0:i1], do[:, :, i0:i1]
        s = torch.bmm(qi.transpose(1, 2), kc) * scale                        # (B, n, V)
        p = torch.exp(s - lse[:, i0:i1, None].to(ct))
        dv += torch.bmm(doi, p)                                              # (B, Cv, V)
        dp = torch.bmm(doi.transpose(1, 2), vc)                              # (B, n, V)
        ds = p * (dp - delta[:, i0:i1, None])
        dq[:, :, i0:i1] = torch.bmm(kc, ds.transpose(1, 2)) * scale          # (B, C, n)
        dk += torch.bmm(qi, ds) * scale                                      # (B, C, V)
    return dq.to(q.dtype), dk.to(k.dtype), dv.to(v.dtype)


vertex_attention_reference = define_attention_op("reference", _fwd, _bwd)

_dispatch.register("vertex_attention", "reference", vertex_attention_reference, priority=0)
