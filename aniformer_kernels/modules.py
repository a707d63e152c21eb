"""Drop-in modules. Parameter names equal the public AniFormer/NPT code, so its checkpoints load unchanged."""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_pointwise_args
from .functional import _in_layout, _pointwise_conv, pointwise_conv, pointwise_conv_split, spadain, spadain_dual
from .functional import to_channels_last, vertex_attention

# Every module here has an ``out_layout`` attribute. ``None`` (the default): the output's layout follows the
# input's, as the ops do. ``"channels_last"``: the block computes on a channels-last copy of its input if it is not
# one already, and returns channels-last. ``"channels_first"``: it returns a contiguous (channels-first) tensor.
# :func:`~aniformer_kernels.patch` sets them from the dataflow of the model it patches (channels-last between its
# modules, channels-first where the model's own code reads a result).


def _enter(x: torch.Tensor, layout: Optional[str]) -> torch.Tensor:
    return to_channels_last(x) if layout == "channels_last" else x


class Conv1x1(nn.Conv1d):
    """``nn.Conv1d(in_channels, out_channels, 1)`` (same parameters and state dict) whose forward is
    :func:`pointwise_conv`: a channels-last GEMM on CUDA where that was measured faster. ``out_layout``: see the
    module's note (``"channels_last"`` keeps a GEMM's result channels-last even for a channels-first input)."""

    out_layout: Optional[str] = None

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__(in_channels, out_channels, kernel_size=1, bias=bias)

    def forward(self, x: torch.Tensor, residual: Optional[torch.Tensor] = None) -> torch.Tensor:
        check_pointwise_args(x, self.weight, self.bias, residual)
        return _pointwise_conv(x, self.weight[..., 0], self.bias, residual, self.out_layout)


class VertexSelfAttention(nn.Module):
    """``x + gamma * attention(q, k, v)`` over the vertices, with q, k, v 1x1 convs of x (C -> C), no scaling.

    ``gamma`` is a 1-element parameter initialised to 0, so a fresh block is the identity.

    The key projection is folded into the query one. With q = Wq x + bq and k = Wk x + bk,
    ``q_i . k_j = (Wk^T q_i) . x_j + q_i . bk``, and the last term does not depend on the key j, so the softmax
    over j drops it: the attention of (Wk^T q, x, v) equals that of (q, k, v). So one conv with the weights
    ``[Wk^T Wq ; Wv]`` and biases ``[Wk^T bq ; bv]`` (one GEMM over x instead of three; Wk^T Wq is C^3 FLOPs per
    call, computed in float32 or wider) gives the queries and the values, and x itself serves as the keys.
    ``key_conv.bias`` gets an exactly zero gradient, its true one. The projection's backward takes the gradients
    of q and v as two blocks (:func:`pointwise_conv_split`), not concatenated.

    gamma is folded into the value projection too: ``gamma * attention(q, k, v) = attention(q, k, gamma * v)``
    (the attention is linear in v), so the value rows of the fused weights are ``gamma * Wv`` (bias
    ``gamma * bv``) and the residual is a plain add of two tensors in one layout, instead of an ``addcmul`` with
    a broadcast 1-element tensor (a strided, unvectorised kernel: 335 µs per inference step of B·T = 6 at
    V = 6,890 on the H100) whose backward adds a reduction and a multiply over the whole output. gamma's gradient
    comes through the weights (C x C elements). Same math; at gamma = 0 (a fresh block) the attention's values
    are exactly zero, and so is its output.
    """

    out_layout: Optional[str] = None

    def __init__(self, channels: int, *, backend: Optional[str] = None):
        super().__init__()
        self.channels = channels
        self.backend = backend
        self.query_conv = nn.Conv1d(channels, channels, kernel_size=1)
        self.key_conv = nn.Conv1d(channels, channels, kernel_size=1)
        self.value_conv = nn.Conv1d(channels, channels, kernel_size=1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = _enter(x, self.out_layout)
        wq, wk, wv = (c.weight[:, :, 0] for c in (self.query_conv, self.key_conv, self.value_conv))
        acc = torch.promote_types(x.dtype, torch.float32)
        with torch.autocast(x.device.type, enabled=False):   # the folded weights in (at least) float32
            wk_t, gamma = wk.t().to(acc), self.gamma.to(acc)
            w = torch.cat([wk_t @ wq.to(acc), gamma * wv.to(acc)]).to(x.dtype)
            # key_conv.bias has no effect (its gradient is exactly zero); it enters as 0 * bk so that it is part of
            # the graph like every other parameter (DistributedDataParallel requires that), with that zero gradient.
            bq = wk_t @ self.query_conv.bias.to(acc) + 0 * self.key_conv.bias.to(acc)
            b = torch.cat([bq, gamma * self.value_conv.bias.to(acc)]).to(x.dtype)
        q, v = pointwise_conv_split(x, w, b, (self.channels, self.channels))      # v: gamma times the values
        return _in_layout(x + vertex_attention(q, x, v, scale=1.0, backend=self.backend), self.out_layout)

    def extra_repr(self) -> str:
        return f"channels={self.channels}"


class SPAdaIN(nn.Module):
    """Instance norm over V, modulated per vertex by ``conv_weight(cond)`` (scale) and ``conv_bias(cond)`` (shift)."""

    out_layout: Optional[str] = None

    def __init__(self, cond_channels: int, channels: int, *, eps: float = 1e-5, backend: Optional[str] = None):
        super().__init__()
        self.eps = eps
        self.backend = backend
        self.conv_weight = nn.Conv1d(cond_channels, channels, kernel_size=1)
        self.conv_bias = nn.Conv1d(cond_channels, channels, kernel_size=1)

    def params(self):
        """(weight_gamma, bias_gamma, weight_beta, bias_beta) as the functional ops take them."""
        return self.conv_weight.weight, self.conv_weight.bias, self.conv_bias.weight, self.conv_bias.bias

    def forward(self, x: torch.Tensor, cond: torch.Tensor, *, relu: bool = False) -> torch.Tensor:
        y = spadain(_enter(x, self.out_layout), cond, *self.params(), eps=self.eps, relu=relu, backend=self.backend)
        return _in_layout(y, self.out_layout)


class SPAdaINResBlock(nn.Module):
    """``conv2(relu(spadain2(conv1(relu(spadain1(x))))) + conv_res(relu(spadain_res(x)))``, all SPAdaINs on cond.

    spadain1 and spadain_res run as one :func:`spadain_dual` (one normalisation of x for both; spadain1's eps and
    backend serve both, as the constructor gives them the same). The final add is conv2's GEMM epilogue
    (:func:`pointwise_conv`'s ``residual``), with conv2's bias added in conv_res instead (the same sum)."""

    out_layout: Optional[str] = None

    def __init__(self, cond_channels: int, channels: int, *, eps: float = 1e-5, backend: Optional[str] = None):
        super().__init__()
        self.spadain1 = SPAdaIN(cond_channels, channels, eps=eps, backend=backend)
        self.conv1 = Conv1x1(channels, channels)
        self.spadain2 = SPAdaIN(cond_channels, channels, eps=eps, backend=backend)
        self.conv2 = Conv1x1(channels, channels)
        self.spadain_res = SPAdaIN(cond_channels, channels, eps=eps, backend=backend)
        self.conv_res = Conv1x1(channels, channels)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # spadain1 and spadain_res normalise the same x: one fused op serves both (x read once).
        a, r = self.spadain1, self.spadain_res
        x = _enter(x, self.out_layout)
        h, res = spadain_dual(x, cond, a.params(), r.params(), eps=a.eps, relu=True, backend=a.backend)
        skip = pointwise_conv(res, self.conv_res.weight, _add(self.conv_res.bias, self.conv2.bias))
        out = pointwise_conv(self.spadain2(self.conv1(h), cond, relu=True), self.conv2.weight, residual=skip)
        return _in_layout(out, self.out_layout)


class VertexLayerNorm(nn.LayerNorm):
    """``nn.LayerNorm(V)`` (same parameters and state dict) whose forward on ``(B, C, V)`` features runs as the
    fused SPAdaIN op: a layer norm over the last axis V of a ``(B, C, V)`` tensor normalises each channel over the
    vertices (the mean and biased variance over V, ``eps`` inside the square root, as instance norm) and then
    scales and shifts every vertex by ``weight[v]``, ``bias[v]``: SPAdaIN with the two-channel condition
    ``(weight; bias)``, broadcast over the batch, and the modulation convs that pick one channel each.

    Under CUDA autocast torch runs ``layer_norm`` in float32: it keeps a float32 copy of its input for the backward
    and hands a float32 result to what follows. Here x is read in its own dtype and the result is written in it
    (the statistics in float32), which halves what a bfloat16 model keeps of the public extractor's three norms and
    the ReLUs after them. Any other input (not three-dimensional, or a last axis other than ``normalized_shape``) goes
    to ``F.layer_norm``, as the original. ``out_layout``: see the module's note."""

    out_layout: Optional[str] = None

    def __init__(self, n_vertices: int, eps: float = 1e-5, *, backend: Optional[str] = None):
        super().__init__(n_vertices, eps=eps)
        self.backend = backend

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 3 or (x.shape[2],) != tuple(self.normalized_shape):
            return F.layer_norm(x, self.normalized_shape, self.weight, self.bias, self.eps)
        B, C, V = x.shape
        cond = torch.stack((self.weight, self.bias))[None].expand(B, 2, V)
        wg, wb, zero = _channel_picks(C, self.weight)
        y = spadain(_enter(x, self.out_layout), cond, wg, zero, wb, zero, eps=self.eps, backend=self.backend)
        return _in_layout(y, self.out_layout)


def _channel_picks(C: int, like: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The modulation weights (C, 2) that take channel 0 and channel 1 of the condition, and a (C,) zero bias, in
    ``like``'s device and dtype: views of one 2 x 2 identity, made at each call (one small kernel; a cached one
    made during a CUDA-graph capture would hold its values only once the graph replays)."""
    eye = torch.eye(2, device=like.device, dtype=like.dtype)
    return eye[0].expand(C, 2), eye[1].expand(C, 2), eye[0, 1].expand(C)


def _add(a: Optional[torch.Tensor], b: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
    """a + b where None counts as zero (a bias that is absent)."""
    return b if a is None else a if b is None else a + b
