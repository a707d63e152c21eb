"""The Gluon PV step's pick per chunk, ``_pv_gluon.plan``'s (config, split), against every other pick, measured in
the attention forward as the model runs it: B·T = 6 channels-last bf16 inputs (the model's layout), the op's calls
replayed from CUDA graphs, one pick forced for every chunk of the forward (a probe for issue 6, bench/NOTES.md,
twenty-sixth and twenty-seventh sessions).

The question it answered: at C = 512, V = 6,890 the model's 4,224-row chunks give the 256-channel config 66
programs on 132 SMs; ``plan`` took the 128-channel config unsplit (132 programs) over the 256-channel one split
in two (132 programs too, 17.3 MB of float32 partials) by a tie-break, fewer splits first. On an H200 (1e0126e)
the split wide tile was 7 % faster, and ``plan`` now takes it (wider tile first on a tie).
``bench/gluon_pv_probe.py --splits`` times the same two on one element's chunk (216 programs); this times them
in the whole forward, at the model's chunks, with each pick's error against float64.

    python bench/pv_plan_ab.py                                   # C = 512 and 1,024 at V = 6,890
    python bench/pv_plan_ab.py --C 512 --V 6890,27554 --splits 1,2,3 --out ab.json

One JSON record per (case, pick) as it finishes, then a table. Needs a GPU on which the Gluon step runs (Hopper, a
Triton with Gluon); elsewhere it says why and exits with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from typing import List, Optional, Sequence, Tuple

import torch

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from aniformer_kernels import vertex_attention  # noqa: E402
from aniformer_kernels.triton import _pv_gluon  # noqa: E402
from bench import harness  # noqa: E402
from bench.cases import GraphedOp  # noqa: E402

#: The model's frame batch (B = 2, T = 3) and the logits' spread of the other attention probes: q.k ~ N(0, 4^2).
FRAMES = 6
AMP = 2.0


def make_inputs(C: int, V: int, i: int) -> Tuple[torch.Tensor, ...]:
    """Input set ``i`` (seeded): q, k, v (FRAMES, C, V) bf16 as (B, C, V) views of (B, V, C) memory."""
    g = torch.Generator(device="cuda").manual_seed(100 + i)
    amp = AMP / C ** 0.25
    q, k = ((torch.randn(FRAMES, V, C, generator=g, device="cuda") * amp).bfloat16().transpose(1, 2)
            for _ in range(2))
    v = torch.randn(FRAMES, V, C, generator=g, device="cuda").bfloat16().transpose(1, 2)
    return q, k, v


def attention(q, k, v):
    return vertex_attention(q, k, v, scale=1.0, backend="triton")


@contextlib.contextmanager
def picks(force: Optional[Tuple[tuple, int]], seen: List[Tuple[int, tuple, int]]):
    """``_pv_gluon.plan`` answering ``force`` for every chunk (None: its own answer), each call's
    (rows, config, split) appended to ``seen``: the forward reads ``_pv_gluon.plan`` once per chunk."""
    plan = _pv_gluon.plan

    def recorded(rows, Cv, sms):
        config, split = force if force is not None else plan(rows, Cv, sms)
        seen.append((rows, tuple(config), split))
        return config, split
    _pv_gluon.plan = recorded
    try:
        yield
    finally:
        _pv_gluon.plan = plan


def candidates(C: int, splits: Sequence[int]) -> List[Optional[Tuple[tuple, int]]]:
    """None (the library's plan), then each config of ``_pv_gluon.CONFIGS`` whose channel tile divides C, with
    each split."""
    return [None] + [(c, s) for c in _pv_gluon.CONFIGS if C % c[2] == 0 for s in splits]


def run_case(C: int, V: int, splits: Sequence[int], cfg: harness.TimingConfig) -> List[dict]:
    ref_args = tuple(t.double() for t in make_inputs(C, V, 0))
    ref = vertex_attention(*ref_args, scale=1.0, backend="reference")
    del ref_args
    flops = 4.0 * FRAMES * V * V * C
    out = []
    for force in candidates(C, splits):
        seen: List[Tuple[int, tuple, int]] = []
        rec = {"C": C, "V": V, "frames": FRAMES, "pick": "plan" if force is None else
               {"config": list(force[0]), "split": force[1]}}
        try:
            with picks(force, seen):
                timing, err = harness.measure(GraphedOp(attention), lambda i: make_inputs(C, V, i), cfg,
                                              check=lambda o: harness.relative_error((o,), (ref,)))
        except torch.cuda.OutOfMemoryError as exc:
            rec.update(status="OOM", reason=str(exc).splitlines()[0][:200])
        else:
            if not seen:
                raise SystemExit("the forward never asked _pv_gluon.plan: the Gluon PV step did not run")
            chunks = sorted({(r, c, s) for r, c, s in seen})
            rec.update(status="ok", ms=timing.ms, ms_per_frame=timing.ms / FRAMES,
                       tflops=flops / (timing.ms * 1e9), err=err,
                       chunks=[{"rows": r, "config": list(c), "split": s} for r, c, s in chunks])
        print(json.dumps(rec), flush=True)
        out.append(rec)
        harness.release_memory()
    return out


def table(records: Sequence[dict]) -> str:
    lines = ["| C | V | pick | chunks (rows: channel tile x split) | ms | TFLOP/s | err |",
             "| --: | --: | --- | --- | --: | --: | --: |"]
    for r in records:
        pick = "plan" if r["pick"] == "plan" else f"{r['pick']['config'][2]}-ch x {r['pick']['split']}"
        if r["status"] != "ok":
            lines.append(f"| {r['C']} | {r['V']} | {pick} | {r['status']} | | | |")
            continue
        chunks = ", ".join(f"{c['rows']}: {c['config'][2]} x {c['split']}" for c in r["chunks"])
        lines.append(f"| {r['C']} | {r['V']} | {pick} | {chunks} | {r['ms']:.3f} | {r['tflops']:.0f} | "
                     f"{r['err']:.1e} |")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--C", default="512,1024")
    ap.add_argument("--V", default="6890")
    ap.add_argument("--splits", default="1,2", help="comma list of splits forced with each config")
    ap.add_argument("--out", default=None, help="JSON file for the records")
    a = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("pv_plan_ab: needs a CUDA GPU", file=sys.stderr)
        return 2
    ok, why = _pv_gluon.supported(*make_inputs(128, 64, 0)[::2])
    if not ok:
        print(f"pv_plan_ab: the Gluon PV step cannot run here: {why}", file=sys.stderr)
        return 2
    cfg = harness.TimingConfig.for_device(torch.device("cuda"), min_reps=20)
    splits = [int(s) for s in a.splits.split(",") if s]
    records = [r for C in map(int, a.C.split(",")) for V in map(int, a.V.split(","))
               for r in run_case(C, V, splits, cfg)]
    print(table(records))
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"env": harness.environment(torch.device("cuda")), "records": records}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
