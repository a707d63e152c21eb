"""Which layout makes AniFormer's 1x1 convs fast at an odd vertex count (issue 7): one C x C pointwise conv of a
(B, C, V) activation, timed four ways on the GPU.

* ``conv1d``        F.conv1d on (B, C, V) contiguous (what nn.Conv1d does; the model's layout today)
* ``conv1d-pad``    the same at V rounded up to a multiple of 64 (time of the padded problem, scaled by nothing)
* ``bmm``           W @ x as a batched matmul on (B, C, V) (row length V: odd at 6,890)
* ``linear-cl``     F.linear on the channels-last layout (B, V, C): one (B*V, C) x (C, C) GEMM, row length C

Work per call: 2 * B * V * C^2 FLOPs (the padded variant is counted at the real V, so its TFLOP/s are the useful
rate). Prints a table; ``--out`` also writes JSON records.

    python bench/conv_layout_gpu.py [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench.harness import Precision, TimingConfig, environment, measure  # noqa: E402


def variants(B: int, C: int, V: int, dtype: torch.dtype, dev):
    w = torch.randn(C, C, device=dev, dtype=dtype) / C ** 0.5
    b = torch.randn(C, device=dev, dtype=dtype)
    Vp = -(-V // 64) * 64

    def gen(shape):
        return lambda i: (torch.randn(*shape, device=dev, generator=torch.Generator(dev).manual_seed(i))
                          .to(dtype),)
    return {
        "conv1d": (lambda x: F.conv1d(x, w[:, :, None], b), gen((B, C, V))),
        "conv1d-pad": (lambda x: F.conv1d(x, w[:, :, None], b), gen((B, C, Vp))),
        "bmm": (lambda x: torch.baddbmm(b[None, :, None], w.expand(B, C, C), x), gen((B, C, V))),
        "linear-cl": (lambda x: F.linear(x, w, b), gen((B, V, C))),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--B", type=int, default=6)
    a = ap.parse_args(argv)
    dev = torch.device("cuda")
    cfg = TimingConfig.for_device(dev)
    env = environment(dev)
    rows = []
    for prec in ("bf16", "tf32"):
        p = Precision(prec)
        with p.flags(), torch.no_grad():
            for V in (6890, 27554):
                for C in (256, 512, 1024):
                    for name, (fn, make) in variants(a.B, C, V, p.dtype, dev).items():
                        t, _ = measure(fn, make, cfg)
                        rows.append(dict(op="pointwise_conv", impl=name, dtype=prec, B=a.B, V=V, C=C, ms=t.ms,
                                         tflops=2 * a.B * V * C * C / (t.ms * 1e9), **env))
    print("| dtype | V | C | " + " | ".join(variants(1, 16, 16, torch.float32, dev)) + " |  (TFLOP/s)")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for key in dict.fromkeys((r["dtype"], r["V"], r["C"]) for r in rows):
        cells = [f"{r['tflops']:.0f}" for r in rows if (r["dtype"], r["V"], r["C"]) == key]
        print(f"| {key[0]} | {key[1]} | {key[2]} | " + " | ".join(cells) + " |")
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, "conv_layout.json"), "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
