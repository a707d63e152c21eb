"""One forward and backward of the fused-score chunked attention for Nsight Compute, after autotuning.

    ncu --clock-control none --profile-from-start off --kernel-name regex:"_scores_fwd|_pv_fwd|_scores_bwd" \
        --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
        python bench/ncu_attention.py [--C 1024] [--V 6890] [--batch 6]

Autotuning (many launches of every config) runs before ``cudaProfilerStart``, so ncu sees only the launches of the
tuned kernels; the chosen configs are printed first, so a profile can be read against them. Without ncu the script
just prints the configs and one CUDA-event timing of each pass."""

from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from aniformer_kernels.triton import _chunked  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--C", type=int, default=1024)
    ap.add_argument("--V", type=int, default=6890)
    ap.add_argument("--batch", type=int, default=6)
    args = ap.parse_args()
    B, C, V = args.batch, args.C, args.V
    amp = 2.0 / C ** 0.25                       # logits of standard deviation 4, as in attention_chunked_gpu.py
    q, k = (torch.randn(B, C, V, device="cuda") * amp for _ in range(2))
    v, do = (torch.randn(B, C, V, device="cuda") for _ in range(2))
    q, k, v, do = (t.bfloat16() for t in (q, k, v, do))
    for _ in range(2):                          # the first call tunes every kernel
        out, lse = _chunked.chunked_forward(q, k, v, 1.0)
        _chunked.chunked_backward(do, q, k, v, out, lse, 1.0)
    torch.cuda.synchronize()
    for name in ("_scores_fwd", "_pv_fwd", "_scores_bwd"):
        print(name, getattr(_chunked, name).best_config, flush=True)
    ev = [torch.cuda.Event(enable_timing=True) for _ in range(3)]
    torch.cuda.profiler.start()
    ev[0].record()
    out, lse = _chunked.chunked_forward(q, k, v, 1.0)
    ev[1].record()
    _chunked.chunked_backward(do, q, k, v, out, lse, 1.0)
    ev[2].record()
    torch.cuda.profiler.stop()
    torch.cuda.synchronize()
    flop = 4 * B * V * V * C
    for name, t in (("forward", ev[0].elapsed_time(ev[1])), ("backward", ev[1].elapsed_time(ev[2]))):
        f = flop * (2.5 if name == "backward" else 1.0)
        print(f"{name}: {t:.3f} ms ({f / t / 1e9:.0f} TFLOP/s; one call, under the profiler if one is attached)")


if __name__ == "__main__":
    main()
