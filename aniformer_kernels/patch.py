"""``patch(model)``: swap this library's modules into a model written like the public AniFormer/NPT code.

Candidates are found by their children's names, never by class, so any model written like the public code
qualifies:

* attention block: children ``query_conv``, ``key_conv``, ``value_conv`` (1x1 ``Conv1d`` with bias, C -> C) and a
  1-element parameter ``gamma``;
* SPAdaIN: children ``conv_weight``, ``conv_bias`` (1x1 ``Conv1d`` with bias, same shapes) and ``norm``;
* residual block: children ``spadain1, conv1, spadain2, conv2, spadain_res, conv_res`` whose SPAdaINs qualify.

The names only nominate a block; its maths decides. Each candidate's replacement is checked against the block
itself before anything is swapped: both run on a float64 CPU copy of the block (constant parameters, such as a
zero-initialised ``gamma``, given random values so that every term counts) on random inputs of the block's shapes,
in train and eval mode, at two input scales. A block whose outputs differ (another scaling, another activation, a
``(1 + gamma)`` modulation, dropout), whose forward does not take the replacement's arguments, or whose shapes the
replacement cannot serve (query/key widths other than C) is left as it is, with a warning naming it and why; so is
everything inside it.

The 1x1 ``nn.Conv1d`` layers outside those blocks (and the residual blocks' own) become :class:`Conv1x1`
(:func:`pointwise_conv`: a GEMM on channels-last activations), and every ``nn.LayerNorm`` over one axis with a
weight and a bias (the public extractor's ``LayerNorm(V)``) a :class:`VertexLayerNorm` (the fused SPAdaIN op on
``(B, C, V)`` features, in their own dtype and layout; ``F.layer_norm`` on anything else), each holding the same
Parameters under the same names.

Layouts. On CUDA the library's ops are fastest on channels-last ``(B, C, V)`` tensors (memory ``(B, V, C)``), and a
model that converts back and forth between its modules pays a copy each way. So on the model's first forward
(again whenever the device type of its first tensor argument changes) ``patch`` watches the dataflow between the
modules it placed: a module whose every result is read only by other such modules hands it on channels-last; one
whose result anything else reads (the model's own code, any other module, the model's output) returns it
channels-first, as the original did. That first forward runs with every such module returning channels-first, as the
original; the plan applies from the next one. What is watched: module calls and torch functions (through a
``TorchFunctionMode``); a result read only by something torch does not see (a C extension's own entry point) or kept
on an attribute for a later call falls outside it, so such a model is patched with ``channels_last=False``.

Replacements hold the *same* Parameter and submodule objects, so an optimizer built before the patch keeps
working and ``state_dict`` keys are unchanged. The model's own ``forward`` must call these blocks as
``block(x)`` / ``block(x, cond)``, as the public code does.
"""

from __future__ import annotations

import copy
import warnings
from typing import Callable, List, Optional, Tuple

import torch
from torch import nn

from torch.overrides import TorchFunctionMode
from torch.utils import _pytree

from .modules import Conv1x1, SPAdaIN, SPAdaINResBlock, VertexLayerNorm, VertexSelfAttention

#: The verification's tolerance, relative to the largest output magnitude (float64 on both sides: the replacement's
#: folded weights and fused ops round differently, ~1e-14; a change of maths moves outputs by orders more).
_RTOL = 1e-7
_SAMPLE_B, _SAMPLE_V = 2, 12


class _Reject(Exception):
    """A candidate the replacement cannot serve; the message says why."""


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


def _plain_1x1(conv) -> bool:
    """An ``nn.Conv1d`` itself (not a subclass, whose forward may differ) with a 1x1 kernel: bias optional."""
    return (type(conv) is nn.Conv1d and conv.kernel_size == (1,) and conv.stride == (1,) and conv.padding == (0,)
            and conv.dilation == (1,) and conv.groups == 1)


def _retyped(module: nn.Module, cls, **attrs) -> nn.Module:
    """An instance of ``cls`` (a subclass of ``module``'s class) holding ``module``'s Parameters, buffers and hooks
    (its own dicts of the same objects), with ``attrs`` set on it."""
    new = cls.__new__(cls)
    new.__dict__.update({k: (v.copy() if isinstance(v, dict) else v) for k, v in module.__dict__.items()})
    new.__dict__.update(attrs)
    return new


def _vertex_norm(norm) -> bool:
    """An ``nn.LayerNorm`` itself over one axis with a weight and a bias: the public extractor's ``LayerNorm(V)``."""
    return (type(norm) is nn.LayerNorm and len(norm.normalized_shape) == 1 and norm.weight is not None
            and norm.bias is not None)


def _need_1x1(m: nn.Module, names) -> List[nn.Conv1d]:
    convs = [getattr(m, n, None) for n in names]
    for n, c in zip(names, convs):
        if not _is_1x1(c):
            raise _Reject(f"{n} is not a 1x1 Conv1d with bias")
    return convs


# ------------------------------------------------------------------ candidates: (kind, builder, sample shapes)

def _attention(m: nn.Module, backend: Optional[str]) -> nn.Module:
    q, k, v = _need_1x1(m, ("query_conv", "key_conv", "value_conv"))
    gamma = getattr(m, "gamma", None)
    if not isinstance(gamma, nn.Parameter) or gamma.numel() != 1:
        raise _Reject("gamma is not a 1-element Parameter")
    C = v.in_channels
    if v.out_channels != C or q.in_channels != C or k.in_channels != C:
        raise _Reject(f"query/key/value convs must all read the block's {C} channels and value_conv write {C}")
    if q.out_channels != C or k.out_channels != C:
        raise _Reject(f"query/key widths {q.out_channels}/{k.out_channels} differ from the {C} channels "
                      f"VertexSelfAttention projects to")
    return _around(VertexSelfAttention, channels=C, backend=backend, query_conv=q, key_conv=k, value_conv=v,
                   gamma=gamma)


def _spadain(m: nn.Module, backend: Optional[str]) -> nn.Module:
    if isinstance(m, SPAdaIN):
        return m
    cw, cb = _need_1x1(m, ("conv_weight", "conv_bias"))
    if cw.weight.shape != cb.weight.shape:
        raise _Reject(f"conv_weight {tuple(cw.weight.shape)} and conv_bias {tuple(cb.weight.shape)} differ")
    eps = getattr(getattr(m, "norm", None), "eps", 1e-5)
    return _around(SPAdaIN, eps=float(eps), backend=backend, conv_weight=cw, conv_bias=cb)


_RES_CHILDREN = ("spadain1", "conv1", "spadain2", "conv2", "spadain_res", "conv_res")


def _resblock(m: nn.Module, backend: Optional[str]) -> nn.Module:
    parts = {}
    for n in _RES_CHILDREN:
        child = getattr(m, n)
        parts[n] = _spadain(child, backend) if n.startswith("spadain") else child
    for n in ("conv1", "conv2", "conv_res"):
        if not _is_1x1(parts[n]):
            raise _Reject(f"{n} is not a 1x1 Conv1d with bias")
        if _plain_1x1(parts[n]):
            parts[n] = _retyped(parts[n], Conv1x1)
    return _around(SPAdaINResBlock, **parts)


def _shapes_attention(m):
    return ((m.value_conv.in_channels,),)


def _shapes_spadain(m):
    w = m.conv_weight.weight
    return ((w.shape[0],), (w.shape[1],))


def _shapes_resblock(m):
    return _shapes_spadain(m.spadain1)


_KINDS: Tuple[Tuple[str, Tuple[str, ...], Callable, Callable, type], ...] = (
    ("attention block", ("query_conv", "key_conv", "value_conv", "gamma"), _attention, _shapes_attention,
     VertexSelfAttention),
    ("residual block", _RES_CHILDREN, _resblock, _shapes_resblock, SPAdaINResBlock),
    ("SPAdaIN", ("conv_weight", "conv_bias", "norm"), _spadain, _shapes_spadain, SPAdaIN),
)


# ------------------------------------------------------------------ verification

def _float64_copy(block: nn.Module) -> nn.Module:
    """A deep copy of ``block`` on the CPU in float64 (its tensors copied there directly, never on its device), with
    every constant floating parameter (a zero gamma, a unit norm weight) given random values."""
    memo = {}
    for t in list(block.parameters()) + list(block.buffers()):
        d = t.detach().to("cpu", torch.float64 if t.is_floating_point() else t.dtype).clone()
        memo[id(t)] = nn.Parameter(d, requires_grad=t.requires_grad) if isinstance(t, nn.Parameter) else d
    twin = copy.deepcopy(block, memo)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in twin.parameters():
            if p.is_floating_point() and p.numel() and bool((p == p.flatten()[0]).all()):
                p.copy_(0.5 + torch.rand(p.shape, generator=g, dtype=p.dtype))
    return twin


def _mismatch(block: nn.Module, build: Callable, shapes: Callable) -> Optional[str]:
    """None if ``build(block)`` computes what ``block`` does (module docstring), else why not."""
    twin = _float64_copy(block)
    candidate = build(twin, "reference")
    g = torch.Generator().manual_seed(1)
    widths = shapes(twin)
    sample = [torch.randn(_SAMPLE_B, w[0], _SAMPLE_V, generator=g, dtype=torch.float64) for w in widths]
    for training in (True, False):
        twin.train(training)
        candidate.train(training)
        for scale in (1.0, 0.05):
            args = [sample[0] * scale] + sample[1:]
            with torch.no_grad():
                try:
                    want = twin(*args)
                except Exception as e:       # the block's own forward refuses the replacement's arguments
                    return f"its forward does not take {_signature(widths)}: {type(e).__name__}: {e}"
                got = candidate(*args)
            if not isinstance(want, torch.Tensor) or want.shape != got.shape:
                return f"its forward returns {getattr(want, 'shape', type(want).__name__)}, not {tuple(got.shape)}"
            err = (got - want).abs().max().item()
            tol = _RTOL * max(1.0, want.abs().max().item())
            if not err <= tol:
                return (f"the replacement's output differs by {err:.3g} ({'train' if training else 'eval'} mode, "
                        f"on random inputs {_signature(widths)}): other maths")
    return None


def _signature(widths) -> str:
    names = ("x", "cond")
    return "(" + ", ".join(f"{n}: (B, {w[0]}, V)" for n, w in zip(names, widths)) + ")"


# ------------------------------------------------------------------ the walk

def _patch(parent: nn.Module, prefix: str, backend: Optional[str], report: dict) -> None:
    for name, child in list(parent.named_children()):
        path = f"{prefix}{name}"
        if _plain_1x1(child):
            new = _retyped(child, Conv1x1)
            setattr(parent, name, new)
            report["convs"].append((path, new))
            continue
        if _vertex_norm(child):
            new = _retyped(child, VertexLayerNorm, backend=backend)
            setattr(parent, name, new)
            report["norms"].append((path, new))
            continue
        kind = next((k for k in _KINDS if all(hasattr(child, n) for n in k[1])), None)
        if kind is None or isinstance(child, kind[4]):
            if kind is None:
                _patch(child, path + ".", backend, report)
            continue
        label, _, build, shapes, _ = kind
        try:
            new = build(child, backend)
            keys, theirs = set(new.state_dict()), set(child.state_dict())
            if keys != theirs:
                raise _Reject(f"its parameters and buffers {sorted(theirs)} are not the replacement's {sorted(keys)}")
            reason = _mismatch(child, build, shapes)
        except _Reject as e:
            reason = str(e)
        if reason is not None:
            report["left"].append((path, type(child).__name__, label, reason))
            continue
        new.train(child.training)
        setattr(parent, name, new)
        report["blocks"].append((path, label, new))
        if label == "residual block":
            report["blocks"].extend((f"{path}.{n}", "SPAdaIN", None) for n in ("spadain1", "spadain2", "spadain_res")
                                    if getattr(child, n) is not getattr(new, n))


def patch(model: nn.Module, *, backend: Optional[str] = None, channels_last: Optional[bool] = None,
          verbose: bool = False) -> int:
    """Replace, in place, every attention, SPAdaIN and residual block inside ``model`` that computes what this
    library's module computes (module docstring), after checking that it does, and the 1x1 ``Conv1d`` layers by
    :class:`Conv1x1` and the ``nn.LayerNorm`` layers over one axis by :class:`VertexLayerNorm`.

    Returns the number of blocks replaced (a residual block counts with its three SPAdaINs; the convs and norms are
    not counted). ``model`` itself is never replaced (only its descendants), and a second call replaces nothing. A
    candidate left as it is raises a ``UserWarning`` naming it and why. ``backend`` is passed to the new modules
    (``None``: environment or auto). ``channels_last``: hand activations channels-last between the modules placed
    here (module docstring); ``None``: where the model runs on CUDA, ``False``: never, ``True``: on every device (the
    same values; the CPU gains nothing from it). ``verbose``: print what was replaced and what was left, and the
    layout plan once the first forward has made it.
    """
    report = {"convs": [], "norms": [], "blocks": [], "left": []}
    _patch(model, "", backend, report)
    for path, cls, label, reason in report["left"]:
        warnings.warn(f"aniformer_kernels.patch: left {path} ({cls}, named like a {label}) as it is: {reason}",
                      stacklevel=2)
    placed = report["convs"] + report["norms"] + [(p, m) for p, _, m in report["blocks"] if m is not None]
    for _, m in placed:
        m.out_layout = "channels_first"          # the original's layout until the first forward plans
    planner = getattr(model, "_aniformer_layout_planner", None)
    if planner is None:
        planner = _LayoutPlanner()
        model._aniformer_layout_planner = planner
        model.register_forward_pre_hook(planner.before, with_kwargs=True)
        model.register_forward_hook(planner.after, with_kwargs=True, always_call=True)
    planner.add(placed, channels_last, verbose)
    if verbose:
        print(_summary(report))
    return len(report["blocks"])


def _summary(report) -> str:
    blocks, convs, left = report["blocks"], report["convs"], report["left"]
    lines = [f"patch: replaced {len(blocks)} blocks"]
    lines += [f"  {path}: {label}" for path, label, _ in blocks]
    for kind, swapped in (("1x1 Conv1d -> Conv1x1", convs), ("LayerNorm -> VertexLayerNorm", report["norms"])):
        lines.append(f"{kind}: {len(swapped)}" + (f" ({', '.join(p for p, _ in swapped)})" if swapped else ""))
    lines.append(f"left as is: {len(left)}")
    lines += [f"  {path} ({cls}): {reason}" for path, cls, _, reason in left]
    return "\n".join(lines)


# ------------------------------------------------------------------ the layout plan

#: Tensor attributes and methods that read metadata only: a result passed to these is not read by the model's code.
_METADATA = {torch.Tensor.size, torch.Tensor.dim, torch.Tensor.__len__, torch.Tensor.numel}
_METADATA_GETTERS = {"shape", "dtype", "device", "requires_grad", "is_cuda", "ndim", "grad_fn", "is_leaf", "names",
                     "layout", "data"}


def _is_metadata(func) -> bool:
    if func in _METADATA:
        return True
    owner = getattr(func, "__self__", None)        # a property getter: Tensor.shape.__get__
    return getattr(owner, "__name__", None) in _METADATA_GETTERS and getattr(func, "__name__", "") == "__get__"


def _tensors(tree) -> List[torch.Tensor]:
    return [t for t in _pytree.tree_leaves(tree) if isinstance(t, torch.Tensor)]


class _Recorder(TorchFunctionMode):
    def __init__(self, planner: "_LayoutPlanner"):
        super().__init__()
        self.planner = planner

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if self.planner.depth == 0 and not _is_metadata(func):
            self.planner.read_by_model(_tensors((args, kwargs)))
        return func(*args, **kwargs)


class _LayoutPlanner:
    """Plans the ``out_layout`` of the modules ``patch`` placed from one watched forward (module docstring)."""

    def __init__(self):
        self.modules: List[Tuple[str, nn.Module]] = []
        self.channels_last: Optional[bool] = None
        self.verbose = False
        self.planned_for: Optional[str] = None
        self._reset()

    def _reset(self):
        self.depth = 0
        self.mode = None
        self.handles = []
        self.produced = {}      # id(tensor) -> (tensor, module index): kept alive while watching so ids stay unique
        self.ran, self.read_by_ours, self.read_by_other = set(), set(), set()

    def add(self, placed, channels_last: Optional[bool], verbose: bool) -> None:
        known = {id(m) for _, m in self.modules}
        self.modules += [(p, m) for p, m in placed if id(m) not in known]
        self.channels_last, self.verbose = channels_last, verbose
        self.planned_for = None
        for _, m in self.modules:
            m.out_layout = "channels_first"

    # hooks on the patched model
    def before(self, model, args, kwargs):
        if self.mode is not None or torch.compiler.is_compiling():
            return None
        if torch.cuda.is_available() and torch.cuda.is_current_stream_capturing():
            return None
        first = next(iter(_tensors((args, kwargs))), None)
        device = first.device.type if first is not None else "cpu"
        if device == self.planned_for:
            return None
        self.planned_for = None
        self.device = device
        for i, (_, m) in enumerate(self.modules):
            m.out_layout = "channels_first"
            self.handles.append(m.register_forward_pre_hook(
                lambda mod, a, kw, i=i: self._enter(i, a, kw), with_kwargs=True))
            self.handles.append(m.register_forward_hook(
                lambda mod, a, kw, out, i=i: self._leave(i, out), with_kwargs=True, always_call=True))
        self.mode = _Recorder(self)
        self.mode.__enter__()
        return None

    def after(self, model, args, kwargs, output):
        if self.mode is None:
            return None
        ok = self.depth == 0
        self.read_by_model(_tensors(output))           # a result the model returns is the user's
        self.mode.__exit__(None, None, None)
        for h in self.handles:
            h.remove()
        if ok:
            self._plan()
        self._reset()
        return None

    def _enter(self, i, args, kwargs):
        if self.depth == 0:
            for t in _tensors((args, kwargs)):
                src = self.produced.get(id(t))
                if src is not None and src[0] is t:
                    self.read_by_ours.add(src[1])
        self.depth += 1

    def _leave(self, i, out):
        self.depth -= 1
        if self.depth == 0:
            self.ran.add(i)
            for t in _tensors(out):
                self.produced[id(t)] = (t, i)

    def read_by_model(self, tensors) -> None:
        for t in tensors:
            src = self.produced.get(id(t))
            if src is not None and src[0] is t:
                self.read_by_other.add(src[1])

    def _plan(self):
        on = self.channels_last if self.channels_last is not None else self.device == "cuda"
        for i, (_, m) in enumerate(self.modules):
            keep = on and i in self.ran and i in self.read_by_ours and i not in self.read_by_other
            m.out_layout = "channels_last" if keep else "channels_first"
        self.planned_for = self.device
        if self.verbose:
            print(self.describe())

    def describe(self) -> str:
        if self.planned_for is None:
            return "patch: the layout plan is made on the model's next forward"
        last = [p for p, m in self.modules if m.out_layout == "channels_last"]
        first = [p for p, m in self.modules if m.out_layout != "channels_last"]
        return (f"patch: layout plan for {self.planned_for}: channels-last out of {len(last)} modules "
                f"({', '.join(last) or 'none'}); channels-first out of {len(first)} ({', '.join(first) or 'none'})")
