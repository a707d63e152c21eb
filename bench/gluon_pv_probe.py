"""The forward's PV step in Gluon (``aniformer_kernels/triton/_pv_gluon.py``, ``pv="gluon"``) against the library's
Triton ``_pv_fwd`` and the normalise-then-cuBLAS step on the same chunk (a probe for issue 6: bench/NOTES.md,
twenty-first and twenty-third sessions).

The Triton kernel cannot keep a register-operand wgmma in flight while the next P tile is scaled without either
racing (the twentieth session's bug) or being serialised by ptxas (every TMA P_IN_A config, note C7513). The Gluon
kernel places the waits by hand (its docstring has the math and the pipeline). This probe runs it in several
ring depths and unroll factors (VARIANTS) on one chunk, against float64 and the library's other two PV steps.

    python bench/gluon_pv_probe.py                 # GPU: check against float64 and the library kernel, time all
    python bench/gluon_pv_probe.py --compile-only  # any machine: sm_90 builds, registers, wgmmas in flight, hazards
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

import torch
import triton

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from aniformer_kernels.triton import _chunked, _pv_gluon  # noqa: E402

#: (BLOCK_M, BLOCK_K, BLOCK_CV, NUM_BUF, UNROLL, num_warps) tried; 64-key steps keep the statistics tile whole.
#: The first five are the twenty-third session's (the last of them the fastest on the H200, 409-499 TFLOP/s at
#: C = 1,024); then the 128-channel tiles, which give a chunk twice the programs (see _pv_gluon.CONFIGS), in
#: three buffers (98 KB: two programs per SM) and in six (192 KB, the library's).
VARIANTS = [(128, 64, 256, 3, 1, 8), (128, 64, 256, 3, 2, 8), (128, 64, 256, 3, 4, 8), (128, 64, 256, 4, 2, 8),
            (128, 64, 256, 4, 4, 8), (128, 64, 128, 3, 4, 8), (128, 64, 128, 6, 4, 8)]
assert all(c in VARIANTS for c in _pv_gluon.CONFIGS)
#: Key-range splits each of the library's configs also runs with (``--splits``; the split's float32 stores and
#: _pv_reduce). At C = 512 (``--C 512``: 54 row tiles, so 108 programs for the 256-channel config unsplit) the split
#: in two of that config is the alternative to the 128-channel config unsplit that ``_pv_gluon.plan`` takes for
#: the model's chunks. On one H100 chunk at C = 1,024 the split in three cost 20 % and the 128-channel config 33 %
#: against the 256-channel config unsplit, the opposite of the tie-break ``plan`` assumed (twenty-fifth session).
SPLITS = (3,)


def compile_report(variant, split=1, V=6890, cv=1024):
    """The sm_90 build of one variant of the library's Gluon kernel (no GPU needed), unsplit or with ``split``
    key ranges: registers, spills, shared memory, the most wgmmas in flight and the register hazards of its loops
    (tests/sass_hazards.py)."""
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from ptx_attention import _compile
    from ptx_loops import disassemble, resource_usage
    from sass_hazards import hazards, max_in_flight
    from triton.experimental.gluon._runtime import GluonASTSource

    R = triton.cdiv(V, _chunked.ROW_BLOCK.value) * _chunked.ROW_BLOCK.value
    vp = triton.cdiv(V, _chunked.PAD) * _chunked.PAD
    rows = 2 * R    # a chunk of two elements' packed rows
    vg = torch.empty(2, V, cv, dtype=torch.bfloat16).transpose(1, 2)    # channels-last (g, Cv, V)
    p = torch.empty(rows, vp, dtype=torch.bfloat16)
    mt = torch.empty(rows, triton.cdiv(vp, _chunked.STAT_TILE))
    lse = torch.empty(2, V)
    part = torch.empty(split, rows, cv) if split > 1 else lse
    _, args, kwargs = _pv_gluon.launch_args(vg, p, mt, torch.empty_like(mt), torch.empty_like(vg), lse, part, V, 0,
                                            R, variant, split)
    fn = _pv_gluon._pv_fwd_gluon
    k = _compile(fn, dict(zip(fn.arg_names, args), **kwargs), None, source=GluonASTSource)
    regs, spill = resource_usage(k.asm["cubin"])
    sass = disassemble(k.asm["cubin"])
    return {"variant": list(variant), "split": split, "unroll": kwargs["UNROLL"], "regs": regs, "spill_bytes": spill, "shared": k.metadata.shared,
            "wgmma_in_flight": max_in_flight(sass), "wgmma_hazards": len(hazards(sass))}


#: Input copies the timed runs cycle through: three of P' (48 MB at C = 1,024, V = 6,890) and v (14 MB) are well
#: past the 50 MB L2, so no run finds its operands left there by the one before.
ROT = 3


def _dense_copy(t):
    """A copy of ``t`` with its strides (P' rows and v's channels-last view stay as the kernels expect them)."""
    return torch.empty_strided(t.shape, t.stride(), dtype=t.dtype, device=t.device).copy_(t)


def _time(fn, reps):
    """Median ms of ``fn(i)`` (i: the input copy, cycled) over ``reps`` runs, CUDA events around each. A ~1 ms
    sleep kernel before each start event keeps the GPU behind the host, so Python's launch overhead (the
    autotuner's dispatch, building TMA descriptors) never shows up as GPU time."""
    for i in range(3):
        fn(i % ROT)
    ev = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(reps)]
    for n, (s, e) in enumerate(ev):
        torch.cuda._sleep(2_000_000)
        s.record()
        fn(n % ROT)
        e.record()
    torch.cuda.synchronize()
    return statistics.median(s.elapsed_time(e) for s, e in ev)


def gpu_probe(C, V, reps, splits=SPLITS):
    """One element's forward chunk (B = 1: rows = V rounded up to the row block, one chunk): the library's
    _scores_fwd and _pv_fwd run by chunked_forward (recorded), then the library PV kernel, the normalise-then-GEMM
    alternative and each Gluon variant on the same P', statistics and v, against float64 and each other. v and out
    channels-last, bf16. Timed on ``ROT`` copies of P' and v in turn."""
    g = torch.Generator(device="cpu").manual_seed(6)
    amp = 2.0 / C ** 0.25                     # logits ~ N(0, 4^2), as bench/attention_chunked_gpu.py
    q, k = ((torch.randn(1, V, C, generator=g) * amp).cuda().bfloat16().transpose(1, 2) for _ in range(2))
    v = torch.randn(1, V, C, generator=g).cuda().bfloat16().transpose(1, 2)
    calls = []
    run = _chunked._pv_fwd.run

    def record(*args, **kwargs):
        calls.append((args, kwargs))
        return run(*args, **kwargs)
    _chunked._pv_fwd.run = record
    try:
        # pv="kernel": the recorded chunk is the Triton PV kernel's (the default step is Gluon's where it runs)
        out_lib, _ = _chunked.chunked_forward(q, k, v, 1.0, fused=True, split=1, pv="kernel",
                                              chunk=triton.cdiv(V, _chunked.ROW_BLOCK.value) * _chunked.ROW_BLOCK.value)
    finally:
        _chunked._pv_fwd.run = run
    assert len(calls) == 1, f"expected one chunk, got {len(calls)}"
    args, kwargs = calls[0]
    names = _chunked._pv_fwd.fn.arg_names
    bound = dict(zip(names, args), **kwargs)
    p, mt, lt, rows = bound["P"], bound["MT"], bound["LT"], bound["rows"]
    big = mt.max(1, keepdim=True).values                 # lse as _pv_fwd forms it from the tile statistics
    lse = (big + torch.log((lt * torch.exp(mt - big)).sum(1, keepdim=True))).squeeze(1).contiguous()
    vp = p.shape[1]
    v2d = v[0].t()                                        # (V, C) channels-last memory
    alpha = torch.exp(mt.double() - lse.double()[:, None]).repeat_interleave(_chunked.STAT_TILE, 1)[:, :vp]
    ref = (p.double() * alpha)[:V] @ torch.nn.functional.pad(v2d.double(), (0, 0, 0, vp - V))
    lib = out_lib[0].t()
    err = lambda o: ((o[:V].double() - ref).abs().max() / ref.abs().max()).item()   # noqa: E731
    flop = 2 * V * V * C
    ps = [p] + [_dense_copy(p) for _ in range(ROT - 1)]
    vvs = [bound["VV"]] + [_dense_copy(bound["VV"]) for _ in range(ROT - 1)]
    v2ds = [x[0].t() for x in vvs]
    lib_args = [tuple(ps[i] if n == "P" else vvs[i] if n == "VV" else a for n, a in zip(names, args))
                for i in range(ROT)]
    rec = [{"impl": "library _pv_fwd", "config": str(_chunked._pv_fwd.best_config), "err": err(lib),
            "ms": _time(lambda i: run(*lib_args[i], **kwargs), reps)}]
    # The other way to the same numbers: normalise P' in place (one memory-bound pass), then a plain GEMM.
    # cuBLAS on the odd key count reads v in place; on the padded one it needs v padded with zero rows (P' is
    # zero past V), which the library would have to keep.
    v_pads = [torch.nn.functional.pad(x, (0, 0, 0, vp - V)) for x in v2ds]
    p_ns = [_dense_copy(x) for x in ps]
    lse_n = torch.empty(1, V, device="cuda")
    norm = lambda i: _chunked.pv_normalise(p_ns[i], mt, lt, lse_n, V, bound["f0"], bound["R"])   # noqa: E731
    rec.append({"impl": "normalise P' in place (the library's _pv_normalise)", "err": None, "ms": _time(norm, reps),
                "gbps_rw": 2 * rows * vp * p.element_size() / 1e6})   # MB moved; divided by ms below
    for i in range(ROT):   # the timing rescaled them over and over: normalised once from P' again
        p_ns[i].copy_(ps[i])
        norm(i)
    rec.append({"impl": "cuBLAS normalised P @ v, K = V (odd)", "err": err(torch.mm(p_ns[0][:V, :V], v2ds[0])),
                "ms": _time(lambda i: torch.mm(p_ns[i][:V, :V], v2ds[i]), reps)})
    rec.append({"impl": "cuBLAS normalised P @ v, K = Vp (v zero-padded)",
                "err": err(torch.mm(p_ns[0][:V], v_pads[0])),
                "ms": _time(lambda i: torch.mm(p_ns[i][:V], v_pads[i]), reps)})
    o_g = torch.empty(V, C, device="cuda", dtype=torch.bfloat16)
    gemm = lambda i: _chunked.pv_gemm(p_ns[i][:V], v2ds[i], o_g)   # noqa: E731
    gemm(0)
    rec.append({"impl": "library pv_gemm: the tail keys, then the aligned depth accumulated (v in place)",
                "err": err(o_g), "ms": _time(gemm, reps)})
    del p_ns, v_pads, o_g
    # The Gluon kernel forms lse itself, as _pv_fwd does (the twenty-second session's probe kernel read it ready).
    # Each variant unsplit, then the library's configs with the key range split as at V = 27,554 (the float32
    # partials and _pv_reduce included in the time).
    lse_g = torch.empty(1, V, device="cuda")
    for variant, split in [(v, 1) for v in VARIANTS] + [(c, s) for c in _pv_gluon.CONFIGS for s in splits]:
        out = torch.full((1, V, C), float("nan"), device="cuda", dtype=torch.bfloat16).transpose(1, 2)
        lse_g.fill_(float("nan"))
        part = torch.full((split, rows, C), float("nan"), device="cuda") if split > 1 else lse_g

        def launch(i, variant=variant, split=split, out=out, part=part):
            _pv_gluon.pv_gluon(vvs[i], ps[i], mt, lt, out, lse_g, part, V, bound["f0"], bound["R"], variant, split)
            if split > 1:
                _chunked.pv_reduce(part, out, rows, bound["f0"], bound["R"], V, split)
        try:
            launch(0)
            torch.cuda.synchronize()
            rec.append({"impl": "gluon", "variant": list(variant), "split": split, "err": err(out[0].t()),
                        "lse_max_diff": (lse_g[0] - lse[:V]).abs().max().item(),
                        "max_diff_to_library": (out[0].t().float() - lib.float()).abs().max().item(),
                        "ms": _time(launch, reps)})
        except Exception as exc:   # a variant that does not build or run on this card: reported, not fatal
            rec.append({"impl": "gluon", "variant": list(variant), "split": split,
                        "error": f"{type(exc).__name__}: {exc}"[:500]})
    for r in rec:
        if "gbps_rw" in r:
            r["gbps_rw"] /= r["ms"]
        elif "ms" in r:
            r["tflops"] = flop / r["ms"] / 1e9
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compile-only", action="store_true", help="sm_90 builds of every variant, no GPU needed")
    ap.add_argument("--C", type=int, default=1024)
    ap.add_argument("--V", type=int, default=6890)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--splits", default=",".join(map(str, SPLITS)),
                    help="comma list of key-range splits each library config also runs with (default %(default)s)")
    ap.add_argument("--lib-pick", action="store_true",
                    help="tune the library's _pv_fwd over its 128 x 256 x 64 TMA P_IN_A configs only (the H200's "
                         "pick at C = 1,024, twenty-first session): no minutes of tuning on a short call")
    ap.add_argument("--out", help="JSON file for the records")
    a = ap.parse_args()
    splits = tuple(int(s) for s in a.splits.split(",") if s)
    if a.compile_only:
        rec = [compile_report(v, cv=a.C) for v in VARIANTS] + [
            compile_report(c, s, cv=a.C) for c in _pv_gluon.CONFIGS for s in splits]
    else:
        if a.lib_pick:
            _chunked._pv_fwd.configs = [c for c in _chunked._pv_fwd.configs if c.kwargs.get("TMA") and (
                c.kwargs["BLOCK_M"], c.kwargs["BLOCK_CV"], c.kwargs["BLOCK_K"]) == (128, 256, 64)]
            assert _chunked._pv_fwd.configs, "no 128 x 256 x 64 TMA config"
        rec = gpu_probe(a.C, a.V, a.reps, splits)
    for r in rec:
        print(json.dumps(r))
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
                       "torch": torch.__version__, "triton": triton.__version__, "records": rec}, f, indent=1)


if __name__ == "__main__":
    main()
