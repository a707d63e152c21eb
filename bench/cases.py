"""The case lists and the implementations timed for each case.

Suites
    ``attention``  vertex attention, op level: forward, and forward + backward ("train").
    ``spadain``    SPAdaIN (+ReLU), op level: forward, and forward + backward.
    ``model``      AniFormer inference (driving ``(B, T, 3, V)``, target ``(B, 3, V)``), no grad.
    ``train``      one AniFormer training step: forward, MSE loss, backward, Adam step.
An op's batch is the model's frame batch, ``B*T`` meshes, so "ms per frame" means the same at both levels.

Implementations (``kind`` comparator | library)
    comparator  ``plain`` (the public code's structure: :mod:`bench.baselines`, and the model
                :class:`aniformer.public_structure.Transformer3D`), ``sdpa-<backend>`` (ops) / ``plain-sdpa``
                (model: ``Transformer3D`` with the SDPA attention hook), ``compile`` (``torch.compile`` of
                ``plain``).
    library     ``lib-<backend>`` for reference, triton, cuda and auto (op-level: the functional op with that
                ``backend=``; model: ``aniformer.model.AniFormer(backend=...)``), and ``lib-patch`` (model:
                ``aniformer_kernels.patch`` applied to ``plain``, its convs included, eager; GPU also
                ``lib-patch-graph``: ``aniformer_kernels.optimize`` of ``plain``, the precision policy and CUDA graphs
                of inference or of a training step's forward and backward); model suites also ``lib-auto-compile``
                (``torch.compile`` of our model, headline case only), ``lib-auto-graph`` (CUDA graphs: inference, or
                forward and backward of a training step; op suites: the op's calls replayed, one graph per input
                set, i.e. device time without the host path), ``lib-auto-cfirst`` (GPU: channels-first activations,
                ``AniFormer(channels_last=False)``; the default is channels-last) and ``lib-auto-ckpt`` (training with per-encoder
                checkpointing); op suites also ``lib-auto-cl`` and ``lib-auto-cl-graph``: the auto op, eager and
                replayed, on the model's channels-last inputs (the other impls, ``lib-auto`` among them, get
                channels-first (B, C, V) tensors and, training, a channels-first output gradient: what a user's
                channels-first code hands the op). A backend that cannot run here is recorded as
                skipped with the reason ``aniformer_kernels.explain_backend`` gives.
Precision (``dtype`` field): ``bf16`` | ``tf32`` | ``fp32``, see :class:`aniformer.inference.Precision`.

Budget (the default GPU lists: a whole ``all`` run is estimated at ~8 minutes on an H100, not yet timed whole)
    * ``torch.compile`` costs 20-45 s of compilation per model shape, so ``compile`` runs only at the headline case of
      each suite (V = 6,890 where listed, the largest B and C, the first dtype);
    * SDPA comparators at V > 8,192 run in bf16 only (fp32 SDPA has only the ~35 TFLOP/s efficient/math kernels);
      ``plain-sdpa`` in the model runs in bf16 only, for the same reason;
    * ``lib-reference`` (the CPU fallback, chunked PyTorch) runs at model level on a GPU only up to V = 8,192: at
      27,554 it takes seconds per call, and the op suites already time it there;
    * op sweeps: V in {3889, 6890, 27554} at C = 1024 and C in {256, 512} at V = 6890 (SPAdaIN, being cheap, runs
      the whole C x V grid), B = 2, T = 3, bf16 and TF32, plus fp32 at the headline shape;
    * model and training: V in {3889, 6890, 27554} x B in {1, 2}, T = 3, bf16 and TF32, plus fp32 at V = 6890, B = 2.
    Explicit ``--V/--batch/--frames/--C/--dtype`` replace the lists by the cross product of what was given.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import itertools
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from aniformer import public_structure

from . import baselines
from .harness import Precision, Skip, relative_error

SUITES = ("attention", "spadain", "model", "train")
OPS = {"attention": "vertex_attention", "spadain": "spadain", "model": "aniformer", "train": "aniformer"}
LIB_BACKENDS = ("reference", "triton", "cuda", "auto")

GPU_V = (3889, 6890, 27554)
GPU_BATCH = (1, 2)
GPU_FRAMES = 3
GPU_C = (256, 512, 1024)
HEADLINE_V = 6890
GPU_DTYPES = ("bf16", "tf32")
SDPA_BF16_ONLY_ABOVE_V = 8192
REFERENCE_MODEL_MAX_V = 8192

CPU_V = (16, 32)
CPU_BATCH = (1,)
CPU_FRAMES = 2
CPU_C = (16,)
#: Model widths: the paper's on a GPU; narrow on a CPU, where the suite checks the harness, not speed.
GPU_MODEL_C = 1024
CPU_MODEL_C = 32
CPU_DTYPES = ("fp32", "bf16")

#: The project's performance targets (H100, B = 2, T = 3), checked against the best library record of each case.
TARGETS = (
    {"what": "inference V=6890 bf16", "match": {"suite": "model", "dtype": "bf16", "B": 2, "T": 3, "V": 6890},
     "metric": "ms_per_frame", "bound": 1.0},
    {"what": "inference V=6890 TF32", "match": {"suite": "model", "dtype": "tf32", "B": 2, "T": 3, "V": 6890},
     "metric": "ms_per_frame", "bound": 1.8},
    {"what": "training step V=6890 bf16", "match": {"suite": "train", "dtype": "bf16", "B": 2, "T": 3, "V": 6890},
     "metric": "ms_per_frame", "bound": 4.0},
    {"what": "training step V=6890 bf16, peak", "match": {"suite": "train", "dtype": "bf16", "B": 2, "T": 3,
                                                          "V": 6890}, "metric": "peak_gib", "bound": 3.0},
    {"what": "inference V=27554 bf16", "match": {"suite": "model", "dtype": "bf16", "B": 2, "T": 3, "V": 27554},
     "metric": "ms_per_frame", "bound": 12.0},
    {"what": "training step V=27554 bf16", "match": {"suite": "train", "dtype": "bf16", "B": 2, "T": 3,
                                                     "V": 27554}, "metric": "ms_per_frame", "bound": 45.0},
    {"what": "training step V=27554 bf16, peak", "match": {"suite": "train", "dtype": "bf16", "B": 2, "T": 3,
                                                           "V": 27554}, "metric": "peak_gib", "bound": 20.0},
)


@dataclasses.dataclass(frozen=True)
class Case:
    suite: str
    pass_: str          # "fwd" | "train" (op suites), "infer" (model), "train" (train)
    dtype: str
    B: int
    T: int
    V: int
    C: int              # op channels; for the model its width (encoders C -> C, C/2, C/2, C/4)

    @property
    def op(self) -> str:
        return OPS[self.suite]

    @property
    def frames(self) -> int:
        return self.B * self.T


def _passes(suite: str) -> Tuple[str, ...]:
    return {"attention": ("fwd", "train"), "spadain": ("fwd", "train"), "model": ("infer",),
            "train": ("train",)}[suite]


def build_cases(suite: str, device: torch.device, *, dtypes: Optional[Sequence[str]] = None,
                Vs: Optional[Sequence[int]] = None, batches: Optional[Sequence[int]] = None,
                frames: Optional[int] = None, Cs: Optional[Sequence[int]] = None) -> List[Case]:
    """The budgeted default list (module docstring), or the cross product of whatever was given."""
    if suite not in SUITES:
        raise ValueError(f"suite {suite!r} is not one of {SUITES}")
    gpu = device.type == "cuda"
    op_level = suite in ("attention", "spadain")
    explicit = any(x is not None for x in (dtypes, Vs, batches, frames, Cs))
    dt = tuple(dtypes or (GPU_DTYPES if gpu else CPU_DTYPES))
    T = frames or (GPU_FRAMES if gpu else CPU_FRAMES)
    out: List[Case] = []
    if explicit or not gpu:
        Vs = tuple(Vs or (GPU_V if gpu else CPU_V))
        Bs = tuple(batches or ((2,) if gpu and op_level else GPU_BATCH if gpu else CPU_BATCH))
        Cs = tuple(Cs or ((GPU_C if gpu else CPU_C) if op_level else (GPU_MODEL_C if gpu else CPU_MODEL_C,)))
        for p, d, B, V, C in itertools.product(_passes(suite), dt, Bs, Vs, Cs):
            out.append(Case(suite, p, d, B, T, V, C))
        return out
    if op_level:
        shapes = ([(V, C) for V in GPU_V for C in GPU_C] if suite == "spadain"
                  else [(V, 1024) for V in GPU_V] + [(HEADLINE_V, C) for C in GPU_C if C != 1024])
        for p in _passes(suite):
            out += [Case(suite, p, d, 2, T, V, C) for d in dt for V, C in shapes]
            out.append(Case(suite, p, "fp32", 2, T, HEADLINE_V, 1024))
    else:
        for p in _passes(suite):
            out += [Case(suite, p, d, B, T, V, GPU_MODEL_C) for d in dt for V in GPU_V for B in GPU_BATCH]
            out.append(Case(suite, p, "fp32", 2, T, HEADLINE_V, GPU_MODEL_C))
    return out


def headline(cases: Sequence[Case]) -> Tuple[int, int, int, str]:
    """(V, B, C, dtype) of the one case per suite where ``compile`` runs (see the budget in the module docstring)."""
    Vs = sorted({c.V for c in cases})
    V = HEADLINE_V if HEADLINE_V in Vs else Vs[0]
    return V, max(c.B for c in cases), max(c.C for c in cases), cases[0].dtype


# ------------------------------------------------------------------------------------------------- library bits

def _kernels():
    import aniformer_kernels
    return aniformer_kernels


def backend_reason(op: str, backend: str, *tensors) -> Optional[str]:
    """None when ``backend`` can run ``op`` on these tensors, else the reason from ``explain_backend``."""
    if backend == "auto":
        return None
    text = _kernels().explain_backend(op, *tensors)
    for line in text.splitlines()[1:]:
        name, _, rest = line.strip().partition(" ")
        if name == backend:
            rest = rest.strip()
            if "skipped (" in rest:
                return rest[rest.index("skipped (") + len("skipped ("):-1]
            return rest if rest.startswith("not registered") else None
    return f"{backend} is not listed by explain_backend"


def auto_choice(op: str, *tensors) -> str:
    """``"auto -> triton"``: the first line of ``explain_backend``."""
    return _kernels().explain_backend(op, *tensors).splitlines()[0].split(": ", 1)[1]


@dataclasses.dataclass
class Impl:
    name: str
    kind: str                     # comparator | library
    build: Callable[[], Callable]  # may raise Skip
    family: str = "plain"         # which reference its output is checked against (model suites)
    detail: Optional[str] = None
    graph_capture: bool = False   # replays CUDA graphs: peak memory read over the capture (bench.harness)
    inputs: Optional[Callable[[int], tuple]] = None   # its own input set i (default: the workload's make_inputs)


def _op_runner(f: Callable, precision: Precision, device_type: str, train: bool) -> Callable:
    """The timed callable of an op: forward under the precision's autocast; for ``train`` also the backward of a
    fixed random output gradient (the last input), returning the output and the gradients of the leaves."""
    if not train:
        def run(*args):
            with precision.autocast(device_type):
                return f(*args)
        return run

    def run_train(*args):
        *xs, grad = args
        leaves = [x for x in xs if isinstance(x, torch.Tensor) and x.requires_grad]
        for x in leaves:
            x.grad = None
        with precision.autocast(device_type):
            out = f(*xs)
        # Under bf16 autocast a plain comparator may return float32; the gradient follows the output's dtype.
        out.backward(grad if grad.dtype == out.dtype else grad.to(out.dtype))
        return (out, *[x.grad for x in leaves])
    return run_train


class GraphedOp:
    """An op call replayed from CUDA graphs, one captured per input set (its tensors' addresses are the key), so
    that timed calls measure the op's device time without its host path (dispatch, autograd, launches: at the
    SPAdaIN op's sizes that host path measured longer than the kernels). :func:`bench.harness.measure` calls
    :meth:`prepare` with every input set before timing, so no capture happens inside the timed calls. The outputs
    live in the graphs' memory pools, which a replay does not allocate: mark its Impl ``graph_capture`` so that
    the harness reads the peak over the capture."""

    def __init__(self, run: Callable):
        self.run, self.graphs = run, {}

    @staticmethod
    def _key(args) -> tuple:
        return tuple(a.data_ptr() for a in args if isinstance(a, torch.Tensor))

    def prepare(self, sets) -> None:
        for args in sets:
            self._graph(args)

    def _graph(self, args):
        key = self._key(args)
        if key not in self.graphs:
            from aniformer.inference import capture_graph
            self.graphs[key] = capture_graph(self.run, args)
        return self.graphs[key]

    def __call__(self, *args):
        graph, out = self._graph(args)
        graph.replay()
        return out


def _compiled(f):
    def build():
        torch._dynamo.reset()   # a fresh cache: no recompile limit hit, no graph from another shape reused
        return torch.compile(f, dynamic=False)
    return build


# ------------------------------------------------------------------------------------------------- op workloads

def _channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` (B, C, V) with the same values in channels-last memory: a (B, C, V) view of a contiguous (B, V, C)."""
    return x.transpose(1, 2).contiguous().transpose(1, 2)


class OpWorkload:
    """Inputs, work, reference and implementations of one op-level case."""

    def __init__(self, case: Case, device: torch.device):
        self.case, self.device = case, device
        self.precision = Precision(case.dtype)
        self.train = case.pass_ == "train"
        self._ref = None
        self._ref_done = False

    # Subclasses define tensors(randn), grad_flags(), output_shape(), plain, lib_fn(backend), extra_comparators(),
    # work() and channels_last_tensors (the tensors the model holds channels-last, by position in tensors()).
    channels_last_tensors: Tuple[int, ...] = ()

    def make_inputs(self, i: int, channels_last: bool = False) -> tuple:
        """Input set ``i``: random (seeded by i) on the device, in the precision's dtype; for ``train`` the leaves
        that have gradients require grad and a random output gradient comes last. ``channels_last``: the same
        values, with the tensors of ``channels_last_tensors`` and the output gradient in the model's channels-last
        memory ((B, C, V) views of (B, V, C) memory, as the model's activations are)."""
        g = torch.Generator(device=self.device).manual_seed(1000 + i)
        dtype = self.precision.dtype

        def randn(*shape):
            return torch.randn(*shape, generator=g, device=self.device).to(dtype)
        xs = self.tensors(randn)
        if channels_last:
            xs = [_channels_last(x) if j in self.channels_last_tensors else x for j, x in enumerate(xs)]
        for x, need in zip(xs, self.grad_flags()):
            x.requires_grad_(self.train and need)
        if self.train:
            grad = randn(*self.output_shape())
            xs.append(_channels_last(grad) if channels_last else grad)
        return tuple(xs)

    def reference(self):
        """The float64 reference outputs (and gradients) on input set 0, on the CPU; None if it cannot run."""
        if not self._ref_done:
            self._ref_done = True
            try:
                # The very values the impls see (rounded to the precision's dtype), widened to float64.
                args = tuple(x.detach().double().requires_grad_(x.requires_grad) for x in self.make_inputs(0))
                run = _op_runner(self.lib_fn("reference"), Precision("fp32"), self.device.type, self.train)
                out = run(*args)
                out = out if isinstance(out, tuple) else (out,)
                self._ref = tuple(o.detach().cpu() for o in out)
            except Exception:  # noqa: BLE001 - no reference means no err column, not a failed case
                self._ref = None
        return self._ref

    def checker(self, family: str) -> Callable:
        return self.check          # one reference per op case, whatever the impl

    def check(self, out) -> Optional[float]:
        ref = self.reference()
        if ref is None:
            return None
        out = out if isinstance(out, tuple) else (out,)
        return relative_error(tuple(o.detach() for o in out), ref)

    def _inputs(self, channels_last: bool) -> Optional[Callable[[int], tuple]]:
        """An impl's own input sets: the channels-last ones, or None (the workload's :meth:`make_inputs`)."""
        return functools.partial(self.make_inputs, channels_last=True) if channels_last else None

    def _lib_impl(self, backend: str, channels_last: bool = False) -> Impl:
        """``lib-<backend>``; ``channels_last``: ``lib-<backend>-cl``, the same op on the model's layout."""
        make = self._inputs(channels_last)
        sample = [t for t in (make or self.make_inputs)(0)[: self.n_op_tensors]]
        why = backend_reason(self.case.op, backend, *sample)
        detail = auto_choice(self.case.op, *sample) if backend == "auto" else None
        del sample

        def build():
            if why is not None:
                raise Skip(why)
            return _op_runner(self.lib_fn(backend), self.precision, self.device.type, self.train)
        return Impl(f"lib-{backend}" + ("-cl" if channels_last else ""), "library", build, detail=detail,
                    inputs=make)

    def _comparator(self, name: str, f: Callable) -> Impl:
        return Impl(name, "comparator", lambda: _op_runner(f, self.precision, self.device.type, self.train))

    def impls(self, head: Tuple[int, int, Optional[int], str]) -> List[Impl]:
        c = self.case
        out = [self._comparator("plain", self.plain)]
        out += self.extra_comparators()
        if (c.V, c.B, c.C, c.dtype) == head:
            out.append(Impl("compile", "comparator", self._compile_build()))
        out += [self._lib_impl(b) for b in LIB_BACKENDS]
        out.append(self._graph_impl())
        # The model's layout: its activations are channels-last on CUDA, where the attention reads q, k, v in place
        # and SPAdaIN runs its channels-last tiles; channels-first attention inputs pay a channels-last copy.
        out += [self._lib_impl("auto", channels_last=True), self._graph_impl(channels_last=True)]
        return out

    def _graph_impl(self, channels_last: bool = False) -> Impl:
        """``lib-auto-graph`` (``lib-auto-cl-graph`` on channels-last inputs): the auto op replayed from CUDA
        graphs (:class:`GraphedOp`): device time only."""
        def build():
            if self.device.type != "cuda":
                raise Skip("CUDA graphs need a CUDA device")
            return GraphedOp(_op_runner(self.lib_fn("auto"), self.precision, self.device.type, self.train))
        return Impl("lib-auto-cl-graph" if channels_last else "lib-auto-graph", "library", build,
                    graph_capture=True, inputs=self._inputs(channels_last))

    def _compile_build(self):
        build = _compiled(self.plain)
        return lambda: _op_runner(build(), self.precision, self.device.type, self.train)


class AttentionWorkload(OpWorkload):
    """q, k ~ N(0, C^-1/2) so that the unscaled logits q.k have unit variance; v ~ N(0, 1)."""

    n_op_tensors = 3
    channels_last_tensors = (0, 1, 2)     # the model's q, v (one GEMM's outputs) and keys (its activations)

    def tensors(self, randn):
        Bt, C, V = self.case.frames, self.case.C, self.case.V
        s = self.case.C ** -0.25
        return [randn(Bt, C, V) * s, randn(Bt, C, V) * s, randn(Bt, C, V)]

    def grad_flags(self):
        return (True, True, True)

    def output_shape(self):
        return (self.case.frames, self.case.C, self.case.V)

    @staticmethod
    def plain(q, k, v):
        return baselines.plain_attention(q, k, v)

    def lib_fn(self, backend):
        va = _kernels().vertex_attention
        return lambda q, k, v: va(q, k, v, scale=1.0, backend=backend)

    def extra_comparators(self):
        if self.case.V > SDPA_BF16_ONLY_ABOVE_V and self.case.dtype != "bf16":
            return []
        out = []
        for b in baselines.SDPA_BACKENDS:
            def f(q, k, v, b=b):
                try:
                    return baselines.sdpa_attention(q, k, v, backend=b)
                except RuntimeError as exc:
                    if "out of memory" in str(exc).lower():
                        raise
                    raise Skip(f"SDPA {b} does not take this case: {str(exc).splitlines()[0][:160]}") from None
            out.append(self._comparator(f"sdpa-{b}", f))
        return out

    def work(self) -> Dict[str, float]:
        c = self.case
        flops = 4.0 * c.frames * c.V * c.V * c.C
        return {"flops": flops * (3.5 if self.train else 1.0)}


class SpadainWorkload(OpWorkload):
    """x ~ 0.5 + 2 N(0, 1) (a nonzero mean, as real features have), cond (xyz) ~ 0.5 N(0, 1), weights ~ 0.5 N,
    gamma bias ~ 1 + 0.1 N, beta bias ~ 0.1 N. All tensors in the precision's dtype; relu=True (as in the res block)."""

    n_op_tensors = 2
    channels_last_tensors = (0,)          # x; the condition (the target's xyz) stays channels-first, as in the model

    def tensors(self, randn):
        Bt, C, V = self.case.frames, self.case.C, self.case.V
        return [0.5 + 2 * randn(Bt, C, V), 0.5 * randn(Bt, 3, V), 0.5 * randn(C, 3), 1 + 0.1 * randn(C),
                0.5 * randn(C, 3), 0.1 * randn(C)]

    def grad_flags(self):
        return (True, False, True, True, True, True)

    def output_shape(self):
        return (self.case.frames, self.case.C, self.case.V)

    @staticmethod
    def plain(x, cond, wg, bg, wb, bb):
        return baselines.plain_spadain(x, cond, wg, bg, wb, bb, relu=True)

    def lib_fn(self, backend):
        sp = _kernels().spadain
        return lambda x, cond, wg, bg, wb, bb: sp(x, cond, wg, bg, wb, bb, relu=True, backend=backend)

    def extra_comparators(self):
        return []

    def work(self) -> Dict[str, float]:
        """Bytes a fused kernel must move: forward reads x, writes y; backward reads dy and x, writes dx."""
        c = self.case
        elt = torch.finfo(self.precision.dtype).bits // 8
        big = c.frames * c.C * c.V * elt
        return {"nbytes": (5.0 if self.train else 2.0) * big}


# ------------------------------------------------------------------------------------------------- model workload

def model_widths(C: int) -> Tuple[int, ...]:
    """Extractor output and the four encoders' widths: (C, C, C/2, C/2, C/4); the paper's C is 1024."""
    return (C, C, C // 2, C // 2, C // 4)


def model_flops_per_frame(V: int, C: int = 1024) -> Tuple[float, float]:
    """(1x1-conv FLOPs, attention FLOPs) of one AniFormer forward per output mesh at Vd = Vt = V, width C.

    convs: feature extractor 3->64->128->C; per encoder Cin->C_i plus q, k, v and the res block's three C_i x C_i
    convs (6 more GEMMs of that size) and six 3->C_i SPAdaIN convs; conv5 C/4->3. attention: 4 V^2 C_i per encoder
    (q.k and p.v). At V = 6,890, C = 1024: 164 + 437 = 602 GFLOP.
    """
    widths = model_widths(C)
    convs = 2.0 * V * (3 * 64 + 64 * 128 + 128 * C + widths[-1] * 3)
    attn = 0.0
    for cin, c in zip(widths, widths[1:]):
        convs += 2.0 * V * (cin * c + 6 * c * c + 6 * 3 * c)
        attn += 4.0 * V * V * c
    return convs, attn


def init_for_benchmark(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Deterministic weights; every 1-element ``gamma`` (0 at init in the public code) set to 0.1 so the attention
    reaches the output and the correctness check sees it; the temporal embedding small and nonzero."""
    torch.manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.Conv1d):
            m.reset_parameters()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma") and p.numel() == 1:
                p.fill_(0.1)
            elif "pos_embed" in name.lower() or "temporal" in name.lower():
                p.normal_(0.0, 0.02)
    return model


def ours_model(C: int, backend: str, **options) -> torch.nn.Module:
    """``aniformer.model.AniFormer(backend=..., **options)`` at width C, imported lazily (the op suites do not
    need it)."""
    try:
        from aniformer.model import AniFormer
    except ImportError as exc:
        raise Skip(f"aniformer.model.AniFormer is not importable ({exc})") from None
    return AniFormer(feat_channels=C, encoder_channels=model_widths(C)[1:], backend=backend, **options)


class ModelWorkload:
    """Model-level case: inputs, reference and implementations. Masters live on the CPU; each impl copies one to
    the device, so only the model being timed occupies GPU memory."""

    def __init__(self, case: Case, device: torch.device):
        self.case, self.device = case, device
        self.precision = Precision(case.dtype)
        self.train = case.suite == "train"
        self.master = init_for_benchmark(public_structure.Transformer3D(
            num_points=case.V, bottleneck_size=case.C, video_len=case.T), seed=0)
        self._ours_master = None
        self._refs: Dict[str, object] = {}

    def make_inputs(self, i: int) -> tuple:
        """Input set ``i`` (float32, on the device): driving, target and, for training, a random ground truth."""
        g = torch.Generator(device=self.device).manual_seed(2000 + i)
        B, T, V = self.case.B, self.case.T, self.case.V
        shapes = [(B, T, 3, V), (B, 3, V)] + ([(B, T, 3, V)] if self.train else [])
        return tuple(0.5 * torch.randn(*s, generator=g, device=self.device) for s in shapes)

    def ours_master(self, backend: str, **options) -> torch.nn.Module:
        """Our model with this backend and options, all sharing one set of weights."""
        if self._ours_master is None:
            self._ours_master = init_for_benchmark(ours_model(self.case.C, "reference"), seed=0)
        m = ours_model(self.case.C, backend, **options)
        m.load_state_dict(self._ours_master.state_dict())
        return m

    def _runner(self, model: torch.nn.Module, vertices_last: bool = False) -> Callable:
        """Inference or a training step of ``model``; ``vertices_last``: its output is ``(B, T, V, 3)`` (the public
        structure's), transposed to the ground truth's ``(B, T, 3, V)`` for the loss."""
        dev, prec = self.device.type, self.precision
        if not self.train:
            model.eval()

            def infer(driving, target):
                with torch.no_grad(), prec.autocast(dev):
                    return model(driving, target)
            return infer
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)

        def step(driving, target, gt):
            opt.zero_grad(set_to_none=True)
            with prec.autocast(dev):
                out = model(driving, target)
                loss = F.mse_loss((out.transpose(-1, -2) if vertices_last else out).float(), gt)
            loss.backward()
            opt.step()
            return loss.detach()
        return step

    def reference(self, family: str):
        """float64 output on input set 0 (inference only; a training step changes the weights it is timed with)."""
        if self.train:
            return None
        if family not in self._refs:
            try:
                if family == "plain":
                    model = copy.deepcopy(self.master)
                    _kernels().patch(model, backend="reference")   # chunked attention: no V x V in float64
                else:
                    model = self.ours_master("reference")
                model = model.double().to(self.device).eval()
                with torch.no_grad():
                    self._refs[family] = model(*(x.double() for x in self.make_inputs(0))).cpu()
                del model
            except Exception:  # noqa: BLE001 - no reference means no err column, not a failed case
                self._refs[family] = None
        return self._refs[family]

    def checker(self, family: str):
        def check(out):
            ref = self.reference(family)
            return None if ref is None or self.train else relative_error(out, ref)
        return check

    def _plain_build(self, attention=None, transform: Optional[Callable] = None):
        def build():
            model = copy.deepcopy(self.master)
            if attention is not None:
                for m in model.modules():
                    if isinstance(m, public_structure.AttentionBlock):
                        m.attention = attention
            model = model.to(self.device)
            return self._runner(transform(model) if transform else model, vertices_last=True)
        return build

    def _lib_build(self, backend: str, graph: bool = False, transform: Optional[Callable] = None, **options):
        def build():
            model = self.ours_master(backend, **options).to(self.device)
            if graph and not self.train:   # inference replayed from a CUDA graph
                from aniformer.inference import GraphedModel
                return GraphedModel(model.eval(), self.precision)
            if graph:                      # forward and backward replayed from CUDA graphs
                from aniformer.inference import graphed_for_training
                model = graphed_for_training(model.train(), *self.make_inputs(0)[:2], self.precision)
            return self._runner(transform(model) if transform else model)
        return build

    def _lib_impl(self, backend: str, name: Optional[str] = None, graph: bool = False,
                  transform: Optional[Callable] = None, **options) -> Impl:
        c, dt = self.case, self.precision.dtype
        detail, why = None, None
        for C in sorted(set(model_widths(c.C))):
            t = torch.empty(c.frames, C, c.V, device=self.device, dtype=dt)
            cond = torch.empty(c.frames, 3, c.V, device=self.device, dtype=dt)
            why = why or backend_reason("vertex_attention", backend, t, t, t) or backend_reason("spadain", backend,
                                                                                               t, cond)
            if backend == "auto" and C == c.C:
                detail = (f"attention {auto_choice('vertex_attention', t, t, t)}, "
                          f"spadain {auto_choice('spadain', t, cond)} (C={C})")
            del t, cond
        build = self._lib_build(backend, graph, transform, **options)

        def checked_build():
            if why is not None:
                raise Skip(why)
            return build()
        return Impl(name or f"lib-{backend}", "library", checked_build, family="ours", detail=detail,
                    graph_capture=graph)

    def impls(self, head: Tuple[int, int, Optional[int], str]) -> List[Impl]:
        c = self.case
        out = [Impl("plain", "comparator", self._plain_build())]
        if c.dtype == "bf16":
            out.append(Impl("plain-sdpa", "comparator", self._plain_build(attention=baselines.sdpa_attention)))
        def compiled(model):
            torch._dynamo.reset()
            return torch.compile(model, dynamic=False)
        if (c.V, c.B, c.C, c.dtype) == head:
            out.append(Impl("compile", "comparator", self._plain_build(transform=compiled)))

        def patched(model):
            _kernels().patch(model)
            return model
        out.append(Impl("lib-patch", "library", self._plain_build(transform=patched)))
        if self.device.type == "cuda":
            def optimized(model):
                return _kernels().optimize(model, self.make_inputs(0)[:2], precision=c.dtype, train=self.train)
            out.append(Impl("lib-patch-graph", "library", self._plain_build(transform=optimized),
                            graph_capture=True))
        gpu_large = self.device.type == "cuda" and c.V > REFERENCE_MODEL_MAX_V
        out += [self._lib_impl(b) for b in LIB_BACKENDS if not (b == "reference" and gpu_large)]
        if (c.V, c.B, c.C, c.dtype) == head:   # our ops are torch.library ops: the whole model compiles
            out.append(self._lib_impl("auto", "lib-auto-compile", transform=compiled))
        if self.device.type == "cuda":
            out.append(self._lib_impl("auto", "lib-auto-graph", graph=True))
            # Channels-first activations (each op pays its own layout copies), against the default channels-last
            # ones: what the layout choice is worth, in the same run.
            out.append(self._lib_impl("auto", "lib-auto-cfirst", channels_last=False))
        if self.train:
            # Activation checkpointing per encoder: the configuration that meets the V = 27,554 memory target.
            out.append(self._lib_impl("auto", "lib-auto-ckpt", checkpoint_encoders=True))
        return out

    def work(self) -> Dict[str, float]:
        convs, attn = model_flops_per_frame(self.case.V, self.case.C)
        per_frame = 3.0 * convs + 3.5 * attn if self.train else convs + attn
        return {"flops": per_frame * self.case.frames}


WORKLOADS = {"attention": AttentionWorkload, "spadain": SpadainWorkload, "model": ModelWorkload,
             "train": ModelWorkload}


def benchmark_impl(benchmark, workload_cls, case: Case, device: torch.device, impl_name: str, *, rounds: int,
                   warmup_rounds: int):
    """Run one implementation of one case under pytest-benchmark (``tests/test_bench_suites.py``).

    Returns the error against the float64 reference (None where the workload has no reference, e.g. a train step).
    """
    from . import harness
    wl = workload_cls(case, device)
    impl = next(i for i in wl.impls(headline([case])) if i.name == impl_name)
    with Precision(case.dtype).flags():
        return harness.pytest_benchmark_case(benchmark, wl, impl, rounds=rounds, warmup_rounds=warmup_rounds)
