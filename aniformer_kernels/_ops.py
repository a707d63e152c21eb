"""Defines each backend's ops as ``torch.library`` custom ops, with fake (meta) implementations and autograd.

Every backend supplies plain-torch launchers with the signatures below; this module wraps them into ops named
``aniformer_kernels::<op>_<backend>`` and ``aniformer_kernels::<op>_<backend>_backward`` so that the shape
logic, the saved tensors and the gradient plumbing are written once, not once per backend.

vertex attention
    forward  ``(q (B,C,V), k (B,C,V), v (B,Cv,V), scale) -> (out (B,Cv,V) in q.dtype, lse (B,V) float32)``
    (statistics are float64 for float64 inputs, so the float64 oracle's backward is exact; float32 otherwise)
    backward ``(grad_out, q, k, v, out, lse, scale) -> (dq, dk, dv)``
    ``lse[b, i] = log Σ_j exp(scale · q[b,:,i]·k[b,:,j])`` is the only statistic the backward needs: it recomputes
    the scores from q and k, so nothing of size V×V is ever saved.

SPAdaIN
    forward  ``(x (B,C,V), cond (B,Cc,V), wg (C,Cc), bg (C,), wb (C,Cc), bb (C,), eps, relu)
              -> (y (B,C,V) in x.dtype, mean (B,C) float32, rstd (B,C) float32)``
    backward ``(grad_y, x, cond, wg, bg, wb, bb, mean, rstd, relu, need_cond_grad) -> (dx, dcond, dwg, dbg, dwb, dbb)``
    ``dcond`` is an empty tensor when ``need_cond_grad`` is false. Only x, cond, the parameters and the two (B, C)
    statistics are saved: γ, β, the normalised x and the ReLU mask are recomputed in the backward.
    ``spadain_dual``: the same with two parameter sets (wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2) on one
    normalisation of x: ``-> (y1, y2, mean, rstd)``; backward ``(grad_y1, grad_y2, x, cond, 8 params, mean, rstd,
    relu, need_cond_grad) -> (dx, dcond, 8 parameter gradients)``.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import torch

_NS = "aniformer_kernels"


def stat_dtype(dtype: torch.dtype) -> torch.dtype:
    """dtype of the saved softmax / normalisation statistics: float64 for float64 inputs, else float32."""
    return torch.float64 if dtype == torch.float64 else torch.float32
_DEFINED: Dict[str, object] = {}
_EAGER: Dict[object, type] = {}  # forward op -> the autograd.Function that runs it in plain eager calls


def call(op, *args):
    """``op(*args)`` for a forward op defined here. A plain eager call (real tensors, no torch.compile tracing, no
    functorch transform or dispatch mode active) runs the same launchers, setup and backward through an
    ``autograd.Function`` instead of the dispatcher: the custom op's Python machinery (argument binding, the
    autograd wrapper, redispatch) measured ~100 us per forward on a CPU host, several times the launchers' own
    cost at small shapes. Everything else (compile, export, fake tensors, vmap) goes through the op itself."""
    fn = _EAGER.get(op)
    if fn is not None and _plain_eager(args):
        return fn.apply(*args)
    return op(*args)


def _plain_eager(args) -> bool:
    if (torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active()
            or torch._C._len_torch_dispatch_stack() > 0):
        return False
    return all(type(a) in (torch.Tensor, torch.nn.Parameter) for a in args if isinstance(a, torch.Tensor))


def _eager_function(name: str, forward: Callable, setup_context: Callable, backward: Callable, n_stats: int):
    """The autograd.Function behind :func:`call`: ``forward`` (the op's implementation), then the op's own
    ``setup_context`` and ``backward``, so both paths save and differentiate identically. The last ``n_stats``
    outputs (statistics) are not differentiable; missing output gradients arrive as zeros, as for the op."""

    def fwd(ctx, *inputs):
        outputs = forward(*inputs)
        setup_context(ctx, inputs, outputs)
        ctx.mark_non_differentiable(*outputs[len(outputs) - n_stats:])
        return outputs

    return type(f"{name}_eager", (torch.autograd.Function,),
                {"forward": staticmethod(fwd), "backward": staticmethod(backward)})


def attention_out_like(q: torch.Tensor, cv: int) -> torch.Tensor:
    """An empty ``(B, cv, V)`` output in the layout of q: channels-last (memory ``(B, V, cv)``) when q's channel
    stride is the smaller one (a channels-last activation, see :func:`aniformer_kernels.is_channels_last`),
    contiguous otherwise. The fake impl returns it, so it is the layout every backend's output has."""
    B, C, V = q.shape
    if C > 1 and V > 1 and q.stride(1) < q.stride(2):
        return q.new_empty((B, V, cv)).transpose(1, 2)
    return q.new_empty((B, cv, V))


def define_attention_op(backend: str, fwd: Callable, bwd: Callable, copy: Optional[Callable] = None):
    """Register the forward/backward launchers of one backend; returns the forward op. The launchers may return
    outputs in any layout; they are given the fake impl's (out like :func:`attention_out_like`, dq, dk, dv like
    ``empty_like`` of q, k, v) here, a copy only where a launcher wrote another layout, made by ``copy`` (see
    :func:`like_fake`)."""
    name = f"vertex_attention_{backend}"

    def forward(q, k, v, scale):
        out, lse = fwd(q, k, v, scale)
        return like_fake(out, attention_out_like(q, v.shape[1]), copy), lse

    def backward_launch(grad_out, q, k, v, out, lse, scale):
        return tuple(like_fake(g, t, copy) for g, t in zip(bwd(grad_out, q, k, v, out, lse, scale), (q, k, v)))

    fwd_op = torch.library.custom_op(
        f"{_NS}::{name}", forward, mutates_args=(),
        schema="(Tensor q, Tensor k, Tensor v, float scale) -> (Tensor, Tensor)")
    bwd_op = torch.library.custom_op(
        f"{_NS}::{name}_backward", backward_launch, mutates_args=(),
        schema="(Tensor grad_out, Tensor q, Tensor k, Tensor v, Tensor out, Tensor lse, float scale)"
               " -> (Tensor, Tensor, Tensor)")

    @fwd_op.register_fake
    def _(q, k, v, scale):
        B, _, V = q.shape
        return attention_out_like(q, v.shape[1]), q.new_empty((B, V), dtype=stat_dtype(q.dtype))

    @bwd_op.register_fake
    def _(grad_out, q, k, v, out, lse, scale):
        return torch.empty_like(q), torch.empty_like(k), torch.empty_like(v)

    def setup_context(ctx, inputs, output):
        q, k, v, scale = inputs
        out, lse = output
        ctx.save_for_backward(q, k, v, out, lse)
        ctx.scale = scale

    def backward(ctx, grad_out, grad_lse):
        q, k, v, out, lse = ctx.saved_tensors
        # lse is an auxiliary output: nothing in the public API returns it, so its gradient is always zero.
        # Every backend reads the incoming gradient through its strides (or copies it itself): no copy here, which
        # would transpose a channels-last gradient for nothing.
        dq, dk, dv = bwd_op(grad_out, q, k, v, out, lse, ctx.scale)
        return dq, dk, dv, None

    fwd_op.register_autograd(backward, setup_context=setup_context)
    _DEFINED[name] = fwd_op
    _EAGER[fwd_op] = _eager_function(name, forward, setup_context, backward, n_stats=1)
    return fwd_op


def _param_names(sets: int):
    if sets == 1:
        return ["weight_gamma", "bias_gamma", "weight_beta", "bias_beta"]
    return [f"{n}{i}" for i in range(1, sets + 1) for n in ("weight_gamma", "bias_gamma", "weight_beta", "bias_beta")]


def define_spadain_op(backend: str, fwd: Callable, bwd: Callable, sets: int = 1):
    """Register the forward/backward launchers of one backend; returns the forward op. ``sets`` parameter sets
    modulate one normalisation of x (``sets=2``: the op ``spadain_dual``, two outputs); the schema, fakes and
    autograd are generated for that count."""
    name = f"spadain_{backend}" if sets == 1 else f"spadain_dual_{backend}"
    params = _param_names(sets)
    n_p = len(params)
    ps = ", ".join(f"Tensor {p}" for p in params)
    grads_in = ", ".join(["Tensor grad_y"] if sets == 1 else [f"Tensor grad_y{i}" for i in range(1, sets + 1)])
    fwd_op = torch.library.custom_op(
        f"{_NS}::{name}", fwd, mutates_args=(),
        schema=f"(Tensor x, Tensor cond, {ps}, float eps, bool relu) -> ({', '.join(['Tensor'] * (sets + 2))})")
    bwd_op = torch.library.custom_op(
        f"{_NS}::{name}_backward", bwd, mutates_args=(),
        schema=f"({grads_in}, Tensor x, Tensor cond, {ps}, Tensor mean, Tensor rstd, bool relu, "
               f"bool need_cond_grad) -> ({', '.join(['Tensor'] * (n_p + 2))})")

    @fwd_op.register_fake
    def _(x, cond, *rest):
        B, C, _ = x.shape
        stat = x.new_empty((B, C), dtype=stat_dtype(x.dtype))
        return (*(torch.empty_like(x) for _ in range(sets)), stat, stat.clone())

    @bwd_op.register_fake
    def _(*args):
        x, cond, p = args[sets], args[sets + 1], args[sets + 2: sets + 2 + n_p]
        need_cond_grad = args[-1]
        dcond = torch.empty_like(cond) if need_cond_grad else cond.new_empty((0,))
        return (torch.empty_like(x), dcond, *(torch.empty_like(t) for t in p))

    def setup_context(ctx, inputs, output):
        x, cond, *p = inputs[: 2 + n_p]
        ctx.relu = inputs[-1]
        mean, rstd = output[sets:]
        ctx.save_for_backward(x, cond, *p, mean, rstd)

    def backward(ctx, *grads):
        x, cond, *p, mean, rstd = ctx.saved_tensors
        need_cond = ctx.needs_input_grad[1]
        # An output the loss does not use has no gradient: it contributes zeros. Every backend reads the gradients
        # through their strides (or copies them itself).
        gy = [g if g is not None else torch.zeros_like(x) for g in grads[:sets]]
        dx, dcond, *dp = bwd_op(*gy, x, cond, *p, mean, rstd, ctx.relu, need_cond)
        return (dx, dcond if need_cond else None, *dp, None, None)

    fwd_op.register_autograd(backward, setup_context=setup_context)
    _DEFINED[name] = fwd_op
    _EAGER[fwd_op] = _eager_function(name, fwd, setup_context, backward, n_stats=2)
    return fwd_op


def param_grads(sums: torch.Tensor, params) -> list:
    """The four parameter gradients ``(dwg, dbg, dwb, dbb)`` of one SPAdaIN set from its partials summed over the
    batch, a ``(C, 2 Cc + 2)`` float32 tensor (columns dwg | dwb | dbg | dbb, the kernels' order), each cast to
    its parameter's dtype as a separate copy (custom-op outputs may not alias one another)."""
    wg, bg, wb, bb = params
    cc = wg.shape[1]
    cols = (sums[:, :cc], sums[:, 2 * cc], sums[:, cc:2 * cc], sums[:, 2 * cc + 1])
    return [like_fake(c.to(p.dtype, memory_format=torch.contiguous_format, copy=True), p)
            for c, p in zip(cols, (wg, bg, wb, bb))]


def like_fake(t: torch.Tensor, ref: torch.Tensor, copy: Optional[Callable] = None) -> torch.Tensor:
    """``t`` with the strides of ``torch.empty_like(ref)``, which the fake impls above return (for a dense ``ref``,
    such as :func:`attention_out_like`'s, those are ref's own); torch.compile checks that real outputs match them.
    Backends whose kernels write contiguous outputs pass them through this (a copy only when the layouts differ,
    e.g. a channels-last ``ref``), by ``copy(dst, src)`` (returning dst; default ``dst.copy_(src)``)."""
    strides = torch.empty_like(ref, device="meta").stride()
    if t.stride() == strides:
        return t
    dst = torch.empty_strided(t.shape, strides, dtype=t.dtype, device=t.device)
    return dst.copy_(t) if copy is None else copy(dst, t)
