"""The public functional ops. The attention and SPAdaIN ops validate their arguments, ask :mod:`._dispatch` for a
backend, and call that backend's ``torch.library`` op; the 1x1 convs are plain PyTorch (``pointwise_conv``, and
``pointwise_conv_split`` with its own autograd backward, which torch.compile traces whole); the layout helpers
change a wide CUDA activation's layout with the tile copy of ``triton/_layout_copy.py``. Nothing else lives
here."""

from __future__ import annotations

import itertools
from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from . import _dispatch, _ops
from ._checks import check_attention_args, check_pointwise_args, check_spadain_args

try:
    from .triton import _layout_copy
except ImportError:            # no Triton on this platform: torch's copies
    _layout_copy = None


def vertex_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, scale: float = 1.0,
                     backend: Optional[str] = None) -> torch.Tensor:
    """Single-head softmax attention over the vertex axis, channels-first.

    ``out[b, :, i] = sum_j softmax_j(scale * q[b, :, i] . k[b, :, j]) * v[b, :, j]``

    Args:
        q, k: ``(B, C, V)``. v: ``(B, Cv, V)``; Cv may differ from C. Same dtype and device; any strides.
        scale: multiplies the logits. AniFormer uses 1.0 (no 1/sqrt(C)).
        backend: ``"auto"``, ``"reference"``, ``"triton"`` or ``"cuda"``; ``None`` reads the environment variable
            ``ANIFORMER_KERNELS_BACKEND`` and defaults to ``"auto"``. An explicit backend that cannot run these
            inputs raises :class:`BackendUnavailableError`.

    Returns:
        ``(B, Cv, V)`` in the dtype of q. Differentiable in q, k and v; no V x V tensor is kept for the backward.
    """
    check_attention_args(q, k, v)
    impl = _dispatch.resolve("vertex_attention", backend, q, k, v)
    out, _ = _ops.call(impl.fn, q, k, v, float(scale))
    return out


#: Smallest channel count (of input and output) at which a CUDA 1x1 conv runs as a channels-last GEMM.
POINTWISE_GEMM_MIN_CHANNELS = 512
#: Largest input channel count (a point's coordinates) at which a CUDA 1x1 conv runs as a GEMM at any width and
#: layout. The reason is its weight gradient: cuDNN took 515 µs for the extractor's first conv's (3 -> 64) in a
#: training step (``wgrad2d_shmem_tiling``, H100, bf16, B = 6, V = 6,890), its largest conv
#: launch, for 16 MFLOP. The GEMM's is one mm over the B*V rows.
POINTWISE_GEMM_MAX_COORD_CHANNELS = 4


def pointwise_conv(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None, *,
                   residual: Optional[torch.Tensor] = None) -> torch.Tensor:
    """1x1 conv over vertices: ``(B, Cin, V)`` with ``weight`` ``(Cout, Cin)`` or ``(Cout, Cin, 1)`` -> ``(B, Cout,
    V)``, ``out[b] = weight @ x[b] + bias (+ residual[b])``; the same math as ``F.conv1d(x, weight, bias)``, plus
    ``residual`` (``(B, Cout, V)``) when given.

    The layout follows x. A *channels-last* x (:func:`is_channels_last`: memory ``(B, V, Cin)``, as the fast model
    keeps its activations) on CUDA in half precision (or TF32, see :func:`_pointwise_as_gemm`) is one ``F.linear``
    over all B*V vertices read in place, and the result is channels-last too (a ``(B, V, Cout)`` tensor seen as
    ``(B, Cout, V)``): no copy at any channel count. A channels-first x gives a contiguous result: from
    ``POINTWISE_GEMM_MIN_CHANNELS`` channels (input and output), and at most ``POINTWISE_GEMM_MAX_COORD_CHANNELS``
    input channels (coordinates), the same GEMM on a channels-last copy of x with the result copied back,
    elsewhere ``F.conv1d``. Measured on the H100 (bf16, B = 6, V = 6,890, C = Cin = Cout =
    1024, bench/conv_layout_gpu.py): cuDNN's conv1d ran at 189 TFLOP/s, the GEMM on channels-last data at 703
    (512: 121 vs 510; 256: 75 vs 143), because a row length of 6,890 elements takes cuBLAS and cuDNN off their
    aligned paths; the two copies (2 x B*V*(Cin + Cout) elements read and written) are cheaper than that difference
    from C = 512 up.

    ``residual``: on the GEMM path with x and residual both channels-last the add is the GEMM's own epilogue
    (``addmm``: ``C = residual + x^T W^T``, one rounding to the dtype, no separate pass over the output); with a bias
    as well the bias is one more pass (a caller that owns both folds the bias into whatever produced the residual,
    as :class:`~aniformer_kernels.SPAdaINResBlock` does). Elsewhere it is an add after the conv.

    A wrong shape, a non-floating tensor or a tensor on another device than x raises an error that names the
    argument (dtypes may differ, as under autocast)."""
    check_pointwise_args(x, weight, bias, residual)
    return _pointwise_conv(x, weight[..., 0] if weight.dim() == 3 else weight, bias, residual)


def _pointwise_conv(x: torch.Tensor, w: torch.Tensor, bias: Optional[torch.Tensor],
                    residual: Optional[torch.Tensor], layout: Optional[str] = None) -> torch.Tensor:
    """:func:`pointwise_conv` on checked arguments, ``w`` (Cout, Cin). ``layout``: ``None``, the output's layout
    as :func:`pointwise_conv` gives it; ``"channels_last"`` or ``"channels_first"``: the output in that layout
    (on the GEMM path a channels-first x then gives its channels-last result without the copy back)."""
    B, _, V = x.shape
    if _pointwise_as_gemm(x, w):
        cl = is_channels_last(x)
        if residual is not None and cl and is_channels_last(residual):
            out = torch.addmm(_rows(residual), _rows(x), w.t())
            out = (out if bias is None else out + bias).view(B, V, -1).transpose(1, 2)
            return _in_layout(out, layout)
        out = F.linear(to_channels_last(x).transpose(1, 2), w, bias).transpose(1, 2)
        out = out if cl or layout == "channels_last" else to_channels_first(out)
    else:
        out = F.conv1d(x, w[:, :, None], bias)
    return _in_layout(out if residual is None else out + residual, layout)


def _in_layout(x: torch.Tensor, layout: Optional[str]) -> torch.Tensor:
    """x unchanged (``layout`` None), or in the layout named ``"channels_last"`` / ``"channels_first"``: one copy
    unless it already is."""
    if layout == "channels_last":
        return to_channels_last(x)
    return to_channels_first(x) if layout == "channels_first" else x


def pointwise_conv_split(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor],
                         sizes: Sequence[int]) -> Tuple[torch.Tensor, ...]:
    """:func:`pointwise_conv` with its output returned as channel blocks of ``sizes`` (views of one result, as
    ``pointwise_conv(x, weight, bias).split(sizes, dim=1)``), and a backward that takes the blocks' gradients as
    they are. Through ``split`` autograd would concatenate them into one (B, sum(sizes), V) gradient first: on the
    channels-last gradients of the fused attention projection that copy (``CatArrayBatchedCopy``) took 1.34 ms of
    a 44 ms training step (H200, bf16, B·T = 6, V = 6,890), ~7x its bytes at the copy rate. Here
    ``dx = sum_i g_i^T W_i`` accumulates block by block in one buffer (an ``addmm`` per further block) and
    ``dW_i = g_i x^T`` per block, so the FLOPs are those of the one GEMM and nothing of size (B, sum, V) is
    written (in half precision dx is rounded to the dtype once per block, where the one GEMM rounds once: at the
    model's two blocks one extra rounding, ~2^-9 relative in bf16). A block gradient autograd leaves undefined (an
    unused output) is skipped."""
    check_pointwise_args(x, weight, bias, None)
    w = weight[..., 0] if weight.dim() == 3 else weight
    if sum(sizes) != w.shape[0]:
        raise ValueError(f"sizes must add up to the weight's {w.shape[0]} output channels, got {list(sizes)}")
    return _SplitProjection.apply(x, w, bias, tuple(int(n) for n in sizes))


def _rows(t: torch.Tensor) -> torch.Tensor:
    """A (B, C, V) tensor as (B*V, C) rows: a view of channels-last memory, else one copy."""
    return to_channels_last(t).transpose(1, 2).reshape(-1, t.shape[1])


class _SplitProjection(torch.autograd.Function):
    """See :func:`pointwise_conv_split`. The backward computes in the gradients' dtype (the forward's compute dtype
    under autocast) and returns each gradient in its input's dtype, as autograd through ``F.linear`` would."""

    @staticmethod
    def forward(ctx, x, w, bias, sizes):
        ctx.save_for_backward(x, w)
        ctx.sizes, ctx.has_bias = sizes, bias is not None
        return _pointwise_conv(x, w, bias, None).split(sizes, dim=1)    # checked by pointwise_conv_split

    @staticmethod
    def backward(ctx, *grads):
        x, w = ctx.saved_tensors
        B, cin, V = x.shape
        want_x, want_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        want_b = ctx.has_bias and ctx.needs_input_grad[2]
        live = [(i, g) for i, g in enumerate(grads) if g is not None]
        dtype = live[0][1].dtype
        xr, wd = _rows(x).to(dtype), w.to(dtype)
        bounds = (0, *itertools.accumulate(ctx.sizes))
        dx = None
        dw = torch.zeros_like(wd) if want_w else None
        db = torch.zeros(w.shape[0], dtype=dtype, device=w.device) if want_b else None
        for i, g in live:
            gr, lo, hi = _rows(g), bounds[i], bounds[i + 1]
            if want_x:
                dx = gr @ wd[lo:hi] if dx is None else dx.addmm_(gr, wd[lo:hi])
            if want_w:
                torch.mm(gr.t(), xr, out=dw[lo:hi])
            if want_b:
                db[lo:hi] = gr.sum(0)
        if dx is not None:
            dx = dx.view(B, V, cin).transpose(1, 2).to(x.dtype)
            if not is_channels_last(x):
                dx = to_channels_first(dx)
        return (dx, None if dw is None else dw.to(w.dtype), None if db is None else db.to(w.dtype), None)


def is_channels_last(x: torch.Tensor) -> bool:
    """Whether a ``(B, C, V)`` tensor is laid out as a dense ``(B, V, C)`` one (``x.transpose(1, 2)`` contiguous),
    the layout in which every 1x1 conv is a GEMM with aligned leading dimensions whatever V is. A tensor with one
    channel or one vertex counts as channels-first (both layouts coincide there)."""
    B, C, V = x.shape
    return C > 1 and V > 1 and x.stride(1) == 1 and x.stride(2) == C and (B == 1 or x.stride(0) == C * V)


def to_channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` as a channels-last ``(B, C, V)`` tensor (:func:`is_channels_last`): one copy unless it already is."""
    if is_channels_last(x):
        return x
    if _tile_copy_serves(x):
        return _layout_copy.relayout(x, channels_last=True)
    return x.transpose(1, 2).contiguous().transpose(1, 2)


def to_channels_first(x: torch.Tensor) -> torch.Tensor:
    """``x`` as a contiguous ``(B, C, V)`` tensor: one copy unless it already is."""
    if x.is_contiguous():
        return x
    if _tile_copy_serves(x):
        return _layout_copy.relayout(x, channels_last=False)
    return x.contiguous()


#: Smallest channel and vertex count at which a CUDA layout copy runs as the tile kernel. Measured on the H100
#: (B = 6, V = 6,890, bf16, channels-first to channels-last and back): 111 / 152 us against torch's 321 / 345 at
#: C = 1,024, 75 / 91 against 151 / 177 at C = 512, but 61 / 57 against 44 / 53 at C = 128.
TILE_COPY_MIN = 512


def _tile_copy_serves(x: torch.Tensor) -> bool:
    """Layout copies of wide CUDA activations run as the tile kernel (``triton/_layout_copy.py``: both sides read
    and written along their unit strides) instead of torch's strided copy, except inside a torch.compile trace,
    where inductor writes its own."""
    return (_layout_copy is not None and _layout_copy.supports(x) and min(x.shape[1], x.shape[2]) >= TILE_COPY_MIN
            and not torch.compiler.is_compiling())


def _pointwise_as_gemm(x: torch.Tensor, w: torch.Tensor) -> bool:
    """CUDA, a half compute dtype (autocast's, if on) or float32 with TF32 matmuls allowed, and a channels-last x,
    or both channel counts >= POINTWISE_GEMM_MIN_CHANNELS, or at most POINTWISE_GEMM_MAX_COORD_CHANNELS input
    channels. float32 without the TF32 flag stays on conv1d: cuDNN convs run TF32 by torch's default
    (``torch.backends.cudnn.allow_tf32``) while a float32 GEMM would run at the true-float32 rate."""
    any_layout = min(w.shape) >= POINTWISE_GEMM_MIN_CHANNELS or w.shape[1] <= POINTWISE_GEMM_MAX_COORD_CHANNELS
    if not x.is_cuda or not (any_layout or is_channels_last(x)):
        return False
    dtype = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else x.dtype
    return dtype in (torch.float16, torch.bfloat16) or (dtype == torch.float32
                                                         and torch.backends.cuda.matmul.allow_tf32)


def spadain(x: torch.Tensor, cond: torch.Tensor, weight_gamma: torch.Tensor, bias_gamma: torch.Tensor,
            weight_beta: torch.Tensor, bias_beta: torch.Tensor, *, eps: float = 1e-5, relu: bool = False,
            backend: Optional[str] = None) -> torch.Tensor:
    """Spatially-adaptive instance norm: ``act(instance_norm(x) * (Wg @ cond + bg) + (Wb @ cond + bb))``.

    Args:
        x: ``(B, C, V)`` features; normalised over V per (b, c) with the biased variance, no affine.
        cond: ``(B, Cc, V)`` per-vertex condition (the target's xyz, Cc = 3).
        weight_gamma, weight_beta: ``(C, Cc)``; bias_gamma, bias_beta: ``(C,)`` -- the two 1x1 convs of cond.
            A Conv1d weight ``(C, Cc, 1)`` is accepted too.
        eps: added to the variance. relu: apply ReLU to the result (fused).
        backend: as for :func:`vertex_attention`.

    Returns:
        ``(B, C, V)`` in the dtype of x.
    """
    params = _checked_params(x, cond, (weight_gamma, bias_gamma, weight_beta, bias_beta))
    impl = _dispatch.resolve("spadain", backend, x, cond)
    y, _, _ = _ops.call(impl.fn, x, cond, *params, float(eps), bool(relu))
    return y


def spadain_dual(x: torch.Tensor, cond: torch.Tensor, params1: Sequence[torch.Tensor],
                 params2: Sequence[torch.Tensor], *, eps: float = 1e-5, relu: bool = False,
                 backend: Optional[str] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Two SPAdaINs of the same x, ``(spadain(x, cond, *params1), spadain(x, cond, *params2))``, from one
    normalisation: x is read once for both outputs (and once in the backward for both gradients). Each ``params``
    is ``(weight_gamma, bias_gamma, weight_beta, bias_beta)`` as for :func:`spadain`; eps and relu are shared.
    This is the residual block's ``spadain1`` and ``spadain_res``."""
    p1 = _checked_params(x, cond, tuple(params1))
    p2 = _checked_params(x, cond, tuple(params2))
    impl = _dispatch.resolve("spadain_dual", backend, x, cond)
    y1, y2, _, _ = _ops.call(impl.fn, x, cond, *p1, *p2, float(eps), bool(relu))
    return y1, y2


def _checked_params(x, cond, params):
    """The four modulation parameters with Conv1d weights ``(C, Cc, 1)`` squeezed to ``(C, Cc)``, checked."""
    if len(params) != 4:
        raise ValueError(f"expected (weight_gamma, bias_gamma, weight_beta, bias_beta), got {len(params)} tensors")
    wg, bg, wb, bb = (w.squeeze(-1) if isinstance(w, torch.Tensor) and w.dim() == 3 and w.shape[-1] == 1 else w
                      for w in params)
    check_spadain_args(x, cond, wg, bg, wb, bb)
    return wg, bg, wb, bb
