"""What the application prints besides its results: quiet by default, details with ``--verbose``.

* warp is initialised through :func:`init_warp`, which keeps its start-up banner, its per-module load timings and its
  native notice that a machine has no CUDA driver off stderr (a CPU machine is a supported target, not a fault);
  warp's own warnings and errors still show. With :func:`set_verbose` everything warp says is shown.
* :func:`progress` is a tqdm bar when stderr is a terminal, and plain lines (one per tenth of the run, and at least
  one a minute) when stderr is a file or a pipe, so that a log holds no carriage-return redraws.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from typing import Optional

_verbose = False
_warp_ready = False
#: warp's native notice on a machine without a CUDA driver; printed by its C++ library straight to fd 2.
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


def set_verbose(flag: bool) -> None:
    """Show the details (warp's banner and load timings) from now on; set before warp is first used."""
    global _verbose
    _verbose = bool(flag)


def verbose() -> bool:
    return _verbose


def init_warp():
    """The ``warp`` module, initialised once, quietly unless :func:`set_verbose` was called (module docstring)."""
    global _warp_ready
    import warp as wp
    if _warp_ready:
        return wp
    if not _verbose:
        if hasattr(wp.config, "log_level"):        # warp >= 1.10
            wp.config.log_level = wp.LOG_WARNING
        if hasattr(wp.config, "quiet"):            # older warp
            wp.config.quiet = True
    with (contextlib.nullcontext() if _verbose else _native_stderr_without(_NO_DRIVER)):
        wp.init()
    _warp_ready = True
    return wp


@contextlib.contextmanager
def _native_stderr_without(needle: str):
    """Hold what native code writes to file descriptor 2 meanwhile, then pass on every line not containing
    ``needle``."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # stderr replaced by an object without a descriptor
        fd = 2
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile(mode="w+b") as held:
        os.dup2(held.fileno(), fd)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            held.seek(0)
            kept = [ln for ln in held.read().decode(errors="replace").splitlines(True) if needle not in ln]
            if kept:
                sys.stderr.write("".join(kept))
                sys.stderr.flush()


class _Lines:
    """A tqdm-like progress report as plain lines: at every tenth of ``total``, at least every ``PERIOD`` seconds,
    and at the end."""

    PERIOD = 60.0

    def __init__(self, total: int, initial: int, desc: str, unit: str, stream):
        self.total, self.n, self.desc, self.unit, self.stream = total, initial, desc, unit, stream
        self.start_n, self.t0, self.postfix = initial, time.time(), ""
        self.every = max(1, total // 10)
        self.last_printed, self.last_time = initial, self.t0

    def set_postfix(self, **values) -> None:
        self.postfix = ", ".join(f"{k} {v}" for k, v in values.items())

    def update(self, n: int = 1) -> None:
        self.n += n
        if (self.n >= self.total or self.n - self.last_printed >= self.every
                or time.time() - self.last_time >= self.PERIOD):
            self._print()

    def _print(self) -> None:
        self.last_printed, self.last_time = self.n, time.time()
        done = self.n - self.start_n
        rate = f", {(time.time() - self.t0) / done:.3g} s/{self.unit}" if done else ""
        self.stream.write(f"{self.desc}: {self.unit} {self.n}/{self.total}{rate}"
                          f"{'; ' + self.postfix if self.postfix else ''}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.n != self.last_printed:
            self._print()


def progress(total: int, *, initial: int = 0, desc: str = "", unit: str = "step", stream=None,
             terminal: Optional[bool] = None):
    """A progress report with ``update(n)``, ``set_postfix(**values)`` and ``close()``: a tqdm bar on a terminal,
    plain lines elsewhere (``terminal``: override the check of ``stream``, default stderr)."""
    stream = sys.stderr if stream is None else stream
    if terminal is None:
        terminal = bool(getattr(stream, "isatty", lambda: False)())
    if terminal:
        from tqdm import tqdm
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, file=stream)
    return _Lines(total, initial, desc, unit, stream)
