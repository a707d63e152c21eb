"""Reference SPAdaIN (spatially-adaptive instance norm) in plain PyTorch: the CPU fallback and the oracle.

Math, for x (B, C, V) and cond (B, Cc, V) (Cc = 3: the target's xyz)::

    mean[b, c] = (1/V) sum_v x[b, c, v]
    var[b, c]  = (1/V) sum_v (x[b, c, v] - mean[b, c])^2          (biased, as InstanceNorm1d)
    rstd       = 1 / sqrt(var + eps)
    xhat       = (x - mean) * rstd
    gamma      = weight_gamma @ cond + bias_gamma[:, None]           (B, C, V), a 1x1 conv of cond
    beta       = weight_beta  @ cond + bias_beta[:, None]
    y          = xhat * gamma + beta,   then max(y, 0) if relu

V = 1 (or any constant row) has var = 0, so xhat = 0 and y = beta: defined, finite, and tested.

Backward (g = dL/dy, masked by y > 0 when relu)::

    dxhat = g * gamma
    dx    = rstd * (dxhat - mean_v(dxhat) - xhat * mean_v(dxhat * xhat))
    dweight_gamma = sum_b (g * xhat) @ cond^T,   dbias_gamma = sum_{b,v} g * xhat
    dweight_beta  = sum_b g @ cond^T,            dbias_beta  = sum_{b,v} g
    dcond = weight_gamma^T (g * xhat) + weight_beta^T g

Numerics: statistics are two-pass in float32 (float64 for float64 inputs), safe for large means; half inputs
are computed in float32 and the output is cast back.
"""

from __future__ import annotations

import torch

from .. import _dispatch
from .._ops import define_spadain_op, like_fake


def _ct(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _modulation(cond, wg, bg, wb, bb, ct):
    c = cond.to(ct)
    gamma = torch.einsum("ok,bkv->bov", wg.to(ct), c) + bg.to(ct)[None, :, None]
    beta = torch.einsum("ok,bkv->bov", wb.to(ct), c) + bb.to(ct)[None, :, None]
    return gamma, beta


def _fwd(x, cond, wg, bg, wb, bb, eps: float, relu: bool):
    ct = _ct(x.dtype)
    xc = x.to(ct)
    mean = xc.mean(dim=2)
    var = (xc - mean[..., None]).pow(2).mean(dim=2)
    rstd = torch.rsqrt(var + eps)
    gamma, beta = _modulation(cond, wg, bg, wb, bb, ct)
    y = (xc - mean[..., None]) * rstd[..., None] * gamma + beta
    if relu:
        y = torch.relu(y)
    # mean/rstd: float32, or float64 for float64 inputs (_ops.stat_dtype)
    return like_fake(y.to(x.dtype), x), mean, rstd


def _bwd(grad_y, x, cond, wg, bg, wb, bb, mean, rstd, relu: bool, need_cond_grad: bool):
    ct = _ct(x.dtype)
    xc, g = x.to(ct), grad_y.to(ct)
    mean, rstd = mean.to(ct)[..., None], rstd.to(ct)[..., None]
    xhat = (xc - mean) * rstd
    gamma, beta = _modulation(cond, wg, bg, wb, bb, ct)
    if relu:
        g = g * (xhat * gamma + beta > 0)
    dxhat = g * gamma
    dx = rstd * (dxhat - dxhat.mean(dim=2, keepdim=True) - xhat * (dxhat * xhat).mean(dim=2, keepdim=True))
    gx = g * xhat
    c = cond.to(ct)
    dwg = torch.einsum("bov,bkv->ok", gx, c)
    dwb = torch.einsum("bov,bkv->ok", g, c)
    dbg = gx.sum(dim=(0, 2))
    dbb = g.sum(dim=(0, 2))
    if need_cond_grad:
        dcond = (torch.einsum("ok,bov->bkv", wg.to(ct), gx) + torch.einsum("ok,bov->bkv", wb.to(ct), g))
        dcond = like_fake(dcond.to(cond.dtype), cond)
    else:
        dcond = cond.new_empty((0,))
    # Outputs take the strides the fake impls promise (empty_like of each input), as torch.compile checks.
    return (like_fake(dx.to(x.dtype), x), dcond, like_fake(dwg.to(wg.dtype), wg), like_fake(dbg.to(bg.dtype), bg),
            like_fake(dwb.to(wb.dtype), wb), like_fake(dbb.to(bb.dtype), bb))


spadain_reference = define_spadain_op("reference", _fwd, _bwd)

_dispatch.register("spadain", "reference", spadain_reference, priority=0)
