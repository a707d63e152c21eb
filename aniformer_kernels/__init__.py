"""aniformer-kernels: fused GPU ops for AniFormer-style mesh transformers, with a PyTorch reference fallback.

Public API::

    vertex_attention(q, k, v, *, scale=1.0, backend=None)       # (B, C, V) x3 -> (B, Cv, V)
    spadain(x, cond, wg, bg, wb, bb, *, eps=1e-5, relu=False, backend=None)
    spadain_dual(x, cond, params1, params2, ...) -> (y1, y2)     # two SPAdaINs of one x, one normalisation
    pointwise_conv(x, weight, bias), Conv1x1                    # 1x1 conv; a channels-last GEMM on CUDA
    VertexSelfAttention, SPAdaIN, SPAdaINResBlock                # drop-in modules, public parameter names
    VertexLayerNorm                                              # LayerNorm(V) over (B, C, V), the fused op
    patch(model) -> int                                          # swap them into an existing model
    optimize(model, example_inputs, precision="bf16", train=True) # patched, under a precision, CUDA-graphed
    available_backends(), explain_backend(op, *tensors)          # what runs here, and what auto picks
    unsupported(op, backend, *tensors)                           # why that backend cannot run them, or None
    BackendUnavailableError                                      # an explicit backend cannot run the inputs

The activation layout helpers (``is_channels_last``, ``to_channels_last``) and ``pointwise_conv_split`` live in
:mod:`aniformer_kernels.layout`; the environment variables the package reads are listed in
:mod:`aniformer_kernels.config`.
"""

from . import _dispatch
from ._dispatch import BackendUnavailableError, available_backends, unsupported
from ._dispatch import explain as explain_backend
from .functional import pointwise_conv, spadain, spadain_dual, vertex_attention
from .modules import Conv1x1, SPAdaIN, SPAdaINResBlock, VertexLayerNorm, VertexSelfAttention
from .graphs import optimize
from .patch import patch

_dispatch._load_backends()

__version__ = "0.1.0"

__all__ = [
    "vertex_attention", "spadain", "spadain_dual", "pointwise_conv",
    "Conv1x1", "VertexSelfAttention", "SPAdaIN", "SPAdaINResBlock", "VertexLayerNorm",
    "patch", "optimize",
    "available_backends", "explain_backend", "unsupported",
    "BackendUnavailableError",
]
