"""Test set-up. Triton kernels run under its interpreter when there is no GPU: the variable must be set before any
kernel module is imported, i.e. before ``import aniformer_kernels``.

Under pytest-xdist (``-n``) each worker is a process of its own, which loads this file first; the workers share the
machine's cores, so each runs torch (and the subprocesses it starts) on its share of them: two workers of two
threads each on two cores would spend much of their time waiting on each other's spinning OpenMP threads."""

import os

_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
if _workers > 1:
    _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    _share = str(max(1, _cores // _workers))
    os.environ.setdefault("OMP_NUM_THREADS", _share)
    os.environ.setdefault("MKL_NUM_THREADS", _share)

try:
    import torch
    _cuda = torch.cuda.is_available()
except Exception:  # pragma: no cover
    _cuda = False
if not _cuda:
    os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest  # noqa: E402


def _needs_extension(item) -> bool:
    """A test of the CUDA extension: marked ``cuda_ext``, or parametrised with ``backend="cuda"``."""
    callspec = getattr(item, "callspec", None)
    return "cuda_ext" in item.keywords or (callspec is not None and callspec.params.get("backend") == "cuda")


def _extension_ruled_out() -> bool:
    """True only where the user ruled the CUDA extension out: ANIFORMER_KERNELS_SKIP_JIT_BUILD=1 and no built
    aniformer_kernels._C. A JIT build that fails is not ruled out, nor a _C that exists but fails to import (which
    is why this asks find_spec, not the loader): their tests run and fail with the reason."""
    import importlib.util

    from aniformer_kernels.config import SKIP_JIT_ENV
    return os.environ.get(SKIP_JIT_ENV) == "1" and importlib.util.find_spec("aniformer_kernels._C") is None


def pytest_collection_modifyitems(config, items):
    if not _cuda:
        skip = pytest.mark.skip(reason="needs a CUDA device")
        for item in items:
            if "gpu" in item.keywords:
                item.add_marker(skip)
        return
    if _extension_ruled_out():
        skip = pytest.mark.skip(reason="ANIFORMER_KERNELS_SKIP_JIT_BUILD=1 and aniformer_kernels._C is not built")
        for item in items:
            if _needs_extension(item):
                item.add_marker(skip)
