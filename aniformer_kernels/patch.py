"""``patch(model)``: swap this library's modules into a model that has the public AniFormer/NPT structure.

Modules are recognised by structure, never by class, so any model written like the public code qualifies:

* attention block: children ``query_conv``, ``key_conv``, ``value_conv`` (1x1 Conv1d, with bias, q/k/v all
  reading C channels, value writing C) and a 1-element parameter ``gamma``; a ``softmax`` child, if any, must be
  ``nn.Softmax`` over the last axis;
* SPAdaIN: children ``conv_weight``, ``conv_bias`` (1x1 Conv1d with bias, same shapes) and ``norm``, an
  ``InstanceNorm1d`` without affine parameters or running statistics;
* residual block: children ``spadain1, conv1, spadain2, conv2, spadain_res, conv_res`` whose SPAdaINs qualify;
  a ``relu`` child, if any, must be ``nn.ReLU``.

Replacements hold the *same* Parameter and submodule objects, so an optimizer built before the patch keeps
working and ``state_dict`` keys are unchanged. The model's own ``forward`` must call these blocks as
``block(x)`` / ``block(x, cond)``, as the public code does.
"""

from __future__ import annotations

from typing import Optional

from torch import nn

from .modules import SPAdaIN, SPAdaINResBlock, VertexSelfAttention


def _around(cls, **attrs) -> nn.Module:
    """An instance of ``cls`` that holds the given (existing) submodules, Parameters and attributes, without running
    ``cls.__init__`` (which would create fresh parameters)."""
    new = cls.__new__(cls)
    nn.Module.__init__(new)
    for name, value in attrs.items():
        setattr(new, name, value)
    return new


def _is_1x1(conv) -> bool:
    return (isinstance(conv, nn.Conv1d) and conv.kernel_size == (1,) and conv.stride == (1,)
            and conv.padding == (0,) and conv.dilation == (1,) and conv.groups == 1 and conv.bias is not None)


def _as_attention(m: nn.Module, backend: Optional[str]) -> Optional[nn.Module]:
    if isinstance(m, VertexSelfAttention):
        return None
    q, k, v = (getattr(m, n, None) for n in ("query_conv", "key_conv", "value_conv"))
    gamma = getattr(m, "gamma", None)
    if not all(_is_1x1(c) for c in (q, k, v)) or not isinstance(gamma, nn.Parameter) or gamma.numel() != 1:
        return None
    softmax = getattr(m, "softmax", None)          # the public block's softmax runs over the keys (last axis)
    if softmax is not None and not (type(softmax) is nn.Softmax and softmax.dim in (-1, 2)):
        return None
    C = v.in_channels
    if not (q.in_channels == k.in_channels == C and v.out_channels == C and q.out_channels == k.out_channels):
        return None
    return _around(VertexSelfAttention, channels=C, backend=backend, query_conv=q, key_conv=k, value_conv=v,
                   gamma=gamma)


def _as_spadain(m: nn.Module, backend: Optional[str]) -> Optional[nn.Module]:
    if isinstance(m, SPAdaIN):
        return None
    cw, cb, norm = (getattr(m, n, None) for n in ("conv_weight", "conv_bias", "norm"))
    if not (_is_1x1(cw) and _is_1x1(cb) and isinstance(norm, nn.InstanceNorm1d)):
        return None
    if norm.affine or norm.track_running_stats or cw.weight.shape != cb.weight.shape:
        return None
    return _around(SPAdaIN, eps=float(norm.eps), backend=backend, conv_weight=cw, conv_bias=cb)


_RES_CHILDREN = ("spadain1", "conv1", "spadain2", "conv2", "spadain_res", "conv_res")


def _as_resblock(m: nn.Module, backend: Optional[str]) -> Optional[nn.Module]:
    if isinstance(m, SPAdaINResBlock):
        return None
    parts = [getattr(m, n, None) for n in _RES_CHILDREN]
    if not all(isinstance(p, nn.Module) for p in parts):
        return None
    if not all(isinstance(getattr(m, n), SPAdaIN) for n in ("spadain1", "spadain2", "spadain_res")):
        return None
    relu = getattr(m, "relu", None)                # the public block's activation; any other is not ours to fuse
    if relu is not None and type(relu) is not nn.ReLU:
        return None
    return _around(SPAdaINResBlock, **dict(zip(_RES_CHILDREN, parts)))


_MATCHERS = (_as_attention, _as_spadain, _as_resblock)


def _patch(parent: nn.Module, backend: Optional[str]) -> int:
    count = 0
    for name, child in list(parent.named_children()):
        count += _patch(child, backend)          # children first: a res block needs its SPAdaINs patched
        for match in _MATCHERS:
            new = match(child, backend)
            if new is not None:
                new.train(child.training)
                setattr(parent, name, new)
                count += 1
                break
    return count


def patch(model: nn.Module, *, backend: Optional[str] = None) -> int:
    """Replace, in place, every public-structure attention, SPAdaIN and residual block inside ``model``.

    Returns the number of modules replaced. ``model`` itself is never replaced (only its descendants), and a
    second call replaces nothing. ``backend`` is passed to the new modules (``None``: environment or auto).
    """
    return _patch(model, backend)
