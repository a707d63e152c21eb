"""Drop-in modules. Parameter names equal the public AniFormer/NPT code, so its checkpoints load unchanged."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from .functional import spadain, vertex_attention


class VertexSelfAttention(nn.Module):
    """``x + gamma * attention(q, k, v)`` over the vertices, with q, k, v 1x1 convs of x (C -> C), no scaling.

    ``gamma`` is a 1-element parameter initialised to 0, so a fresh block is the identity. The three projections
    run as one 1x1 conv with the concatenated weights (one GEMM reading x once; q, k, v are channel slices of its
    output, which the attention reads through their strides), and the residual is one ``addcmul``.
    """

    def __init__(self, channels: int, *, backend: Optional[str] = None):
        super().__init__()
        self.channels = channels
        self.backend = backend
        self.query_conv = nn.Conv1d(channels, channels, kernel_size=1)
        self.key_conv = nn.Conv1d(channels, channels, kernel_size=1)
        self.value_conv = nn.Conv1d(channels, channels, kernel_size=1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        convs = (self.query_conv, self.key_conv, self.value_conv)
        qkv = F.conv1d(x, torch.cat([c.weight for c in convs]), torch.cat([c.bias for c in convs]))
        q, k, v = qkv.split(self.channels, dim=1)
        # gamma in x's dtype: under bf16 autocast the block's output stays bf16 (a float32 1-element tensor would
        # promote it, doubling the bytes every later norm reads).
        return torch.addcmul(x, self.gamma.to(x.dtype), vertex_attention(q, k, v, scale=1.0, backend=self.backend))

    def extra_repr(self) -> str:
        return f"channels={self.channels}"


class SPAdaIN(nn.Module):
    """Instance norm over V, modulated per vertex by ``conv_weight(cond)`` (scale) and ``conv_bias(cond)`` (shift)."""

    def __init__(self, cond_channels: int, channels: int, *, eps: float = 1e-5, backend: Optional[str] = None):
        super().__init__()
        self.eps = eps
        self.backend = backend
        self.conv_weight = nn.Conv1d(cond_channels, channels, kernel_size=1)
        self.conv_bias = nn.Conv1d(cond_channels, channels, kernel_size=1)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, *, relu: bool = False) -> torch.Tensor:
        return spadain(x, cond, self.conv_weight.weight, self.conv_weight.bias, self.conv_bias.weight,
                       self.conv_bias.bias, eps=self.eps, relu=relu, backend=self.backend)


class SPAdaINResBlock(nn.Module):
    """``conv2(relu(spadain2(conv1(relu(spadain1(x))))) + conv_res(relu(spadain_res(x)))``, all SPAdaINs on cond."""

    def __init__(self, cond_channels: int, channels: int, *, eps: float = 1e-5, backend: Optional[str] = None):
        super().__init__()
        self.spadain1 = SPAdaIN(cond_channels, channels, eps=eps, backend=backend)
        self.conv1 = nn.Conv1d(channels, channels, kernel_size=1)
        self.spadain2 = SPAdaIN(cond_channels, channels, eps=eps, backend=backend)
        self.conv2 = nn.Conv1d(channels, channels, kernel_size=1)
        self.spadain_res = SPAdaIN(cond_channels, channels, eps=eps, backend=backend)
        self.conv_res = nn.Conv1d(channels, channels, kernel_size=1)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.spadain2(self.conv1(self.spadain1(x, cond, relu=True)), cond, relu=True))
        return out + self.conv_res(self.spadain_res(x, cond, relu=True))
