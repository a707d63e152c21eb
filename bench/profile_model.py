"""Where a call's time goes: device time per category (attention, convs, norms, optimizer, other) under
``torch.profiler``, for inference and for a training step, for any implementation of the model suites, and for the
op suites' calls (``--suite attention``: the op's forward and backward, or ``--op-pass fwd``).

    python bench/profile_model.py --V 6890 --batch 2 --dtype bf16 --impl lib-auto,plain --out DIR
    python bench/profile_model.py --device cpu --V 64 --C 32        # CPU: self CPU time instead of kernels
    python bench/profile_model.py --suite attention --C 512 --impl lib-auto,lib-auto-cl --host

Each kernel is attributed to the op that launched it, through the chain of enclosing profiler ranges: the
outermost op range whose name matches a category decides (so the bmm inside our attention op counts as attention,
the batch_norm inside instance_norm as a norm, the q/k/v projections as convs). Ops no rule claims take the
category of the module they run in (a forward hook labels each attention and norm module), else "other"; backward
kernels are attributed by their autograd node's name (``ConvolutionBackward0`` is a conv, ``BmmBackward0`` and
``SoftmaxBackward0`` the plain model's attention: nothing else in either model uses bmm or softmax outside the
attention, as the tests check on the CPU). "wall" is the elapsed time of the profiled calls divided by their
number; "busy" the summed device time of their kernels: wall - busy is time the GPU sat idle (launch gaps,
host work). "kernels" counts the kernel launches per call: an eager call whose host time per launch exceeds its
kernels' device time per launch waits on the host. On CUDA the top kernels are also listed with the op that
launched them and its input shapes. Writes ``profile.json`` and ``profile.md`` to ``--out``.

``--host`` adds where the host's time goes: cProfile over the same number of calls, without the torch profiler,
and the Python functions with the most time of their own per call: the eager model is host-bound (on an H100 it
ran at 2.77 ms per frame against 1.57 from CUDA graphs, about 6 ms of host time per call of six frames).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import sys
import time
from collections import defaultdict
from typing import Dict, List, Optional, Sequence

import torch

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import cases as cases_mod  # noqa: E402
from bench import harness  # noqa: E402

CATEGORIES = ("attention", "conv", "norm", "optimizer", "other")
#: (category, pattern on an op's profiler range name), tried in this order on each range from the outermost inward.
RULES = (
    ("attention", re.compile(r"vertex_attention|scaled_dot_product|BmmBackward|SoftmaxBackward|"
                             r"aten::bmm|aten::_softmax|aten::softmax")),
    ("norm", re.compile(r"spadain|instance_norm|batch_norm|BatchNormBackward")),
    ("conv", re.compile(r"conv|Convolution|aten::linear|aten::addmm|aten::mm\b|AddmmBackward|MmBackward")),
    ("optimizer", re.compile(r"Optimizer|adam|_foreach", re.IGNORECASE)),
)
#: Layout copies (a cross-cutting total, counted inside the categories too): CUDA kernels and CPU ops that move data
#: from one layout to another (``.contiguous()``, ``F.pad``, ``torch.cat``, strided ``copy_``). In a channels-first
#: model they took a third of the device time; the channels-last layout exists to remove them.
COPY = re.compile(r"direct_copy|copy_kernel|CatArrayBatchedCopy|constant_pad|aten::copy_|aten::contiguous|"
                  r"aten::clone|aten::cat\b")
#: CUPTI's own activity records (a stalled launch queue, a buffer hand-over), which the profiler lists as CPU events
#: owning kernels. Their kernel durations are not device time: at V = 27,554 (H100) the kernels
#: under "Command Buffer Full" summed to 26 s per step of a 176 ms step. They are left out and counted.
CUPTI_MARKERS = ("Command Buffer Full", "Activity Buffer Request")
#: Module class names whose forward gets a label range (used for ops that no rule claims).
LABELS = (("attention", re.compile(r"Attention")), ("norm", re.compile(r"SPAdaIN(?!ResBlock)|InstanceNorm")))


def categorize(names_outer_to_inner: Sequence[str]) -> str:
    """The category of the outermost op range that matches a rule; failing that, of the innermost module label
    (an elementwise op inside an attention module, e.g. the residual ``x + gamma * out``, is attention time)."""
    ops = [n for n in names_outer_to_inner if not n.startswith("label::")]
    labels = [n for n in names_outer_to_inner if n.startswith("label::")]
    for name in ops:
        for cat, pat in RULES:
            if pat.search(name):
                return cat
    return labels[-1][len("label::"):] if labels else "other"


@contextlib.contextmanager
def module_labels(model: torch.nn.Module):
    """Profiler ranges ``label::<category>`` around the forward of the attention and norm modules."""
    handles, stack = [], []

    def pre(mod, args, cat=None):
        r = torch.profiler.record_function(f"label::{cat}")
        r.__enter__()
        stack.append(r)

    def post(mod, args, out):
        stack.pop().__exit__(None, None, None)

    for m in model.modules():
        cls = type(m).__name__
        cat = next((c for c, pat in LABELS if pat.search(cls)), None)
        if cat is not None:
            handles.append(m.register_forward_pre_hook(lambda mod, args, c=cat: pre(mod, args, c)))
            handles.append(m.register_forward_hook(post))
    try:
        yield
    finally:
        for h in handles:
            h.remove()


def _chain(evt) -> List[str]:
    names = []
    while evt is not None:
        names.append(evt.name)
        evt = evt.cpu_parent
    return names[::-1]


def breakdown(events, device_type: str) -> Dict[str, object]:
    """Per-category time in µs (kernels on CUDA; self CPU time on the CPU) and the top kernels."""
    per_cat: Dict[str, float] = defaultdict(float)
    per_kernel: Dict[tuple, float] = defaultdict(float)
    per_launch: Dict[tuple, float] = defaultdict(float)   # (category, kernel, launching op, its input shapes)
    launch_calls: Dict[tuple, int] = defaultdict(int)     # kernel launches under each of those keys
    copies = 0.0
    markers = 0   # kernels listed under CUPTI_MARKERS, left out
    kernels = 0   # kernel launches (CUDA) or CPU ops counted
    for evt in events:
        if device_type == "cuda":
            if not evt.kernels:
                continue
            if evt.name in CUPTI_MARKERS:
                markers += len(evt.kernels)
                continue
            cat = categorize(_chain(evt))
            shapes = str([list(sh) for sh in (evt.input_shapes or []) if sh])[:120]
            kernels += len(evt.kernels)
            for k in evt.kernels:
                per_cat[cat] += k.duration
                per_kernel[(cat, k.name[:90])] += k.duration
                launch = (cat, k.name[:60], evt.name, shapes)
                per_launch[launch] += k.duration
                launch_calls[launch] += 1
                copies += k.duration if COPY.search(k.name) else 0.0
        else:
            if evt.device_type != torch.autograd.DeviceType.CPU or evt.is_user_annotation:
                continue
            if evt.name.startswith(("label::", "ProfilerStep", "## ")):
                continue
            cat = categorize(_chain(evt))
            kernels += 1
            per_cat[cat] += evt.self_cpu_time_total
            per_kernel[(cat, evt.name[:90])] += evt.self_cpu_time_total
            copies += evt.self_cpu_time_total if COPY.search(evt.name) else 0.0
    # Kept in the JSON: the 12 costliest kernels, and the 40 costliest (kernel, op, shapes) launches with their
    # launch counts, so a kernel's time per call can be read off (the markdown shows the first 8 of each).
    top = sorted(per_kernel.items(), key=lambda kv: -kv[1])[:12]
    launches = sorted(per_launch.items(), key=lambda kv: -kv[1])[:40]
    return {"us": {c: per_cat.get(c, 0.0) for c in CATEGORIES}, "copies_us": copies, "marker_kernels": markers,
            "kernels": kernels,
            "top": [{"category": c, "name": n, "us": us} for (c, n), us in top],
            "top_launches": [{"category": c, "kernel": k, "op": op, "input_shapes": sh, "us": us,
                              "launches": launch_calls[(c, k, op, sh)]} for (c, k, op, sh), us in launches]}


def host_profile(fn, inputs, steps: int, device: torch.device, top: int = 30) -> Dict[str, object]:
    """cProfile over ``steps`` calls of ``fn``: the host's seconds per call (``host_us``; more than the calls take
    unprofiled, since cProfile adds its own overhead to every Python call) and the ``top`` functions by time of
    their own, with calls and cumulative time per model call. A host sync inside a call shows up as a builtin
    waiting (e.g. ``item``)."""
    import cProfile
    import pstats
    harness.synchronize(device)
    prof = cProfile.Profile()
    prof.enable()
    for i in range(steps):
        fn(*inputs[i % 2])
    harness.synchronize(device)
    prof.disable()
    rows, total = [], 0.0
    for (path, line, name), (_, calls, own, cum, _) in pstats.Stats(prof).stats.items():
        total += own
        where = os.path.relpath(path, harness.ROOT) if path.startswith(harness.ROOT) else os.path.basename(path)
        rows.append({"function": f"{where}:{line}({name})", "calls": calls / steps, "own_us": own / steps * 1e6,
                     "cum_us": cum / steps * 1e6})
    rows.sort(key=lambda r: -r["own_us"])
    return {"host_us": total / steps * 1e6, "top": rows[:top]}


def profile_impl(suite: str, impl_name: str, case: cases_mod.Case, device: torch.device, steps: int,
                 warmup: int, host: bool = False) -> Dict[str, object]:
    wl = cases_mod.WORKLOADS[suite](case, device)
    impl = next((i for i in wl.impls(cases_mod.headline([case])) if i.name == impl_name), None)
    if impl is None:
        raise SystemExit(f"--impl {impl_name!r} is not an implementation of the {suite} suite")
    with wl.precision.flags():
        fn = impl.build()
        inputs = [(impl.inputs or wl.make_inputs)(i % 2) for i in range(2)]
        for i in range(warmup):
            fn(*inputs[i % 2])
        harness.synchronize(device)
        acts = [torch.profiler.ProfilerActivity.CPU]
        if device.type == "cuda":
            acts.append(torch.profiler.ProfilerActivity.CUDA)
        with contextlib.ExitStack() as stack:
            for m in _closure_modules(fn):
                stack.enter_context(module_labels(m))
            # Shapes name the GEMM behind each kernel (e.g. which one of the attention backward's picks an
            # unaligned cuBLAS kernel); recording them costs host time only.
            with torch.profiler.profile(activities=acts, record_shapes=True) as prof:
                t0 = time.perf_counter()
                for i in range(steps):
                    fn(*inputs[i % 2])
                harness.synchronize(device)
                wall = (time.perf_counter() - t0) / steps * 1e6
        host_rec = host_profile(fn, inputs, steps, device) if host else None
    res = breakdown(prof.events(), device.type)
    per_call = {c: us / steps for c, us in res["us"].items()}
    return {"host": host_rec, "suite": suite, "impl": impl_name, "V": case.V, "B": case.B, "T": case.T, "C": case.C,
            "dtype": case.dtype, "frames": case.frames, "steps": steps, "wall_us": wall,
            "busy_us": sum(per_call.values()), "us": per_call, "copies_us": res["copies_us"] / steps,
            "kernels": res["kernels"] / steps,
            "marker_kernels_left_out": res["marker_kernels"],
            "top": [dict(t, us=t["us"] / steps) for t in res["top"]],
            "top_launches": [dict(t, us=t["us"] / steps, launches=t["launches"] / steps)
                             for t in res["top_launches"]],
            "device": harness.device_name(device)}


def _closure_modules(fn) -> List[torch.nn.Module]:
    """The nn.Modules a timed callable closes over (the bench runners are closures over the model)."""
    out = []
    for cell in getattr(fn, "__closure__", None) or ():
        try:
            val = cell.cell_contents
        except ValueError:
            continue
        if isinstance(val, torch.nn.Module):
            out.append(val)
    return out


def to_markdown(records: Sequence[Dict[str, object]]) -> str:
    lines = ["| suite | impl | V | C | B·T | dtype | wall ms/frame | busy ms/frame | kernels per call | "
             + " | ".join(CATEGORIES) + " | of which layout copies |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | " + " | ".join("---" for _ in CATEGORIES)
             + " | --- |"]
    for r in records:
        f = r["frames"]
        busy = r["busy_us"] or 1.0
        cells = [f"{r['us'][c] / 1e3 / f:.3f} ({100 * r['us'][c] / busy:.0f} %)" for c in CATEGORIES]
        lines.append(f"| {r['suite']} | {r['impl']} | {r['V']} | {r['C']} | {f} | {r['dtype']} | "
                     f"{r['wall_us'] / 1e3 / f:.3f} | {r['busy_us'] / 1e3 / f:.3f} | {r.get('kernels', 0):g} | "
                     + " | ".join(cells)
                     + f" | {r['copies_us'] / 1e3 / f:.3f} ({100 * r['copies_us'] / busy:.0f} %) |")
    lines.append("")
    for r in records:
        lines.append(f"Top kernels, {r['suite']} {r['impl']} V={r['V']} (µs per call):")
        lines += [f"- {t['category']}: {t['us']:.0f} `{t['name']}`" for t in r["top"][:8]]
        lines.append("")
        if r.get("top_launches"):
            lines.append(f"Top kernel launches by op and input shapes, {r['suite']} {r['impl']} (µs per call; "
                         "launches per call in brackets):")
            lines += [f"- {t['category']}: {t['us']:.0f} ({t.get('launches', 0):g}) `{t['kernel']}` from `{t['op']}` "
                      f"{t['input_shapes']}" for t in r["top_launches"][:8]]
            lines.append("")
        if r.get("host"):
            h = r["host"]
            lines.append(f"Host time (cProfile), {r['suite']} {r['impl']}: {h['host_us'] / 1e3:.2f} ms per call "
                         "(profiled); top functions by own time (µs per call, calls per call in brackets):")
            lines += [f"- {t['own_us']:.0f} ({t['calls']:g}) `{t['function']}`, cumulative {t['cum_us']:.0f}"
                      for t in h["top"][:15]]
            lines.append("")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> List[Dict[str, object]]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--V", type=int, default=6890)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--C", type=int, default=None, help="model width (default 1024 on a GPU, 32 on a CPU)")
    ap.add_argument("--dtype", default="bf16")
    ap.add_argument("--suite", default="model,train",
                    help="model (inference), train, or both; or an op suite: attention, spadain")
    ap.add_argument("--op-pass", default="train", choices=("fwd", "train"),
                    help="the op suites' pass: the forward, or forward and backward (default)")
    ap.add_argument("--impl", default="lib-auto,plain")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--host", action="store_true", help="also cProfile the calls: where the host time goes")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    device = torch.device(a.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    C = a.C or (1024 if device.type == "cuda" else 32)
    steps = a.steps or (10 if device.type == "cuda" else 2)
    records = []
    for suite in a.suite.split(","):
        pass_ = {"model": "infer", "train": "train"}.get(suite, a.op_pass)
        case = cases_mod.Case(suite, pass_, a.dtype, a.batch, a.frames, a.V, C)
        for impl in a.impl.split(","):
            rec = profile_impl(suite, impl, case, device, steps, warmup=3 if device.type == "cuda" else 1,
                               host=a.host)
            records.append(rec)
            harness.release_memory()
    md = to_markdown(records)
    print(md)
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        env = harness.environment(device)
        with open(os.path.join(a.out, "profile.json"), "w") as f:
            json.dump({"env": env, "records": records}, f, indent=1)
        with open(os.path.join(a.out, "profile.md"), "w") as f:
            f.write(f"Profile breakdown ({env.get('gpu', device.type)}, torch {env.get('torch')}, "
                    f"commit {env.get('commit')})\n\n" + md)
    return records


if __name__ == "__main__":
    main()
