"""Plain PyTorch comparators with the structure of the public AniFormer code (mikecheninoulu/AniFormer).

These are what a user runs today without this library; the suite times them in the same process as ours.
Nothing here imports ``aniformer_kernels``.

* :func:`plain_attention` -- the SAGAN-style block of the public code, channels-first
  (:func:`aniformer.public_structure.plain_attention`)::

      energy = q^T k            (B, V, V)   bmm
      P      = softmax(energy)  over keys, no 1/sqrt(C)
      out    = v P^T            (B, Cv, V)  bmm

  It materialises two V x V matrices per call (energy and P), which is why it runs out of memory at V = 27,554.
* :func:`sdpa_attention` -- the same math through ``torch.nn.functional.scaled_dot_product_attention`` with
  ``scale=1.0``, optionally pinned to one SDPA backend (flash, efficient, cudnn, math); the model-level
  ``plain-sdpa`` rows set it as the ``attention`` hook of every block of the plain model.
* :func:`plain_spadain` -- eager SPAdaIN: ``instance_norm(x) * conv1x1(cond) + conv1x1(cond)``, then ReLU.

The model-level comparator is :class:`aniformer.public_structure.Transformer3D`, the one plain-PyTorch definition of
the public structure (the README's ``patch()`` example and the tests run it too); ``bench/cases.py`` builds it.
"""

from __future__ import annotations

import contextlib
from typing import Optional

import torch
import torch.nn.functional as F

from aniformer.public_structure import plain_attention

__all__ = ["SDPA_BACKENDS", "plain_attention", "plain_spadain", "sdpa_attention"]

#: SDPA backends by the names used in the benchmark records.
SDPA_BACKENDS = ("flash", "efficient", "cudnn", "math")


def _sdpa_backend(name: str):
    from torch.nn.attention import SDPBackend
    return {"flash": SDPBackend.FLASH_ATTENTION, "efficient": SDPBackend.EFFICIENT_ATTENTION,
            "cudnn": SDPBackend.CUDNN_ATTENTION, "math": SDPBackend.MATH}[name]


def sdpa_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, backend: Optional[str] = None
                   ) -> torch.Tensor:
    """The same attention through SDPA (one head, ``scale=1.0``), channels-first in and out.

    ``backend`` pins one SDPA backend (one of :data:`SDPA_BACKENDS`); ``None`` lets PyTorch choose. The
    ``(B, C, V) -> (B, 1, V, C)`` transposes are copied to contiguous memory here, as a channels-first user must:
    the fused backends take only a unit-stride head dimension, and a pinned one refuses a transposed view instead
    of copying it (on an H100 the mem-efficient backend reports "No available kernel" for a transposed view at
    every shape, and runs at C = 1,024 from contiguous inputs). A backend that refuses
    the shape or dtype raises ``RuntimeError`` (PyTorch's "No available kernel").
    """
    ctx = contextlib.nullcontext()
    if backend is not None:
        from torch.nn.attention import sdpa_kernel
        ctx = sdpa_kernel([_sdpa_backend(backend)])
    with ctx:
        out = F.scaled_dot_product_attention(*(t.transpose(1, 2)[:, None].contiguous() for t in (q, k, v)),
                                             scale=1.0)
    return out[:, 0].transpose(1, 2)


def plain_spadain(x: torch.Tensor, cond: torch.Tensor, weight_gamma: torch.Tensor, bias_gamma: torch.Tensor,
                  weight_beta: torch.Tensor, bias_beta: torch.Tensor, eps: float = 1e-5, relu: bool = True
                  ) -> torch.Tensor:
    """Eager SPAdaIN as the public code computes it: ``relu(instance_norm(x) * (Wg cond + bg) + (Wb cond + bb))``.

    x ``(B, C, V)``, cond ``(B, Cc, V)``, weights ``(C, Cc)``, biases ``(C,)``; five kernels or more (norm,
    two convs, mul, add, relu), each a full pass over a ``(B, C, V)`` tensor.
    """
    y = (F.instance_norm(x, eps=eps) * F.conv1d(cond, weight_gamma[..., None], bias_gamma)
         + F.conv1d(cond, weight_beta[..., None], bias_beta))
    return torch.relu(y) if relu else y
