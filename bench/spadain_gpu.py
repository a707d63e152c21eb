"""GPU benchmark of the fused SPAdaIN (+ReLU) op: CUDA C++ and Triton against eager PyTorch, in one run.

    python bench/spadain_gpu.py [--out DIR] [--install] [--variants] [--tests] [--layouts first,last]

Steps, in this order (each result is written to DIR as soon as it exists, so a run cut short keeps what it did):

1. ``--install``: ``pip install --no-build-isolation --no-deps -e .`` with ANIFORMER_KERNELS_FORCE_CUDA=1 (timed; the
   log goes to DIR/install.log). If it fails, the CUDA backend falls back to its JIT build, which is reported.
2. Correctness at every benchmark shape: forward and backward of both backends against the reference op (float32
   math on the same inputs), max abs error.
3. Timing, B·T = 6, V in {6890, 27554}, C in {256, 512, 1024}, bf16 and fp32, relu on (the model's case): forward,
   and backward alone (gradients of x and the four parameters; cond is the target's xyz and needs none), for cuda,
   triton and eager PyTorch (instance_norm, two 1x1 convs, mul, add, relu). CUDA events after warm-up, median of
   REPS runs, inputs rotated over enough copies to exceed 3x the 50 MB L2, random data. Bandwidth counts the
   minimum traffic: forward reads x and writes y, backward reads x and grad_y and writes dx. Each case is timed
   twice: as eager calls (what a Python caller pays, host overhead included: at V = 6,890 the op's dispatch and
   autograd cost more than its kernels) and as CUDA-graph replays (``*_graph_ms``: device time only, the way the
   model's fast path runs; one graph per input set, the sets replayed back to back between two events so that
   the GPU never waits for the host; backward = graph(forward + backward) - graph(forward)). The ceiling is a
   device-to-device copy of 1 GiB measured in the same run (bytes read + written). ``--layouts first,last`` repeats
   the timings with x and grad_y channels-last (memory (B, V, C), the model's ``channels_last=True`` layout): Triton
   reads them in place, the CUDA kernels through a copy in and out (what ``auto`` avoids by taking Triton).
4. Saved-activation bytes per op (torch.autograd.graph.saved_tensors_hooks, unique storages).
5. ``--pairs``: the residual block's two SPAdaINs of one x, bf16, every shape: ``spadain_dual`` against two single
   ops, per backend (outputs summed, so both variants pay the same extra add), errors vs the reference.
6. ``--variants``: at C = 512, the Triton kernels with other register-tile limits and the CUDA kernels with each
   forced rows-per-block; at C = 256 and 1024, V = 6,890, bf16, the channels-last Triton tiles, channels per
   program, ``_ACC_TILES`` and the pipelined chunk loops (``CL_VARIANTS``), single and dual op, as CUDA-graph
   replays (for choosing the defaults). ``--loops``: of those only the default tile, pipelined and plain.
7. ``--tests``: the GPU tests of tests/test_spadain_kernels.py and tests/test_setup_build.py.

Writes DIR/spadain_gpu.json (DIR defaults to bench/results/<gpu name>/) and prints a table last.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))   # run as a script from a checkout that is not installed (SKIP_BUILD device calls)
REPS = 20
WARMUP = 3
L2_BYTES = 50 * 2 ** 20
SHAPES = [(6, C, V) for V in (6890, 27554) for C in (256, 512, 1024)]
DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}


def install(out: Path) -> dict:
    env = dict(os.environ, ANIFORMER_KERNELS_FORCE_CUDA="1")
    major, minor = torch.cuda.get_device_capability()
    env.setdefault("TORCH_CUDA_ARCH_LIST", f"{major}.{minor}")
    env.setdefault("MAX_JOBS", str(os.cpu_count() or 4))
    t0 = time.time()
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--no-build-isolation", "--no-deps", "-e", "."],
                         cwd=ROOT, env=env, capture_output=True, text=True)
    (out / "install.log").write_text(res.stdout + "\n---- stderr ----\n" + res.stderr)
    return {"returncode": res.returncode, "seconds": round(time.time() - t0, 1),
            "tail": (res.stdout + res.stderr)[-1500:] if res.returncode else ""}


def eager_spadain(x, cond, wg, bg, wb, bb, eps=1e-5, relu=True):
    y = F.instance_norm(x, eps=eps) * F.conv1d(cond, wg[..., None], bg) + F.conv1d(cond, wb[..., None], bb)
    return torch.relu(y) if relu else y


def make_sets(B, C, V, dtype, n, seed=0, layout="first", weights=None):
    """n input sets (x, cond, grad_y) and one parameter set; ``layout="last"``: x and grad_y channels-last.
    ``weights``: the dtype of cond and the parameters (default: x's); AniFormer's modules hold them in float32
    under bf16 autocast, which the kernels are specialised on (a different register allocation: see
    ``aniformer_kernels.triton.spadain._launch_plan``)."""
    wdtype = weights or dtype
    from aniformer_kernels import to_channels_last
    g = torch.Generator(device="cuda").manual_seed(seed)
    sets = []
    for _ in range(n):
        x = torch.randn(B, C, V, device="cuda", dtype=torch.float32, generator=g).mul_(2).add_(1).to(dtype)
        cond = torch.randn(B, 3, V, device="cuda", generator=g).to(wdtype)
        gy = torch.randn(B, C, V, device="cuda", generator=g).to(dtype)
        if layout == "last":
            x, gy = to_channels_last(x), to_channels_last(gy)
        sets.append((x, cond, gy))
    params = [torch.randn(C, 3, device="cuda", generator=g).mul_(0.5), torch.randn(C, device="cuda", generator=g),
              torch.randn(C, 3, device="cuda", generator=g).mul_(0.5), torch.randn(C, device="cuda", generator=g)]
    return sets, [p.to(wdtype) for p in params]


def median_ms(fn, n_sets):
    for i in range(WARMUP):
        fn(i % n_sets)
    torch.cuda.synchronize()
    times = []
    for i in range(REPS):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn(i % n_sets)
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    times.sort()
    return times[len(times) // 2]


def graph_ms(fn, sets, params, backward: bool) -> float:
    """Median device time of one call of ``fn`` (with ``backward``: forward and torch.autograd.grad of x and the
    parameters), replayed from CUDA graphs captured once per input set (:class:`bench.cases.GraphedOp`); one
    timing covers a replay of every set in turn (rotating past the L2) and is divided by their number."""
    from bench.cases import GraphedOp
    if backward:
        def run(x, cond, gy, *ps):
            return torch.autograd.grad(fn(x, cond, *ps), [x, *ps], gy)
        calls = [(x.detach().requires_grad_(), cond, gy, *[p.detach().requires_grad_() for p in params])
                 for x, cond, gy in sets]
    else:
        def run(x, cond, *ps):
            with torch.no_grad():
                return fn(x, cond, *ps)
        calls = [(x, cond, *params) for x, cond, _ in sets]
    op = GraphedOp(run)
    op.prepare(calls)

    def replay_all(_):
        for args in calls:
            op(*args)
    return median_ms(replay_all, 1) / len(calls)


def copy_bandwidth():
    n = 2 ** 30 // 4
    srcs = [torch.randn(n, device="cuda") for _ in range(2)]
    dst = torch.empty(n, device="cuda")
    ms = median_ms(lambda i: dst.copy_(srcs[i]), 2)
    del srcs, dst
    return 2 * n * 4 / ms / 1e6


def forward_fn(backend):
    import aniformer_kernels as ak
    if backend == "eager":
        return eager_spadain
    return lambda x, cond, wg, bg, wb, bb: ak.spadain(x, cond, wg, bg, wb, bb, relu=True, backend=backend)


def pair_fn(kind):
    """The residual block's two SPAdaINs of one x (two parameter sets, 8 tensors), summed so that one output carries
    both: ``dual-<backend>`` = one ``spadain_dual`` call, ``singles-<backend>`` = two ``spadain`` calls."""
    import aniformer_kernels as ak
    variant, backend = kind.split("-", 1)
    if variant == "dual":
        def dual(x, cond, *p):
            y1, y2 = ak.spadain_dual(x, cond, p[:4], p[4:], relu=True, backend=backend)
            return y1 + y2
        return dual

    def singles(x, cond, *p):
        return (ak.spadain(x, cond, *p[:4], relu=True, backend=backend)
                + ak.spadain(x, cond, *p[4:], relu=True, backend=backend))
    return singles


def saved_bytes(fn, x, cond, params):
    seen = {}

    def pack(t):
        seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    leaves = [x.detach().requires_grad_()] + [p.detach().requires_grad_() for p in params]
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn(leaves[0], cond, *leaves[1:])
    return sum(seen.values())


def check(backend, x, cond, gy, params, fn=None, ref=None):
    """Normwise relative errors ||a - b|| / ||b|| of y, dx and the parameter gradients against the reference op
    (float32 math); ``fn`` and ``ref`` replace the backend's op and the reference op (the pair comparison).

    Not the max-abs error: with the ReLU on, a pre-activation within rounding of 0 takes the other branch in the
    reference, and that one element's dx then differs by |dy * gamma / sigma|. Over 85 M elements some always do, so
    max |dx - dx_ref| / max |dx_ref| read 0.2 in fp32 on the H200 (seventh session), bit-identical for the cuda and
    triton backends (they round the pre-activation alike) and varying with the random data. Checked on the CPU
    (reference op, fp32 against float64, B = 2, C = 256, V = 27,554): one element flipped, max-abs 0.023 of max |dx|,
    1.5e-7 outside that element's (b, c) row. The GPU tests bound the error against float64 by twice plain
    PyTorch's, which meets the same flips."""
    fn, ref = fn or forward_fn(backend), ref or forward_fn("reference")
    out = {}
    results = []
    for f in (fn, ref):
        leaves = [x.detach().float().requires_grad_()] if f is ref else [x.detach().requires_grad_()]
        ps = [p.detach().float().requires_grad_() if f is ref else p.detach().requires_grad_() for p in params]
        y = f(leaves[0], cond.float() if f is ref else cond, *ps)
        grads = torch.autograd.grad(y, leaves + ps, gy.float() if f is ref else gy)
        results.append([y] + list(grads))
    names = ["y", "dx"] + [f"dparam{i}" for i in range(len(params))]
    for name, a, b in zip(names, *results):
        out[name] = (a.float() - b.float()).norm().item() / (b.float().norm().item() or 1.0)
    return out


def time_case(backend, sets, params, fn=None):
    fn = fn or forward_fn(backend)
    n = len(sets)
    with torch.no_grad():
        fwd = median_ms(lambda i: fn(sets[i][0], sets[i][1], *params), n)
    graphs = []
    for x, cond, gy in sets:
        leaves = [x.detach().requires_grad_()] + [p.detach().requires_grad_() for p in params]
        y = fn(leaves[0], cond, *leaves[1:])
        graphs.append((y, leaves, gy))

    def bwd_step(i):
        y, leaves, gy = graphs[i]
        torch.autograd.grad(y, leaves, gy, retain_graph=True)

    bwd = median_ms(bwd_step, n)
    del graphs
    return fwd, bwd


def time_case_graphs(backend, sets, params, fn=None) -> dict:
    """:func:`graph_ms` of the forward and of forward + backward; the backward is their difference. A capture
    that fails is recorded with its error, not raised (the eager timings of the case stand)."""
    fn = fn or forward_fn(backend)
    try:
        fwd = graph_ms(fn, sets, params, backward=False)
        both = graph_ms(fn, sets, params, backward=True)
    except Exception as exc:  # noqa: BLE001 - reported in the results
        torch.cuda.synchronize()
        return {"graph_error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
    return {"fwd_graph_ms": fwd, "bwd_graph_ms": both - fwd}


def run_tests(out: Path, timeout: int) -> dict:
    t0 = time.time()
    try:
        res = subprocess.run([sys.executable, "-m", "pytest", "-q", "--maxfail=8", "-p", "no:cacheprovider",
                              "tests/test_spadain_kernels.py", "tests/test_setup_build.py"],
                             cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        text, rc = res.stdout + res.stderr, res.returncode
    except subprocess.TimeoutExpired as exc:
        text, rc = (exc.stdout or b"").decode() if isinstance(exc.stdout, bytes) else (exc.stdout or ""), "timeout"
    (out / "tests.log").write_text(text)
    return {"returncode": rc, "seconds": round(time.time() - t0, 1), "summary": text.strip().splitlines()[-3:]}


#: The channels-last Triton configurations ``--variants`` times: (elements per program, warps, channels per program
#: (None: _cl_block_c's choice), _ACC_TILES, the chunk loops: "pipelined" as _FWD_STAGES and _BWD_DX_STAGES, or
#: "plain" loads); the first two are the default and the default with plain loops (``--loops``).
CL_VARIANTS = ((2048, 8, None, True, "pipelined"), (2048, 8, None, True, "plain"),
               (4096, 8, None, False, "pipelined"), (2048, 8, 32, True, "pipelined"), (1024, 8, 32, True, "pipelined"),
               (2048, 4, None, True, "pipelined"), (1024, 8, None, True, "pipelined"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=None,
                    help="result folder (default: bench/results/<gpu name>/)")
    ap.add_argument("--install", action="store_true")
    ap.add_argument("--tests", action="store_true")
    ap.add_argument("--variants", action="store_true", help="also time other Triton tile limits at C = 512")
    ap.add_argument("--loops", action="store_true",
                    help="of --variants only the channels-last default tile with pipelined and with plain chunk "
                         "loops (C = 256, 512, 1,024)")
    ap.add_argument("--tests-timeout", type=int, default=120)
    ap.add_argument("--layouts", default="first",
                    help="comma list of x layouts to time: first (contiguous), last (channels-last)")
    ap.add_argument("--pairs", action="store_true",
                    help="also time the residual block's pair (spadain_dual vs two single ops), bf16")
    args = ap.parse_args()
    layouts = args.layouts.split(",")
    if not set(layouts) <= {"first", "last"}:   # checked before the install and the copy-bandwidth run
        ap.error(f"--layouts takes first and/or last, got {args.layouts!r}")
    if args.out is None:
        args.out = ROOT / "bench" / "results" / torch.cuda.get_device_name().replace(" ", "_")
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"device": torch.cuda.get_device_name(), "torch": torch.__version__}
    path = args.out / "spadain_gpu.json"

    def save():
        path.write_text(json.dumps(result, indent=1))

    if args.install:
        result["install"] = install(args.out)
        save()
    t0 = time.time()
    import triton

    import aniformer_kernels as ak
    from aniformer_kernels.cuda import spadain as cuda_spadain
    result["triton"] = triton.__version__
    result["cuda_extension"] = {"error": cuda_spadain.extension_error(),
                                "module": getattr(cuda_spadain.load_extension(), "__file__", None),
                                "load_seconds": round(time.time() - t0, 1)}
    backends = [b for b in ("cuda", "triton") if b in ak.available_backends("spadain")]
    result["backends"] = backends
    save()

    result["copy_GBps"] = copy_bandwidth()
    save()
    rows = []
    result["cases"] = rows
    for layout, (dname, dtype) in ((lo, d) for lo in layouts for d in DTYPES.items()):
        for B, C, V in SHAPES:
            x_bytes = B * C * V * dtype.itemsize
            n_sets = max(2, math.ceil(3 * L2_BYTES / x_bytes))
            sets, params = make_sets(B, C, V, dtype, n_sets, layout=layout)
            row = {"layout": layout, "dtype": dname, "B": B, "C": C, "V": V, "n_sets": n_sets}
            for backend in backends + ["eager"]:
                if backend != "eager":
                    row[f"{backend}_err"] = check(backend, *sets[0], params)
                fwd, bwd = time_case(backend, sets, params)
                row[f"{backend}_fwd_ms"], row[f"{backend}_bwd_ms"] = fwd, bwd
                row[f"{backend}_fwd_GBps"] = 2 * x_bytes / fwd / 1e6
                row[f"{backend}_bwd_GBps"] = 3 * x_bytes / bwd / 1e6
                for key, val in time_case_graphs(backend, sets, params).items():
                    row[f"{backend}_{key}"] = val
                if f"{backend}_fwd_graph_ms" in row:
                    row[f"{backend}_fwd_graph_GBps"] = 2 * x_bytes / row[f"{backend}_fwd_graph_ms"] / 1e6
                    row[f"{backend}_bwd_graph_GBps"] = 3 * x_bytes / row[f"{backend}_bwd_graph_ms"] / 1e6
                row[f"{backend}_saved_MB"] = saved_bytes(forward_fn(backend), sets[0][0], sets[0][1], params) / 1e6
            rows.append(row)
            del sets
            torch.cuda.empty_cache()
            save()
    if args.pairs and backends:
        pairs = []
        result["pair_cases"] = pairs
        kinds = [f"dual-{b}" for b in backends] + [f"singles-{b}" for b in backends]
        for B, C, V in SHAPES:
            dtype = DTYPES["bf16"]
            x_bytes = B * C * V * dtype.itemsize
            sets, params = make_sets(B, C, V, dtype, max(2, math.ceil(3 * L2_BYTES / x_bytes)))
            params2 = make_sets(B, C, 1, dtype, 1, seed=1)[1]
            row = {"dtype": "bf16", "B": B, "C": C, "V": V}
            for kind in kinds:
                fn = pair_fn(kind)
                row[f"{kind}_err"] = max(check(kind, *sets[0], params + params2, fn=fn,
                                               ref=pair_fn("singles-reference")).values())
                row[f"{kind}_fwd_ms"], row[f"{kind}_bwd_ms"] = time_case(kind, sets, params + params2, fn=fn)
            pairs.append(row)
            del sets
            torch.cuda.empty_cache()
            save()
    if args.variants:
        # Triton's register-tile limit (rows x vertices per program; past it V is walked in chunks), at C = 512.
        from aniformer_kernels.triton import spadain as tri_spadain
        default = tri_spadain._MAX_TILE
        variants = []
        result["triton_tile_variants"] = variants
        for tile in (4096, 16384):
            tri_spadain._MAX_TILE = tile
            for dname, dtype in DTYPES.items():
                for V in (6890, 27554):
                    B, C = 6, 512
                    x_bytes = B * C * V * dtype.itemsize
                    sets, params = make_sets(B, C, V, dtype, max(2, math.ceil(3 * L2_BYTES / x_bytes)))
                    fwd, bwd = time_case("triton", sets, params)
                    variants.append({"max_tile": tile, "dtype": dname, "C": C, "V": V, "fwd_ms": fwd, "bwd_ms": bwd,
                                     "err": check("triton", *sets[0], params)})
                    del sets
                    save()
        tri_spadain._MAX_TILE = default
    if args.variants or args.loops:
        from aniformer_kernels.triton import spadain as tri_spadain
        # Channels-last tiles (elements per program, warps), V split as _split_v decides, device time (CUDA graphs),
        # bf16, B = 6, V = 6,890: the configurations behind _CL_TILE and _CL_WARPS (the sixth session's ptxas table:
        # 8,192 / 16 spilled, 2,048 / 8 did not; the seventh session's H200 run chose 4,096 / 8 and showed the split
        # no slower than none).
        # Channels per program (block_c; None: _cl_block_c's choice, 16 at these sizes) trades the backward's
        # shuffles against its cross-warp reductions (ptxas sm_90, single-set backward per chunk: 16 x 256 560
        # shuffles / 62 barriers, 32 x 128 480 / 48, 64 x 64 400 / 88; seventh session), so it is swept too, and
        # so is _ACC_TILES (no shuffles in the chunk loop; spill-free for one set at 2,048 and 1,024, not 4,096). The
        # eighth session's run chose 2,048 / 8 with ACC_TILES (the default since); its neighbours are swept now.
        # The pipelined chunk loops (_FWD_STAGES, _BWD_DX_STAGES, twenty-fourth session) against plain loads.
        cl_default = (tri_spadain._CL_TILE, tri_spadain._CL_WARPS, tri_spadain._cl_block_c, tri_spadain._ACC_TILES,
                      tri_spadain._FWD_STAGES, tri_spadain._BWD_DX_STAGES)
        plain_loads = ({phase: (1, 1) for phase in cl_default[4]}, {key: 1 for key in cl_default[5]})
        cl_variants = []
        result["triton_cl_variants"] = cl_variants
        # (Earlier sessions' rows are not repeated: the default, the previous one and the neighbours are.)
        for tile, warps, block_c, acc, stages in CL_VARIANTS if args.variants else CL_VARIANTS[:2]:
            tri_spadain._CL_TILE, tri_spadain._CL_WARPS, tri_spadain._ACC_TILES = tile, warps, acc
            tri_spadain._cl_block_c = cl_default[2] if block_c is None else (lambda B, C, elt, sms, n=block_c: n)
            piped = stages == "pipelined"
            tri_spadain._FWD_STAGES, tri_spadain._BWD_DX_STAGES = cl_default[4:] if piped else plain_loads
            for C in (256, 512, 1024):
                B, V, dtype = 6, 6890, DTYPES["bf16"]
                x_bytes = B * C * V * dtype.itemsize
                sets, params = make_sets(B, C, V, dtype, max(2, math.ceil(3 * L2_BYTES / x_bytes)), layout="last",
                                         weights=torch.float32)
                row = {"cl_tile": tile, "warps": warps, "block_c": block_c, "acc_tiles": acc, "loops": stages,
                       "C": C, "V": V,
                       "err": max(check("triton", *sets[0], params).values())}
                row.update(time_case_graphs("triton", sets, params))
                # The residual block's dual op too (its backward holds twice the sums, and spills sooner).
                params2 = make_sets(B, C, 1, dtype, 1, seed=1, weights=torch.float32)[1]
                dual = time_case_graphs("dual-triton", sets, params + params2, fn=pair_fn("dual-triton"))
                row.update({f"dual_{k}": v for k, v in dual.items()})
                cl_variants.append(row)
                del sets
                save()
        (tri_spadain._CL_TILE, tri_spadain._CL_WARPS, tri_spadain._cl_block_c, tri_spadain._ACC_TILES,
         tri_spadain._FWD_STAGES, tri_spadain._BWD_DX_STAGES) = cl_default
    if args.variants:
        # The CUDA kernels' rows (channels) per block, forced, at C = 512 (0 = the heuristic the op uses).
        ext = cuda_spadain.load_extension()
        rows_variants = []
        result["cuda_rows_variants"] = rows_variants
        for dname, dtype in DTYPES.items() if ext is not None else ():
            for V in (6890, 27554):
                B, C = 6, 512
                x_bytes = B * C * V * dtype.itemsize
                sets, params = make_sets(B, C, V, dtype, max(2, math.ceil(3 * L2_BYTES / x_bytes)))
                p32 = [p.float().contiguous() for p in params]
                c32 = [s_[1].float().contiguous() for s_ in sets]
                stats = [ext.spadain_fwd(s_[0], c, *p32, 1e-5, True, 0)[1:] for s_, c in zip(sets, c32)]
                n = len(sets)
                for nrows in (0, 1, 2, 4):
                    fwd = median_ms(lambda i: ext.spadain_fwd(sets[i][0], c32[i], *p32, 1e-5, True, nrows), n)
                    bwd = None if nrows == 4 else median_ms(
                        lambda i: ext.spadain_bwd(sets[i][2], sets[i][0], c32[i], *p32, *stats[i], True, nrows), n)
                    rows_variants.append({"rows": nrows, "dtype": dname, "C": C, "V": V, "fwd_ms": fwd, "bwd_ms": bwd})
                del sets, stats
                save()
    if args.tests:
        result["tests"] = run_tests(args.out, args.tests_timeout)
        save()

    cp = result["copy_GBps"]
    print(f"device {result['device']}  torch {result['torch']}  triton {result['triton']}  copy {cp:.0f} GB/s")
    print(f"cuda extension: {result['cuda_extension']}")
    if "install" in result:
        print(f"install: rc {result['install']['returncode']} in {result['install']['seconds']} s")
    if "tests" in result:
        print(f"tests: rc {result['tests']['returncode']} in {result['tests']['seconds']} s: {result['tests']['summary']}")
    head = f"{'x':5} {'dtype':5} {'C':>5} {'V':>6} |"
    for b in backends + ["eager"]:
        head += f" {b + ' fwd ms (%cp)':>20} {b + ' bwd ms (%cp)':>20} {'MB':>6} |"
    print(head)
    for r in rows:
        line = f"{r['layout']:5} {r['dtype']:5} {r['C']:>5} {r['V']:>6} |"
        for b in backends + ["eager"]:
            line += (f" {r[b + '_fwd_ms']:>11.3f} ({100 * r[b + '_fwd_GBps'] / cp:>4.0f}%)"
                     f" {r[b + '_bwd_ms']:>11.3f} ({100 * r[b + '_bwd_GBps'] / cp:>4.0f}%) {r[b + '_saved_MB']:>6.0f} |")
        print(line)
    print("CUDA-graph replays (device time only):")
    print(head.replace(" fwd ms (%cp)", " fwd gr (%cp)").replace(" bwd ms (%cp)", " bwd gr (%cp)"))
    for r in rows:
        line = f"{r['layout']:5} {r['dtype']:5} {r['C']:>5} {r['V']:>6} |"
        for b in backends + ["eager"]:
            if b + "_fwd_graph_ms" not in r:
                line += f" {r.get(b + '_graph_error', '?')[:48]:>48} |"
                continue
            line += (f" {r[b + '_fwd_graph_ms']:>11.3f} ({100 * r[b + '_fwd_graph_GBps'] / cp:>4.0f}%)"
                     f" {r[b + '_bwd_graph_ms']:>11.3f} ({100 * r[b + '_bwd_graph_GBps'] / cp:>4.0f}%) {'':>6} |")
        print(line)
    for r in rows:
        errs = {b: f"{max(r[b + '_err'].values()):.1e}" for b in backends}
        print(f"{r['dtype']} C={r['C']} V={r['V']} normwise rel err vs reference (worst output): {errs}")
    for r in result.get("pair_cases", []):
        print(f"pair bf16 C={r['C']} V={r['V']}: " + ", ".join(
            f"{k} fwd {r[k + '_fwd_ms']:.3f} bwd {r[k + '_bwd_ms']:.3f} ms (err {r[k + '_err']:.1e})"
            for k in [f"{v}-{b}" for v in ("dual", "singles") for b in result["backends"]]))
    for v in result.get("cuda_rows_variants", []):
        print(f"cuda rows {v['rows']} {v['dtype']} C={v['C']} V={v['V']}: fwd {v['fwd_ms']:.3f} ms bwd {v['bwd_ms']}")
    for v in result.get("triton_cl_variants", []):
        times = (f"fwd {v['fwd_graph_ms']:.3f} bwd {v['bwd_graph_ms']:.3f} ms" if "fwd_graph_ms" in v
                 else v.get("graph_error"))
        if "dual_fwd_graph_ms" in v:
            times += f", dual fwd {v['dual_fwd_graph_ms']:.3f} bwd {v['dual_bwd_graph_ms']:.3f} ms"
        print(f"triton channels-last tile {v['cl_tile']} warps {v['warps']} block_c {v['block_c']} acc_tiles "
              f"{v['acc_tiles']} loops {v['loops']} bf16 C={v['C']} V={v['V']}: {times} (device time) "
              f"err {v['err']:.1e}")
    for v in result.get("triton_tile_variants", []):
        print(f"triton max_tile {v['max_tile']} {v['dtype']} C={v['C']} V={v['V']}: fwd {v['fwd_ms']:.3f} ms "
              f"bwd {v['bwd_ms']:.3f} ms err {max(v['err'].values()):.1e}")


if __name__ == "__main__":
    main()
