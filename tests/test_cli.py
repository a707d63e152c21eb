"""The ``aniformer`` command at toy sizes: train (log, curve, atomic checkpoint), exact resume, eval JSON, animate
files, the demo's pipeline (``--quick``), torchrun, and error messages that name the file."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import trimesh

from aniformer import cli
from aniformer.animate import animate, load_mesh, windows, write_mesh, write_meshes
from aniformer.data import PairDataset, SyntheticBodies
from aniformer.evaluate import EVAL_SEED, SPLITS, split_members
from aniformer.metrics import pmd
from aniformer.train import LOG_COLUMNS, TrainConfig, load_checkpoint, load_model, lr_at, predict, read_log

# 200 vertices, 6-frame motions, width 8: 3 steps per epoch, so a 4-step run crosses an epoch boundary.
TINY = ["--vertices", "200", "--sequence-frames", "6", "--feat-channels", "8", "--encoder-channels", "8", "8", "8",
        "8", "--pairs-per-epoch", "6", "--batch-size", "2", "--pool", "max", "--no-progress", "--log-every", "1",
        "--device", "cpu"]
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module", autouse=True)
def reference_ops():
    """The CLI is under test here, not the kernels: run the reference ops (conftest's TRITON_INTERPRET=1 would
    otherwise let ``auto`` pick the Triton kernels, interpreted on the CPU, which is slow)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ANIFORMER_KERNELS_BACKEND", "reference")
        yield


def _is_png(path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == PNG


@pytest.fixture(scope="module")
def run(tmp_path_factory, reference_ops):
    out = tmp_path_factory.mktemp("run")
    assert cli.main(["train", "--out", str(out), "--steps", "4", *TINY]) == 0
    return out


def test_train_writes_log_curve_and_checkpoint(run):
    rows = read_log(run / "log.csv")
    with open(run / "log.csv") as f:
        assert f.readline().strip().split(",") == list(LOG_COLUMNS)
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert [int(r["epoch"]) for r in rows] == [0, 0, 0, 1]
    assert all(np.isfinite(r[k]) and r[k] >= 0 for r in rows for k in ("loss", "rec", "edge", "motion", "time"))
    assert all(r["lr"] == 5e-5 for r in rows)
    assert _is_png(run / "loss.png")
    ckpt = load_checkpoint(str(run / "checkpoint.pt"))
    assert (ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]) == (4, 1, 1)
    assert ckpt["config"]["vertices"] == 200 and ckpt["config"]["pool"] == "max"
    assert {"model", "optimizer", "torch_rng"} <= set(ckpt)
    assert not [p for p in os.listdir(run) if ".tmp" in p], "atomic writes must not leave temporary files"


def test_resume_continues_exactly_where_it_stopped(run, tmp_path):
    assert cli.main(["train", "--out", str(tmp_path), "--steps", "2", *TINY]) == 0
    assert load_checkpoint(str(tmp_path / "checkpoint.pt"))["step"] == 2
    assert cli.main(["train", "--out", str(tmp_path), "--steps", "4", "--resume", *TINY]) == 0
    cols = ("step", "epoch", "loss", "rec", "edge", "motion")
    resumed = [[r[c] for c in cols] for r in read_log(tmp_path / "log.csv")]
    straight = [[r[c] for c in cols] for r in read_log(run / "log.csv")]
    assert resumed == straight
    a = load_checkpoint(str(run / "checkpoint.pt"))["model"]
    b = load_checkpoint(str(tmp_path / "checkpoint.pt"))["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_cosine_lr_schedule(tmp_path):
    """lr * (1 + cos(pi s / total)) / 2 before optimizer step s (0-based): the log's lr column (the rate of the
    step just taken) falls from the base rate towards 0; constant is the paper's default; a bad name fails."""
    cfg = TrainConfig(lr=1e-3, lr_schedule="cosine")
    assert lr_at(cfg, 0, 4) == 1e-3 and lr_at(cfg, 2, 4) == pytest.approx(5e-4) and lr_at(cfg, 4, 4) == 0.0
    assert lr_at(TrainConfig(lr=1e-3), 3, 4) == 1e-3
    with pytest.raises(ValueError, match="lr_schedule"):
        lr_at(TrainConfig(lr_schedule="linear"), 0, 4)
    assert cli.main(["train", "--out", str(tmp_path), "--steps", "4", "--lr", "1e-3", "--lr-schedule", "cosine",
                     *TINY]) == 0
    lrs = [r["lr"] for r in read_log(tmp_path / "log.csv")]
    assert lrs == pytest.approx([1e-3 * (1 + np.cos(np.pi * s / 4)) / 2 for s in range(4)])
    assert load_checkpoint(str(tmp_path / "checkpoint.pt"))["config"]["lr_schedule"] == "cosine"


def test_edge_weight_sets_the_edge_term_of_the_trained_loss(tmp_path):
    """--edge-weight w trains on rec + w edge + 5e-4 motion: each log row's loss is that sum of its terms; the
    checkpoint records w, and a negative weight is refused."""
    assert cli.main(["train", "--out", str(tmp_path), "--steps", "2", "--edge-weight", "0.5", *TINY]) == 0
    for r in read_log(tmp_path / "log.csv"):
        assert r["loss"] == pytest.approx(r["rec"] + 0.5 * r["edge"] + 5e-4 * r["motion"], rel=1e-5)
    assert load_checkpoint(str(tmp_path / "checkpoint.pt"))["config"]["edge_weight"] == 0.5
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["train", "--edge-weight", "-1"])


def test_eval_writes_json_report(run, tmp_path):
    out = tmp_path / "eval.json"
    assert cli.main(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(out), "--pairs", "5",
                     "--batch-size", "2", "--device", "cpu"]) == 0
    report = json.loads(out.read_text())
    assert report["step"] == 4 and set(report["splits"]) == set(SPLITS)
    # The baseline, recomputed pair by pair from the same pairs: checks the averaging over uneven batches.
    bodies = SyntheticBodies(n_vertices=200, n_frames=6)
    for i, split in enumerate(SPLITS):
        r = report["splits"][split]
        assert r["pairs"] == 5 and r["meshes"] == 15
        ids, motions = split_members(bodies, split)
        ds = PairDataset(bodies, list(ids), list(motions), frames=3, pairs_per_epoch=5, seed=EVAL_SEED + i)
        base = np.mean([pmd(s["target"][None].expand_as(s["gt"]), s["gt"]).mean().item() for s in ds])
        assert r["baseline_pmd"] == pytest.approx(base, rel=1e-9)
        assert r["pmd_x1e-4"] == pytest.approx(r["pmd"] / 1e-4) and np.isfinite(r["pmd"]) and r["pmd"] > 0


def test_windows_cover_every_frame_once_in_full_windows():
    for n in range(1, 9):
        for w in range(1, 5):
            kept = []
            for start, stop, keep in windows(n, w):
                assert stop - start == min(w, n) and start <= keep < stop
                kept += range(keep, stop)
            assert kept == list(range(n)), (n, w)


def test_animate_writes_meshes_and_preview(run, tmp_path):
    bodies = SyntheticBodies(n_vertices=200, n_frames=6)
    driving = bodies.sequence(bodies.test_identities[1], bodies.unseen_motions[0])[:5]   # 5 frames, window 3
    write_meshes(str(tmp_path / "driving"), driving, bodies.faces, "obj")
    target = bodies.rest(bodies.test_identities[0])
    write_mesh(str(tmp_path / "target.ply"), target, bodies.faces)
    out = tmp_path / "anim"
    assert cli.main(["animate", "--target", str(tmp_path / "target.ply"), "--driving", str(tmp_path / "driving"),
                     "--checkpoint", str(run / "checkpoint.pt"), "--out", str(out), "--format", "ply",
                     "--device", "cpu"]) == 0
    files = sorted(p for p in os.listdir(out) if p.endswith(".ply"))
    assert files == [f"frame_{i:04d}.ply" for i in range(5)]
    assert _is_png(out / "preview.png")
    # Frames 0-2 come from the first window, 3-4 from the window of the last three frames.
    model, cfg, _ = load_model(str(run / "checkpoint.pt"))
    assert cfg.origin is not None and 0.5 < cfg.origin[1] < 1.5          # the bodies stand on y = 0
    d = torch.stack([torch.from_numpy(load_mesh(str(tmp_path / "driving" / f"frame_{i:04d}.obj"))[0])
                     for i in range(5)]).transpose(1, 2)
    t = torch.from_numpy(load_mesh(str(tmp_path / "target.ply"))[0]).T[None]
    with torch.no_grad():
        want = torch.cat([predict(model, d[None, 0:3], t, cfg.origin)[0],
                          predict(model, d[None, 2:5], t, cfg.origin)[0, 1:]]).transpose(1, 2)
    got = np.stack([load_mesh(str(out / f))[0] for f in files])
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5)
    np.testing.assert_allclose(animate(model, d.transpose(1, 2).numpy(), t[0].T.numpy(), window=3,
                                       origin=cfg.origin), want.numpy(), atol=1e-6)


def test_demo_quick_runs_the_whole_pipeline(tmp_path):
    from aniformer.demo import run_demo
    res = run_demo(str(tmp_path), quick=True, device="cpu")
    assert _is_png(res["preview"]) and _is_png(res["curve"])
    assert len(res["animation"]) == 8 and all(os.path.isfile(p) for p in res["animation"])
    report = json.loads(open(res["eval"]).read())
    assert set(report["splits"]) == set(SPLITS)
    assert np.isfinite(res["animation_pmd_x1e-4"]) and res["animation_baseline_pmd_x1e-4"] > 0
    # The animated clip is the median of one scored clip per unseen motion, and the files say what was scored.
    clips, clip = report["clips"], report["animated_clip"]
    bodies = SyntheticBodies(n_vertices=200, n_frames=8)
    assert sorted(c["motion"] for c in clips) == sorted(bodies.unseen_motions)
    assert all(c["target"] in bodies.test_identities and c["driver"] in bodies.test_identities
               and c["target"] != c["driver"] for c in clips)
    ranked = sorted(c["pmd_x1e-4"] for c in clips)
    assert clip in clips and clip["pmd_x1e-4"] == ranked[len(clips) // 2]
    assert res["animation_pmd_x1e-4"] == pytest.approx(clip["pmd_x1e-4"], rel=1e-4)
    assert res["animation_baseline_pmd_x1e-4"] == pytest.approx(clip["baseline_pmd_x1e-4"], rel=1e-6)


def test_median_clip_is_the_middle_one_or_the_worse_of_two():
    from aniformer.demo import median_clip
    clips = [{"pmd_x1e-4": v} for v in (5.0, 1.0, 9.0)]
    assert median_clip(clips)["pmd_x1e-4"] == 5.0
    assert median_clip(clips + [{"pmd_x1e-4": 7.0}])["pmd_x1e-4"] == 7.0


def test_demo_gpu_schedule_is_the_paper_model_with_the_fused_kernels(tmp_path):
    """The GPU demo schedule builds: the full 6,890-vertex template and the paper's widths, bf16 with backend auto,
    3,000 steps; its model runs forward and backward (here on the CPU, at a few vertices; on an H200 the schedule
    trains in about 6 minutes)."""
    from aniformer.demo import demo_config
    from aniformer.train import build_model
    cfg, pairs, name = demo_config(str(tmp_path), torch.device("cuda"))
    assert name == "gpu" and cfg.device == "cuda" and pairs == 256
    assert (cfg.vertices, cfg.feat_channels, tuple(cfg.encoder_channels)) == (6890, 1024, (1024, 512, 512, 256))
    assert cfg.bf16 and cfg.backend == "auto" and cfg.steps == 3000 and cfg.frames == 3
    model = build_model(cfg)
    d, t = torch.randn(1, cfg.frames, 3, 24), torch.randn(1, 3, 24)
    with torch.no_grad():   # gamma starts at 0: give the attention a say in the gradient check below
        for m in model.modules():
            if hasattr(m, "gamma"):
                m.gamma.fill_(0.1)
    out = model(d, t)
    assert out.shape == (1, cfg.frames, 3, 24) and torch.isfinite(out).all()
    out.square().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)


def one_line_error(capsys, argv, status=1) -> str:
    """``aniformer argv`` fails with ``status`` and one line on stderr, ``aniformer <command>: error: ...``, and no
    traceback; returns the line."""
    if status == 2:
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        assert exit_info.value.code == 2
    else:
        assert cli.main(argv) == status
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and ": error: " in lines[0] and "Traceback" not in err, err
    return lines[0]


def test_errors_name_the_file(tmp_path, capsys):
    missing = str(tmp_path / "nope.pt")
    assert "nope.pt' does not exist" in one_line_error(capsys, ["eval", "--checkpoint", missing])
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        cli.main(["eval", "--checkpoint", missing, "--debug"])
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="bad.obj"):
        load_mesh(str(bad))
    not_ckpt = tmp_path / "weights.pt"
    torch.save({"weights": torch.zeros(1)}, not_ckpt)
    with pytest.raises(ValueError, match="weights.pt"):
        load_checkpoint(str(not_ckpt))
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    line = one_line_error(capsys, ["eval", "--checkpoint", str(text)])
    assert "notes.pt" in line and "not a torch.save file" in line


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_a_checkpoint_holding_code_is_refused(tmp_path, capsys):
    """weights_only=True: a pickle that would run code is refused with one line naming the file."""
    path = tmp_path / "evil.pt"
    torch.save({"model": _Evil(), "config": {}, "step": 0}, path)
    line = one_line_error(capsys, ["eval", "--checkpoint", str(path)])
    assert "evil.pt" in line and "weights_only=True" in line


BAD_ARGUMENTS = [
    (["train", "--steps", "0"], "--steps: must be at least 1, got 0"),
    (["train", "--steps", "-5"], "--steps: must be at least 1, got -5"),
    (["train", "--epochs", "0"], "--epochs: must be at least 1"),
    (["train", "--batch-size", "-1"], "--batch-size: must be at least 1"),
    (["train", "--batch-size", "0"], "--batch-size: must be at least 1"),
    (["train", "--save-every", "0"], "--save-every: must be at least 1"),
    (["train", "--log-every", "0"], "--log-every: must be at least 1"),
    (["train", "--pairs-per-epoch", "0"], "--pairs-per-epoch: must be at least 1"),
    (["train", "--frames", "0"], "--frames: must be at least 1"),
    (["train", "--vertices", "0"], "--vertices: must be at least 1"),
    (["train", "--encoder-channels", "8", "0", "8", "8"], "--encoder-channels: must be at least 1"),
    (["train", "--workers", "-1"], "--workers: must be at least 0"),
    (["train", "--lr", "0"], "--lr: must be a positive finite number"),
    (["train", "--lr=-1e-3"], "--lr: must be a positive finite number"),
    (["train", "--lr", "nan"], "--lr: must be a positive finite number"),
    (["train", "--lr", "fast"], "--lr: expected a number"),
    (["train", "--steps", "2.5"], "--steps: expected an integer"),
    (["train", "--device", "gpu7"], "--device: expected auto or a torch device"),
    (["train", "--backend", "fused"], "--backend: invalid choice"),
    (["eval", "--checkpoint", "x.pt", "--pairs", "0"], "--pairs: must be at least 1"),
    (["eval", "--checkpoint", "x.pt", "--batch-size", "0"], "--batch-size: must be at least 1"),
    (["animate", "--target", "t.obj", "--driving", "d", "--checkpoint", "c.pt", "--out", "o", "--rows", "0"],
     "--rows: must be at least 1"),
    (["demo", "--steps", "0"], "--steps: must be at least 1"),
]


@pytest.mark.parametrize("argv,message", BAD_ARGUMENTS, ids=[" ".join(a[0:1] + a[-2:]) for a, _ in BAD_ARGUMENTS])
def test_the_parser_refuses_bad_numbers(capsys, argv, message):
    """Counts below 1, rates that are not positive and finite, unknown devices and backends: one ``error:`` line
    naming the argument, exit status 2, before anything runs."""
    line = one_line_error(capsys, argv, status=2)
    assert line.startswith(f"aniformer {argv[0]}: error: argument ") and message in line, line


def test_the_command_fails_in_one_line_and_shows_a_traceback_with_debug(tmp_path):
    """The installed command in a subprocess: a bad argument exits 2 and a missing checkpoint exits 1, each with one
    line on stderr; --debug shows the traceback."""
    run = lambda *argv: subprocess.run([sys.executable, "-m", "aniformer", *argv], capture_output=True, text=True,
                                       timeout=120)
    proc = run("train", "--steps", "0", "--out", str(tmp_path / "run"))
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "aniformer train: error: argument --steps: must be at least 1, got 0 (see aniformer train --help)"]
    assert not (tmp_path / "run").exists()
    missing = str(tmp_path / "none.pt")
    proc = run("eval", "--checkpoint", missing)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
        f"aniformer eval: error: checkpoint {missing!r} does not exist"]
    proc = run("--debug", "eval", "--checkpoint", missing)
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "FileNotFoundError" in proc.stderr


def test_animate_names_both_files_when_the_meshes_do_not_fit(run, tmp_path, capsys):
    """A target with another vertex count than the driving frames, for a model that pairs vertices by index
    (pool=None): one line naming the target and the driving file."""
    args = [a for a in TINY if a not in ("--pool", "max")]
    assert cli.main(["train", "--out", str(tmp_path / "run"), "--steps", "1", *args]) == 0
    bodies = SyntheticBodies(n_vertices=200, n_frames=6)
    write_meshes(str(tmp_path / "driving"), bodies.sequence(0, 0)[:3], bodies.faces, "obj")
    box = trimesh.creation.box()
    write_mesh(str(tmp_path / "box.obj"), box.vertices, box.faces)
    line = one_line_error(capsys, ["animate", "--target", str(tmp_path / "box.obj"), "--driving",
                                   str(tmp_path / "driving"), "--checkpoint", str(tmp_path / "run" / "checkpoint.pt"),
                                   "--out", str(tmp_path / "anim"), "--device", "cpu"])
    assert "box.obj" in line and "frame_0000.obj" in line and "8 vertices" in line and "200" in line


def test_torchrun_two_processes(tmp_path):
    """DistributedDataParallel over two CPU processes (gloo): rank 0 logs and checkpoints, the others do not."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "aniformer",
           "train", "--out", str(tmp_path), "--steps", "2", *TINY, "--pairs-per-epoch", "8"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = load_checkpoint(str(tmp_path / "checkpoint.pt"))
    assert ckpt["step"] == 2 and [int(r["step"]) for r in read_log(tmp_path / "log.csv")] == [1, 2]
    assert proc.stdout.count("trained to step 2") == 1
    assert "x2" in proc.stdout


def test_bf16_autocast_and_the_paper_architecture_train(tmp_path):
    """pool=None (the default, paper architecture) keeps one vertex order; --bf16 autocasts the forward."""
    args = [a for a in TINY if a not in ("--pool", "max")]
    assert cli.main(["train", "--out", str(tmp_path), "--steps", "2", "--bf16", *args]) == 0
    ckpt = load_checkpoint(str(tmp_path / "checkpoint.pt"))
    assert ckpt["config"]["pool"] is None and ckpt["config"]["bf16"]
    assert all(np.isfinite(r["loss"]) for r in read_log(tmp_path / "log.csv"))
    with pytest.raises(ValueError, match="pool='max'"):
        cli.main(["--debug", "train", "--out", str(tmp_path / "x"), "--steps", "1", "--shuffle", "yes", *args])


def test_fp64_training_runs_in_float64_and_loads_for_eval(tmp_path):
    """--fp64 trains the model in float64 (its checkpoint's weights are float64) and the checkpoint evaluates like
    any other (load_model casts it to float32); combined with --bf16 it is a clear error."""
    args = [a for a in TINY if a not in ("--pool", "max")]
    assert cli.main(["train", "--out", str(tmp_path), "--steps", "2", "--fp64", *args]) == 0
    ckpt = load_checkpoint(str(tmp_path / "checkpoint.pt"))
    assert ckpt["config"]["fp64"] and all(v.dtype == torch.float64 for v in ckpt["model"].values()
                                          if v.is_floating_point())
    assert all(np.isfinite(r["loss"]) for r in read_log(tmp_path / "log.csv"))
    model, _, _ = load_model(str(tmp_path / "checkpoint.pt"))
    assert next(model.parameters()).dtype == torch.float32
    with pytest.raises(ValueError, match="fp64"):
        cli.main(["train", "--out", str(tmp_path / "x"), "--steps", "1", "--fp64", "--bf16", *args, "--debug"])


@pytest.fixture
def deterministic_twice(tmp_path):
    """``run(steps, args)``: two ``--deterministic`` trainings of ``steps`` steps with ``args``, their checkpoints.
    The flag sets CUBLAS_WORKSPACE_CONFIG for the process (cuBLAS reads it once, so it stays); the other tests get
    theirs back."""
    old = os.environ.get("CUBLAS_WORKSPACE_CONFIG")

    def run(steps, args):
        for name in ("a", "b"):
            assert cli.main(["train", "--out", str(tmp_path / name), "--steps", str(steps), "--deterministic",
                             *args]) == 0
        return [load_checkpoint(str(tmp_path / name / "checkpoint.pt")) for name in ("a", "b")]

    yield run
    if old is None:
        os.environ.pop("CUBLAS_WORKSPACE_CONFIG", None)
    else:
        os.environ["CUBLAS_WORKSPACE_CONFIG"] = old


def _same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_deterministic_training_is_recorded_and_restores_torch_settings(deterministic_twice):
    """--deterministic trains with torch's deterministic algorithms on (every op of the CPU training path has one,
    or this raises) and records itself in the checkpoint's config; afterwards torch's settings are what they were.
    Two such runs of one seed end with the same weights, bit for bit."""
    from aniformer.train import deterministic_algorithms
    before = torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.benchmark
    ckpts = deterministic_twice(2, TINY)
    assert [c["config"]["deterministic"] for c in ckpts] == [True, True]
    assert (torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.benchmark) == before
    assert _same_weights(ckpts[0]["model"], ckpts[1]["model"])
    torch.backends.cudnn.benchmark = True
    try:
        with deterministic_algorithms(True):
            assert torch.are_deterministic_algorithms_enabled() and not torch.backends.cudnn.benchmark
            assert os.environ["CUBLAS_WORKSPACE_CONFIG"]
        assert torch.backends.cudnn.benchmark and not torch.are_deterministic_algorithms_enabled()
        with deterministic_algorithms(False):
            assert not torch.are_deterministic_algorithms_enabled() and torch.backends.cudnn.benchmark
    finally:
        torch.backends.cudnn.benchmark = before[1]


@pytest.mark.gpu
@pytest.mark.parametrize("path", ["fp32-reference", "bf16-fused"])
def test_gpu_deterministic_training_repeats_bit_for_bit(deterministic_twice, monkeypatch, path):
    """On CUDA two --deterministic runs of one seed end with identical weights: the reference ops in float32, and
    bf16 with the fused kernels (``auto``). Without the flag two float32 runs on an H100 part by step 50."""
    args = [a if a != "cpu" else "cuda" for a in TINY]
    if path == "bf16-fused":
        monkeypatch.delenv("ANIFORMER_KERNELS_BACKEND")
        args += ["--bf16", "--backend", "auto"]
    ckpts = deterministic_twice(5, args)
    assert _same_weights(ckpts[0]["model"], ckpts[1]["model"]), path


def test_cuda_graph_training_refuses_what_it_cannot_do(tmp_path):
    """--cuda-graph needs CUDA and is not combined with encoder checkpointing: each is a clear error before any data
    is made (several processes are fine: tests/test_ddp.py)."""
    from aniformer.train import _check_cuda_graph
    with pytest.raises(ValueError, match="needs a CUDA device"):
        cli.main(["--debug", "train", "--out", str(tmp_path), "--steps", "1", "--cuda-graph", *TINY])
    cfg = TrainConfig(cuda_graph=True)
    _check_cuda_graph(cfg, torch.device("cuda"), world=2)
    cfg.checkpoint_encoders = True
    with pytest.raises(ValueError, match="checkpoint_encoders"):
        _check_cuda_graph(cfg, torch.device("cuda"), world=1)
    _check_cuda_graph(TrainConfig(), torch.device("cpu"), world=1)   # off: nothing to check


@pytest.mark.gpu
@pytest.mark.parametrize("bf16", [False, True])
def test_cuda_graph_training_follows_the_eager_run(tmp_path, bf16):
    """The same seed and schedule with and without --cuda-graph: the replayed forward and backward train the same
    model (losses step by step within the precision policies' difference), and the checkpoint resumes eagerly."""
    args = [a if a != "cpu" else "cuda" for a in TINY] + (["--bf16"] if bf16 else [])
    logs = []
    for name, extra in (("eager", []), ("graph", ["--cuda-graph"])):
        out = tmp_path / name
        assert cli.main(["train", "--out", str(out), "--steps", "5", *extra, *args]) == 0
        logs.append([r["loss"] for r in read_log(out / "log.csv")])
    assert len(logs[0]) == len(logs[1]) == 5
    np.testing.assert_allclose(logs[1], logs[0], rtol=5e-2 if bf16 else 1e-2)
    assert cli.main(["train", "--out", str(tmp_path / "graph"), "--steps", "6", "--resume",
                     str(tmp_path / "graph" / "checkpoint.pt"), *args]) == 0


def aniformer(*argv, timeout=240) -> subprocess.CompletedProcess:
    """``python -m aniformer argv`` in a subprocess, on the reference ops, one thread."""
    env = dict(os.environ, ANIFORMER_KERNELS_BACKEND="reference", OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "aniformer", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def error_line(proc: subprocess.CompletedProcess, status=1) -> str:
    """The one stderr line of a failed command (no traceback, no other output)."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == status and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return lines[0]


def test_a_run_directory_is_owned(tmp_path):
    """A second ``train`` into a folder holding a run is refused (the run's files untouched) unless --resume or
    --overwrite; --resume refuses flags that contradict the checkpoint, naming each; --overwrite replaces the run
    and says what it deleted."""
    out = tmp_path / "run"
    assert cli.main(["train", "--out", str(out), "--steps", "2", *TINY]) == 0
    (out / "eval.json").write_text("{}")
    kept = {n: (out / n).read_bytes() for n in ("checkpoint.pt", "log.csv", "loss.png")}

    line = error_line(aniformer("train", "--out", out, "--steps", "2", "--seed", "1", *TINY))
    assert f"{out} holds a run (checkpoint.pt, log.csv)" in line and "--resume" in line and "--overwrite" in line
    line = error_line(aniformer("train", "--out", out, "--steps", "3", "--resume", "--lr", "1e-3", "--seed", "1",
                                *TINY))
    assert "--lr 0.001 contradicts the checkpoint's lr=5e-05" in line, line
    assert "--seed 1 contradicts the checkpoint's seed=0" in line and "--pool" not in line   # --pool max agrees
    assert {n: (out / n).read_bytes() for n in kept} == kept

    proc = aniformer("train", "--out", out, "--steps", "1", "--seed", "1", "--overwrite", *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"--overwrite: deleted the previous run's checkpoint.pt, log.csv, loss.png, eval.json in {out}" \
        in proc.stderr
    ckpt = load_checkpoint(str(out / "checkpoint.pt"))
    assert ckpt["step"] == 1 and ckpt["config"]["seed"] == 1 and not (out / "eval.json").exists()
    assert [int(r["step"]) for r in read_log(out / "log.csv")] == [1]
    line = error_line(aniformer("train", "--out", out, "--resume", "--overwrite", *TINY))
    assert "--overwrite would delete" in line


def test_a_second_run_into_a_busy_folder_is_refused(tmp_path):
    """While a run writes into a folder, a second one (even with --overwrite) is refused, naming the first's
    process; the first's lock dies with it (SIGKILL), and the run then resumes."""
    out = tmp_path / "run"
    env = dict(os.environ, ANIFORMER_KERNELS_BACKEND="reference", OMP_NUM_THREADS="1")
    first = subprocess.Popen([sys.executable, "-m", "aniformer", "train", "--out", str(out), "--epochs", "10000",
                              *TINY], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not (out / "checkpoint.pt").exists():
            assert first.poll() is None and time.time() < deadline, first.stderr.read() if first.poll() else ""
            time.sleep(0.2)
        line = error_line(aniformer("train", "--out", out, "--overwrite", "--steps", "1", *TINY))
        assert f"{out} is in use by another run (process {first.pid} holds" in line, line
        assert first.poll() is None
    finally:
        first.kill()
        first.wait()
    step = load_checkpoint(str(out / "checkpoint.pt"))["step"]
    proc = aniformer("train", "--out", out, "--resume", "--steps", step + 1, *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert load_checkpoint(str(out / "checkpoint.pt"))["step"] == step + 1


def _flip_tensor_bytes(path, tensor: torch.Tensor, n=64) -> None:
    """Flip ``n`` bytes in the middle of ``tensor``'s data inside the checkpoint file (torch.save stores tensor
    data uncompressed, so its bytes appear in the file as they are)."""
    blob = bytearray(path.read_bytes())
    data = tensor.contiguous().numpy().tobytes()
    at = blob.find(data)
    assert at >= 0 and blob.find(data, at + 1) < 0
    mid = at + len(data) // 2
    blob[mid:mid + n] = bytes(b ^ 0xFF for b in blob[mid:mid + n])
    path.write_bytes(bytes(blob))


def test_a_damaged_checkpoint_is_refused(tmp_path):
    """64 flipped bytes inside a weight tensor: the checksum stored with the checkpoint no longer matches, and
    eval and --resume refuse the file in one line naming it."""
    out = tmp_path / "run"
    assert cli.main(["train", "--out", str(out), "--steps", "2", *TINY]) == 0
    ckpt_path = out / "checkpoint.pt"
    ckpt = load_checkpoint(str(ckpt_path))
    assert ckpt["format"] == 2 and len(torch.load(ckpt_path, weights_only=True)["checksum"]) == 64
    biggest = max(ckpt["model"].values(), key=lambda t: t.numel())
    _flip_tensor_bytes(ckpt_path, biggest)
    damaged = f"{str(ckpt_path)!r} is damaged: its content does not match the checksum stored with it"
    assert damaged in error_line(aniformer("eval", "--checkpoint", ckpt_path, "--pairs", 2, "--device", "cpu"))
    assert damaged in error_line(aniformer("train", "--out", out, "--resume", "--steps", 3, *TINY))


@pytest.mark.slow
def test_a_diverging_run_stops_and_keeps_its_last_good_checkpoint(tmp_path):
    """A learning rate of 1e30 overflows the weights after the first step. At a log step the non-finite loss stops
    the run; between log steps the weights are checked before each save. Either way: one line saying so, and the
    checkpoint on disk is the finite one of step 1."""
    for name, extra, what in (("loss", [], "non-finite loss"),
                              ("weights", ["--log-every", "100"], "weight tensors are non-finite")):
        out = tmp_path / name
        args = [*TINY, *extra, "--steps", "8", "--lr", "1e30", "--save-every", "1"]
        line = error_line(aniformer("train", "--out", out, *args))
        assert line.startswith("aniformer train: error: training diverged at step 2: ") and what in line, line
        assert f"the last good checkpoint, {out / 'checkpoint.pt'} at step 1, is kept" in line
        ckpt = load_checkpoint(str(out / "checkpoint.pt"))
        assert ckpt["step"] == 1 and all(torch.isfinite(v).all() for v in ckpt["model"].values())
        assert not [p for p in os.listdir(out) if p.endswith(".tmp")]
    # Finite weights of 1e30 still predict NaN: eval says so instead of reporting a PMD.
    line = error_line(aniformer("eval", "--checkpoint", out / "checkpoint.pt", "--pairs", 2, "--device", "cpu"))
    assert "the model's predictions are not finite on seen_motions" in line and "no report written" in line
    assert not (out / "eval.json").exists()


def test_checkpoints_are_written_through_mkstemp_and_checked_finite(tmp_path):
    """A symlink planted where a temporary name derived from the process id would go is not followed; a save that
    fails part-way leaves the previous checkpoint and no temporary file; non-finite weights are never written."""
    from aniformer.errors import DivergedError
    from aniformer.train import save_checkpoint
    path = tmp_path / "checkpoint.pt"
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    os.symlink(victim, f"{path}.tmp{os.getpid()}")
    good = {"model": {"w": torch.ones(3)}, "config": {}, "step": 1}
    save_checkpoint(str(path), good)
    assert victim.read_text() == "keep me" and load_checkpoint(str(path))["step"] == 1
    with pytest.raises(Exception):
        save_checkpoint(str(path), dict(good, step=2, unpicklable=lambda: None))
    assert load_checkpoint(str(path))["step"] == 1
    with pytest.raises(DivergedError, match="1 of 2 weight tensors are non-finite \\(b\\)"):
        save_checkpoint(str(path), dict(good, step=3, model={"w": torch.ones(3), "b": torch.tensor([0.0, np.inf])}))
    assert load_checkpoint(str(path))["step"] == 1
    assert sorted(os.listdir(tmp_path)) == sorted(["checkpoint.pt", "victim.txt", f"checkpoint.pt.tmp{os.getpid()}"])


def test_ctrl_c_writes_a_checkpoint_and_the_run_resumes(tmp_path):
    """SIGINT during training: the step in flight finishes, a checkpoint of it is written, the command exits with
    status 130 and no traceback; --resume then continues from that step, the log without a gap."""
    out = tmp_path / "run"
    env = dict(os.environ, ANIFORMER_KERNELS_BACKEND="reference", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "aniformer", "train", "--out", str(out), "--epochs", "10000",
                             "--save-every", "100000", *TINY], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while len(read_log(out / "log.csv")) < 5:   # past the first epoch's checkpoint (step 3)
            assert proc.poll() is None and time.time() < deadline
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr[-3000:]
    step = load_checkpoint(str(out / "checkpoint.pt"))["step"]
    assert f"interrupted at step {step} " in stderr and step >= 5
    assert [int(r["step"]) for r in read_log(out / "log.csv")] == list(range(1, step + 1))
    assert cli.main(["train", "--out", str(out), "--resume", "--steps", str(step + 2), *TINY]) == 0
    assert [int(r["step"]) for r in read_log(out / "log.csv")] == list(range(1, step + 3))


def test_a_partial_last_log_row_does_not_block_resume(run, tmp_path):
    """A run killed while writing a log row leaves it cut short: --resume drops it and continues, and the log ends
    as the straight run's; a bad row before the last is an error naming the file and line."""
    out = tmp_path / "run"
    assert cli.main(["train", "--out", str(out), "--steps", "2", *TINY]) == 0
    with open(out / "log.csv", "a") as f:
        f.write("3,1,0.19")
    assert [int(r["step"]) for r in read_log(out / "log.csv")] == [1, 2]
    proc = aniformer("train", "--out", out, "--resume", "--steps", 4, *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    resumed, straight = read_log(out / "log.csv"), read_log(run / "log.csv")
    assert [(r["step"], r["epoch"]) for r in resumed] == [(r["step"], r["epoch"]) for r in straight]
    # one thread in the subprocess: float sums in another order than this process's
    assert [r["loss"] for r in resumed] == pytest.approx([r["loss"] for r in straight], rel=1e-5)
    with open(out / "log.csv", "a") as f:
        f.write("5,1,x,0,0,0,0,0\n6,1,0,0,0,0,0,0\n")
    with pytest.raises(ValueError, match="log.csv: line 6 is not a row of 8 numbers"):
        read_log(out / "log.csv")


def test_animate_orders_frames_naturally_and_never_mixes_output_folders(run, tmp_path, capsys):
    """A driving folder of step1, step2, step10 runs in that order (not step1, step10, step2). A second animation
    into the same folder is refused, or with --overwrite replaces the first's files and says so; a folder holding
    other files is refused either way; a target with a NaN vertex is refused naming the file and the vertex."""
    bodies = SyntheticBodies(n_vertices=200, n_frames=6)
    seq = bodies.sequence(bodies.test_identities[1], bodies.unseen_motions[0])
    for t, name in enumerate(("step1", "step2", "step10")):
        write_mesh(str(tmp_path / "driving" / f"{name}.obj"), seq[t], bodies.faces)
    target = tmp_path / "target.obj"
    write_mesh(str(target), bodies.rest(bodies.test_identities[0]), bodies.faces)
    out = tmp_path / "anim"
    base = ["animate", "--target", str(target), "--checkpoint", str(run / "checkpoint.pt"), "--out", str(out),
            "--device", "cpu"]
    assert cli.main([*base, "--driving", str(tmp_path / "driving")]) == 0
    model, cfg, _ = load_model(str(run / "checkpoint.pt"))
    want = animate(model, seq[:3], load_mesh(str(target))[0], window=3, origin=cfg.origin)
    got = np.stack([load_mesh(str(out / f"frame_{i:04d}.obj"))[0] for i in range(3)])
    np.testing.assert_allclose(got, want, atol=1e-6)

    line = error_line(aniformer(*base, "--driving", tmp_path / "driving"))
    assert f"{out} holds an earlier animation (4 files)" in line and "--overwrite" in line
    two = [str(tmp_path / "driving" / f"step{i}.obj") for i in (1, 2)]
    assert cli.main([*base, "--overwrite", "--driving", *two]) == 0
    assert f"--overwrite: deleted the earlier animation's 4 files in {out}" in capsys.readouterr().err
    assert sorted(os.listdir(out)) == ["frame_0000.obj", "frame_0001.obj", "preview.png"]
    (out / "notes.txt").write_text("mine")
    line = one_line_error(capsys, [*base, "--overwrite", "--driving", *two])
    assert f"{out} holds files animate did not write (notes.txt)" in line
    assert sorted(os.listdir(out)) == ["frame_0000.obj", "frame_0001.obj", "notes.txt", "preview.png"]

    lines = target.read_text().splitlines()
    lines[7] = "v 0.1 nan 0.2"
    target.write_text("\n".join(lines) + "\n")
    line = error_line(aniformer(*base[:-4], "--out", tmp_path / "anim2", "--driving", *two, "--device", "cpu"))
    assert f"{target}: vertex 7 (0-based) has a non-finite coordinate (0.1" in line, line
    assert not (tmp_path / "anim2").exists()


def test_demo_refuses_a_used_folder(tmp_path, capsys):
    """A second demo into a folder holding one is refused before it trains; --overwrite replaces it."""
    (tmp_path / "eval.json").write_text("{}")
    (tmp_path / "train").mkdir()
    line = one_line_error(capsys, ["demo", "--quick", "--out", str(tmp_path), "--device", "cpu"])
    assert f"{tmp_path} holds an earlier demo (eval.json, train)" in line
    (tmp_path / "mine.txt").write_text("x")
    line = one_line_error(capsys, ["demo", "--quick", "--out", str(tmp_path), "--device", "cpu", "--overwrite"])
    assert "holds files the demo did not write (mine.txt)" in line
    (tmp_path / "mine.txt").unlink()
    assert cli.main(["demo", "--quick", "--out", str(tmp_path), "--device", "cpu", "--overwrite"]) == 0
    assert "--overwrite: deleted the earlier demo's eval.json, train" in capsys.readouterr().err
    assert set(json.loads((tmp_path / "eval.json").read_text())["splits"]) == set(SPLITS)


def test_training_checkpoints_load_with_weights_only(run):
    """The README's way to a trained model without the package's loader: ``torch.load(..., weights_only=True)``
    unpickles no code, and its config rebuilds the model that holds its weights."""
    from aniformer.train import build_model
    ckpt = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    model = build_model(TrainConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    reference, _, _ = load_model(str(run / "checkpoint.pt"))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), reference.state_dict().values()))
