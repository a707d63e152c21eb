"""GPU check and timing of the Triton vertex attention: the fused (flash) kernels, config by config, against the
chunked GEMM algorithm, torch SDPA (scale=1.0, every backend that accepts the shape) and plain bmm -> softmax -> bmm.

    python bench/attention_flash_gpu.py [--out DIR] [--sweep] [--long] [--C 256 512 1024]

Checks (same rule as the GPU tests): every timed implementation's output (and gradients, where timed) against the
float64 reference; error at most twice that of plain PyTorch in the same dtype, plus 1e-3 * max|reference|.
Timing: CUDA events around each call after warm-up, median of >= 10 calls, input sets rotated so that together they
exceed the 50 MB L2 twice (at most 32 sets: the short sequences of ``--rule`` may stay in L2), random data. TFLOP/s count 4*B*V^2*C forward and 2.5x that backward; peak memory is
``max_memory_allocated`` during one call minus what was allocated before it.

``--sweep`` times every flash config of each kernel by itself (the autotuner's candidates) at V = 6890;
``--long`` adds the forward at V = 3889 and 27554 and the TF32 forward at C = 1024; ``--rule`` instead times
flash against chunked, forward and backward, at short sequences (the dispatch rule); ``--variants`` first times
extra forward configs at C = 256 (``VARIANTS``). Results: ``DIR/*.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import torch
import triton

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from aniformer_kernels.reference import attention as ref  # noqa: E402
from aniformer_kernels.triton import _chunked, _flash  # noqa: E402
from aniformer_kernels.triton import attention as tri_attn  # noqa: E402

L2 = 50 * 2**20
RECORDS = []


def log(*a):
    print(*a, flush=True)


def make_sets(B, C, Cv, V, dtype, n_min=2, seed=0):
    g = torch.Generator(device="cuda").manual_seed(seed)
    per = B * V * (2 * C + 2 * Cv) * torch.empty((), dtype=dtype).element_size()
    n = min(32, max(n_min, math.ceil(2 * L2 / per)))  # tiny problems: 32 sets, which may stay in L2
    amp = (2.0 / C ** 0.5) ** 0.5
    sets = []
    for _ in range(n):
        q = (torch.randn(B, C, V, device="cuda", generator=g) * amp).to(dtype)
        k = (torch.randn(B, C, V, device="cuda", generator=g) * amp).to(dtype)
        v = torch.randn(B, Cv, V, device="cuda", generator=g).to(dtype)
        do = torch.randn(B, Cv, V, device="cuda", generator=g).to(dtype)
        sets.append((q, k, v, do))
    return sets


def timed(fn, sets, reps=10, warm=2):
    """(median ms, peak extra MiB): fn(*set) rotated over the sets."""
    for i in range(warm):
        fn(*sets[i % len(sets)])
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fn(*sets[0])
    torch.cuda.synchronize()
    peak = (torch.cuda.max_memory_allocated() - base) / 2**20
    times = []
    for i in range(reps):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        s = sets[i % len(sets)]
        a.record()
        fn(*s)
        b.record()
        times.append((a, b))
    torch.cuda.synchronize()
    return statistics.median(a.elapsed_time(b) for a, b in times), peak


def flops(B, C, Cv, V, kind):
    f = 2.0 * B * V * V * (C + Cv)
    return f * (2.5 if kind == "bwd" else 1.0)


def err(a, b):
    return (a.double() - b.double()).abs().max().item()


class Oracle:
    """float64 reference and plain-PyTorch (same dtype) results on input set 0, for the error rule."""

    def __init__(self, q, k, v, do, with_grad):
        q64, k64, v64, do64 = (t.double() for t in (q, k, v, do))
        out, lse = ref._fwd(q64, k64, v64, 1.0)
        self.ref = [out] + (list(ref._bwd(do64, q64, k64, v64, out, lse, 1.0)) if with_grad else [])
        del q64, k64, v64, do64, lse
        leaves = [t.clone().requires_grad_(with_grad) for t in (q, k, v)]
        o = plain(*leaves)
        self.plain = [o.detach()] + (list(torch.autograd.grad(o, leaves, do)) if with_grad else [])
        self.plain_err = [err(p, r) for p, r in zip(self.plain, self.ref)]
        del leaves, o

    def check(self, got):
        out = []
        for g, r, ep in zip(got, self.ref, self.plain_err):
            e = err(g, r)
            ok = bool(torch.isfinite(g).all()) and e <= 2 * ep + 1e-3 * r.abs().max().item() + 1e-6
            out.append((e, ep, ok))
        return out


def plain(q, k, v):
    s = torch.bmm(q.transpose(1, 2), k)
    return torch.bmm(v, torch.softmax(s, dim=-1).transpose(1, 2))


def sdpa_fn(backend):
    from torch.nn.attention import SDPBackend, sdpa_kernel
    be = getattr(SDPBackend, backend)

    def run(qt, kt, vt):
        with sdpa_kernel([be]):
            return torch.nn.functional.scaled_dot_product_attention(qt, kt, vt, scale=1.0)
    return run


def record(**kw):
    RECORDS.append(kw)
    tf = kw.get("tflops")
    chk = kw.get("check")
    log(f"  {kw['impl']:<34} {kw['kind']:<4} C={kw['C']:<5} V={kw['V']:<6} {kw['dtype']:<5} "
        f"{kw.get('ms', float('nan')):9.3f} ms {tf if tf is None else round(tf, 1)!s:>7} TFLOP/s "
        f"peak {kw.get('peak_mib', float('nan')):8.1f} MiB {'' if chk is None else chk}")


def run_case(B, C, V, dtype, *, sweep, grads, label):
    Cv = C
    dn = {torch.bfloat16: "bf16", torch.float16: "fp16", torch.float32: label}[dtype]
    sets = make_sets(B, C, Cv, V, dtype)
    q0, k0, v0, do0 = sets[0]
    oracle = Oracle(q0, k0, v0, do0, grads)
    base = dict(C=C, V=V, B=B, dtype=dn)
    f_f, f_b = flops(B, C, Cv, V, "fwd"), flops(B, C, Cv, V, "bwd")

    def add(impl, kind, fn, check_out=None, **extra):
        try:
            ms, peak = timed(fn, sets)
        except Exception as exc:  # noqa: BLE001 - a baseline that rejects the shape is recorded, not fatal
            record(impl=impl, kind=kind, status=f"error: {type(exc).__name__}: {str(exc).splitlines()[0][:120]}",
                   **base)
            torch.cuda.empty_cache()
            return None
        chk = None
        if check_out is not None:
            chk = [(round(e, 6), round(ep, 6), ok) for e, ep, ok in oracle.check(check_out)]
        record(impl=impl, kind=kind, ms=ms, tflops=(f_f if kind == "fwd" else f_b) / ms / 1e9, peak_mib=peak,
               check=chk, **base, **extra)
        return ms

    # ---- flash, autotuned launchers
    out, lse = _flash.flash_forward(q0, k0, v0, 1.0)
    add("flash", "fwd", lambda q, k, v, do: _flash.flash_forward(q, k, v, 1.0), [out],
        config=str(_flash._fwd_kernel.best_config))
    if grads:
        g = _flash.flash_backward(do0, q0, k0, v0, out, lse, 1.0)
        fw = {id(s[0]): _flash.flash_forward(*s[:3], 1.0) for s in sets}
        add("flash", "bwd", lambda q, k, v, do: _flash.flash_backward(do, q, k, v, *fw[id(q)], 1.0), [out] + list(g),
            config=f"dkdv {_flash._bwd_dkdv_kernel.best_config}; dq {_flash._bwd_dq_kernel.best_config}")
        del fw
    # ---- chunked
    out_c, lse_c = _chunked.chunked_forward(q0, k0, v0, 1.0)
    add("chunked", "fwd", lambda q, k, v, do: _chunked.chunked_forward(q, k, v, 1.0), [out_c])
    log(f"    lse flash vs chunked: max diff {err(lse, lse_c):.3g}")
    if grads:
        g = _chunked.chunked_backward(do0, q0, k0, v0, out_c, lse_c, 1.0)
        fw = {id(s[0]): _chunked.chunked_forward(*s[:3], 1.0) for s in sets}
        add("chunked", "bwd", lambda q, k, v, do: _chunked.chunked_backward(do, q, k, v, *fw[id(q)], 1.0),
            [out_c] + list(g))
        # cross: flash backward on the chunked forward (same lse semantics)
        gx = _flash.flash_backward(do0, q0, k0, v0, out_c, lse_c, 1.0)
        log(f"    flash bwd on chunked fwd: {oracle.check([out_c] + list(gx))}")
        del fw
    # ---- plain torch
    ms_pf = add("plain bmm-softmax-bmm", "fwd", lambda q, k, v, do: plain(q, k, v), oracle.plain[:1])
    if grads:
        def plain_fb(q, k, v, do):
            leaves = [t.detach().requires_grad_() for t in (q, k, v)]
            return torch.autograd.grad(plain(*leaves), leaves, do)
        ms_fb = add("plain bmm-softmax-bmm", "f+b", plain_fb)
        if ms_fb is not None and ms_pf is not None:
            RECORDS[-1]["bwd_tflops"] = f_b / (ms_fb - ms_pf) / 1e9
    # ---- SDPA on (B, 1, V, C) contiguous copies made outside the timing
    tsets = [tuple(t.transpose(1, 2).unsqueeze(1).contiguous() for t in s) for s in sets]
    for be in ("FLASH_ATTENTION", "EFFICIENT_ATTENTION", "CUDNN_ATTENTION"):
        fn = sdpa_fn(be)
        try:
            o_s = fn(*tsets[0][:3]).squeeze(1).transpose(1, 2)
        except Exception as exc:  # noqa: BLE001
            record(impl=f"sdpa {be}", kind="fwd", status=f"rejects: {str(exc).splitlines()[0][:100]}", **base)
            continue
        try:
            ms, peak = timed(lambda q, k, v, do: fn(q, k, v), tsets)
            record(impl=f"sdpa {be}", kind="fwd", ms=ms, tflops=f_f / ms / 1e9, peak_mib=peak,
                   check=[(round(e, 6), round(ep, 6), ok) for e, ep, ok in oracle.check([o_s])], **base)
            if grads:
                def sdpa_fb(q, k, v, do):
                    leaves = [t.detach().requires_grad_() for t in (q, k, v)]
                    return torch.autograd.grad(fn(*leaves), leaves, do)
                ms2, peak2 = timed(sdpa_fb, tsets)
                record(impl=f"sdpa {be}", kind="f+b", ms=ms2, tflops=None, peak_mib=peak2,
                       bwd_tflops=f_b / (ms2 - ms) / 1e9, **base)
        except Exception as exc:  # noqa: BLE001
            record(impl=f"sdpa {be}", kind="f+b", status=f"error: {str(exc).splitlines()[0][:100]}", **base)
        torch.cuda.empty_cache()
    del tsets
    # ---- flash config sweep
    if sweep:
        sweep_configs(sets, oracle, base, f_f, f_b, grads)
    del sets, oracle
    torch.cuda.empty_cache()


#: Forward candidates beyond the library's list, for C <= 256 (``--variants``): deeper pipelines, 16 warps (the
#: 128 x 256 float32 accumulator at 64 registers a thread), narrower value blocks.
VARIANTS = [
    _flash._cfg(8, 3, BLOCK_M=128, BLOCK_N=64, BLOCK_C=256, BLOCK_CV=128),
    _flash._cfg(4, 3, BLOCK_M=64, BLOCK_N=128, BLOCK_C=256, BLOCK_CV=128),
    _flash._cfg(16, 2, BLOCK_M=128, BLOCK_N=128, BLOCK_C=256, BLOCK_CV=256),
    _flash._cfg(16, 2, BLOCK_M=128, BLOCK_N=64, BLOCK_C=256, BLOCK_CV=256),
    _flash._cfg(8, 2, BLOCK_M=64, BLOCK_N=128, BLOCK_C=256, BLOCK_CV=256),
    _flash._cfg(8, 2, BLOCK_M=128, BLOCK_N=128, BLOCK_C=256, BLOCK_CV=64),
]


def variants(B, C, V):
    sets = make_sets(B, C, C, V, torch.bfloat16)
    oracle = Oracle(*sets[0], with_grad=False)
    sweep_configs(sets, oracle, dict(C=C, V=V, B=B, dtype="bf16"), flops(B, C, C, V, "fwd"), None, False,
                  fwd_configs=VARIANTS)


def sweep_configs(sets, oracle, base, f_f, f_b, grads, fwd_configs=None):
    # The launchers copy misaligned inputs (V % 16 != 0) into aligned buffers; the kernels alone see those.
    sets = [tuple(_flash._aligned(t) for t in s) for s in sets]
    q0, k0, v0, do0 = sets[0]
    B, C, V = q0.shape
    Cv = v0.shape[1]
    prec = _flash.precision(q0.dtype)
    meta = dict(C=C, CV=Cv, PREC=prec)
    for cfg in fwd_configs or _flash._prune(_flash._FWD_CONFIGS, {"q_ptr": q0}, C=C, CV=Cv):
        kw = dict(cfg.kwargs, num_warps=cfg.num_warps, num_stages=cfg.num_stages)

        def fwd(q, k, v, do, kw=kw):
            out = torch.empty_like(v)
            lse = torch.empty((B, V), dtype=torch.float32, device=q.device)
            grid = (triton.cdiv(Cv, kw["BLOCK_CV"]), triton.cdiv(V, kw["BLOCK_M"]), B)
            _flash._fwd_kernel.fn[grid](q, k, v, out, lse, *q.stride(), *k.stride(), *v.stride(), *out.stride(),
                                        *lse.stride(), V, _flash._LOG2E, 0, **meta, **kw)
            return out
        t0 = time.time()
        try:
            o = fwd(*sets[0])
            ms, peak = timed(fwd, sets)
        except Exception as exc:  # noqa: BLE001 - out of resources etc.
            record(impl=f"flash fwd {cfg}", kind="fwd", status=f"error: {str(exc).splitlines()[0][:100]}", **base)
            continue
        n_split = triton.cdiv(Cv, kw["BLOCK_CV"])
        record(impl="flash fwd cfg", kind="fwd", ms=ms, tflops=f_f / ms / 1e9, peak_mib=peak,
               executed_tflops=2.0 * B * V * V * (n_split * C + Cv) / ms / 1e9, config=str(cfg),
               compile_s=round(time.time() - t0, 1), check=[ok for *_, ok in oracle.check([o])], **base)
        log(f"      {cfg}")
    if not grads:
        return
    out, lse = _flash.flash_forward(q0, k0, v0, 1.0)
    delta = (do0.float() * out.float()).sum(1)
    for name, kern, configs in (("dkdv", _flash._bwd_dkdv_kernel, _flash._DKDV_CONFIGS),
                                ("dq", _flash._bwd_dq_kernel, _flash._DQ_CONFIGS)):
        for cfg in _flash._prune(configs, {"q_ptr": q0}, C=C, CV=Cv):
            kw = dict(cfg.kwargs, num_warps=cfg.num_warps, num_stages=cfg.num_stages)

            def bwd(q, k, v, do, kw=kw, name=name, kern=kern):
                if name == "dkdv":
                    dk, dv = torch.empty_like(k), torch.empty_like(v)
                    grid = (triton.cdiv(max(C, Cv), kw["BLOCK_D"]), triton.cdiv(V, kw["BLOCK_N"]), B)
                    kern.fn[grid](q, k, v, do, lse, delta, dk, dv, *q.stride(), *k.stride(), *v.stride(),
                                  *do.stride(), *lse.stride(), *dk.stride(), *dv.stride(), V, 1.0, _flash._LOG2E, 0,
                                  **meta, **kw)
                    return dk, dv
                dq = torch.empty_like(q)
                grid = (triton.cdiv(C, kw["BLOCK_D"]), triton.cdiv(V, kw["BLOCK_M"]), B)
                kern.fn[grid](q, k, v, do, lse, delta, dq, *q.stride(), *k.stride(), *v.stride(), *do.stride(),
                              *lse.stride(), *dq.stride(), V, 1.0, _flash._LOG2E, 0, **meta, **kw)
                return (dq,)
            t0 = time.time()
            try:
                bwd(*sets[0])
                ms, peak = timed(bwd, sets)
            except Exception as exc:  # noqa: BLE001
                record(impl=f"flash {name} {cfg}", kind="bwd", status=f"error: {str(exc).splitlines()[0][:100]}",
                       **base)
                continue
            useful = (6.0 if name == "dkdv" else 4.0) * B * V * V * C  # of the 10*B*V^2*C backward (C == Cv)
            n_split = triton.cdiv(C, kw["BLOCK_D"])
            executed = (n_split * (4.0 * C) + (4.0 if name == "dkdv" else 2.0) * C) * B * V * V
            record(impl=f"flash {name} cfg", kind="bwd", ms=ms, tflops=useful / ms / 1e9, peak_mib=peak,
                   executed_tflops=executed / ms / 1e9, config=str(cfg), compile_s=round(time.time() - t0, 1),
                   **base)
            log(f"      {cfg}")


def rule_sweep(B, Cs, Vs=(37, 512, 2048, 3889)):
    """flash vs chunked, forward and backward, at shorter sequences (bf16 at every C; fp16, fp32 at the smallest C):
    where does each algorithm win?"""
    cases = [(torch.bfloat16, "bf16", C) for C in Cs]
    cases += [(torch.float16, "fp16", Cs[0]), (torch.float32, "fp32", Cs[0])]
    for dtype, dn, C in cases:
        for V in Vs:
            sets = make_sets(B, C, C, V, dtype)
            base = dict(C=C, V=V, B=B, dtype=dn)
            fw = {id(s[0]): _flash.flash_forward(*s[:3], 1.0) for s in sets}
            for impl, f, b in (("flash", _flash.flash_forward, _flash.flash_backward),
                               ("chunked", _chunked.chunked_forward, _chunked.chunked_backward)):
                ms, peak = timed(lambda q, k, v, do, f=f: f(q, k, v, 1.0), sets)
                record(impl=f"rule {impl}", kind="fwd", ms=ms, tflops=flops(B, C, C, V, "fwd") / ms / 1e9,
                       peak_mib=peak, **base)
                ms, peak = timed(lambda q, k, v, do, b=b: b(do, q, k, v, *fw[id(q)], 1.0), sets)
                record(impl=f"rule {impl}", kind="bwd", ms=ms, tflops=flops(B, C, C, V, "bwd") / ms / 1e9,
                       peak_mib=peak, **base)
            del sets, fw


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "bench/results"))
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--long", action="store_true")
    ap.add_argument("--rule", action="store_true")
    ap.add_argument("--variants", action="store_true")
    ap.add_argument("--C", type=int, nargs="*", default=[256, 512, 1024])
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    env = dict(gpu=torch.cuda.get_device_name(), torch=torch.__version__, triton=triton.__version__,
               allow_tf32=torch.backends.cuda.matmul.allow_tf32)
    log(env)
    path = os.path.join(args.out, "attention_flash_gpu.json")

    def dump():
        with open(path, "w") as f:
            json.dump(dict(env=env, records=RECORDS), f, indent=1, default=str)

    B = 6
    if args.variants:
        variants(B, 256, 6890)
        dump()
    if args.rule:
        rule_sweep(B, args.C)
        dump()
        return
    for C in args.C:
        log(f"== bf16 B={B} V=6890 C={C} forward + backward")
        t0 = time.time()
        run_case(B, C, 6890, torch.bfloat16, sweep=args.sweep, grads=True, label="bf16")
        log(f"   ({time.time() - t0:.0f} s)")
        dump()
    if args.long:
        for V in (3889, 27554):
            for C in args.C:
                log(f"== bf16 B={B} V={V} C={C} forward")
                run_case(B, C, V, torch.bfloat16, sweep=False, grads=False, label="bf16")
                dump()
        torch.backends.cuda.matmul.allow_tf32 = True
        log(f"== tf32 B={B} V=6890 C=1024 forward")
        run_case(B, 1024, 6890, torch.float32, sweep=False, grads=False, label="tf32")
        torch.backends.cuda.matmul.allow_tf32 = False
        dump()
    dump()
    log("\n== summary (TFLOP/s counting 4BV^2C fwd, 10BV^2C bwd; bwd of f+b rows in bwd_tflops)")
    for r in RECORDS:
        if r.get("ms") is not None and "cfg" not in r["impl"]:
            bt = r.get("bwd_tflops")
            log(f"{r['impl']:<26} {r['kind']:<4} {r['dtype']:<5} C={r['C']:<5} V={r['V']:<6} {r['ms']:9.3f} ms "
                f"{(r['tflops'] or 0):7.1f} {'' if bt is None else f'(bwd {bt:.1f})'} peak {r['peak_mib']:.0f} MiB")


if __name__ == "__main__":
    main()
