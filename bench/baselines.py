"""Plain PyTorch comparators with the structure of the public AniFormer code (mikecheninoulu/AniFormer).

These are what a user runs today without this library; the suite times them in the same process as ours.
Nothing here imports ``aniformer_kernels``.

* :func:`plain_attention` -- the SAGAN-style block of the public code, channels-first::

      energy = q^T k            (B, V, V)   bmm
      P      = softmax(energy)  over keys, no 1/sqrt(C)
      out    = v P^T            (B, Cv, V)  bmm

  It materialises two V x V matrices per call (energy and P), which is why it runs out of memory at V = 27,554.
* :func:`sdpa_attention` -- the same math through ``torch.nn.functional.scaled_dot_product_attention`` with
  ``scale=1.0``, optionally pinned to one SDPA backend (flash, efficient, cudnn, math).
* :func:`plain_spadain` -- eager SPAdaIN: ``instance_norm(x) * conv1x1(cond) + conv1x1(cond)``, then ReLU.
* :class:`PlainAniFormer` -- the public model built from those blocks, with the public parameter names (so
  ``aniformer_kernels.patch`` recognises its blocks). Two deliberate departures from the public file, both
  to make it run at any V and at the cost of nothing measurable: the feature extractor's ``LayerNorm(V)`` is an
  instance norm over V (the supplement's choice, as in ``aniformer.AniFormer``), and the temporal embedding is
  per frame and channel, ``(1, T, 1024, 1)``, broadcast over V instead of ``(1, T, 1024, V)``. The frames of a
  clip run as one batch of N*T meshes (the public code loops over frames; batching is what a user tuning it
  would do first, and it is what our model does).
"""

from __future__ import annotations

import contextlib
from typing import Callable, Optional

import torch
import torch.nn.functional as F
from torch import nn

Attention = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

#: SDPA backends by the names used in the benchmark records.
SDPA_BACKENDS = ("flash", "efficient", "cudnn", "math")


def plain_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``v @ softmax(q^T k)^T`` for channels-first q, k ``(B, C, V)`` and v ``(B, Cv, V)``, as the public code."""
    energy = torch.bmm(q.permute(0, 2, 1), k)
    attention = torch.softmax(energy, dim=-1)
    return torch.bmm(v, attention.permute(0, 2, 1))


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


class PlainAttentionBlock(nn.Module):
    """Public ``AttentionBlock``: ``x + gamma * attention(query_conv(x), key_conv(x), value_conv(x))``."""

    def __init__(self, planes: int, attention: Attention = plain_attention):
        super().__init__()
        self.query_conv = nn.Conv1d(planes, planes, 1)
        self.key_conv = nn.Conv1d(planes, planes, 1)
        self.value_conv = nn.Conv1d(planes, planes, 1)
        self.gamma = nn.Parameter(torch.zeros(1))
        self.attention = attention

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.gamma * self.attention(self.query_conv(x), self.key_conv(x), self.value_conv(x))


class PlainSPAdaIN(nn.Module):
    """Public ``SPAdaIN``: ``norm(x) * conv_weight(cond) + conv_bias(cond)`` with an affine-free instance norm."""

    def __init__(self, cond_channels: int, planes: int):
        super().__init__()
        self.conv_weight = nn.Conv1d(cond_channels, planes, 1)
        self.conv_bias = nn.Conv1d(cond_channels, planes, 1)
        self.norm = nn.InstanceNorm1d(planes)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.norm(x) * self.conv_weight(cond) + self.conv_bias(cond)


class PlainSPAdaINResBlock(nn.Module):
    """Public ``SPAdaINResBlock``:
    ``conv2(relu(spadain2(conv1(relu(spadain1(x)))))) + conv_res(relu(spadain_res(x)))``."""

    def __init__(self, cond_channels: int, planes: int):
        super().__init__()
        self.spadain1 = PlainSPAdaIN(cond_channels, planes)
        self.conv1 = nn.Conv1d(planes, planes, 1)
        self.spadain2 = PlainSPAdaIN(cond_channels, planes)
        self.conv2 = nn.Conv1d(planes, planes, 1)
        self.spadain_res = PlainSPAdaIN(cond_channels, planes)
        self.conv_res = nn.Conv1d(planes, planes, 1)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.conv2(torch.relu(self.spadain2(self.conv1(torch.relu(self.spadain1(x, cond))), cond)))
        return out + self.conv_res(torch.relu(self.spadain_res(x, cond)))


class PlainPoseFeature(nn.Module):
    """Feature extractor 3 -> 64 -> 128 -> 1024, each 1x1 conv followed by an instance norm over V and ReLU."""

    def __init__(self, bottleneck: int = 1024):
        super().__init__()
        self.conv1 = nn.Conv1d(3, 64, 1)
        self.conv2 = nn.Conv1d(64, 128, 1)
        self.conv3 = nn.Conv1d(128, bottleneck, 1)
        self.norm1 = nn.InstanceNorm1d(64)
        self.norm2 = nn.InstanceNorm1d(128)
        self.norm3 = nn.InstanceNorm1d(bottleneck)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.norm1(self.conv1(x)))
        x = torch.relu(self.norm2(self.conv2(x)))
        return torch.relu(self.norm3(self.conv3(x)))


class PlainDecoder(nn.Module):
    """Four encoders [1x1 conv -> attention -> SPAdaIN res block], 1024, 512, 512, 256 channels; conv5 and 2 tanh."""

    def __init__(self, bottleneck: int = 1024, attention: Attention = plain_attention):
        super().__init__()
        widths = (bottleneck, bottleneck, bottleneck // 2, bottleneck // 2, bottleneck // 4)
        for i in range(4):
            setattr(self, f"conv{i + 1}", nn.Conv1d(widths[i], widths[i + 1], 1))
            setattr(self, f"att_block{i + 1}", PlainAttentionBlock(widths[i + 1], attention))
            setattr(self, f"spadain_block{i + 1}", PlainSPAdaINResBlock(3, widths[i + 1]))
        self.conv5 = nn.Conv1d(widths[-1], 3, 1)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        for i in range(1, 5):
            x = getattr(self, f"conv{i}")(x)
            x = getattr(self, f"att_block{i}")(x)
            x = getattr(self, f"spadain_block{i}")(x, cond)
        return 2 * torch.tanh(self.conv5(x))


class PlainAniFormer(nn.Module):
    """The public AniFormer in plain PyTorch: driving ``(N, T, 3, V)``, target ``(N, 3, V)`` -> ``(N, T, 3, V)``.

    ``attention`` replaces the bmm-softmax-bmm of every attention block (e.g. :func:`sdpa_attention`).
    The driving and target meshes must have the same V (the public model has no max-pool path).
    """

    def __init__(self, frames: int, bottleneck: int = 1024, attention: Attention = plain_attention):
        super().__init__()
        self.frames = frames
        self.Temporal_pos_embed = nn.Parameter(torch.zeros(1, frames, bottleneck, 1))
        self.encoder = PlainPoseFeature(bottleneck)
        self.decoder = PlainDecoder(bottleneck, attention)

    def forward(self, driving: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        N, T, _, V = driving.shape
        if T != self.frames or target.shape[-1] != V:
            raise ValueError(f"driving {tuple(driving.shape)} must be (N, {self.frames}, 3, V) and target "
                             f"{tuple(target.shape)} (N, 3, V) with the same V")
        feat = self.encoder(driving.reshape(N * T, 3, V)).view(N, T, -1, V) + self.Temporal_pos_embed
        # Row n*T + t of the frame batch is frame t of clip n, so each clip's target repeats T times in a row.
        cond = target.repeat_interleave(T, dim=0)
        return self.decoder(feat.reshape(N * T, -1, V), cond).view(N, T, 3, V)
