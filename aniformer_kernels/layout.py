"""The activation layout helpers and the layout-aware internal op.

AniFormer's activations are logical ``(B, C, V)`` tensors, either channels-first (contiguous) or *channels-last*:
memory ``(B, V, C)``, the logical tensor being its ``transpose(1, 2)``. In the channels-last layout every 1x1 conv is
a GEMM with aligned leading dimensions whatever V is, and the attention reads q, k, v in place. The ops accept both
layouts and return their output in the layout of their main input.

    is_channels_last(x)                              # x's memory is a dense (B, V, C) tensor
    to_channels_last(x)                              # x in that layout (one copy unless it already is)
    to_channels_first(x)                             # x contiguous (one copy unless it already is)
    pointwise_conv_split(x, weight, bias, sizes)     # a 1x1 conv whose output comes as channel blocks (q and v of
                                                     # one projection), with a backward that needs no concat

They are defined beside the ops that use them (:mod:`aniformer_kernels.functional`).
"""

from .functional import is_channels_last, pointwise_conv_split, to_channels_first, to_channels_last

__all__ = ["is_channels_last", "to_channels_last", "to_channels_first", "pointwise_conv_split"]
