"""The AniFormer model (Chen et al., BMVC 2021): animate a target mesh with the motion of a driving sequence.

Shapes are channels-first, as the 1x1 Conv1d's use: driving ``(N, T, 3, Vd)``, target ``(N, 3, Vt)``, output
``(N, T, 3, Vt)``. Every frame shares the weights, so the ``N * T`` frames run as one batch of ``B = N * T``.

Architecture (the supplement's Tables 1-4, the public code where they are silent; the widths are the defaults)::

    extractor   3 -> 64 -> 128 -> C (C = 1024): per layer 1x1 conv, norm over V, ReLU        (B, C, Vd)
    temporal    + E[t], one learnable (C,) vector per frame index t < max_frames
    encoder i   1x1 conv -> VertexSelfAttention -> SPAdaINResBlock(cond = target xyz)
                C -> 1024 -> 512 -> 512 -> 256                                              (B, Ci, Vt)
    head        1x1 conv 256 -> 3, then 2 * tanh                                            (B, 3, Vt)

The extractor's norm is an instance norm over V (the supplement's choice, any V); ``extractor_norm="layer"`` gives
the public code's ``LayerNorm(V)``, which ties the model to one vertex count.

What the first encoder's conv reads. The public code (``TransformerDecoder.forward``) feeds ``conv1`` the driving
features alone (1024 -> 1024); the target enters every encoder through the SPAdaIN condition (its xyz), never through
the conv. We follow it: with ``pool=None`` the driving and target meshes must share one vertex order (``Vd == Vt``,
e.g. both SMPL), and driving vertex v is the feature of target vertex v.

The temporal embedding. ``E`` has shape ``(1, max_frames, C, 1)`` and broadcasts over the vertices, so it works for
any V. A term that is constant over V passes linearly through the first conv and is then removed by the first
instance norm (of the SPAdaIN block); only the attention logits would still see it. We therefore add ``E[t]`` to the
extractor's last pre-activation, ``relu(norm3(conv3(h)) + E[t])``: the ReLU turns the per-frame shift into a
per-vertex pattern that the later norms keep. With ``n_vertices`` set (the public layout, see ``aniformer.convert``)
``E`` is per vertex, ``(1, max_frames, C, V)``, and is added after the ReLU, exactly where the public code adds it,
so converted checkpoints reproduce the public outputs. Both start at zero, as in the public code.

The max-pool variant (``pool="max"``, for driving and target meshes of different topology, e.g. DFAUST at 6,890
driving MG-cloth at 27,554). The driving features are max-pooled over the driving vertices into one code ``z``
``(B, C)`` per frame. A code broadcast over the target vertices is constant over V: fed straight into the first
conv, every instance norm after it would remove it and the output would not depend on the motion (up to the
attention logits, zero while the gammas are zero at initialisation). So before any norm sees it, the code is mixed
with per-vertex features of the target by a conv and a ReLU, with no norm in between::

    f_t = extractor(target xyz)                         (N, C, Vt), the same extractor weights, no embedding
    h   = relu(fuse([z broadcast over Vt ; f_t]))       (B, C, Vt), fuse: 1x1 conv 2C -> C

The ReLU's threshold at each vertex depends on ``z``, so ``h`` varies over the vertices in a motion-dependent way
that the norms cannot remove. ``fuse`` is applied as two matmuls (code part once per frame, target part once per
target mesh) instead of materialising the concatenation. The output is invariant to the order of the driving
vertices and equivariant to the order of the target vertices.

Numerics: plain float32 (or the parameters' dtype); attention and SPAdaIN run through ``aniformer_kernels`` with the
``backend`` given (``None``: environment variable, else auto).
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from aniformer_kernels import (Conv1x1, SPAdaINResBlock, VertexLayerNorm, VertexSelfAttention, pointwise_conv, spadain,
                               unsupported)
from aniformer_kernels.layout import to_channels_last

_EXTRACTOR_WIDTHS = (64, 128)


class FeatureExtractor(nn.Module):
    """Per-vertex features of a point set: three 1x1 convs 3 -> 64 -> 128 -> C, each followed by a norm over the
    vertex axis and a ReLU.

    ``norm="instance"``: ``InstanceNorm1d`` (per channel over V, biased variance, eps 1e-5, no affine): any V.
    ``norm="layer"``: ``LayerNorm(n_vertices)`` over V with a per-vertex affine, as the public code (the library's
    ``VertexLayerNorm``: the fused norm in the features' dtype and layout); V is fixed.

    ``forward(x, frame_embed=None, channels_last=False)``. ``frame_embed`` ``(T, C)``, with the instance norm only:
    x holds clips of T frames (``B = N * T``, element b is frame ``b % T``) and ``E[b % T]`` is added before the last
    ReLU, ``relu(norm3(conv3(h)) + E[t])``. That is an adaptive instance norm whose condition is the frame index
    (scale 1, shift ``E^T onehot(t)``), and it runs as the library's SPAdaIN op with a one-hot condition: one fused
    normalise + shift + ReLU in the layout of its input. (The condition has T channels; the CUDA kernels take up to 8, the
    Triton ones 16, so auto moves to the next backend for longer clips. An explicit ``backend`` that cannot take T
    channels runs the tail as ``InstanceNorm1d``, add, ReLU instead of failing.)
    ``channels_last``: the 128-channel ``h`` is made
    channels-last (``B * V * 128`` elements copied), so conv3 is a GEMM that writes the C-channel output
    channels-last, which the norm then reads and writes in place: the model's activations start channels-last
    without the transposing copy of the widest tensor (measured on the H100, bf16, B = 6, V = 6,890: that copy
    took 342 µs, InstanceNorm1d and the separate add and ReLU ~0.35 ms more).
    """

    def __init__(self, channels: int, *, norm: str = "instance", n_vertices: Optional[int] = None,
                 backend: Optional[str] = None):
        super().__init__()
        widths = (3,) + _EXTRACTOR_WIDTHS + (channels,)
        for i in range(3):
            setattr(self, f"conv{i + 1}", Conv1x1(widths[i], widths[i + 1]))
            setattr(self, f"norm{i + 1}", nn.InstanceNorm1d(widths[i + 1]) if norm == "instance"
                    else VertexLayerNorm(n_vertices, backend=backend))
        self.backend = backend

    def forward(self, x: torch.Tensor, frame_embed: Optional[torch.Tensor] = None, *,
                channels_last: bool = False) -> torch.Tensor:
        x = F.relu(self.norm1(self.conv1(x)))
        x = F.relu(self.norm2(self.conv2(x)))
        x = self.conv3(to_channels_last(x) if channels_last else x)
        if frame_embed is None:
            return F.relu(self.norm3(x))
        if not isinstance(self.norm3, nn.InstanceNorm1d):
            raise ValueError("frame_embed is added after an instance norm; this extractor has a layer norm")
        T, C = frame_embed.shape
        B, _, V = x.shape
        if B % T or C != x.shape[1]:
            raise ValueError(f"frame_embed {tuple(frame_embed.shape)} must be (T, C) with T dividing the batch and "
                             f"C the channels of the features {tuple(x.shape)}")
        onehot = torch.eye(T, dtype=frame_embed.dtype, device=x.device).repeat(B // T, 1)    # (B, T): e_{b % T}
        cond = onehot[:, :, None].expand(B, T, V)
        if unsupported("spadain", self.backend, x, cond) is not None:
            return F.relu(self.norm3(x) + frame_embed.repeat(B // T, 1)[:, :, None])
        zeros = frame_embed.new_zeros(C)
        return spadain(x, cond, frame_embed.new_zeros(C, T), zeros + 1, frame_embed.t(), zeros,
                       eps=self.norm3.eps, relu=True, backend=self.backend)


class EncoderBlock(nn.Module):
    """``spadain_block(attention(conv(x)), cond)``: 1x1 conv C_in -> C_out, single-head vertex self-attention with
    head dim C_out and no 1/sqrt(C) scaling, SPAdaIN residual block conditioned on ``cond`` (the target's xyz)."""

    def __init__(self, in_channels: int, out_channels: int, *, backend: Optional[str] = None):
        super().__init__()
        self.conv = Conv1x1(in_channels, out_channels)
        self.attention = VertexSelfAttention(out_channels, backend=backend)
        self.spadain_block = SPAdaINResBlock(3, out_channels, backend=backend)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.spadain_block(self.attention(self.conv(x)), cond)


class AniFormer(nn.Module):
    """AniFormer: ``forward(driving (N, T, 3, Vd), target (N, 3, Vt)) -> (N, T, 3, Vt)`` (see the module docstring).

    Args:
        feat_channels: width C of the extractor's output (1024 in the paper).
        encoder_channels: output widths of the four encoders ((1024, 512, 512, 256) in the paper).
        max_frames: number of learnable temporal embeddings; inputs may have any ``T <= max_frames``.
        pool: ``None`` (driving and target share vertices, ``Vd == Vt``) or ``"max"`` (any ``Vd``, ``Vt``).
        backend: passed to every attention and SPAdaIN op (``None``: ``ANIFORMER_KERNELS_BACKEND``, else auto).
        checkpoint_encoders: recompute each encoder in the backward (``torch.utils.checkpoint``) instead of
            keeping its activations; same outputs and gradients, less memory.
        extractor_norm: ``"instance"`` (any V) or ``"layer"`` (``LayerNorm(n_vertices)``, the public code's).
        n_vertices: ``None``, or the one vertex count this model accepts. When set the temporal embedding is per
            vertex, ``(1, max_frames, C, n_vertices)``, as in the public code. Needed by ``extractor_norm="layer"``.
        channels_last: on CUDA, make the encoders' activations channels-last (``(B, C, V)`` tensors whose memory
            is ``(B, V, C)``; from the extractor's last conv on, see :class:`FeatureExtractor`, or one copy after
            the extractor with ``pool="max"`` or ``n_vertices``): every 1x1 conv is then a GEMM on the activations in
            place and the attention and SPAdaIN kernels read and write them without layout copies, whatever V is.
            On by default: measured on the H100 (bf16, B = 2, T = 3, V = 6,890), inference 2.34 ms per frame
            against 3.43 channels-first, where each op pays its own layout copies; a training step 9.27 against
            9.59 (``python -m bench model|train`` times channels-first as ``lib-auto-cfirst``). Same math either
            way; nothing changes on the CPU.
    """

    def __init__(self, feat_channels: int = 1024, encoder_channels: Sequence[int] = (1024, 512, 512, 256),
                 max_frames: int = 32, pool: Optional[str] = None, backend: Optional[str] = None,
                 checkpoint_encoders: bool = False, extractor_norm: str = "instance",
                 n_vertices: Optional[int] = None, channels_last: bool = True):
        super().__init__()
        encoder_channels = tuple(int(c) for c in encoder_channels)
        if len(encoder_channels) != 4 or min(encoder_channels) < 1 or feat_channels < 1:
            raise ValueError(f"encoder_channels must be four positive widths and feat_channels positive, got "
                             f"feat_channels={feat_channels}, encoder_channels={encoder_channels}")
        if max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        if pool not in (None, "max"):
            raise ValueError(f"pool must be None or 'max', got {pool!r}")
        if extractor_norm not in ("instance", "layer"):
            raise ValueError(f"extractor_norm must be 'instance' or 'layer', got {extractor_norm!r}")
        if extractor_norm == "layer" and n_vertices is None:
            raise ValueError("extractor_norm='layer' normalises over a fixed vertex count: give n_vertices")
        if pool == "max" and n_vertices is not None:
            raise ValueError("pool='max' exists for meshes of any vertex count; it cannot be combined with "
                             "n_vertices (the public layout, which has no max-pool variant)")
        self.feat_channels = int(feat_channels)
        self.encoder_channels = encoder_channels
        self.max_frames = int(max_frames)
        self.pool = pool
        self.backend = backend
        self.checkpoint_encoders = bool(checkpoint_encoders)
        self.extractor_norm = extractor_norm
        self.n_vertices = n_vertices
        self.channels_last = bool(channels_last)

        self.extractor = FeatureExtractor(feat_channels, norm=extractor_norm, n_vertices=n_vertices, backend=backend)
        self.temporal_embed = nn.Parameter(torch.zeros(1, max_frames, feat_channels, n_vertices or 1))
        if pool == "max":
            self.fuse = Conv1x1(2 * feat_channels, feat_channels)
        widths = (feat_channels,) + encoder_channels
        self.encoders = nn.ModuleList(EncoderBlock(widths[i], widths[i + 1], backend=backend) for i in range(4))
        self.head = Conv1x1(encoder_channels[-1], 3)

    def _check(self, driving: torch.Tensor, target: torch.Tensor) -> None:
        for name, t, ndim, shape in (("driving", driving, 4, "(N, T, 3, Vd)"), ("target", target, 3, "(N, 3, Vt)")):
            if not isinstance(t, torch.Tensor) or not t.is_floating_point():
                raise TypeError(f"{name} must be a floating torch.Tensor of shape {shape}, got "
                                f"{getattr(t, 'dtype', type(t).__name__)}")
            if t.dim() != ndim or t.shape[-2] != 3:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
        N, T, _, Vd = driving.shape
        if target.shape[0] != N:
            raise ValueError(f"target has batch size {target.shape[0]} but driving has {N}")
        if not 1 <= T <= self.max_frames:
            raise ValueError(f"driving has T={T} frames; this model has temporal embeddings for 1..{self.max_frames}")
        Vt = target.shape[2]
        if self.pool is None and Vd != Vt:
            raise ValueError(f"driving has Vd={Vd} vertices but target has Vt={Vt}; without pool='max' both meshes "
                             f"must share one vertex order")
        if self.n_vertices is not None and Vd != self.n_vertices:
            raise ValueError(f"driving has {Vd} vertices but this model was built for n_vertices={self.n_vertices}")

    def forward(self, driving: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        self._check(driving, target)
        N, T, _, Vd = driving.shape
        Vt = target.shape[2]
        B, C = N * T, self.feat_channels

        frames = driving.reshape(B, 3, Vd)
        if self.n_vertices is None:
            # channels-last from the extractor's last conv on (the max-pool variant reduces and mixes first)
            x = self.extractor(frames, self.temporal_embed[0, :T, :, 0],
                               channels_last=self.channels_last and frames.is_cuda and self.pool is None)
        else:
            x = self.extractor(frames) + self.temporal_embed[:, :T].expand(N, T, C, Vd).reshape(B, C, Vd)

        if self.pool == "max":
            code = x.amax(dim=2)                                                        # (B, C)
            w_code, w_target = self.fuse.weight[:, :C, 0], self.fuse.weight[:, C:]
            from_target = pointwise_conv(self.extractor(target), w_target, self.fuse.bias)  # (N, C, Vt)
            from_code = (code @ w_code.t()).view(N, T, C, 1)
            x = F.relu(from_code + from_target[:, None]).reshape(B, C, Vt)

        cond = target[:, None].expand(N, T, 3, Vt).reshape(B, 3, Vt)
        if self.channels_last and x.is_cuda:
            x = to_channels_last(x)
        for block in self.encoders:
            if self.checkpoint_encoders and torch.is_grad_enabled():
                x = checkpoint(block, x, cond, use_reentrant=False)
            else:
                x = block(x, cond)
        return (2 * torch.tanh(self.head(x))).view(N, T, 3, Vt)
