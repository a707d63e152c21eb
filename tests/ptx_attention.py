"""Compile the fused attention's Triton kernels for sm_90 without a GPU, as the launchers call them, and report what
each autotune config becomes: registers and stack (spill) bytes per thread, shared memory per program, the
tensor-core instructions in its PTX (Hopper's ``wgmma.mma_async`` against the sm_80 ``mma.sync``), its Tensor Memory
Accelerator copies (``cp.async.bulk.tensor`` instructions, global to shared and shared to global), the writes of
its SASS loops into registers an in-flight wgmma still reads (:func:`sass_hazards.hazards`), the most wgmmas its
loops keep in flight (1: serialised, :func:`sass_hazards.max_in_flight`), how many of its
programs one H100 multiprocessor holds (:func:`programs_per_sm`), or the compile error. Run as a script, outside
TRITON_INTERPRET (the interpreter replaces the kernels and their config lists); prints JSON on its last line.

    python tests/ptx_attention.py DTYPE LAYOUT [C [V [CONFIGS]]]
        DTYPE   bf16 (the half path as the model runs it) | tf32 (float32 through ._scaled_half: float16 kernels
                that write float32 outputs)
        LAYOUT  cl (channels-last, read in place) | cf (channels-first, padded copies)
        CONFIGS all (default) | paths (per kernel the first config of each combination of its boolean
                meta-parameters, TMA, SCALE_P, P_IN_A: every code path compiled once)
        -> {"kernels": {name: [{"config": str, "regs": int, "spill_bytes": int, "shared": int, "wgmma": int,
                               "mma_sync": int, "tma_loads": int, "tma_stores": int, "wgmma_hazards": int,
                               "wgmma_in_flight": int, "per_sm": int} or
                               {"config": str, "error": str}, ...]}, "shared_limit": int}

How: the launchers (``_chunked.chunked_forward``/``chunked_backward``, ``_scaled_half.forward``/``backward``) run on
CPU tensors with the fused kernels forced (``fused=True``) and each Triton kernel's ``run`` replaced by a recorder,
so every launch's real arguments are captured (nothing is computed; the buffers stay uninitialised). Each
argument is specialised as Triton's runtime would (``native_specialize_impl``: 16-divisible pointers and integers,
integers equal to 1 as constants) and each config the kernel's pruning keeps for an sm_90 device is compiled for
``GPUTarget("cuda", 90, 32)``, TMA configs included (the launchers ask a CUDA device for TMA; here they are kept as
an H100 would keep them). The PV kernel's key split (``SPLIT`` > 1, with the reduce kernel) and a backward in
several chunks are forced once each.
A config whose shared memory exceeds the H100's 227 KB per block is reported with its size: the autotuner drops
those at run time (OutOfResources); only a compile error is a failure.
"""

import json
import os
import re
import sys

from ptx_loops import API_MISMATCH, disassemble, resource_usage   # (this folder is on sys.path)
from sass_hazards import hazards, max_in_flight

#: The H100's (and H200's) opt-in shared memory per block, bytes.
SHARED_LIMIT = 227 * 1024
#: An H100 multiprocessor: registers, shared memory (the 1 KB each resident block reserves counted per block),
#: warps, and resident blocks at most.
SM_REGISTERS, SM_SHARED, SM_BLOCK_RESERVED, SM_WARPS, SM_BLOCKS = 65536, 228 * 1024, 1024, 64, 32


def programs_per_sm(regs: int, num_warps: int, shared: int) -> int:
    """How many programs of a kernel one H100 multiprocessor holds at once: the least of what its registers
    allow (allocated per warp in units of 256, i.e. per thread in multiples of 8), its shared memory (each block
    also reserves 1 KB), its 64 warps and 32 blocks."""
    per_block_regs = -(-regs // 8) * 8 * 32 * num_warps
    return min(SM_REGISTERS // per_block_regs, SM_SHARED // (shared + SM_BLOCK_RESERVED), SM_WARPS // num_warps,
               SM_BLOCKS)


#: A tensor copy's direction in its PTX: global to shared (shared::cta or ::cluster by version), shared to global.
_TMA_LOAD = re.compile(r"cp\.async\.bulk\.tensor\.\dd\.shared::\w+\.global")
_TMA_STORE = re.compile(r"cp\.async\.bulk\.tensor\.\dd\.global\.shared::")


def _capture(module, names, calls=None):
    """Replace each kernel's ``run`` (an Autotuner's or a JITFunction's) by a recorder of (name, kernel, args,
    kwargs); returns the list the records go to (``calls``, or a new one)."""
    calls = [] if calls is None else calls
    for name in names:
        kern = getattr(module, name)

        def run(*args, grid, warmup, _name=name, _kern=kern, **kwargs):
            calls.append((_name, _kern, args, kwargs))
        kern.run = run        # an instance attribute: kernel[grid](...) calls self.run
    return calls


def _launches(dtype: str, layout: str, C: int, V: int):
    """The recorded launches of one forward and one backward, a forward with its key range split in two and a
    backward in several chunks (query chunks channels-first, the key-chunked path channels-last)."""
    import torch

    from aniformer_kernels.triton import (_chunked, _chunked_bwd_kernels, _chunked_fwd_kernels, _layout_copy,
                                          _scaled_half)
    calls = _capture(_chunked_fwd_kernels, ["_scores_fwd", "_pv_fwd", "_pv_reduce"])
    _capture(_layout_copy, ["_copy_tiles"], calls)      # channels-first operands' channels-last copies
    _capture(_chunked_bwd_kernels, ["_scores_bwd", "_delta_kernel"], calls)
    _capture(_scaled_half, ["_scale_half"], calls)      # the TF32 path's float16 conversions
    dt = torch.bfloat16 if dtype == "bf16" else torch.float32

    def make(c):
        if layout == "cl":      # (B, V, C) memory seen as (B, C, V)
            return torch.empty((2, V, c), dtype=dt).transpose(1, 2)
        return torch.empty((2, c, V), dtype=dt)
    q, k, v, g = make(C), make(C), make(C), make(C)
    for t in (q, k, v, g):
        t.normal_()
    if dtype == "bf16":
        fwd, bwd = _chunked.chunked_forward, _chunked.chunked_backward
    else:
        torch.backends.cuda.matmul.allow_tf32 = True     # the scaled-half path's precision flag ("tf32")
        fwd, bwd = _scaled_half.forward, _scaled_half.backward
    out, lse = fwd(q, k, v, 1.0, fused=True)
    fwd(q, k, v, 1.0, fused=True, split=2)
    bwd(g, q, k, v, out, lse, 1.0, fused=True)
    bwd(g, q, k, v, out, lse, 1.0, fused=True, chunk=128)   # several chunks: key chunks when channels-last
    return calls


def _configs(kern, bound, configs: str):
    """The configs an sm_90 device keeps for this launch (the kernel's pruning with TMA_OK as a Hopper GPU would
    have it), or the launch's own meta-parameters for a plain JITFunction."""
    import triton
    if not hasattr(kern, "configs"):
        return [None]
    kw = dict(bound)
    if "TMA_OK" in kw:
        kw["TMA_OK"] = hasattr(triton.language, "make_tensor_descriptor")
    prune = getattr(kern, "early_config_prune", None)
    kept = prune(kern.configs, kw, **kw) if prune else kern.configs
    if configs == "all":
        return kept
    paths = {}
    for c in kept:
        paths.setdefault(tuple(sorted((n, v) for n, v in c.kwargs.items() if isinstance(v, bool))), c)
    return list(paths.values())


def _compile(fn, bound, cfg, source=None):
    """``fn`` compiled for sm_90 with the launch's arguments ``bound`` (name -> value) and ``cfg``'s
    meta-parameters, each argument specialised as Triton's runtime specialises it. ``source`` is the AST source
    class (Triton's by default; Gluon's for a ``gluon.jit`` kernel, whose ``num_warps`` is also a parameter)."""
    import triton
    from triton.backends.compiler import BaseBackend, GPUTarget
    from triton.compiler import ASTSource
    from triton.runtime.jit import native_specialize_impl

    values = dict(bound)
    options = {}
    if cfg is not None:
        values.update(cfg.kwargs)
        options = {"num_warps": cfg.num_warps, "num_stages": cfg.num_stages}
    for key in ("num_warps", "num_stages"):
        if key in values:
            options[key] = values[key] if key in fn.arg_names else values.pop(key)
    sig, consts, attrs = {}, {}, {}
    for i, (name, p) in enumerate(zip(fn.arg_names, fn.params)):
        val = values[name]
        if p.is_constexpr:
            sig[name], consts[(i,)] = "constexpr", val
            continue
        ty, spec = native_specialize_impl(BaseBackend, val, False, not p.do_not_specialize,
                                          not p.do_not_specialize_on_alignment)
        if ty == "constexpr":
            sig[name], consts[(i,)] = "constexpr", val
            continue
        sig[name] = ty
        if spec == "D":
            attrs[(i,)] = [["tt.divisibility", 16]]
    src = (source or ASTSource)(fn=fn, signature=sig, constexprs=consts, attrs=attrs)
    return triton.compile(src, target=GPUTarget("cuda", 90, 32), options=options)


def main(dtype: str, layout: str, C: int = 1024, V: int = 370, configs: str = "all") -> dict:
    import triton
    try:
        from triton.runtime.jit import native_specialize_impl  # noqa: F401
        from triton.compiler import ASTSource  # noqa: F401
    except ImportError as exc:
        print(f"triton {triton.__version__}: no {exc.name}")
        sys.exit(API_MISMATCH)
    report, seen = {}, set()
    for name, kern, args, kwargs in _launches(dtype, layout, C, V):
        fn = kern.fn if hasattr(kern, "configs") else kern
        bound = dict(zip(fn.arg_names, args), **kwargs)
        for cfg in _configs(kern, bound, configs):
            label = "launch" if cfg is None else " ".join(
                [f"{n}={v}" for n, v in cfg.kwargs.items()] + [f"w{cfg.num_warps}", f"s{cfg.num_stages}"])
            key = (name, label, tuple(sorted((n, repr(_spec(v))) for n, v in bound.items())))
            if key in seen:
                continue
            seen.add(key)
            try:
                k = _compile(fn, bound, cfg)
            except Exception as exc:        # a compile error: the finding this script exists for
                report.setdefault(name, []).append({"config": label, "error": f"{type(exc).__name__}: {exc}"[:2000]})
                continue
            regs, spill = resource_usage(k.asm["cubin"])
            sass = disassemble(k.asm["cubin"])
            ptx = k.asm["ptx"]
            report.setdefault(name, []).append({"config": label, "regs": regs, "spill_bytes": spill,
                                                "shared": k.metadata.shared, "wgmma": ptx.count("wgmma.mma_async"),
                                                "mma_sync": ptx.count("mma.sync"),
                                                "tma_loads": len(_TMA_LOAD.findall(ptx)),
                                                "tma_stores": len(_TMA_STORE.findall(ptx)),
                                                "wgmma_hazards": len(hazards(sass)),
                                                "wgmma_in_flight": max_in_flight(sass),
                                                "per_sm": programs_per_sm(regs, k.metadata.num_warps,
                                                                          k.metadata.shared)})
    return {"kernels": report, "shared_limit": SHARED_LIMIT}


def _spec(v):
    """What a launch's argument contributes to its specialisation (tensors by dtype and 16-byte alignment)."""
    import torch
    if isinstance(v, torch.Tensor):
        return (str(v.dtype), v.data_ptr() % 16 == 0)
    if isinstance(v, int) and not isinstance(v, bool):
        return ("int", v == 1, v % 16 == 0)
    return v


if __name__ == "__main__":
    if os.environ.get("TRITON_INTERPRET") == "1":
        sys.exit("run outside TRITON_INTERPRET")
    a = sys.argv[1:]
    print(json.dumps(main(a[0], a[1], *(int(x) for x in a[2:4]), *a[4:5])))
