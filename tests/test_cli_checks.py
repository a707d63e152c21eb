"""The ``aniformer`` command as a new user meets it: named training schedules, a warning before a paper-sized model
trains on a CPU, a killed run that leaves nothing behind, help text for every flag, and ``animate`` refusing meshes
that do not fit the checkpoint."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from aniformer import cli
from aniformer.animate import write_mesh, write_meshes
from aniformer.data import SyntheticBodies
from aniformer.demo import SCHEDULES
from aniformer.train import CHECKPOINT_NAME, LOG_NAME, TrainConfig

TINY = ["--vertices", "200", "--sequence-frames", "6", "--feat-channels", "8", "--encoder-channels", "8", "8", "8",
        "8", "--pairs-per-epoch", "6", "--batch-size", "2", "--no-progress", "--log-every", "1", "--device", "cpu"]


def _config(argv):
    args = cli.build_parser().parse_args(argv)
    return cli.config_from_args(args, cli.given_fields(argv))


def test_a_schedule_sets_the_run_and_flags_given_override_it():
    paper = _config(["train"])
    assert (paper.vertices, paper.feat_channels, paper.lr, paper.steps) == (6890, 1024, 5e-5, None)
    assert paper == _config(["train", "--schedule", "paper"])
    cpu = _config(["train", "--schedule", "cpu"])
    for name, value in SCHEDULES["cpu"][0].items():
        assert getattr(cpu, name) == value, name
    mixed = _config(["train", "--schedule", "cpu", "--steps", "50", "--vertices", "300"])
    assert (mixed.steps, mixed.vertices, mixed.feat_channels) == (50, 300, 64)
    assert _config(["train", "--schedule", "quick"]).steps == SCHEDULES["quick"][0]["steps"]


def test_a_paper_sized_model_on_a_cpu_is_warned_about_with_the_cpu_command(capsys):
    cli.warn_if_too_big_for_a_cpu(_config(["train", "--device", "cpu"]))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warning" in err[0] and "6890 vertices" in err[0], err
    assert "aniformer train --schedule cpu" in err[0]
    cli.warn_if_too_big_for_a_cpu(_config(["train", "--device", "cpu", "--schedule", "cpu"]))
    assert capsys.readouterr().err == ""


def test_every_option_has_help_and_no_none_default_is_shown():
    parser = cli.build_parser()
    for action in cli._all_actions(parser):
        if action.option_strings and action.dest != "help":
            assert action.help, f"{action.option_strings} has no help text"
    sub = next(a for a in parser._actions if a.choices and "train" in a.choices)
    for name, p in sub.choices.items():
        text = p.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text, name
        assert text.count("(default:") <= len(p._actions), name
    assert "--pool {none,max}" in sub.choices["train"].format_help()


@pytest.mark.slow
def test_a_run_killed_before_its_first_checkpoint_leaves_no_log(tmp_path):
    """SIGKILL gives the run no chance to tidy up: its log rows stay in memory until the first checkpoint, so the
    folder holds no run afterwards, and a new run into it starts without --overwrite."""
    out = tmp_path / "run"
    env = dict(os.environ, ANIFORMER_KERNELS_BACKEND="reference", OMP_NUM_THREADS="1")
    argv = [a for a in TINY if a != "--no-progress"]
    # one epoch of 200 steps: a progress line every 20 steps, no checkpoint before the end
    proc = subprocess.Popen([sys.executable, "-m", "aniformer", "train", "--out", str(out), "--epochs", "1",
                             "--pool", "max", *argv, "--pairs-per-epoch", "400"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 180
        line = ""
        while "train: step" not in line and time.time() < deadline:
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "the run ended before reporting a step"
        assert "train: step 20/200" in line, line or "no progress reported within 180 s"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert not (out / LOG_NAME).exists() and not (out / CHECKPOINT_NAME).exists()
    assert cli.main(["train", "--out", str(out), "--steps", "1", "--pool", "max", *TINY]) == 0
    assert (out / LOG_NAME).exists() and (out / CHECKPOINT_NAME).exists()


@pytest.fixture(scope="module")
def template_run(tmp_path_factory):
    """A pool=None checkpoint of the 200-vertex template and three driving frames of that template."""
    out = tmp_path_factory.mktemp("template")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ANIFORMER_KERNELS_BACKEND", "reference")
        assert cli.main(["train", "--out", str(out / "run"), "--steps", "1", *TINY]) == 0
    bodies = SyntheticBodies(n_vertices=200, n_frames=6)
    write_meshes(str(out / "driving"), bodies.sequence(0, 0)[:3], bodies.faces, "obj")
    return out, bodies


def _animate(out, target, driving, capsys):
    capsys.readouterr()
    status = cli.main(["animate", "--target", str(target), "--driving", str(driving), "--checkpoint",
                       str(out / "run" / CHECKPOINT_NAME), "--out", str(out / "anim"), "--device", "cpu"])
    err = capsys.readouterr().err.strip().splitlines()
    return status, err


def test_animate_refuses_meshes_that_are_not_the_checkpoints_template(template_run, tmp_path, capsys):
    out, bodies = template_run
    box = trimesh.creation.box()
    write_mesh(str(tmp_path / "box.obj"), box.vertices, box.faces)
    write_meshes(str(tmp_path / "boxes"), np.stack([box.vertices] * 3), box.faces, "obj")
    status, err = _animate(out, tmp_path / "box.obj", tmp_path / "boxes", capsys)
    assert status == 1 and len(err) == 1 and "box.obj has 8 vertices" in err[0] and "200-vertex" in err[0], err
    # the template's vertices in another order: same count, other faces
    perm = np.random.default_rng(0).permutation(200)
    rest = bodies.rest(16)
    inverse = np.argsort(perm)
    write_mesh(str(tmp_path / "shuffled.obj"), rest[perm], inverse[bodies.faces])
    status, err = _animate(out, tmp_path / "shuffled.obj", out / "driving", capsys)
    assert status == 1 and len(err) == 1 and "shuffled.obj" in err[0] and "not in the template's order" in err[0]
    assert not (out / "anim").exists() or not os.listdir(out / "anim")
    # the template itself, faces listed in another order, is accepted
    write_mesh(str(tmp_path / "target.obj"), rest, bodies.faces[::-1])
    status, err = _animate(out, tmp_path / "target.obj", out / "driving", capsys)
    assert status == 0, err
