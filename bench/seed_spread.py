"""Run-to-run spread of PMD against the precision gap: is a faster, lower-precision training path "within 3 %" of
the float32 reference on every eval split, and is that gap larger than what rounding and the seed alone do?

Trains the same schedule once per (seed, path) with ``python -m aniformer train`` and evaluates each checkpoint
with ``python -m aniformer eval``; a path is a name and the extra training flags, by default

* ``fp32`` -- ``--backend reference`` in float32 (the oracle);
* ``bf16`` -- ``--bf16`` with ``--backend auto`` (on a GPU the fused kernels; on a CPU the reference ops under
  bfloat16 autocast, which measures bf16 rounding but not our kernels);
* ``fp64`` -- ``--fp64`` (the reference ops, everything in float64; ask for it with ``--paths``): how far float32
  itself ends from nearly exact arithmetic, the yardstick for any same-seed gap;
* ``bf16-ref`` -- ``--bf16`` with ``--backend reference`` (ask for it with ``--paths``): bfloat16 autocast with the
  reference ops, so the convs run in bfloat16 and attention and SPAdaIN read and write bfloat16 but compute in
  float32. It is bf16 training without our kernels, the training-level form of the tests' rule (a kernel's error
  at most twice plain PyTorch's in the same dtype): ``bf16``'s same-seed gap measured against this path's tells
  the kernels' share from bfloat16's own. On a CPU it runs what ``bf16`` runs.
* ``fp32-again`` -- ``fp32`` once more, same code, flags and seed (ask for it with ``--paths``): the gap between
  two runs that differ in nothing but the order the machine happens to sum in. On a CPU it is 0 (the trainings
  are bitwise repeatable); on a GPU some backward passes sum with float atomics in whatever order the threads
  arrive (the edge loss's ``index_select``, whose CUDA backward PyTorch lists as nondeterministic; cuDNN's
  weight-gradient algorithms may be others), and training amplifies that round-off like any other. Its same-seed
  gap is the floor below which no other path's gap can be asked to stay.

The report gives, per split, each run's PMD, each path's mean and sample standard deviation over the seeds, and
for every seed and every path but fp32 the relative gap |path - fp32| / fp32 of that same-seed pair; with two
seeds or more also the gap of the means and each path's gap to another seed's fp32 (see ``summarise``). A
same-seed gap is only evidence about the fast path where it is clearly larger than the spread between seeds of one
path and than the fp64-fp32 gap (rounding alone). Everything after ``--`` goes to ``aniformer train`` unchanged
(the schedule); on a GPU add ``--deterministic`` there, or fp32-again's gap is not 0.

    python bench/seed_spread.py --seeds 0 1 2 --out DIR [--pairs 32 1024] [--parallel 6] -- --steps 500 ...

``--pairs`` (default 256, the eval CLI's default) can list several counts. On the CPU (float32 against float64,
seeds 0-2, the demo's CPU schedule) a split's PMD moved by up to
44 % between 32 and 1,024 pairs, while the same-seed gaps moved less (0.1-4.6 % per split, mean 2.1 %, on 32 pairs;
0.3-4.7 %, mean 1.6 %, on 1,024): every model is scored on the same pairs, so much of the draw cancels in a gap.

``--collect DIR [DIR ...]`` trains nothing and reports the runs already under those folders (earlier ``--out``
folders, e.g. one per path when each path needs its own device call).

``--parallel N`` runs N of the (seed, path) jobs at once: on a GPU a small model's training step is bound by its
kernel launches, so several processes sharing the card finish sooner than one after another (each job's own time
is then not its time alone; the report says so). A job that fails is reported and left out of the summary.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Dict, List

PATHS = {"fp32": ["--backend", "reference"], "bf16": ["--bf16", "--backend", "auto"],
         "fp64": ["--fp64", "--backend", "reference"], "bf16-ref": ["--bf16", "--backend", "reference"]}
PATHS["fp32-again"] = PATHS["fp32"]


def _run(cmd: List[str], log: str) -> None:
    with open(log, "w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise SystemExit(f"{' '.join(cmd)} failed with exit code {rc}; see {log}")


def train_and_eval(out: str, seed: int, path: str, train_args: List[str], pairs: List[int]) -> Dict[str, float]:
    """PMD x 1e-4 per split (and the baseline's under ``baseline:<split>``) of one run, evaluated on each count of
    ``pairs`` (with several counts the keys are ``<split> @<count>``, one report ``eval-<count>.json`` each)."""
    run_dir = os.path.join(out, f"seed{seed}-{path}")
    t0 = time.time()
    _run([sys.executable, "-m", "aniformer", "train", "--seed", str(seed), "--no-progress", "--out", run_dir,
          *PATHS[path], *train_args], run_dir + ".train.log")
    train_seconds = time.time() - t0
    for n in pairs:
        _run([sys.executable, "-m", "aniformer", "eval", "--checkpoint", os.path.join(run_dir, "checkpoint.pt"),
              "--pairs", str(n), "--out", _report_path(run_dir, n, pairs)], run_dir + f".eval{_tag(n, pairs)}.log")
    return {"train_seconds": train_seconds, **read_reports(run_dir, pairs)}


def _tag(n: int, pairs: List[int]) -> str:
    return f"-{n}" if len(pairs) > 1 else ""


def _report_path(run_dir: str, n: int, pairs: List[int]) -> str:
    return os.path.join(run_dir, f"eval{_tag(n, pairs)}.json")


def read_reports(run_dir: str, pairs: List[int], found: Dict[int, str] = None) -> Dict[str, float]:
    """PMD x 1e-4 per split (the baseline's under ``baseline:<split>``) from a run's eval reports, one per count of
    ``pairs`` (with several counts the keys are ``<split> @<count>``); ``found`` maps a count to its report where
    it is not the file this script would name (see :func:`find_report`)."""
    pmd = {}
    for n in pairs:
        with open((found or {}).get(n) or _report_path(run_dir, n, pairs)) as f:
            splits = json.load(f)["splits"]
        suffix = f" @{n}" if len(pairs) > 1 else ""
        pmd.update({name + suffix: s["pmd_x1e-4"] for name, s in splits.items()})
        pmd.update({f"baseline:{name}{suffix}": s["baseline_pmd_x1e-4"] for name, s in splits.items()})
    return pmd


def find_report(run_dir: str, n: int):
    """A run's eval report on ``n`` pairs per split: ``eval-<n>.json`` (a run evaluated on several counts) or
    ``eval.json`` (one count), checked against the pair count the report records; None if there is none."""
    for name in (f"eval-{n}.json", "eval.json"):
        path = os.path.join(run_dir, name)
        if os.path.isfile(path):
            with open(path) as f:
                splits = json.load(f)["splits"]
            if splits and all(s.get("pairs") == n for s in splits.values()):
                return path
    return None


def collect(dirs: List[str], seeds: List[int], paths: List[str], pairs: List[int]):
    """The runs of earlier calls: for each (seed, path) the first of ``dirs`` holding ``seed<S>-<path>`` with an
    eval report on each count of ``pairs`` (the layout this script writes), so paths trained in separate calls,
    or on separate machines, are compared without training again. Returns (runs, failed) as the training loop
    builds them, each run with its folder under ``source``."""
    runs: Dict[str, Dict[str, Dict[str, float]]] = {path: {} for path in paths}
    failed = []
    for seed in seeds:
        for path in paths:
            names = [os.path.join(d, f"seed{seed}-{path}") for d in dirs]
            for run_dir in names:
                found = {n: find_report(run_dir, n) for n in pairs}
                if all(found.values()):
                    runs[path][str(seed)] = {"source": run_dir, **read_reports(run_dir, pairs, found)}
                    break
            else:
                failed.append({"seed": seed, "path": path,
                               "error": f"no eval report on {' and '.join(map(str, pairs))} pairs in any of {names}"})
    return runs, failed


def summarise(runs: Dict[str, Dict[str, Dict[str, float]]], seeds: List[int]) -> dict:
    """Per split: each path's mean and sample std over seeds, and each other path's same-seed relative gaps to
    fp32 (``same_seed_gap[path]``, one per seed) and the relative gap of its mean over seeds to fp32's
    (``mean_gap[path]``: a single pair's gap carries that pair's chaotic divergence, the means over seeds less).
    With two seeds or more, ``other_seed_gap[path]`` (fp32 included) is the mean over ordered pairs of different
    seeds s != r of |path(s) - fp32(r)| / fp32(r): what a "same-seed" gap would be if the seed were forgotten. A
    path whose same-seed gaps are no smaller than it has kept nothing of the seed's shared start and data order
    by the end of training, and its same-seed gap is a draw from the spread between seeds."""
    splits = [k for k in next(iter(next(iter(runs.values())).values()))
              if ":" not in k and k not in ("train_seconds", "source")]
    out = {}
    for split in splits:
        row = {}
        for path, by_seed in runs.items():
            vals = [by_seed[str(s)][split] for s in seeds]
            row[path] = {"mean": statistics.fmean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else None,
                         "values": vals}
        if "fp32" in runs:
            ref = runs["fp32"]
            row["same_seed_gap"] = {path: [abs(by_seed[str(s)][split] - ref[str(s)][split]) / ref[str(s)][split]
                                           for s in seeds] for path, by_seed in runs.items() if path != "fp32"}
            row["mean_gap"] = {path: abs(row[path]["mean"] - row["fp32"]["mean"]) / row["fp32"]["mean"]
                               for path in runs if path != "fp32"}
            if len(seeds) > 1:
                row["other_seed_gap"] = {path: statistics.fmean(
                    abs(by_seed[str(s)][split] - ref[str(r)][split]) / ref[str(r)][split]
                    for s in seeds for r in seeds if r != s) for path, by_seed in runs.items()}
        out[split] = row
    return out


def markdown(summary: dict, seeds: List[int], paths: List[str]) -> str:
    others = [p for p in paths if p != "fp32"] if "fp32" in paths else []
    means = others if len(seeds) > 1 else []     # with one seed the gap of the means is the same-seed gap
    crossed = paths if len(seeds) > 1 and "fp32" in paths else []
    lines = [f"PMD x 1e-4 per split; seeds {', '.join(map(str, seeds))}; mean ± sample std over seeds "
             "(std / mean in brackets), the same-seed gaps |path - fp32| / fp32"
             + (", the gap of the means over seeds, |mean path - mean fp32| / mean fp32" if means else "")
             + (", the mean gap to fp32 of another seed, |path(s) - fp32(r)| / fp32(r) over s != r (fp32's is its "
                "own spread as a gap)" if crossed else "") + ".", "",
             "| split | " + " | ".join(paths + [f"same-seed gaps, {p}" for p in others]
                                       + [f"gap of the means, {p}" for p in means]
                                       + [f"gap to another seed, {p}" for p in crossed]) + " |",
             "| --- |" + " --: |" * (len(paths) + len(others) + len(means) + len(crossed))]
    for split, row in summary.items():
        cells = []
        for p in paths:
            m, s = row[p]["mean"], row[p]["std"]
            cells.append(f"{m:.2f}" + (f" ± {s:.2f} ({100 * s / m:.0f} %)" if s is not None else ""))
        cells += [", ".join(f"{100 * g:.1f} %" for g in row["same_seed_gap"][p]) for p in others]
        cells += [f"{100 * row['mean_gap'][p]:.1f} %" for p in means]
        cells += [f"{100 * row['other_seed_gap'][p]:.1f} %" for p in crossed]
        lines.append(f"| {split} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def report(a, train_args: List[str], runs, failed, final: bool = True):
    """Write seed_spread.json / .md over the seeds that finished on every path; the markdown, or None if none did."""
    seeds = [s for s in a.seeds if all(str(s) in runs[p] for p in a.paths)]
    if not seeds:
        return None
    summary = summarise({p: runs[p] for p in a.paths}, seeds)
    with open(os.path.join(a.out, "seed_spread.json"), "w") as f:
        json.dump({"seeds": seeds, "train_args": train_args, "pairs": a.pairs, "parallel": a.parallel,
                   "complete": final, "runs": runs, "failed": failed, "summary": summary}, f, indent=1)
    md = markdown(summary, seeds, a.paths)
    if a.parallel > 1:
        md += (f"\n{a.parallel} jobs ran at once: each run's train_seconds in the JSON shares the device with the "
               "others.\n")
    with open(os.path.join(a.out, "seed_spread.md"), "w") as f:
        f.write(md)
    if final:
        print(md)
    return md


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    train_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--paths", nargs="+", choices=sorted(PATHS), default=["fp32", "bf16"])
    p.add_argument("--pairs", type=int, nargs="+", default=[256],
                   help="eval pairs per split; several counts evaluate every checkpoint on each (rows per count)")
    p.add_argument("--parallel", type=int, default=1, help="(seed, path) jobs run at once")
    p.add_argument("--out", required=True)
    p.add_argument("--collect", nargs="+", metavar="DIR",
                   help="train nothing: report the runs found in these earlier --out folders (see collect)")
    a = p.parse_args(own)
    if a.parallel < 1:
        p.error(f"--parallel must be >= 1, got {a.parallel}")
    os.makedirs(a.out, exist_ok=True)
    if a.collect:
        if train_args:
            p.error("--collect trains nothing: drop the training flags after --")
        a.parallel = 1     # the runs' own records say how they ran
        runs, failed = collect(a.collect, a.seeds, a.paths, a.pairs)
        for f in failed:
            print(f"seed {f['seed']} {f['path']}: {f['error']}", flush=True)
        if report(a, train_args, runs, failed) is None:
            raise SystemExit(f"no seed found on every path: {failed}")
        return 0
    runs: Dict[str, Dict[str, Dict[str, float]]] = {path: {} for path in a.paths}
    jobs = [(seed, path) for seed in a.seeds for path in a.paths]
    failed = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=a.parallel) as pool:   # threads wait on subprocesses
        futures = {pool.submit(train_and_eval, a.out, seed, path, train_args, a.pairs): (seed, path)
                   for seed, path in jobs}
        for fut in concurrent.futures.as_completed(futures):
            seed, path = futures[fut]
            try:
                runs[path][str(seed)] = fut.result()
            except SystemExit as e:   # _run's message names the command and its log
                failed.append({"seed": seed, "path": path, "error": str(e)})
                print(f"seed {seed} {path}: FAILED: {e}", flush=True)
                continue
            print(f"seed {seed} {path}: " + ", ".join(f"{k} {v:.2f}" for k, v in runs[path][str(seed)].items()
                                                       if ":" not in k), flush=True)
            report(a, train_args, runs, failed, final=False)   # a run cut off later still leaves these
    if report(a, train_args, runs, failed) is None:
        raise SystemExit(f"no seed finished on every path: {failed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
