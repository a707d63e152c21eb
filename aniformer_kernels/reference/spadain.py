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

``spadain_dual`` applies two parameter sets to one normalisation of x (the residual block's spadain1 and
spadain_res): outputs y1, y2; in the backward the two dxhat terms add before the one dx formula, and dcond sums.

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


def _stats(xc, eps):
    mean = xc.mean(dim=2)
    var = (xc - mean[..., None]).pow(2).mean(dim=2)
    return mean, torch.rsqrt(var + eps)


def _fwd_sets(x, cond, sets, eps: float, relu: bool):
    """y for each parameter set (wg, bg, wb, bb) of ``sets``, all from one normalisation of x."""
    ct = _ct(x.dtype)
    xc = x.to(ct)
    mean, rstd = _stats(xc, eps)
    xhat = (xc - mean[..., None]) * rstd[..., None]
    ys = []
    for wg, bg, wb, bb in sets:
        gamma, beta = _modulation(cond, wg, bg, wb, bb, ct)
        y = xhat * gamma + beta
        ys.append(like_fake((torch.relu(y) if relu else y).to(x.dtype), x))
    # mean/rstd: float32, or float64 for float64 inputs (_ops.stat_dtype)
    return (*ys, mean, rstd)


def _bwd_sets(grads, x, cond, sets, mean, rstd, relu: bool, need_cond_grad: bool):
    """dx, dcond and the four parameter gradients of each set; the sets' dxhat add up before the one dx formula."""
    ct = _ct(x.dtype)
    xc, c = x.to(ct), cond.to(ct)
    mean, rstd = mean.to(ct)[..., None], rstd.to(ct)[..., None]
    xhat = (xc - mean) * rstd
    dxhat = torch.zeros_like(xhat)
    dcond = torch.zeros_like(c) if need_cond_grad else None
    param_grads = []
    for grad_y, (wg, bg, wb, bb) in zip(grads, sets):
        gamma, beta = _modulation(cond, wg, bg, wb, bb, ct)
        g = grad_y.to(ct)
        if relu:
            g = g * (xhat * gamma + beta > 0)
        dxhat += g * gamma
        gx = g * xhat
        param_grads += [like_fake(torch.einsum("bov,bkv->ok", gx, c).to(wg.dtype), wg),
                        like_fake(gx.sum(dim=(0, 2)).to(bg.dtype), bg),
                        like_fake(torch.einsum("bov,bkv->ok", g, c).to(wb.dtype), wb),
                        like_fake(g.sum(dim=(0, 2)).to(bb.dtype), bb)]
        if need_cond_grad:
            dcond += torch.einsum("ok,bov->bkv", wg.to(ct), gx) + torch.einsum("ok,bov->bkv", wb.to(ct), g)
    dx = rstd * (dxhat - dxhat.mean(dim=2, keepdim=True) - xhat * (dxhat * xhat).mean(dim=2, keepdim=True))
    dcond = like_fake(dcond.to(cond.dtype), cond) if need_cond_grad else cond.new_empty((0,))
    # Outputs take the strides the fake impls promise (empty_like of each input), as torch.compile checks.
    return (like_fake(dx.to(x.dtype), x), dcond, *param_grads)


def _fwd(x, cond, wg, bg, wb, bb, eps: float, relu: bool):
    return _fwd_sets(x, cond, [(wg, bg, wb, bb)], eps, relu)


def _bwd(grad_y, x, cond, wg, bg, wb, bb, mean, rstd, relu: bool, need_cond_grad: bool):
    return _bwd_sets([grad_y], x, cond, [(wg, bg, wb, bb)], mean, rstd, relu, need_cond_grad)


def _fwd_dual(x, cond, wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2, eps: float, relu: bool):
    return _fwd_sets(x, cond, [(wg1, bg1, wb1, bb1), (wg2, bg2, wb2, bb2)], eps, relu)


def _bwd_dual(grad_y1, grad_y2, x, cond, wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2, mean, rstd, relu: bool,
              need_cond_grad: bool):
    return _bwd_sets([grad_y1, grad_y2], x, cond, [(wg1, bg1, wb1, bb1), (wg2, bg2, wb2, bb2)], mean, rstd, relu,
                     need_cond_grad)


spadain_reference = define_spadain_op("reference", _fwd, _bwd)
spadain_dual_reference = define_spadain_op("reference", _fwd_dual, _bwd_dual, sets=2)

_dispatch.register("spadain", "reference", spadain_reference, priority=0)
_dispatch.register("spadain_dual", "reference", spadain_dual_reference, priority=0)
