"""Training on several processes (``torchrun``, DistributedDataParallel): N processes at batch b train the model that
one process at batch N b trains, on the same pairs; rank 0 alone owns the run folder; ``--resume`` continues an
N-process run; a failed CUDA-graph capture on one process leaves every process eager.

The process tests run twice: two gloo processes on the CPU, and two NCCL processes on two GPUs (marked gpu, skipped
with fewer than two). Toy sizes (200 vertices, width 8, a few steps), the reference ops."""

import os
import subprocess
import sys

import pytest
import torch

from aniformer import cli
from aniformer.train import (TrainConfig, load_checkpoint, pair_sampler, read_log, training_set,
                             make_bodies)

# 200 vertices, 6-frame motions, width 8, 8 pairs per epoch; pool=None, the paper's architecture, whose every
# parameter gets a gradient (DDP needs that without find_unused_parameters).
TOY = ["--vertices", "200", "--sequence-frames", "6", "--feat-channels", "8", "--encoder-channels", "8", "8", "8",
       "8", "--pairs-per-epoch", "8", "--no-progress", "--log-every", "1"]
TINY = [*TOY, "--backend", "reference"]
# A rate 20x the recipe's, so that 4 steps move the weights well clear of their rounding noise.
LR = ["--lr", "1e-3"]
STEPS = 4   # 2 steps per epoch at 4 pairs a step: the run crosses an epoch boundary

# The device of each process; the process group is gloo on the CPU and NCCL on CUDA (aniformer.train.train).
DISTS = [pytest.param("cpu", id="gloo-cpu"),
         pytest.param("cuda", id="nccl-cuda", marks=[
             pytest.mark.gpu,
             pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two CUDA devices")])]


@pytest.fixture(autouse=True)
def one_thread(monkeypatch):
    """The in-process runs use the thread count of the torchrun processes (one), which keeps the CPU's own
    summation order out of the comparisons."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    yield
    torch.set_num_threads(threads)


def torchrun(*argv, nproc=2, env=None, timeout=300) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc_per_node nproc -m aniformer argv``, with ``env`` added to the environment."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(nproc), "-m",
           "aniformer", *map(str, argv)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})


def trained(out, *argv, nproc=1, env=None):
    """Train into ``out`` (in this process for one process and no ``env``, under torchrun otherwise); the
    checkpoint."""
    args = ["train", "--out", str(out), *map(str, argv)]
    if nproc == 1 and env is None:
        assert cli.main(args) == 0
    else:
        proc = torchrun(*args, nproc=nproc, env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
    return load_checkpoint(str(out / "checkpoint.pt"))


#: On CUDA, float32 means float32: cuDNN's convolutions run TF32 by torch's default, which NVIDIA's libraries drop
#: for the whole process with this variable (torch's own flag is not a command-line option).
EXACT_FP32 = {"cuda": {"NVIDIA_TF32_OVERRIDE": "0"}, "cpu": None}


def distance(a: dict, b: dict, names) -> float:
    """The Euclidean distance between the tensors ``names`` of two state dicts, all of them as one vector."""
    return sum(float((a[k].double() - b[k].double()).square().sum()) for k in names) ** 0.5


def test_the_processes_deal_out_disjoint_pairs_that_one_process_takes_together():
    """For N = 2, 3, 4 at batch 2 and over two epochs: the processes' indices are disjoint, and their k-th batches
    together are the k-th batch of one process at batch 2N (a dropped tail aside)."""
    cfg = TrainConfig(vertices=200, sequence_frames=6, pairs_per_epoch=30, seed=3)
    dataset = training_set(cfg, make_bodies(cfg))
    b = 2
    for world in (2, 3, 4):
        one = pair_sampler(dataset, cfg, 0, 1)
        ranks = [pair_sampler(dataset, cfg, r, world) for r in range(world)]
        for epoch in (0, 1):
            for s in (one, *ranks):
                s.set_epoch(epoch)
            order, shards = list(one), [list(s) for s in ranks]
            assert len({i for s in shards for i in s}) == sum(map(len, shards)), (world, epoch)
            for k in range(len(shards[0]) // b):
                together = sorted(i for s in shards for i in s[k * b:(k + 1) * b])
                assert together == sorted(order[k * world * b:(k + 1) * world * b]), (world, epoch, k)
    first, second = (list(pair_sampler(dataset, cfg, 0, 1)) for _ in range(2))
    assert first == second   # a function of (seed, epoch) alone


@pytest.mark.parametrize("device", DISTS)
def test_two_processes_train_what_one_process_at_twice_the_batch_trains(tmp_path, device):
    """Two processes at batch 2 against one at batch 4 on the same pairs, 4 Adam steps: the weights agree to within
    float32 rounding, and so do the logged losses (averaged over the processes).

    The tolerance is measured, not assumed: the same one-process run in float64 (``--fp64``) gives float32's own
    rounding error of this trajectory. Measured on the CPU, per tensor, the float32-float64 distance is at most
    4e-4 of the distance the tensor travelled, for all but the biases that a normalisation follows (SPAdaIN's
    instance norm, the extractor's pooling): their gradient is zero up to rounding, Adam turns that noise into steps
    of +-lr, and float64 ends 0.2-1.3x as far from float32 as they travelled. Rounding decides those biases (3 % of
    the weights), so they are held only to Adam's bound (a step moves an element by about lr at most). On the rest,
    float64 lies 1e-4 of the travelled distance from float32, the two-process run 6x closer than that (summing the
    batch as two halves is one more rounding of the same sums); the assertion allows 4x the float32-float64
    distance. One process at batch 2 (what a missing all-reduce gives each rank: its own half of every batch) ends
    6,700x that distance away: the test tells the two apart by three orders of magnitude."""
    args, env = [*TINY, *LR, "--device", device, "--steps", STEPS], EXACT_FP32[device]
    two = trained(tmp_path / "two", *args, "--batch-size", 2, nproc=2, env=env)["model"]
    one = trained(tmp_path / "one", *args, "--batch-size", 4, env=env)["model"]
    f64 = trained(tmp_path / "fp64", *args, "--batch-size", 4, "--fp64", env=env)["model"]
    init = trained(tmp_path / "init", *args, "--batch-size", 4, "--lr", 1e-30, "--steps", 1, env=env)["model"]
    half = trained(tmp_path / "half", *args, "--batch-size", 2, env=env)["model"]

    weights = [k for k in one if one[k].is_floating_point()]
    by_rounding = [k for k in weights if distance(one, f64, [k]) > 0.1 * distance(one, init, [k])]
    assert by_rounding and all(k.endswith(".bias") for k in by_rounding), by_rounding
    determined = [k for k in weights if k not in by_rounding]
    assert sum(one[k].numel() for k in determined) > 0.9 * sum(one[k].numel() for k in weights)
    floor = distance(one, f64, determined)
    assert 0 < floor < 1e-2 * distance(one, init, determined), floor
    assert distance(two, one, determined) <= 4 * floor, (distance(two, one, determined), floor)
    assert distance(half, one, determined) > 40 * floor, (distance(half, one, determined), floor)
    lr = float(LR[1])
    for k in by_rounding:
        assert (two[k] - one[k]).abs().max() <= 2 * STEPS * lr * 1.01, k

    logs = [read_log(tmp_path / name / "log.csv") for name in ("two", "one")]
    assert [(r["step"], r["epoch"]) for r in logs[0]] == [(r["step"], r["epoch"]) for r in logs[1]] \
        == [(s, (s - 1) // 2) for s in range(1, STEPS + 1)]
    losses = [[r[c] for r in log for c in ("loss", "rec", "edge", "motion")] for log in logs]
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)


@pytest.mark.parametrize("device", DISTS)
@pytest.mark.slow
def test_a_two_process_run_resumes_with_two_processes(tmp_path, device):
    """2 steps, then --resume to 4, both on two processes: the log and the weights are the straight 4-step run's.
    Resuming with another number of processes is refused in one line naming the one to use; so is a second
    two-process run into the folder: rank 0's claim fails and every process stops with its error, the run's files
    untouched."""
    args = [*TINY, "--device", device, "--batch-size", 2]
    straight = trained(tmp_path / "straight", *args, "--steps", STEPS, nproc=2)
    out = tmp_path / "resumed"
    assert trained(out, *args, "--steps", 2, nproc=2)["step"] == 2
    kept = (out / "checkpoint.pt").read_bytes()
    proc = subprocess.run([sys.executable, "-m", "aniformer", "train", "--out", str(out), "--resume", "--steps",
                           str(STEPS), *map(str, args)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "written by a run of 2 process(es), this one has 1" in proc.stderr \
        and "torchrun --nproc_per_node 2" in proc.stderr, proc.stderr[-3000:]
    proc = torchrun("train", "--out", out, "--steps", STEPS, *args)
    assert proc.returncode != 0 and f"{out} holds a run (checkpoint.pt, log.csv)" in proc.stderr, proc.stderr[-3000:]
    assert (out / "checkpoint.pt").read_bytes() == kept

    resumed = trained(out, *args, "--steps", STEPS, "--resume", nproc=2)
    assert (resumed["step"], resumed["epoch"], resumed["world_size"]) == (STEPS, 2, 2)
    cols = ("step", "epoch", "loss", "rec", "edge", "motion")
    logs = [[[r[c] for c in cols] for r in read_log(d / "log.csv")] for d in (out, tmp_path / "straight")]
    assert logs[0] == logs[1]
    assert all(torch.equal(resumed["model"][k], straight["model"][k]) for k in straight["model"])


def _capture_worker(rank: int, port: int, fail_on: list, out: str) -> None:
    """One gloo process of :func:`test_a_failed_capture_on_one_process_leaves_every_process_eager`."""
    import json

    import torch.distributed as dist

    from aniformer import inference, train
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        def capture(model, driving, target, precision):
            if rank in fail_on:
                raise RuntimeError(f"operation not permitted when stream is capturing (rank {rank})")
            return inference.PolicyForward(model, precision)

        inference.graphed_for_training = capture
        cfg = TrainConfig(vertices=200, feat_channels=8, encoder_channels=(8, 8, 8, 8))
        model = train.build_model(cfg)
        x = torch.zeros(1, 3, 3, 20), torch.zeros(1, 3, 20)
        net = train._graphed_forward(model, *x, cfg, 2, torch.device("cpu"), rank == 0)
        with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
            json.dump({"ddp": type(net).__name__, "inner": type(net.module).__name__}, f)
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("fail_on", [[], [1]], ids=["none", "rank1"])
@pytest.mark.slow
def test_a_failed_capture_on_one_process_leaves_every_process_eager(tmp_path, capfd, fail_on):
    """--cuda-graph on several processes: DDP wraps the graphed module where every process captured; where any
    failed, every process wraps the eager model (their DDP buckets and all-reduces must match) and rank 0 alone
    says why, in one line. Two gloo processes, the capture replaced by a stand-in that fails where asked."""
    import json
    import socket

    import torch.multiprocessing as mp
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_capture_worker, args=(port, fail_on, str(tmp_path)), nprocs=2)
    got = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    inner = "AniFormer" if fail_on else "PolicyForward"
    assert got == [{"ddp": "DistributedDataParallel", "inner": inner}] * 2
    lines = [ln for ln in capfd.readouterr().err.splitlines() if ln.startswith("cuda_graph:")]
    assert lines == ([] if not fail_on else
                     ["cuda_graph: training eagerly, the CUDA-graph capture failed: the capture failed on another "
                      "process"])


@pytest.mark.gpu
@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two CUDA devices")
def test_two_gpus_train_bf16_with_the_fused_kernels_from_cuda_graphs(tmp_path):
    """NCCL, bf16, the fused kernels (``--backend auto``): the two-process run with --cuda-graph captures (no
    fallback line) and follows the eager two-process run step by step within the precision policies' difference
    (as one process does, tests/test_cli.py), then resumes on two processes, graphed again."""
    args = [*TOY, "--backend", "auto", "--device", "cuda", "--bf16", "--batch-size", 2]
    logs = []
    for name, extra in (("eager", []), ("graph", ["--cuda-graph"])):
        proc = torchrun("train", "--out", tmp_path / name, "--steps", 5, *extra, *args)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "cuda_graph: training eagerly" not in proc.stderr, proc.stderr[-3000:]
        logs.append([r["loss"] for r in read_log(tmp_path / name / "log.csv")])
    assert len(logs[0]) == len(logs[1]) == 5
    assert logs[1] == pytest.approx(logs[0], rel=5e-2)
    proc = torchrun("train", "--out", tmp_path / "graph", "--steps", 6, "--resume", "--cuda-graph", *args)
    assert proc.returncode == 0 and "cuda_graph: training eagerly" not in proc.stderr, proc.stderr[-3000:]
    assert load_checkpoint(str(tmp_path / "graph" / "checkpoint.pt"))["step"] == 6


def test_the_scaling_report_of_bench_ddp_scaling():
    """bench/ddp_scaling.py's arithmetic on made-up records: efficiency = step on 1 GPU / step on N (the same batch
    per GPU), the all-reduce's share of the N-GPU step, the exposed part from the no_sync step, the largest peak
    over the processes; a case that failed on a process gets no row; a graphed case that fell back says so."""
    from bench.ddp_scaling import summarise, table
    one = [{"V": 6890, "B": 2, "mode": "eager", "step_ms": 40.0, "peak_mib": 1000.0},
           {"V": 6890, "B": 2, "mode": "graph", "step_ms": 36.0, "peak_mib": 1100.0, "graphed": True},
           {"V": 27554, "B": 2, "mode": "eager", "step_ms": 150.0, "peak_mib": 4000.0}]
    rank = lambda r, mode, step, nosync, peak, **kw: {"V": 6890, "B": 2, "mode": mode, "rank": r, "step_ms": step,
                                                      "no_sync_ms": nosync, "allreduce_ms": 2.0, "grad_mib": 45.8,
                                                      "peak_mib": peak, **kw}
    many = [rank(0, "eager", 42.0, 41.0, 1050.0), rank(1, "eager", 44.0, 41.5, 1060.0),
            rank(0, "graph", 40.0, 36.0, 1150.0, graphed=False), rank(1, "graph", 40.0, 36.0, 1150.0, graphed=True),
            {"V": 27554, "B": 2, "mode": "eager", "rank": 0, "error": "OutOfMemoryError: ..."}]
    rows = summarise(one, many, 2)
    assert [(r["V"], r["mode"]) for r in rows] == [(6890, "eager"), (6890, "graph")]
    eager, graph = rows
    assert eager["efficiency"] == pytest.approx(40 / 44) and eager["exposed"] == pytest.approx(1 - 41.5 / 44)
    assert eager["allreduce_share"] == pytest.approx(2 / 44) and eager["peak_mib_n"] == 1060.0
    assert not graph["graphed"]
    text = table(rows, 2, "H100")
    assert "| 6,890 | 2 | eager | 40.00 | 44.00 | 90.9 % | 2.00 (4.5 %) | 5.7 % | 1,000 / 1,060 |" in text
    assert "graph (fell back to eager)" in text
