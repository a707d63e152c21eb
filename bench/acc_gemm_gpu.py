"""Ways to run the chunked attention backward's float32 accumulation dk^T, dv^T += A B (A: bf16 (V, rows), the
transpose of a chunk's dS or P; B: bf16 (rows, C), the transpose of the chunk's q or dO), timed on a GPU.

    python bench/acc_gemm_gpu.py [--out results.json]
    TRITON_INTERPRET=1 python bench/acc_gemm_gpu.py --smoke     # CPU: the Triton kernel at tiny sizes, vs float64

Why: in the eighth session's H200 profile of a training step (B·T = 6, V = 6,890, bf16) cuBLAS ran this
accumulation (``aten::baddbmm.dtype_out``, float32 output from bf16 inputs, what ``_chunked._baddbmm_`` calls) on
``cutlass_80_tensorop_s16816gemm_bf16_*`` kernels (Ampere mma.sync), ~424 TFLOP/s at C = 1,024, ~0.85 ms per frame,
while its bf16 GEMMs elsewhere run on sm90 kernels. Variants, each on the operands' real layouts (A a transposed
view of a (rows, Vp) buffer, B a transposed channels-last view):
  baddbmm      ``aten::baddbmm.dtype_out(acc, A, B, float32, out=acc)`` (the library's call today)
  addmm        ``aten::addmm.dtype_out`` on the 2-D views (one batch element per group at these sizes)
  bmm+add      ``torch.bmm(A, B, out_dtype=float32)`` into a scratch buffer, then ``acc += scratch``
  bf16+add     bf16 GEMM into a bf16 scratch, then ``acc += scratch`` (rounds each chunk's partial: less exact)
  triton       :func:`_acc_gemm` here: one Triton kernel loading the float32 accumulator tile, running the MMAs and
               storing it back (beta = 1 in the epilogue), autotuned
Timing: :func:`bench.harness.measure` (CUDA events after warm-up, median, operand sets rotated past the L2); the
kernels' names from the profiler; the error of the accumulator after 4 chunks against float64. Shapes: the chunk sizes the planner picks for C = 1,024 and
512 at V = 6,890 (1,728 and 2,304 rows) and C = 1,024 at V = 27,554.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import torch
import triton
import triton.language as tl

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from aniformer_kernels.triton import _chunked  # noqa: E402
from bench import harness  # noqa: E402

_INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"


def _configs():
    if _INTERPRET:
        return [triton.Config({"BLOCK_M": 16, "BLOCK_N": 16, "BLOCK_K": 16, "GROUP": 2}, num_warps=4, num_stages=1)]
    return [triton.Config({"BLOCK_M": m, "BLOCK_N": n, "BLOCK_K": k, "GROUP": 8}, num_warps=w, num_stages=s)
            for m, n, k, w, s in ((128, 128, 64, 8, 4), (128, 256, 64, 8, 3), (256, 128, 64, 8, 3),
                                  (128, 128, 64, 4, 4), (128, 64, 64, 4, 4), (64, 128, 64, 4, 4))]


@triton.autotune(configs=_configs(), key=["M", "N", "K"])
@triton.jit
def _acc_gemm(A, B, ACC, M, N, K, sa_m, sa_k, sb_k, sb_n, sc_m, sc_n,
              BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr, GROUP: tl.constexpr):
    """ACC (M, N) float32 += A (M, K) @ B (K, N), any strides; grid cdiv(M, BLOCK_M) * cdiv(N, BLOCK_N), programs
    ordered in groups of GROUP row blocks so that neighbours share B's column blocks in L2. The accumulator tile is
    loaded first and the MMAs accumulate into it (float32 in registers), so the sum over chunks is as exact as the
    library's cuBLAS call with beta = 1."""
    pid = tl.program_id(0)
    n_m, n_n = tl.cdiv(M, BLOCK_M), tl.cdiv(N, BLOCK_N)
    first = (pid // (GROUP * n_n)) * GROUP
    rows = tl.minimum(n_m - first, GROUP)
    pm = first + (pid % (GROUP * n_n)) % rows
    pn = (pid % (GROUP * n_n)) // rows
    offs_m = pm * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_n = pn * BLOCK_N + tl.arange(0, BLOCK_N)
    offs_k = tl.arange(0, BLOCK_K)
    mm, mn = offs_m < M, offs_n < N
    cp = ACC + offs_m[:, None].to(tl.int64) * sc_m + offs_n[None, :] * sc_n
    acc = tl.load(cp, mask=mm[:, None] & mn[None, :], other=0.0)
    for k0 in range(0, K, BLOCK_K):
        kk = k0 + offs_k
        a = tl.load(A + offs_m[:, None].to(tl.int64) * sa_m + kk[None, :] * sa_k, mask=mm[:, None] & (kk < K)[None, :],
                    other=0.0)
        b = tl.load(B + kk[:, None].to(tl.int64) * sb_k + offs_n[None, :] * sb_n, mask=(kk < K)[:, None] & mn[None, :],
                    other=0.0)
        acc = tl.dot(a, b, acc)
    tl.store(cp, acc, mask=mm[:, None] & mn[None, :])


def acc_gemm_triton(acc: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """acc (M, N) float32 += a (M, K) @ b (K, N) with :func:`_acc_gemm`."""
    M, K = a.shape
    N = b.shape[1]
    grid = lambda meta: (triton.cdiv(M, meta["BLOCK_M"]) * triton.cdiv(N, meta["BLOCK_N"]),)  # noqa: E731
    _acc_gemm[grid](a, b, acc, M, N, K, *a.stride(), *b.stride(), *acc.stride())


def _operands(V, rows, C, seed, device, dtype=torch.bfloat16):
    """A = the transpose of a (rows, Vp) buffer's first V columns; B = the transpose of a channels-last (C, rows)
    view, i.e. rows of a (rows, C) tensor: the strides the library's backward hands to the GEMM."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    Vp = -(-V // 64) * 64
    buf = torch.randn(rows, Vp, generator=g).to(device, dtype) * 0.01
    a = buf[:, :V].t()                                          # (V, rows), strides (1, Vp)
    b = torch.randn(rows, C, generator=g).to(device, dtype)     # (rows, C), strides (C, 1)
    return a, b


def variants():
    def baddbmm(acc, a, b):    # the library's call
        _chunked._baddbmm_(acc[None], a[None], b[None])

    def addmm(acc, a, b):
        torch.ops.aten.addmm.dtype_out(acc, a, b, torch.float32, out=acc)

    def bmm_add(acc, a, b):
        acc += torch.bmm(a[None], b[None], out_dtype=torch.float32)[0]

    def bf16_add(acc, a, b):
        acc += a @ b

    return {"baddbmm": baddbmm, "addmm": addmm, "bmm+add": bmm_add, "bf16+add": bf16_add,
            "triton": acc_gemm_triton}


def _kernels(fn, acc, a, b):
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CUDA]) as p:
        fn(acc, a, b)
        torch.cuda.synchronize()
    return sorted({e.name[:90] for e in p.events() if e.device_type.name == "CUDA"})


def _error(fn, V, rows, C, device, dtype=torch.bfloat16):
    """Relative Frobenius error of the accumulator after 4 chunks against float64."""
    acc = torch.zeros(V, C, dtype=torch.float32, device=device)
    want = torch.zeros(V, C, dtype=torch.float64, device=device)
    for seed in range(4):
        a, b = _operands(V, rows, C, 100 + seed, device, dtype)
        fn(acc, a, b)
        want += a.double() @ b.double()
    return ((acc.double() - want).norm() / want.norm()).item()


def smoke() -> int:
    """Under TRITON_INTERPRET=1 on the CPU: the Triton kernel at odd small sizes against float64 (float16 operands:
    the interpreter's bfloat16 dot is unusable)."""
    worst = 0.0
    for V, rows, C in ((37, 20, 48), (70, 33, 16)):
        worst = harness.worst_error(worst, _error(acc_gemm_triton, V, rows, C, "cpu", torch.float16))
    print(f"triton acc_gemm, interpreter, worst relative error vs float64: {worst:.2e}")
    return 0 if worst < 1e-5 else 1


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--smoke", action="store_true", help="CPU, under TRITON_INTERPRET=1: check the Triton kernel")
    args = ap.parse_args()
    if args.smoke:
        return smoke()
    print(torch.cuda.get_device_name(), "torch", torch.__version__, "triton", triton.__version__, flush=True)
    rows_out = []
    cfg = harness.TimingConfig.for_device(torch.device("cuda"), 20)
    for V, rows, C in ((6890, 1728, 1024), (6890, 2304, 512), (27554, 600, 1024)):
        def make_inputs(i, V=V, rows=rows, C=C):     # (acc, A, B): what each variant takes
            return (torch.zeros(V, C, dtype=torch.float32, device="cuda"), *_operands(V, rows, C, i, "cuda"))
        flops = 2 * V * rows * C
        for name, fn in variants().items():
            try:
                ms = harness.measure(fn, make_inputs, cfg)[0].ms
                row = dict(variant=name, V=V, rows=rows, C=C, ms=ms, tflops=flops / ms / 1e9,
                           err=_error(fn, V, rows, C, "cuda"), kernels=_kernels(fn, *make_inputs(0)))
            except (RuntimeError, TypeError) as exc:     # an API this torch lacks, or a cuBLAS refusal
                row = dict(variant=name, V=V, rows=rows, C=C, error=str(exc)[:200])
            rows_out.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(device=torch.cuda.get_device_name(), torch=torch.__version__, triton=triton.__version__,
                           rows=rows_out), f, indent=1)
    print(f"\n{'variant':10} {'V':>6} {'rows':>5} {'C':>5} {'ms':>8} {'TF/s':>6} {'err':>8}  kernels")
    for r in rows_out:
        if "error" in r:
            print(f"{r['variant']:10} {r['V']:6} {r['rows']:5} {r['C']:5}  failed: {r['error'][:80]}")
        else:
            print(f"{r['variant']:10} {r['V']:6} {r['rows']:5} {r['C']:5} {r['ms']:8.3f} {r['tflops']:6.0f} "
                  f"{r['err']:8.1e}  {'; '.join(k[:40] for k in r['kernels'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
