"""The forward's PV step written in Gluon, against the library's Triton ``_pv_fwd`` on the same chunk (a probe for
issue 6: bench/NOTES.md, twenty-first session).

The Triton kernel cannot keep a register-operand wgmma in flight while the next P tile is scaled without either
racing (the twentieth session's bug) or being serialised by ptxas (every TMA P_IN_A config, note C7513). Gluon
places the waits by hand. This kernel computes, for one chunk of packed rows r and one block of output channels,

    out[r, c] = sum_t exp(m[r, t] - lse[r]) * sum_{j in tile t} P'[r, j] v[j, c]

with P' (rows, Vp) and the per-tile maxima m (rows, n_tiles) as ``_scores_fwd`` writes them, lse per row, v (Vk, CV)
channels-last: grid (CV / BLOCK_CV, cdiv(rows, BLOCK_M)); 64-key steps through a ring of NUM_BUF TMA buffers; P
scaled in float32 and rounded to the input dtype (as the library does), then wgmma's register operand. UNROLL steps
per loop iteration, each with its own P registers: step u's P is scaled while step u - 1's MMA runs, and each
iteration ends with no MMA in flight, so no register tensor crosses the loop's back edge (a loop-carried copy lets
ptxas reuse registers an MMA still reads: found by tests/sass_hazards.py in a first version).

    python bench/gluon_pv_probe.py                 # GPU: check against float64 and the library kernel, time both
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
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import mbarrier, tma, warpgroup_mma, warpgroup_mma_wait
from triton.experimental.gluon.nvidia.hopper import TensorDescriptor

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from aniformer_kernels.triton import _chunked  # noqa: E402

# Renamed after triton 3.6 (the lent GPUs have 3.6, CI a later one).
_barrier = gl.barrier if hasattr(gl, "barrier") else gl.thread_barrier
_tma_load = getattr(tma, "async_load", None) or tma.async_copy_global_to_shared

#: (BLOCK_M, BLOCK_K, BLOCK_CV, NUM_BUF, UNROLL, num_warps) tried; 64-key steps keep the statistics tile whole.
VARIANTS = [(128, 64, 256, 3, 1, 8), (128, 64, 256, 3, 2, 8), (128, 64, 256, 3, 4, 8), (128, 64, 256, 4, 2, 8),
            (128, 64, 256, 4, 4, 8)]


@gluon.jit
def _refill(p_desc, v_desc, p_s, v_s, bars, r0, c0, s, n_steps, BLOCK_K: gl.constexpr, NUM_BUF: gl.constexpr):
    """Step s's P' and v tiles into buffer s % NUM_BUF (whose step s - NUM_BUF's MMA has been waited for), if
    s < n_steps."""
    _barrier()   # every warp is past its register loads of that buffer
    if s < n_steps:
        nb = s % NUM_BUF
        mbarrier.expect(bars.index(nb), p_desc.block_type.nbytes + v_desc.block_type.nbytes)
        _tma_load(p_desc, [r0, s * BLOCK_K], bars.index(nb), p_s.index(nb))
        _tma_load(v_desc, [s * BLOCK_K, c0], bars.index(nb), v_s.index(nb))


@gluon.jit
def _pv_probe(p_desc, v_desc, MT, LSE, OUT, rows, n_steps, st_r, so_r,
              TILE: gl.constexpr, NUM_BUF: gl.constexpr, UNROLL: gl.constexpr, num_warps: gl.constexpr):
    # p_desc: P' (rows, Vp) in [BLOCK_M, BLOCK_K] blocks; v_desc: v (Vk, CV) in [BLOCK_K, BLOCK_CV] blocks (keys
    # past Vk read as zeros); MT (rows, n_tiles) float32 row stride st_r; LSE (rows,); OUT (rows, CV) row stride so_r.
    BLOCK_M: gl.constexpr = p_desc.block_type.shape[0]
    BLOCK_K: gl.constexpr = p_desc.block_type.shape[1]
    BLOCK_CV: gl.constexpr = v_desc.block_type.shape[1]
    dtype: gl.constexpr = p_desc.dtype
    r0 = gl.program_id(1) * BLOCK_M
    c0 = gl.program_id(0) * BLOCK_CV
    mma: gl.constexpr = gl.NVMMADistributedLayout(version=[3, 0], warps_per_cta=[num_warps, 1],
                                                   instr_shape=[16, BLOCK_CV, 16])
    a_l: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=mma, k_width=2)
    row_l: gl.constexpr = gl.SliceLayout(1, a_l)
    p_s = gl.allocate_shared_memory(dtype, [NUM_BUF, BLOCK_M, BLOCK_K], p_desc.layout)
    v_s = gl.allocate_shared_memory(dtype, [NUM_BUF, BLOCK_K, BLOCK_CV], v_desc.layout)
    bars = gl.allocate_shared_memory(gl.int64, [NUM_BUF, 1], mbarrier.MBarrierLayout())
    for i in gl.static_range(NUM_BUF):
        mbarrier.init(bars.index(i), count=1)
    for i in gl.static_range(NUM_BUF):   # steps 0 .. NUM_BUF - 1; step s's buffer then takes step s + NUM_BUF
        mbarrier.expect(bars.index(i), p_desc.block_type.nbytes + v_desc.block_type.nbytes)
        _tma_load(p_desc, [r0, i * BLOCK_K], bars.index(i), p_s.index(i))
        _tma_load(v_desc, [i * BLOCK_K, c0], bars.index(i), v_s.index(i))
    offs_r = r0 + gl.arange(0, BLOCK_M, layout=row_l)
    m_r = offs_r < rows
    lse = gl.load(LSE + offs_r, mask=m_r, other=0.0)
    st = MT + offs_r.to(gl.int64) * st_r
    m_next = gl.load(st, mask=m_r, other=float("-inf"))   # the statistics go straight into P's row layout
    acc = gl.zeros([BLOCK_M, BLOCK_CV], gl.float32, layout=mma)
    for jj in range(0, n_steps, UNROLL):
        for u in gl.static_range(UNROLL):
            j = jj + u
            buf = j % NUM_BUF
            alpha = gl.exp2((m_next - lse) * 1.4426950408889634)
            m_next = gl.load(st + ((j + 1) * BLOCK_K) // TILE, mask=m_r & (j + 1 < n_steps), other=float("-inf"))
            mbarrier.wait(bars.index(buf), (j // NUM_BUF) & 1)
            p = p_s.index(buf).load(a_l)
            p = (p.to(gl.float32) * alpha[:, None]).to(dtype)
            acc = warpgroup_mma(p, v_s.index(buf), acc, is_async=True)
            if u > 0:   # retire step j - 1's MMA (its P registers and buffer), step j's stays in flight
                acc, p_last = warpgroup_mma_wait(num_outstanding=1, deps=(acc, p_last))
                _refill(p_desc, v_desc, p_s, v_s, bars, r0, c0, j - 1 + NUM_BUF, n_steps, BLOCK_K, NUM_BUF)
            p_last = p
        acc, p_last = warpgroup_mma_wait(num_outstanding=0, deps=(acc, p_last))
        _refill(p_desc, v_desc, p_s, v_s, bars, r0, c0, jj + UNROLL - 1 + NUM_BUF, n_steps, BLOCK_K, NUM_BUF)
    for i in gl.static_range(NUM_BUF):
        mbarrier.invalidate(bars.index(i))
    offs_o = r0 + gl.arange(0, BLOCK_M, layout=gl.SliceLayout(1, mma))
    offs_c = c0 + gl.arange(0, BLOCK_CV, layout=gl.SliceLayout(0, mma))
    gl.store(OUT + offs_o.to(gl.int64)[:, None] * so_r + offs_c[None, :], acc.to(OUT.dtype.element_ty),
             mask=(offs_o < rows)[:, None])


def _descriptors(p, v2d, bm, bk, bcv):
    el = gl.bfloat16 if p.dtype == torch.bfloat16 else gl.float16
    pd = TensorDescriptor.from_tensor(p, [bm, bk], gl.NVMMASharedLayout.get_default_for([bm, bk], el))
    vd = TensorDescriptor.from_tensor(v2d, [bk, bcv], gl.NVMMASharedLayout.get_default_for([bk, bcv], el))
    return pd, vd


def launch(p, mt, lse, v2d, out, variant):
    """out (rows, CV) from P' (rows, Vp), m (rows, n_tiles), lse (rows,), v (Vk, CV) with one variant."""
    bm, bk, bcv, nb, unroll, warps = variant
    rows, vp = p.shape
    assert vp % (bk * unroll) == 0 and v2d.shape[1] % bcv == 0, (p.shape, v2d.shape, variant)
    pd, vd = _descriptors(p, v2d, bm, bk, bcv)
    _pv_probe[(v2d.shape[1] // bcv, triton.cdiv(rows, bm))](
        pd, vd, mt, lse, out, rows, vp // bk, mt.stride(0), out.stride(0),
        TILE=_chunked.STAT_TILE, NUM_BUF=nb, UNROLL=unroll, num_warps=warps)


def compile_report(variant, rows=3456, vp=6912, cv=1024):
    """The sm_90 build of one variant (no GPU needed): registers, spills, shared memory, the most wgmmas in flight
    and the register hazards of its loops (tests/sass_hazards.py)."""
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from ptx_attention import _compile
    from ptx_loops import disassemble, resource_usage
    from sass_hazards import hazards, max_in_flight
    from triton.experimental.gluon._runtime import GluonASTSource

    bm, bk, bcv, nb, unroll, warps = variant
    p = torch.empty(rows, vp, dtype=torch.bfloat16)
    v2d = torch.empty(vp, cv, dtype=torch.bfloat16)
    mt = torch.empty(rows, vp // _chunked.STAT_TILE)
    pd, vd = _descriptors(p, v2d, bm, bk, bcv)
    bound = dict(p_desc=pd, v_desc=vd, MT=mt, LSE=torch.empty(rows), OUT=torch.empty(rows, cv, dtype=torch.bfloat16),
                 rows=rows, n_steps=vp // bk, st_r=mt.stride(0), so_r=cv,
                 TILE=_chunked.STAT_TILE, NUM_BUF=nb, UNROLL=unroll, num_warps=warps)
    k = _compile(_pv_probe, bound, None, source=GluonASTSource)
    regs, spill = resource_usage(k.asm["cubin"])
    sass = disassemble(k.asm["cubin"])
    return {"variant": list(variant), "regs": regs, "spill_bytes": spill, "shared": k.metadata.shared,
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


def gpu_probe(C, V, reps):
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
        out_lib, _ = _chunked.chunked_forward(q, k, v, 1.0, fused=True, split=1,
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
    for variant in VARIANTS:
        out = torch.full((rows, C), float("nan"), device="cuda", dtype=torch.bfloat16)
        try:
            launch(p, mt, lse, v2d, out, variant)
            torch.cuda.synchronize()
            rec.append({"impl": "gluon", "variant": list(variant), "err": err(out),
                        "max_diff_to_library": (out[:V].float() - lib.float()).abs().max().item(),
                        "ms": _time(lambda i: launch(ps[i], mt, lse, v2ds[i], out, variant), reps)})
        except Exception as exc:   # a variant that does not build or run on this card: reported, not fatal
            rec.append({"impl": "gluon", "variant": list(variant), "error": f"{type(exc).__name__}: {exc}"[:500]})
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
    ap.add_argument("--lib-pick", action="store_true",
                    help="tune the library's _pv_fwd over its 128 x 256 x 64 TMA P_IN_A configs only (the H200's "
                         "pick at C = 1,024, twenty-first session): no minutes of tuning on a short call")
    ap.add_argument("--out", help="JSON file for the records")
    a = ap.parse_args()
    if a.compile_only:
        rec = [compile_report(v) for v in VARIANTS]
    else:
        if a.lib_pick:
            _chunked._pv_fwd.configs = [c for c in _chunked._pv_fwd.configs if c.kwargs.get("TMA") and (
                c.kwargs["BLOCK_M"], c.kwargs["BLOCK_CV"], c.kwargs["BLOCK_K"]) == (128, 256, 64)]
            assert _chunked._pv_fwd.configs, "no 128 x 256 x 64 TMA config"
        rec = gpu_probe(a.C, a.V, a.reps)
    for r in rec:
        print(json.dumps(r))
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
                       "torch": torch.__version__, "triton": triton.__version__, "records": rec}, f, indent=1)


if __name__ == "__main__":
    main()
