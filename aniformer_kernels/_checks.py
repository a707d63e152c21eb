"""Argument checks shared by every backend. Each error names the argument and what was expected."""

from __future__ import annotations

from typing import Optional, Sequence

import torch

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def check_tensor(name: str, t, ndim: int, layout: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {layout}, got {type(t).__name__}")
    if t.dim() != ndim:
        raise ValueError(f"{name} must have shape {layout} ({ndim} dims), got shape {tuple(t.shape)}")
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be a floating tensor (float16, bfloat16, float32, float64), got {t.dtype}")


def check_same(names: Sequence[str], tensors: Sequence[torch.Tensor], *, dtype: bool = True) -> None:
    first_name, first = names[0], tensors[0]
    for n, t in zip(names[1:], tensors[1:]):
        if t.device != first.device:
            raise ValueError(f"{n} is on {t.device} but {first_name} is on {first.device}")
        if dtype and t.dtype != first.dtype:
            raise TypeError(f"{n} has dtype {t.dtype} but {first_name} has dtype {first.dtype}")


def check_dim(name: str, t: torch.Tensor, dim: int, expected: int, what: str, layout: Optional[str] = None) -> None:
    if t.shape[dim] != expected:
        shape = f" (shape {tuple(t.shape)}{', expected ' + layout if layout else ''})"
        raise ValueError(f"{name}: {what} is {t.shape[dim]} but must be {expected}{shape}")


def check_attention_args(q, k, v) -> None:
    check_tensor("q", q, 3, "(B, C, V)")
    check_tensor("k", k, 3, "(B, C, V)")
    check_tensor("v", v, 3, "(B, Cv, V)")
    check_same(("q", "k", "v"), (q, k, v))
    check_dim("k", k, 0, q.shape[0], "batch size B", "(B, C, V) like q")
    check_dim("k", k, 1, q.shape[1], "channel count C", "(B, C, V) like q")
    check_dim("k", k, 2, q.shape[2], "vertex count V", "(B, C, V) like q")
    check_dim("v", v, 0, q.shape[0], "batch size B", "(B, Cv, V)")
    check_dim("v", v, 2, q.shape[2], "vertex count V", "(B, Cv, V)")
    for n, t in (("q", q), ("k", k), ("v", v)):
        if t.numel() == 0:
            raise ValueError(f"{n} is empty (shape {tuple(t.shape)}); B, C and V must all be at least 1")


def check_spadain_args(x, cond, weight_gamma, bias_gamma, weight_beta, bias_beta) -> None:
    check_tensor("x", x, 3, "(B, C, V)")
    check_tensor("cond", cond, 3, "(B, Cc, V)")
    if x.numel() == 0:
        raise ValueError(f"x is empty (shape {tuple(x.shape)}); B, C and V must all be at least 1")
    check_dim("cond", cond, 0, x.shape[0], "batch size B", "(B, Cc, V) with B and V of x")
    check_dim("cond", cond, 2, x.shape[2], "vertex count V", "(B, Cc, V) with B and V of x")
    C, Cc = x.shape[1], cond.shape[1]
    for n, w in (("weight_gamma", weight_gamma), ("weight_beta", weight_beta)):
        check_tensor(n, w, 2, "(C, Cc)")
    wshape = tuple(weight_gamma.shape)
    if wshape == tuple(weight_beta.shape) and wshape[0] == C and wshape[1] != Cc:
        # Both weights agree on the condition's width (3 for xyz): the odd one out is cond.
        raise ValueError(f"cond has {Cc} channels (shape {tuple(cond.shape)}) but weight_gamma and weight_beta "
                         f"{wshape} take {wshape[1]}: cond must be (B, {wshape[1]}, V)")
    for n, w in (("weight_gamma", weight_gamma), ("weight_beta", weight_beta)):
        if tuple(w.shape) != (C, Cc):
            raise ValueError(f"{n} must have shape (C, Cc) = ({C}, {Cc}) for x {tuple(x.shape)} and "
                             f"cond {tuple(cond.shape)}, got {tuple(w.shape)}")
    for n, b in (("bias_gamma", bias_gamma), ("bias_beta", bias_beta)):
        check_tensor(n, b, 1, "(C,)")
        if b.shape[0] != C:
            raise ValueError(f"{n} must have shape (C,) = ({C},), got {tuple(b.shape)}")
    check_same(("x", "cond", "weight_gamma", "bias_gamma", "weight_beta", "bias_beta"),
               (x, cond, weight_gamma, bias_gamma, weight_beta, bias_beta), dtype=False)


def check_pointwise_args(x, weight, bias, residual) -> None:
    """:func:`~aniformer_kernels.pointwise_conv`'s arguments: x (B, Cin, V), weight (Cout, Cin) or (Cout, Cin, 1),
    bias (Cout,) or None, residual (B, Cout, V) or None, all on x's device (dtypes may differ: autocast casts)."""
    check_tensor("x", x, 3, "(B, Cin, V)")
    if not isinstance(weight, torch.Tensor):
        raise TypeError(f"weight must be a torch.Tensor of shape (Cout, Cin), got {type(weight).__name__}")
    if weight.dim() not in (2, 3) or (weight.dim() == 3 and weight.shape[2] != 1):
        raise ValueError(f"weight must have shape (Cout, Cin) or (Cout, Cin, 1), got shape {tuple(weight.shape)}")
    check_tensor("weight", weight, weight.dim(), "(Cout, Cin)")
    check_dim("weight", weight, 1, x.shape[1], "input channel count Cin", "(Cout, Cin) with Cin of x")
    cout = weight.shape[0]
    named = [("x", x), ("weight", weight)]
    if bias is not None:
        check_tensor("bias", bias, 1, "(Cout,)")
        check_dim("bias", bias, 0, cout, "length", "(Cout,) with Cout of weight")
        named.append(("bias", bias))
    if residual is not None:
        check_tensor("residual", residual, 3, "(B, Cout, V)")
        if tuple(residual.shape) != (x.shape[0], cout, x.shape[2]):
            raise ValueError(f"residual must be (B, Cout, V) = {(x.shape[0], cout, x.shape[2])}, "
                             f"got {tuple(residual.shape)}")
        named.append(("residual", residual))
    check_same(*zip(*named), dtype=False)
