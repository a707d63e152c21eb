"""``optimize(model, example_inputs, precision="bf16", train=True)``: the whole fast path in user code.

It :func:`~aniformer_kernels.patch`\\ es the model, runs it under a precision policy and replays it from CUDA graphs:

* ``fp32``: float32, TF32 off in matmuls and cuDNN convolutions; ``tf32``: float32 with TF32 allowed in both;
  ``bf16``: float32 weights under ``torch.autocast(dtype=torch.bfloat16)`` (TF32 on for what stays float32). The
  flags hold while the graphs are captured (the kernels chosen then are what replays run) and around every eager
  call.
* ``train=True``: forward and backward are captured once for the example's shapes with
  ``torch.cuda.make_graphed_callables`` and replayed; the user's loss and optimizer stay outside. A graphed backward
  hands each parameter its gradient as a view of the graph's static buffer, and autograd keeps such a tensor as
  ``.grad`` when none is there yet, so the next replay would overwrite it (``zero_grad(set_to_none=False)`` would then
  double every later gradient): each parameter is hooked to store a copy when ``.grad`` is None (none is made when
  ``.grad`` exists, which autograd adds to in place). The optimizer must update the parameters in place (every
  ``torch.optim`` one does); new Parameter objects are not seen by the replays.
* ``train=False``: one graph per input shape, captured on first use, replayed under ``torch.no_grad``.

Where graphs cannot serve it runs the patched model eagerly under the same policy, and says why with a
``UserWarning`` (and ``.fallback``): CPU inputs, or, for training, inputs whose shapes, dtypes or devices differ from
the example's (the graphs replay fixed shapes). The returned module computes what ``model`` does; its parameters
are the model's own objects, so save ``model.state_dict()`` as before.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Dict, Optional, Sequence, Tuple

import torch
from torch import nn

from .patch import patch

PRECISIONS = ("bf16", "tf32", "fp32")


def check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")


@contextlib.contextmanager
def tf32_flags(precision: str):
    """TF32 on for ``bf16``/``tf32`` and off for ``fp32``, in matmuls and cuDNN convolutions; restored after.
    (PyTorch's own default is TF32 off in matmuls but on in cuDNN convolutions.)"""
    check_precision(precision)
    old_mm, old_conv = torch.get_float32_matmul_precision(), torch.backends.cudnn.allow_tf32
    torch.set_float32_matmul_precision("highest" if precision == "fp32" else "high")
    torch.backends.cudnn.allow_tf32 = precision != "fp32"
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(old_mm)
        torch.backends.cudnn.allow_tf32 = old_conv


def precision_autocast(precision: str, device_type: str):
    """bf16 autocast for ``bf16``, nothing otherwise; wrap forwards only. Autocast's weight-cast cache is off: a
    cache filled during a CUDA graph capture would hand the replays tensors freed when the capture ends."""
    check_precision(precision)
    if precision == "bf16":
        return torch.autocast(device_type, dtype=torch.bfloat16, cache_enabled=False)
    return contextlib.nullcontext()


@contextlib.contextmanager
def precision_policy(precision: str, device_type: str):
    """The flags and autocast of ``precision`` (module docstring) together, restored after."""
    with tf32_flags(precision), precision_autocast(precision, device_type):
        yield


class _PolicyForward(nn.Module):
    def __init__(self, model: nn.Module, precision: str, device_type: str):
        super().__init__()
        self.model, self.precision, self.device_type = model, precision, device_type

    def forward(self, *args):
        with precision_policy(self.precision, self.device_type):
            return self.model(*args)


def _key(args) -> Tuple:
    return tuple((tuple(a.shape), a.dtype, a.device) if isinstance(a, torch.Tensor) else ("value", a) for a in args)


def own_grads(model: nn.Module) -> None:
    """Hook every parameter of ``model`` so that a gradient arriving while ``.grad`` is None is stored as a copy,
    never as the incoming tensor (a graphed backward's static buffer; module docstring)."""
    for p in model.parameters():
        # the flag lives on the tensor: a model graphed twice is hooked once
        if p.requires_grad and not getattr(p, "_aniformer_owns_grad", False):
            # g is None for a parameter the forward never uses (the graphed backward still reports it)
            p.register_hook(lambda g, p=p: g.clone() if g is not None and p.grad is None else None)
            p._aniformer_owns_grad = True


class OptimizedModel(nn.Module):
    """What :func:`optimize` returns: call it as the model. ``fallback``: why it runs eagerly, or None."""

    def __init__(self, model: nn.Module, example: Sequence[torch.Tensor], precision: str, train: bool,
                 warmup: int):
        super().__init__()
        self.model, self.precision, self.train_graphs, self.warmup = model, precision, train, int(warmup)
        self.fallback: Optional[str] = None
        self._example_key = _key(example)
        self._graphed = None
        self._graphs: Dict[Tuple, tuple] = {}
        self._warned = set()
        device = next((a.device for a in example if isinstance(a, torch.Tensor)), torch.device("cpu"))
        self.device_type = device.type
        self._eager = _PolicyForward(model, precision, device.type)
        model.train(train)
        if device.type != "cuda":
            self.fallback = f"the example inputs are on {device}: CUDA graphs need CUDA tensors; running eagerly"
            warnings.warn(f"aniformer_kernels.optimize: {self.fallback}", stacklevel=3)
            return
        with torch.no_grad():
            self._eager(*example)                  # plans the patched model's layouts, eagerly
        if train:
            static = tuple(a.detach() if isinstance(a, torch.Tensor) else a for a in example)
            self._graphed = torch.cuda.make_graphed_callables(self._eager, static, num_warmup_iters=self.warmup,
                                                              allow_unused_input=True)
            own_grads(model)   # after the capture: a hook registered before it would be captured in the graph

    def state_dict(self, *args, **kwargs):
        """The model's own ``state_dict`` (its keys, not this wrapper's)."""
        return self.model.state_dict(*args, **kwargs)

    def load_state_dict(self, *args, **kwargs):
        return self.model.load_state_dict(*args, **kwargs)

    def _eagerly(self, why: str, args):
        if why not in self._warned:
            self._warned.add(why)
            warnings.warn(f"aniformer_kernels.optimize: {why}; running eagerly", stacklevel=3)
        return self._eager(*args)

    def forward(self, *args):
        if self.fallback is not None:
            return self._eager(*args)
        key = _key(args)
        if self.train_graphs:
            if key != self._example_key:
                return self._eagerly(f"inputs {key} differ from the example's {self._example_key} (the training "
                                     f"graphs replay fixed shapes)", args)
            return self._graphed(*args)
        if any(isinstance(a, torch.Tensor) and not a.is_cuda for a in args):
            return self._eagerly("inputs on the CPU", args)
        if key not in self._graphs:
            self._graphs[key] = self._capture(args)
        graph, static, out = self._graphs[key]
        for s, a in zip(static, args):
            if isinstance(s, torch.Tensor):
                s.copy_(a)
        graph.replay()
        return torch.utils._pytree.tree_map(lambda t: t.clone() if isinstance(t, torch.Tensor) else t, out)

    @torch.no_grad()
    def _capture(self, args):
        static = tuple(a.clone() if isinstance(a, torch.Tensor) else a for a in args)
        device = next(a.device for a in static if isinstance(a, torch.Tensor))
        side = torch.cuda.Stream(device=device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            for _ in range(max(1, self.warmup)):   # lazy builds, autotuning and allocator growth happen here
                self._eager(*static)
        torch.cuda.current_stream(device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = self._eager(*static)
        return graph, static, out


def optimize(model: nn.Module, example_inputs: Sequence[torch.Tensor], *, precision: str = "bf16",
             train: bool = True, backend: Optional[str] = None, warmup: int = 3) -> OptimizedModel:
    """``model`` patched (:func:`~aniformer_kernels.patch`, in place), under ``precision`` and replayed from CUDA
    graphs captured for ``example_inputs`` (the positional arguments of one call), as a module to call instead of
    ``model`` (module docstring). ``train``: capture forward and backward, for training with the user's own loss and
    optimizer (``model`` is put in train mode); ``False``: inference graphs (eval mode). Falls back to eager, with a
    warning saying why, where graphs cannot serve."""
    check_precision(precision)
    example = tuple(example_inputs) if isinstance(example_inputs, (tuple, list)) else (example_inputs,)
    patch(model, backend=backend)
    return OptimizedModel(model, example, precision, bool(train), warmup)
