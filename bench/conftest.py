"""Shared set-up of the pytest-benchmark files: the device, the rounds, one CPU thread on a CPU."""

import pytest
import torch

from bench import harness

GPU = torch.cuda.is_available()
DEVICE = torch.device("cuda" if GPU else "cpu")
ROUNDS, WARMUP = (10, 2) if GPU else (2, 1)


@pytest.fixture(autouse=True, scope="module")
def _one_cpu_thread():
    # Timing on a small shared CPU is noise with several threads; one keeps the smoke runs steady.
    with harness.cpu_threads(None if GPU else 1):
        yield
