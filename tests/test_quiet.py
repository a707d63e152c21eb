"""Quiet by default: a command's stderr holds its own messages only (no warp banner, no notice of a missing CUDA
driver, no progress-bar redraws in a file); ``--verbose`` shows warp's details."""

import io
import os
import subprocess
import sys

from aniformer import console

TINY = ["--vertices", "200", "--sequence-frames", "6", "--feat-channels", "8", "--encoder-channels", "8", "8", "8",
        "8", "--pairs-per-epoch", "6", "--batch-size", "2", "--pool", "max", "--log-every", "1", "--device", "cpu"]
NOISE = ("Warp", "warp", "CUDA driver", "leaked", "Warning", "\r")


def _train(tmp_path, *extra):
    env = dict(os.environ, ANIFORMER_KERNELS_BACKEND="reference", OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "aniformer", *extra, "train", "--out", str(tmp_path / "run"),
                           "--steps", "3", *TINY], capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_a_training_run_into_a_pipe_prints_plain_progress_lines_and_nothing_else(tmp_path):
    """stderr is a pipe here: the progress is one plain line per reported step, and warp (which poses the synthetic
    bodies) says nothing, on a machine with or without a CUDA driver."""
    proc = _train(tmp_path)
    lines = proc.stderr.splitlines()
    assert lines == [ln for ln in lines if ln.startswith("train: step ")] and len(lines) == 3, proc.stderr
    assert lines[-1].startswith("train: step 3/3, ") and "loss " in lines[-1]
    assert not any(word in proc.stderr for word in NOISE), proc.stderr
    assert "trained to step 3" in proc.stdout


def test_verbose_shows_warps_details(tmp_path):
    proc = _train(tmp_path, "--verbose")
    assert "Warp" in proc.stderr + proc.stdout


def test_progress_is_a_bar_on_a_terminal_and_lines_elsewhere():
    stream = io.StringIO()
    bar = console.progress(100, initial=40, desc="train", stream=stream)
    for step in range(60):
        bar.set_postfix(loss=f"{1 / (step + 1):.3g}")
        bar.update(1)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue() and 5 <= len(lines) <= 7, lines
    assert lines[-1].startswith("train: step 100/100, ") and lines[-1].endswith("; loss 0.0167")
    stream = io.StringIO()
    bar = console.progress(5, desc="train", stream=stream, terminal=True)
    bar.update(5)
    bar.close()
    assert "\r" in stream.getvalue() and "5/5" in stream.getvalue()
