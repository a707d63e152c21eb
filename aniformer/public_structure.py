"""An independent plain-PyTorch model with the structure of the public AniFormer code (Chen et al., BMVC 2021,
``model/model_3Dtransformer_temporal_embedding.py``), written from its description: it imports nothing of this
project, so it stands in for a user's own model (the README's ``patch()`` example runs on it, on a CPU too).

It is the fixture for three claims: the drop-in modules have the public parameter names, ``patch()`` swaps them into
a model like this without changing its outputs or its Parameter objects, and ``aniformer.convert`` turns its
state_dict into an :class:`aniformer.AniFormer` with the same outputs. It is also the benchmark's ``plain``
comparator (``bench/cases.py``): what a user runs without this library.

Structure (parameter names are the public ones; they are what checkpoints contain):

* ``PoseFeature``: ``conv1..3`` (1x1, 3 -> 64 -> 128 -> 1024) each followed by ``norm1..3 = LayerNorm(num_points)``
  over the vertex axis and a ReLU. LayerNorm(V) ties the model to one vertex count.
* ``AttentionBlock`` (SAGAN style): ``query_conv, key_conv, value_conv`` (1x1, C -> C), ``softmax`` over the last
  axis, ``gamma`` (1 element, zero-initialised). ``energy = bmm(q^T, k)`` (V x V, no 1/sqrt(C)),
  ``A = softmax(energy)``, ``out = gamma * bmm(v, A^T) + x``. The keyword-only ``attention`` argument of the
  blocks and models below replaces that bmm-softmax-bmm (see :data:`Attention`); the default is the public code's.
* ``SPAdaIN(norm, input_nc, planes)``: ``norm = InstanceNorm1d(planes)`` (no affine), ``conv_weight``, ``conv_bias``
  (1x1, input_nc -> planes) of the condition; ``out = conv_weight(cond) * norm(x) + conv_bias(cond)``.
* ``SPAdaINResBlock(input_nc, planes)``: ``spadain1, relu, conv1, spadain2, conv2, spadain_res, conv_res``;
  ``conv2(relu(spadain2(conv1(relu(spadain1(x)))))) + conv_res(relu(spadain_res(x)))``.
* ``TransformerDecoder``: ``conv1..4`` (1024 -> 1024 -> 512 -> 512 -> 256) each followed by ``att_block1..4`` and
  ``spadain_block1..4`` (condition: the target's xyz), then ``2 * tanh(conv5(x))`` (256 -> 3). It also owns
  ``norm1..3 = LayerNorm(num_points)``, which its forward never uses: they are in every public checkpoint.
* ``Transformer3D``: ``Temporal_pos_embed`` (1, video_len, 1024, num_points), zero-initialised, added to the features
  of every frame after the extractor. Input ``(b, f, 3, p)`` and target ``(b, 3, p)``; output ``(b, f, p, 3)`` (the
  public code transposes the last two axes at the end).

Deviations from the public file, none of which changes the math: the decoder runs once on the ``b * f`` frames as
one batch instead of once per frame in a Python loop (it treats every mesh on its own, so the outputs are the
same; batching is what a user tuning the model does first, and what :class:`aniformer.AniFormer` does), the output
is in the decoder's dtype on the input's device (the public code writes into a float64 CUDA buffer), and the
feature width is a parameter (``bottleneck_size``, 1024 in the public code) that sets the extractor's last width as
well.
"""

from __future__ import annotations

import functools
from typing import Callable, Optional

import torch
import torch.nn.functional as F
from torch import nn

#: An attention hook: ``(q (B, C, V), k (B, C, V), v (B, Cv, V)) -> (B, Cv, V)``, channels-first, computing
#: ``v @ softmax(q^T k)^T`` (softmax over the keys, no 1/sqrt(C)) by whatever means; ``None`` is the public code's
#: bmm-softmax-bmm (:func:`plain_attention` with the block's ``softmax``).
Attention = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def plain_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                    softmax: Callable[[torch.Tensor], torch.Tensor] = functools.partial(torch.softmax, dim=-1)
                    ) -> torch.Tensor:
    """The public code's attention: ``energy = bmm(q^T, k)`` (B, V, V), ``bmm(v, softmax(energy)^T)`` (B, Cv, V).

    It materialises two V x V matrices per call (energy and its softmax).
    """
    energy = torch.bmm(q.permute(0, 2, 1), k)
    return torch.bmm(v, softmax(energy).permute(0, 2, 1))


class PoseFeature(nn.Module):
    def __init__(self, num_points: int, bottleneck_size: int = 1024):
        super().__init__()
        self.conv1 = nn.Conv1d(3, 64, 1)
        self.conv2 = nn.Conv1d(64, 128, 1)
        self.conv3 = nn.Conv1d(128, bottleneck_size, 1)
        self.norm1 = nn.LayerNorm(num_points)
        self.norm2 = nn.LayerNorm(num_points)
        self.norm3 = nn.LayerNorm(num_points)

    def forward(self, x):
        x = F.relu(self.norm1(self.conv1(x)))
        x = F.relu(self.norm2(self.conv2(x)))
        return F.relu(self.norm3(self.conv3(x)))


class SPAdaIN(nn.Module):
    def __init__(self, norm, input_nc: int, planes: int):
        super().__init__()
        self.conv_weight = nn.Conv1d(input_nc, planes, 1)
        self.conv_bias = nn.Conv1d(input_nc, planes, 1)
        self.norm = norm(planes)

    def forward(self, x, addition):
        return self.conv_weight(addition) * self.norm(x) + self.conv_bias(addition)


class SPAdaINResBlock(nn.Module):
    def __init__(self, input_nc: int, planes: int, norm=nn.InstanceNorm1d):
        super().__init__()
        self.spadain1 = SPAdaIN(norm, input_nc, planes)
        self.relu = nn.ReLU()
        self.conv1 = nn.Conv1d(planes, planes, kernel_size=1)
        self.spadain2 = SPAdaIN(norm, input_nc, planes)
        self.conv2 = nn.Conv1d(planes, planes, kernel_size=1)
        self.spadain_res = SPAdaIN(norm, input_nc, planes)
        self.conv_res = nn.Conv1d(planes, planes, kernel_size=1)

    def forward(self, x, addition):
        out = self.conv2(self.relu(self.spadain2(self.conv1(self.relu(self.spadain1(x, addition))), addition)))
        residual = self.conv_res(self.relu(self.spadain_res(x, addition)))
        return out + residual


class AttentionBlock(nn.Module):
    """``x + gamma * attention(query_conv(x), key_conv(x), value_conv(x))``; ``attention=None`` (the default) is the
    public code's bmm, ``self.softmax``, bmm. The hook is a plain attribute: it can also be set after construction."""

    def __init__(self, planes: int, *, attention: Optional[Attention] = None):
        super().__init__()
        self.query_conv = nn.Conv1d(planes, planes, kernel_size=1)
        self.key_conv = nn.Conv1d(planes, planes, kernel_size=1)
        self.value_conv = nn.Conv1d(planes, planes, kernel_size=1)
        self.softmax = nn.Softmax(dim=-1)
        self.gamma = nn.Parameter(torch.zeros(1))
        self.attention = attention

    def forward(self, x):
        q, k, v = self.query_conv(x), self.key_conv(x), self.value_conv(x)
        out = plain_attention(q, k, v, self.softmax) if self.attention is None else self.attention(q, k, v)
        return x + self.gamma * out


class TransformerDecoder(nn.Module):
    def __init__(self, num_points: int, bottleneck_size: int = 1024, *, attention: Optional[Attention] = None):
        super().__init__()
        c = bottleneck_size
        self.att_block1 = AttentionBlock(c, attention=attention)
        self.att_block2 = AttentionBlock(c // 2, attention=attention)
        self.att_block3 = AttentionBlock(c // 2, attention=attention)
        self.att_block4 = AttentionBlock(c // 4, attention=attention)
        self.conv1 = nn.Conv1d(c, c, 1)
        self.conv2 = nn.Conv1d(c, c // 2, 1)
        self.conv3 = nn.Conv1d(c // 2, c // 2, 1)
        self.conv4 = nn.Conv1d(c // 2, c // 4, 1)
        self.conv5 = nn.Conv1d(c // 4, 3, 1)
        self.spadain_block1 = SPAdaINResBlock(3, c)
        self.spadain_block2 = SPAdaINResBlock(3, c // 2)
        self.spadain_block3 = SPAdaINResBlock(3, c // 2)
        self.spadain_block4 = SPAdaINResBlock(3, c // 4)
        # Present in the public decoder (hence in its checkpoints) but never used by its forward.
        self.norm1 = nn.LayerNorm(num_points)
        self.norm2 = nn.LayerNorm(num_points)
        self.norm3 = nn.LayerNorm(num_points)
        self.th = nn.Tanh()

    def forward(self, x, addition):
        for i in range(1, 5):
            x = getattr(self, f"conv{i}")(x)
            x = getattr(self, f"spadain_block{i}")(getattr(self, f"att_block{i}")(x), addition)
        return 2 * self.th(self.conv5(x))


class Transformer3D(nn.Module):
    """Driving ``(b, f, 3, p)`` with ``f == video_len`` and ``p == num_points``, target ``(b, 3, p)`` ->
    ``(b, f, p, 3)``. ``attention`` replaces the bmm-softmax-bmm of every attention block (``None``: the public
    code's)."""

    def __init__(self, num_points: int = 6890, bottleneck_size: int = 1024, video_len: int = 1, *,
                 attention: Optional[Attention] = None):
        super().__init__()
        self.num_points = num_points
        self.bottleneck_size = bottleneck_size
        self.Temporal_pos_embed = nn.Parameter(torch.zeros(1, video_len, bottleneck_size, num_points))
        self.encoder = PoseFeature(num_points, bottleneck_size)
        self.decoder = TransformerDecoder(num_points, bottleneck_size, attention=attention)

    def forward(self, source_sq, target_ms):
        b, f, c, p = source_sq.shape
        f_sq = self.encoder(source_sq.reshape(b * f, c, p)).view(b, f, -1, p)
        f_sq = f_sq + self.Temporal_pos_embed
        # Row i * f + t of the frame batch is frame t of clip i, so each clip's target repeats f times in a row.
        out = self.decoder(f_sq.reshape(b * f, -1, p), target_ms.repeat_interleave(f, dim=0))
        return out.view(b, f, 3, p).transpose(3, 2)


def randomize_(model: nn.Module, seed: int = 0) -> nn.Module:
    """Give every parameter that the public code initialises to a constant (gammas, LayerNorm affine, the temporal
    embedding) random values, so that no block is an identity and every parameter reaches the output."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.copy_(0.5 + torch.rand(p.shape, generator=g))
            elif name == "Temporal_pos_embed":
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
            elif ".norm" in name:
                base = 1.0 if name.endswith("weight") else 0.0
                p.copy_(base + 0.3 * torch.randn(p.shape, generator=g))
    return model
