"""Check and time the query-chunked GEMM attention (aniformer_kernels/triton/_chunked.py) on a CUDA GPU.

    python bench/attention_chunked_gpu.py [--out results.json] [--quick] [--profile]

Cases: B = 6, V in {3889, 6890, 27554}, C = Cv in {512, 1024}, bfloat16, and float32 with TF32 at C = 1024.
Variants, forward and backward:
  chunked        the module's default (half dtypes: fused score kernels, scores in registers; TF32: GEMM path)
  chunked-cl     the same on channels-last inputs ((B, C, V) views of (B, V, C) memory, as the model's
                 activations), read in place
  chunked-cl-notma chunked-cl with the fused kernels (forward and backward) tuned over their configs without TMA
                 (before the tenth session; since the seventeenth the score kernels' TMA configs also store
                 through descriptors)
  chunked-cl-elem chunked-cl with the forward's chunks cut per batch element (equal chunks within each, as
                 before the eleventh session's packed rows: 3,456 rows at V = 6,890)
  chunked-cl-gemmpv chunked-cl with the forward's PV step as P' normalised in place, then cuBLAS (pv="gemm";
                 its backward is chunked-cl's)
  chunked-cl-gluonpv chunked-cl with the forward's PV step by the Gluon kernel (pv="gluon"; Hopper; backward as
                 chunked-cl's)
  chunked-gemm   the GEMM score path for half dtypes (float32 score block from cuBLAS + softmax kernels; v2)
  chunked-s16    the GEMM path with the score block in the input dtype (logits rounded before exp)
  chunked-fused  TF32 only: channels-last, the fused score kernels forced on float32 (their float32 configs)
  scaled-half    TF32 only: the op's TF32 path (triton/_scaled_half.py: the fused float16 kernels on q, k, v, dO
                 scaled by powers of two, float32 outputs); scaled-half-cl on channels-last inputs
  plain          bmm -> softmax -> bmm in the input dtype (materialises B x V x V), autograd backward
  plain-pad      the same at V rounded up to a multiple of 64 (cuBLAS fast path), V = 6890 only
  sdpa           torch SDPA, scale = 1.0, mem-efficient backend (the only one accepting C > 256), autograd
TFLOP/s count 4*B*V^2*C forward and 2.5x that backward (at the variant's own V). Timing: CUDA events, 3 warm-ups,
median of >= 10 runs, two input sets alternated (each larger than the 50 MB L2), random normal data with logits of
standard deviation 4; the chunked variants also as CUDA-graph replays (one graph per input set: device time, the
"graph TF/s" column), since eager calls of the chunked launchers can be bound by the host. Peak =
torch.cuda.max_memory_allocated during one call minus the memory held before it
(so it includes the outputs). Errors: relative Frobenius error vs a float64 reference on batch element 0.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from aniformer_kernels import to_channels_last  # noqa: E402
from aniformer_kernels.reference import attention as ref  # noqa: E402
from aniformer_kernels.triton import _chunked, _scaled_half  # noqa: E402

try:
    from torch.nn.attention import SDPBackend, sdpa_kernel
except ImportError:  # pragma: no cover
    SDPBackend = sdpa_kernel = None


def _inputs(B, C, V, dtype, seed):
    g = torch.Generator(device="cuda").manual_seed(seed)
    amp = math.sqrt(4.0) / C ** 0.25
    q = torch.randn(B, C, V, device="cuda", generator=g) * amp
    k = torch.randn(B, C, V, device="cuda", generator=g) * amp
    v = torch.randn(B, C, V, device="cuda", generator=g)
    do = torch.randn(B, C, V, device="cuda", generator=g)
    return [t.to(dtype) for t in (q, k, v, do)]


def _time(fn, sets, reps):
    """Median milliseconds of fn(*set) over reps calls, alternating the input sets."""
    for i in range(3):
        fn(*sets[i % len(sets)])
    starts = [torch.cuda.Event(enable_timing=True) for _ in range(reps)]
    ends = [torch.cuda.Event(enable_timing=True) for _ in range(reps)]
    for i in range(reps):
        args = sets[i % len(sets)]
        starts[i].record()
        fn(*args)
        ends[i].record()
    torch.cuda.synchronize()
    return statistics.median(s.elapsed_time(e) for s, e in zip(starts, ends))


def _time_graphed(fn, sets, reps):
    """:func:`_time` of CUDA-graph replays of fn(*set), one graph per input set: device time without the host's
    launch path (the eager timings of the chunked launchers, two kernels per chunk, can be bound by the host at
    C = 512). fn must already have run eagerly on these shapes (autotuning happens outside the capture). None,
    with the reason printed, where capture fails."""
    graphs = []
    try:
        for args in sets:
            g = torch.cuda.CUDAGraph()
            with torch.cuda.graph(g):
                fn(*args)
            graphs.append((g,))
    except RuntimeError as exc:
        print(f"# CUDA graph capture failed: {str(exc)[:160]}", flush=True)
        return None
    return _time(torch.cuda.CUDAGraph.replay, graphs, reps)


def _peak(fn, args):
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    res = fn(*args)
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated() - base
    del res
    return peak


# ------------------------------------------------------------------------------------------------------- variants

def _launchers(kw):
    """(forward, backward) launchers: the chunked module's, or with ``scaled_half=True`` in ``kw`` (removed) the
    TF32 path's."""
    if kw.pop("scaled_half", False):
        return _scaled_half.forward, _scaled_half.backward
    return _chunked.chunked_forward, _chunked.chunked_backward


def chunked_fwd(**kw):
    fwd, _ = _launchers(kw)
    return lambda q, k, v, do: fwd(q, k, v, 1.0, **kw)


#: Options of the forward launcher only (the backward takes the rest of a variant's options).
FORWARD_ONLY = ("pv",)


def chunked_bwd(**kw):
    fwd, bwd = _launchers(kw)
    bkw = {k: v for k, v in kw.items() if k not in FORWARD_ONLY}

    def prep(q, k, v, do):
        out, lse = fwd(q, k, v, 1.0, **kw)
        return (do, q, k, v, out, lse)

    def run(do, q, k, v, out, lse):
        return bwd(do, q, k, v, out, lse, 1.0, **bkw)
    return prep, run


def plain_fwd(q, k, v, do=None):
    s = torch.bmm(q.transpose(1, 2), k)
    return torch.bmm(v, torch.softmax(s, dim=-1).transpose(1, 2))


def sdpa_fwd(qt, kt, vt, do=None):
    with sdpa_kernel([SDPBackend.EFFICIENT_ATTENTION]):
        return F.scaled_dot_product_attention(qt, kt, vt, scale=1.0)


def _to_sdpa(q, k, v, do):
    return [t.transpose(1, 2).unsqueeze(1).contiguous() for t in (q, k, v, do)]


def autograd_bwd(fwd):
    def prep(*ts):
        leaves = [t.detach().requires_grad_(True) for t in ts[:3]]
        out = fwd(*leaves)
        return (out, ts[3], leaves)

    def run(out, do, leaves):
        for t in leaves:
            t.grad = None
        out.backward(do, retain_graph=True)
        return [t.grad for t in leaves]
    return prep, run


# ------------------------------------------------------------------------------------------------------- checks

def _err(a, b):
    return ((a.double() - b).norm() / b.norm()).item()


def errors(q, k, v, do, **kw):
    """Relative errors (out, dq, dk, dv) of chunked and plain vs float64, batch element 0."""
    q, k, v, do = (t[:1] for t in (q, k, v, do))
    q64, k64, v64, do64 = (t.double() for t in (q, k, v, do))
    o64, l64 = ref._fwd(q64, k64, v64, 1.0)
    want = [o64] + list(ref._bwd(do64, q64, k64, v64, o64, l64.double(), 1.0))
    prep, run = chunked_bwd(**kw)
    args = prep(q, k, v, do)
    got = [args[4]] + list(run(*args))
    prep, run = autograd_bwd(plain_fwd)
    o, d, leaves = prep(q, k, v, do)
    plain = [o.detach()] + run(o, d, leaves)
    return ([_err(a, b) for a, b in zip(got, want)], [_err(a, b) for a, b in zip(plain, want)])


# ------------------------------------------------------------------------------------------------------- main

class _fused_configs:
    """Within the block the autotuned fused kernels (:func:`_scores_fwd`, :func:`_pv_fwd`, :func:`_scores_bwd`)
    tune over the configs ``keep`` accepts (their tuning caches set aside, so each variant tunes afresh)."""

    KERNELS = (_chunked._scores_fwd, _chunked._pv_fwd, _chunked._scores_bwd)

    def __init__(self, keep):
        self.keep = keep

    def __enter__(self):
        self.saved = [(k.configs, dict(k.cache)) for k in self.KERNELS]
        for k in self.KERNELS:
            k.configs = [c for c in k.configs if self.keep(c)]
            k.cache.clear()

    def __exit__(self, *exc):
        for k, (configs, cache) in zip(self.KERNELS, self.saved):
            k.configs = configs
            k.cache.clear()
            k.cache.update(cache)


class _element_chunks:
    """Within the block the fused forward cuts its chunks per batch element as before the packed rows (eleventh
    session): each element's R packed rows in equal whole-block chunks of at most n rows, whatever the waves."""

    def __init__(self, V):
        self.R = -(-V // _chunked.ROW_BLOCK.value) * _chunked.ROW_BLOCK.value

    def chunks(self, total, n, Cv, sms):
        rb, R = _chunked.ROW_BLOCK.value, self.R
        step = -(-(R // rb) // -(-R // n)) * rb          # equal chunks of whole blocks, at most n rows
        return tuple((e + f, min(step, R - f)) for e in range(0, total, R) for f in range(0, R, step))

    def __enter__(self):
        self.saved = _chunked.forward_chunks
        _chunked.forward_chunks = self.chunks

    def __exit__(self, *exc):
        _chunked.forward_chunks = self.saved


def _chunked_row(name, kw, sets, B, C, V, label, flops, reps):
    e_c, e_p = errors(*sets[0], **kw)
    t_f = _time(chunked_fwd(**kw), sets, reps)
    m_f = _peak(chunked_fwd(**kw), sets[0])
    prep, run = chunked_bwd(**kw)
    bsets = [prep(*s) for s in sets]
    t_b = _time(run, bsets, reps)
    m_b = _peak(run, bsets[0])
    g_f = _time_graphed(chunked_fwd(**kw), sets, reps)
    g_b = _time_graphed(run, bsets, reps)
    del bsets
    return dict(variant=name, dtype=label, B=B, C=C, V=V, fwd_ms=t_f, bwd_ms=t_b, fwd_graph_ms=g_f, bwd_graph_ms=g_b,
                fwd_tflops=flops / t_f / 1e9, bwd_tflops=2.5 * flops / t_b / 1e9,
                fwd_peak_mib=m_f / 2**20, bwd_peak_mib=m_b / 2**20,
                err=dict(zip(("out", "dq", "dk", "dv"), e_c)), err_plain=dict(zip(("out", "dq", "dk", "dv"), e_p)))


def run_case(B, C, V, dtype, reps, rows, wanted=None):
    """Time every variant (those named in ``wanted``, when given) and baseline at one shape into ``rows``."""
    tf32 = dtype == torch.float32
    torch.backends.cuda.matmul.allow_tf32 = tf32
    label = "tf32" if tf32 else str(dtype).replace("torch.", "")
    flops = 4 * B * V * V * C
    sets = [_inputs(B, C, V, dtype, seed) for seed in (1, 2)]
    # (name, launcher options, channels-last inputs, the context it runs in): the default path (fused score kernels
    # for half dtypes) in both layouts, channels-last without the TMA configs or with per-element forward chunks,
    # the GEMM score path the fused kernels replaced (v2), and that path with half-precision score blocks.
    every = (lambda: _fused_configs(lambda c: True))
    # TF32 (the GEMM score path by default, 123 TFLOP/s forward at C = 1,024 on the H100, ninth session, against a
    # target of 330): also channels-last in place, and the fused score kernels forced on float32 (their float32
    # configs, sized for the H100's shared memory; never timed before).
    variants = [("chunked", {}, False, every), ("chunked-cl", {}, True, every)] + (
        [("chunked-fused", dict(fused=True), True, every), ("scaled-half", dict(scaled_half=True), False, every),
         ("scaled-half-cl", dict(scaled_half=True), True, every)] if tf32 else [
            ("chunked-cl-notma", {}, True, lambda: _fused_configs(lambda c: not c.kwargs.get("TMA"))),
            ("chunked-cl-elem", {}, True, lambda: _element_chunks(V)),
            ("chunked-cl-gemmpv", dict(pv="gemm"), True, every),
            ("chunked-cl-gluonpv", dict(pv="gluon"), True, every),
            ("chunked-gemm", dict(fused=False), False, every),
            ("chunked-s16", dict(score_dtype=dtype, fused=False), False, every)])
    if wanted is not None:
        variants = [v for v in variants if v[0] in wanted]
    cl_sets = [[to_channels_last(t) for t in st] for st in sets]
    for name, kw, cl, context in variants:
        try:
            with context():
                rows.append(_chunked_row(name, kw, cl_sets if cl else sets, B, C, V, label, flops, reps))
        except (ValueError, RuntimeError) as exc:   # a path this card or Triton cannot run (or a failed build):
            # recorded, and the sweep goes on to the other variants and the baselines
            rows.append(dict(variant=name, dtype=label, B=B, C=C, V=V, failed=f"{type(exc).__name__}: {exc}"[:400]))
        print(json.dumps(rows[-1]), flush=True)
    del cl_sets
    baselines = [("plain", V, plain_fwd, None)]
    if V == 6890:
        baselines.append(("plain-pad", -(-V // 64) * 64, plain_fwd, None))
    if sdpa_kernel is not None:
        baselines.append(("sdpa", V, sdpa_fwd, _to_sdpa))
    if wanted is not None:
        baselines = [b for b in baselines if b[0] in wanted]
    for name, Vb, fwd, conv in baselines:
        if name == "plain" and V > 20000 and tf32:
            continue                               # B x V x V float32 scores and their gradients: > 80 GB
        try:
            bs = sets if Vb == V else [_inputs(B, C, Vb, dtype, seed) for seed in (1, 2)]
            if conv is not None:
                bs = [conv(*s) for s in bs]
            fl = 4 * B * Vb * Vb * C
            t_f = _time(fwd, bs, reps)
            m_f = _peak(fwd, bs[0])
            prep, run = autograd_bwd(fwd)
            bsets = [prep(*s) for s in bs]
            t_b = _time(run, bsets, reps)
            m_b = _peak(run, bsets[0])
            del bsets, bs
            rows.append(dict(variant=name, dtype=label, B=B, C=C, V=Vb, fwd_ms=t_f, bwd_ms=t_b,
                             fwd_tflops=fl / t_f / 1e9, bwd_tflops=2.5 * fl / t_b / 1e9,
                             fwd_peak_mib=m_f / 2**20, bwd_peak_mib=m_b / 2**20))
        except torch.cuda.OutOfMemoryError:
            rows.append(dict(variant=name, dtype=label, B=B, C=C, V=Vb, oom=True))
        print(json.dumps(rows[-1]), flush=True)
        torch.cuda.empty_cache()
    del sets
    torch.cuda.empty_cache()


def profile(B=6, C=1024, V=6890, dtype=torch.bfloat16):
    """Per-kernel CUDA time of one chunked forward and backward (the breakdown behind the NOTES)."""
    from torch.profiler import ProfilerActivity, profile as prof
    q, k, v, do = _inputs(B, C, V, dtype, 1)
    out, lse = _chunked.chunked_forward(q, k, v, 1.0)
    _chunked.chunked_backward(do, q, k, v, out, lse, 1.0)
    torch.cuda.synchronize()
    for name, fn in (("forward", lambda: _chunked.chunked_forward(q, k, v, 1.0)),
                     ("backward", lambda: _chunked.chunked_backward(do, q, k, v, out, lse, 1.0))):
        with prof(activities=[ProfilerActivity.CUDA]) as p:
            fn()
            torch.cuda.synchronize()
        print(f"--- {name} B={B} C={C} V={V} {dtype}")
        print(p.key_averages().table(sort_by="cuda_time_total", row_limit=10, max_name_column_width=70))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--quick", action="store_true", help="V = 6890 only")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--variants", default=None, help="comma-separated variant and baseline names (default: all)")
    ap.add_argument("--C", default="1024,512", help="comma-separated head dims of the bfloat16 cases (\"\": none)")
    ap.add_argument("--no-tf32", action="store_true", help="leave out the float32 (TF32) cases")
    args = ap.parse_args()
    wanted = None if args.variants is None else set(args.variants.split(","))
    print(torch.cuda.get_device_name(), "torch", torch.__version__, "triton", __import__("triton").__version__)
    if args.profile:
        profile()
    rows = []
    Vs = [6890] if args.quick else [3889, 6890, 27554]
    cases = [(6, int(C), V, torch.bfloat16) for V in Vs for C in args.C.split(",") if C] + (
        [] if args.no_tf32 else [(6, 1024, V, torch.float32) for V in Vs])
    meta = dict(device=torch.cuda.get_device_name(), torch=torch.__version__,
                triton=__import__("triton").__version__, workspace_bytes=_chunked.WORKSPACE_BYTES)
    for B, C, V, dtype in cases:
        run_case(B, C, V, dtype, args.reps, rows, wanted)
        if args.out:   # after every case: a run cut off by its time limit keeps the cases it finished
            with open(args.out, "w") as f:
                json.dump(dict(meta=meta, rows=rows), f, indent=1)
    torch.backends.cuda.matmul.allow_tf32 = False
    print(f"\n{'variant':16} {'dtype':8} {'C':>5} {'V':>6} {'fwd ms':>8} {'TF/s':>6} {'bwd ms':>8} {'TF/s':>6} "
          f"{'graph TF/s':>11} {'fwd MiB':>8} {'bwd MiB':>8}  err out/dq/dk/dv (plain)")
    for r in rows:
        if r.get("oom") or r.get("failed"):
            print(f"{r['variant']:16} {r['dtype']:8} {r['C']:5} {r['V']:6}  {r.get('failed') or 'out of memory'}")
            continue
        e = ""
        if "err" in r:
            e = " ".join(f"{r['err'][x]:.1e}" for x in ("out", "dq", "dk", "dv")) + " (" + \
                " ".join(f"{r['err_plain'][x]:.1e}" for x in ("out", "dq", "dk", "dv")) + ")"
        flops = 4 * r["B"] * r["V"] ** 2 * r["C"]
        graph = "/".join("-" if r.get(key) is None else f"{mult * flops / r[key] / 1e9:.0f}"
                         for key, mult in (("fwd_graph_ms", 1.0), ("bwd_graph_ms", 2.5)))
        print(f"{r['variant']:16} {r['dtype']:8} {r['C']:5} {r['V']:6} {r['fwd_ms']:8.2f} {r['fwd_tflops']:6.0f} "
              f"{r['bwd_ms']:8.2f} {r['bwd_tflops']:6.0f} {graph:>11} {r['fwd_peak_mib']:8.0f} "
              f"{r['bwd_peak_mib']:8.0f}  {e}")


if __name__ == "__main__":
    main()
