"""Fast inference: the precision policy and CUDA-graph replay of a model at fixed shapes.

Precision policy (``Precision(name)``; the same three names everywhere: the Python API, ``aniformer animate
--precision``, ``python -m bench --dtype``):

* ``fp32``: float32 tensors, TF32 off in matmuls and cuDNN convolutions (true float32; the attention kernels read
  ``torch.backends.cuda.matmul.allow_tf32`` and follow it).
* ``tf32``: float32 tensors, TF32 tensor cores allowed in matmuls and convolutions (10-bit mantissa products,
  float32 accumulation).
* ``bf16``: float32 weights under ``torch.autocast(dtype=bfloat16)``: the 1x1 convs run in bf16 and hand bf16
  activations to the attention and SPAdaIN ops, which keep their statistics in float32.

The end-to-end output error of each policy against the float64 reference is the ``err`` column of
``python -m bench model``; ``tests/test_inference.py`` bounds it on random weights on the CPU.

CUDA graphs (``GraphedModel``): eager AniFormer launches a few hundred kernels per call, which at V = 6,890 costs
a visible share of a ~1 ms forward. ``GraphedModel`` captures one forward per input shape (after a warm-up on a side
stream that also triggers every lazy build and autotune) into a ``torch.cuda.CUDAGraph`` and replays it; inputs are
copied into the graph's static buffers, so callers pass ordinary tensors. The model's weights must not be replaced
(in-place updates are seen by the replay; new Parameter objects are not).

Training with CUDA graphs (``graphed_for_training``): the same launch gaps cost the backward too (about 1.8 ms of
idle GPU in an 11.8 ms attention backward on an H100). ``graphed_for_training`` wraps
``torch.cuda.make_graphed_callables`` around the model under a precision policy: forward and backward are captured
once for one input shape and replayed; the loss and the optimizer step stay outside (Adam updates the parameters in
place, which the replays see). ``make_graphed_callables`` hands each parameter's gradient back as a view of the
graph's static buffer, and autograd keeps such a tensor as ``.grad`` when none is there yet, so the next replay
would overwrite it: ``zero_grad(set_to_none=False)`` then doubles every gradient of the second step, and two
backwards before a step give twice the second one.
``graphed_for_training`` therefore hooks each parameter to copy its gradient when ``.grad`` is None (one copy of
the parameters per step under ``set_to_none=True``; none where ``.grad`` exists, which is added to in place).
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Tuple

import torch

# The precision policy's flags and autocast, and the gradient-copy hooks a graphed backward needs, are the library's.
from aniformer_kernels.graphs import PRECISIONS, own_grads, precision_autocast, precision_policy, tf32_flags


@dataclasses.dataclass(frozen=True)
class Precision:
    """A precision policy: ``bf16``, ``tf32`` or ``fp32`` (module docstring)."""

    name: str

    def __post_init__(self):
        if self.name not in PRECISIONS:
            raise ValueError(f"precision {self.name!r} is not one of {PRECISIONS}")

    @property
    def dtype(self) -> torch.dtype:
        """The dtype the ops see (and op-level inputs have)."""
        return torch.bfloat16 if self.name == "bf16" else torch.float32

    def autocast(self, device_type: str):
        """bf16 autocast for ``bf16``, nothing otherwise. Wrap forwards only (the backward runs outside it); the
        cast-weight cache is off (a cache filled during a CUDA graph capture would hand the replay freed tensors)."""
        return precision_autocast(self.name, device_type)

    def flags(self):
        """TF32 on for ``bf16``/``tf32`` and off for ``fp32``, in matmuls and cuDNN convolutions; restored after."""
        return tf32_flags(self.name)

    def apply(self, device_type: str):
        """``flags()`` and ``autocast()`` together: wrap an inference call or a training forward."""
        return precision_policy(self.name, device_type)


def as_precision(p) -> Precision:
    return p if isinstance(p, Precision) else Precision(str(p))


class PolicyForward(torch.nn.Module):
    """``model(driving, target)`` under a precision policy (on the inputs' device type), as one module: what the
    CUDA-graph paths capture and what ``animate`` runs."""

    def __init__(self, model: torch.nn.Module, precision="fp32"):
        super().__init__()
        self.model, self.precision = model, as_precision(precision)

    def forward(self, driving, target):
        with self.precision.apply(driving.device.type):
            return self.model(driving, target)


def capture_graph(run, args, warmup: int = 2):
    """``(graph, out)``: ``run(*args)`` captured in a CUDA graph after ``warmup`` (at least one) eager calls on a
    side stream, where lazy builds, autotuning and allocator growth happen, as ``torch.cuda.graph`` requires.
    Replaying the graph recomputes ``out`` in place from the same ``args`` tensors."""
    device = next(a.device for a in args if isinstance(a, torch.Tensor))
    side = torch.cuda.Stream(device=device)
    side.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(side):
        for _ in range(max(1, warmup)):
            run(*args)
    torch.cuda.current_stream(device).wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = run(*args)
    return graph, out


class GraphedModel:
    """``model(driving, target)`` replayed from one CUDA graph per input shape (module docstring).

    ``GraphedModel(model, precision="fp32", warmup=2)``; calling it returns a tensor owned by the graph, valid until
    the next call with the same shape (``clone()`` it to keep it). No autograd: inference only.
    """

    def __init__(self, model: torch.nn.Module, precision="fp32", warmup: int = 2):
        if not torch.cuda.is_available():
            raise RuntimeError("GraphedModel needs a CUDA device (CUDA graphs); run the model directly on the CPU")
        self._run, self.warmup = PolicyForward(model, precision), int(warmup)
        self._graphs: Dict[Tuple, Tuple[torch.cuda.CUDAGraph, Tuple[torch.Tensor, ...], torch.Tensor]] = {}

    def _capture(self, driving: torch.Tensor, target: torch.Tensor):
        static = (driving.clone(), target.clone())
        graph, out = capture_graph(self._run, static, self.warmup)
        return graph, static, out

    @torch.no_grad()
    def __call__(self, driving: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if not (driving.is_cuda and target.is_cuda):
            raise ValueError(f"GraphedModel takes CUDA tensors, got driving on {driving.device} and target on "
                             f"{target.device}")
        key = (tuple(driving.shape), tuple(target.shape), driving.dtype, target.dtype, driving.device)
        if key not in self._graphs:
            self._graphs[key] = self._capture(driving, target)
        graph, (d, t), out = self._graphs[key]
        d.copy_(driving)
        t.copy_(target)
        graph.replay()
        return out


def graphed_for_training(model: torch.nn.Module, driving: torch.Tensor, target: torch.Tensor,
                         precision="fp32", warmup: int = 3) -> torch.nn.Module:
    """A module computing ``model(driving, target)`` under ``precision`` whose forward and backward replay CUDA
    graphs captured for these input shapes (module docstring). Call it with tensors of the same shapes, dtypes and
    devices as ``driving`` and ``target``; it returns a tensor with autograd history. The model must be in train
    mode and its parameters must stay the same objects."""
    if not (driving.is_cuda and target.is_cuda):
        raise ValueError(f"graphed_for_training takes CUDA tensors, got driving on {driving.device} and target on "
                         f"{target.device}")
    graphed = torch.cuda.make_graphed_callables(PolicyForward(model, precision),
                                                (driving.detach(), target.detach()), num_warmup_iters=int(warmup))
    own_grads(model)   # after the capture: a hook registered before it would be captured (and run) in the graph
    return graphed


