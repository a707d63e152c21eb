"""The training step on N GPUs of one host against one GPU, at the same batch per GPU: scaling efficiency, the
all-reduce's share of the step and peak memory per GPU.

    python bench/ddp_scaling.py --gpus 2 --V 6890 27554 --batch 2 --out DIR

launches ``torchrun --standalone --nproc_per_node 1`` and then ``--nproc_per_node N`` on this script's worker; each
process times :func:`aniformer.train.train_step` (the paper's model, bf16 autocast, the fused kernels, the real loss
and Adam) on its own pairs of the synthetic training set, eager (``DistributedDataParallel`` around the model) and
CUDA-graphed (DDP around the captured forward and backward, its all-reduce outside the graphs: what ``aniformer
train --cuda-graph`` runs). Data loading is left out: each process reuses its B pairs.

Per V and mode the report gives

* ``step_1`` and ``step_N``: ms per optimizer step (the median of ``--repeats`` means over ``--steps`` steps);
* ``efficiency``: throughput on N GPUs over N times one GPU's, (N B / step_N) / (N B / step_1) = step_1 / step_N
  (the per-GPU batch is the same);
* ``allreduce_ms``: one all-reduce of the gradients' volume (float32, every parameter) alone, and its share of
  step_N; ``exposed``: 1 - (the N-GPU step under ``no_sync()``, no all-reduce) / step_N, the part of the step the
  all-reduce adds (eager DDP overlaps its buckets with the backward; under CUDA graphs it follows the replay);
* ``peak_mib_1`` and ``peak_mib_N``: ``torch.cuda.max_memory_allocated`` per GPU over warm-up and timing (the
  largest over the N processes).

Writes DIR/ddp_scaling.json (with every process's record and the command) and DIR/ddp_scaling.md, and prints the
table. Needs N CUDA devices; on fewer it stops before launching anything.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Dict, List

MODES = ("eager", "graph")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python bench/ddp_scaling.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--gpus", type=int, default=2, help="N, the GPUs of the multi-GPU run (default 2)")
    p.add_argument("--V", type=int, nargs="+", default=[6890, 27554], help="template sizes (default 6890 27554)")
    p.add_argument("--batch", type=int, default=2, help="pairs per GPU (default 2)")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--warmup", type=int, default=5, help="untimed steps per case (default 5)")
    p.add_argument("--steps", type=int, default=10, help="steps per timed repeat (default 10)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported (default 3)")
    p.add_argument("--out", required=True, help="folder for ddp_scaling.json and ddp_scaling.md")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def _timed(run, steps: int, repeats: int) -> float:
    """Median over ``repeats`` of the mean ms per call of ``steps`` calls of ``run``, the device synchronised."""
    import torch
    means = []
    for _ in range(repeats):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(steps):
            run()
        torch.cuda.synchronize()
        means.append((time.perf_counter() - t0) * 1e3 / steps)
    return statistics.median(means)


def _allreduce_ms(numel: int, device, repeats: int = 20) -> float:
    import torch
    import torch.distributed as dist
    buf = torch.zeros(numel, dtype=torch.float32, device=device)
    for _ in range(3):
        dist.all_reduce(buf)
    return _timed(lambda: dist.all_reduce(buf), repeats, 3)


def worker(a: argparse.Namespace) -> None:
    """One process of a torchrun launch: every (V, mode) case, its record in a{world}-rank{rank}.json."""
    import gc

    import torch
    import torch.distributed as dist
    from torch.utils.data import default_collate

    from aniformer import train as T
    from aniformer.inference import PolicyForward

    rank, local, world = T._distributed()
    device = torch.device("cuda", local)
    torch.cuda.set_device(device)
    if world > 1:
        dist.init_process_group("nccl", device_id=device)
    records = []
    for V in a.V:
        cfg = T.TrainConfig(vertices=V, bf16=True, backend="auto", batch_size=a.batch, cuda_graph=False)
        bodies = T.make_bodies(cfg)
        origin = T.data_origin(bodies)
        dataset = T.training_set(cfg, bodies)
        pairs = default_collate([dataset[rank * a.batch + j] for j in range(a.batch)])   # disjoint per rank
        driving, target, gt, faces = T.batch_on(pairs, device, torch.float32)
        for mode in a.modes:
            torch.manual_seed(0)
            model = T.build_model(cfg).to(device)
            model.train()
            optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
            gc.collect()
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
            rec = {"V": V, "B": a.batch, "mode": mode, "world": world, "rank": rank,
                   "device": torch.cuda.get_device_name(device), "base_mib": base / 2**20}
            try:
                if mode == "graph":
                    forward = T._graphed_forward(model, driving, target, cfg, world, device, rank == 0)
                    inner = forward.module if world > 1 else forward
                    rec["graphed"] = isinstance(inner, PolicyForward)
                else:
                    forward = T._ddp(model, device) if world > 1 else model

                def step():
                    T.train_step(forward, optimizer, driving, target, gt, faces, lr=cfg.lr, origin=origin,
                                 bf16=True)

                for _ in range(a.warmup):
                    step()
                rec["step_ms"] = _timed(step, a.steps, a.repeats)
                if world > 1:
                    with forward.no_sync():
                        step()
                        rec["no_sync_ms"] = _timed(step, a.steps, a.repeats)
                    numel = sum(p.numel() for p in model.parameters() if p.requires_grad)
                    rec["grad_mib"] = numel * 4 / 2**20
                    rec["allreduce_ms"] = _allreduce_ms(numel, device)
                rec["peak_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
            except Exception as exc:  # noqa: BLE001 - a failed case is reported, the others still run
                rec["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
            records.append(rec)
            print(json.dumps(rec), flush=True)
            del model, optimizer
            forward = step = None
            gc.collect()
            torch.cuda.empty_cache()
            if world > 1:
                dist.barrier()
    with open(os.path.join(a.out, f"a{world}-rank{rank}.json"), "w") as f:
        json.dump(records, f, indent=1)
    if world > 1:
        dist.destroy_process_group()


def _launch(a: argparse.Namespace, argv: List[str], n: int) -> List[dict]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n),
           os.path.abspath(__file__), *argv, "--worker"]
    print("$", " ".join(cmd), flush=True)
    proc = subprocess.run(cmd)
    if proc.returncode != 0:
        print(f"the {n}-GPU launch exited with status {proc.returncode}", file=sys.stderr)
    records = []
    for r in range(n):
        path = os.path.join(a.out, f"a{n}-rank{r}.json")
        if os.path.exists(path):
            with open(path) as f:
                records += json.load(f)
    return records


def summarise(one: List[dict], many: List[dict], n: int) -> List[Dict]:
    """One row per (V, mode) present in both runs (see the module docstring for the columns)."""
    rows = []
    for base in (r for r in one if "step_ms" in r):
        ranks = [r for r in many if (r["V"], r["mode"]) == (base["V"], base["mode"]) and "step_ms" in r]
        if len(ranks) < n:
            continue
        step_n = max(r["step_ms"] for r in ranks)
        no_sync = max(r["no_sync_ms"] for r in ranks)
        allreduce = max(r["allreduce_ms"] for r in ranks)
        rows.append({
            "V": base["V"], "B": base["B"], "mode": base["mode"], "gpus": n,
            "graphed": base["mode"] == "graph" and all(r.get("graphed") for r in ranks + [base]),
            "step_1_ms": base["step_ms"], "step_n_ms": step_n, "efficiency": base["step_ms"] / step_n,
            "allreduce_ms": allreduce, "allreduce_share": allreduce / step_n, "exposed": 1 - no_sync / step_n,
            "grad_mib": ranks[0]["grad_mib"], "peak_mib_1": base["peak_mib"],
            "peak_mib_n": max(r["peak_mib"] for r in ranks)})
    return rows


def table(rows: List[Dict], n: int, device: str) -> str:
    lines = [f"Training step, bf16, fused kernels, B per GPU as listed, {n} GPUs against 1 ({device})", "",
             f"| V | B/GPU | mode | 1 GPU ms | {n} GPUs ms | efficiency | all-reduce ms (share) | exposed | "
             f"peak MiB 1 / {n} |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mode = r["mode"] if r["mode"] == "eager" or r["graphed"] else "graph (fell back to eager)"
        lines.append(f"| {r['V']:,} | {r['B']} | {mode} | {r['step_1_ms']:.2f} | {r['step_n_ms']:.2f} | "
                     f"{100 * r['efficiency']:.1f} % | {r['allreduce_ms']:.2f} ({100 * r['allreduce_share']:.1f} %) | "
                     f"{100 * r['exposed']:.1f} % | {r['peak_mib_1']:,.0f} / {r['peak_mib_n']:,.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    a = parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    if a.worker:
        worker(a)
        return 0
    import torch
    have = torch.cuda.device_count()
    if a.gpus < 2 or have < a.gpus:
        print(f"needs --gpus >= 2 CUDA devices, this machine has {have}", file=sys.stderr)
        return 2
    one = _launch(a, argv, 1)
    many = _launch(a, argv, a.gpus)
    device = (one or many or [{"device": "?"}])[0]["device"]
    rows = summarise(one, many, a.gpus)
    text = table(rows, a.gpus, device)
    cmd = "python bench/ddp_scaling.py " + " ".join(argv)
    with open(os.path.join(a.out, "ddp_scaling.json"), "w") as f:
        json.dump({"command": cmd, "rows": rows, "records": one + many}, f, indent=1)
    with open(os.path.join(a.out, "ddp_scaling.md"), "w") as f:
        f.write(text + f"\n`{cmd}`\n")
    print(text)
    for r in one + many:
        if "error" in r:
            print(f"V={r['V']} {r['mode']} on {r['world']} GPU(s), rank {r['rank']}: {r['error']}", file=sys.stderr)
    return 0 if rows and not any("error" in r for r in one + many) else 1


if __name__ == "__main__":
    sys.exit(main())
