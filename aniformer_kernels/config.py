"""Every environment variable aniformer-kernels reads, read here and nowhere else.

====================================  ==================  =========================================================
Variable                              Read                Effect
====================================  ==================  =========================================================
``ANIFORMER_KERNELS_BACKEND``         at every op call    The backend of calls that pass ``backend=None``: ``auto``
                                                          (default; also when unset or blank), ``reference``,
                                                          ``triton`` or ``cuda``, case and blanks ignored. An
                                                          explicit ``backend=`` argument wins. :data:`ENV_VAR`.
``ANIFORMER_KERNELS_SKIP_JIT_BUILD``  when the CUDA       ``1``: never JIT-build the CUDA extension from csrc/
                                      backend loads       (minutes of nvcc); the ``cuda`` backend is then available
                                                          only where setup.py built it. :data:`SKIP_JIT_ENV`.
``ANIFORMER_KERNELS_WORKSPACE_MIB``   at every attention  The bound, in MiB, on the attention's per-chunk buffers
                                      call                (default 64; a positive whole number). More memory means
                                                          fewer, larger chunks: fewer launches, which is what an
                                                          eager call waits on at V = 6,890 and above.
                                                          :data:`WORKSPACE_ENV`.
``XDG_CACHE_HOME``                    when the CUDA       Where the JIT build goes: ``$XDG_CACHE_HOME/
                                      backend loads       aniformer_kernels/`` (default ``~/.cache``), one folder
                                                          per torch / CUDA version and source hash.
``TRITON_INTERPRET``                  at import, and per  Triton's own. ``1``: the Triton kernels run in Triton's
                                      call for backend    interpreter on CPU tensors (the CPU tests), with one small
                                      availability        autotune config per kernel; the ``triton`` backend then
                                                          accepts CPU tensors. Set it before ``import
                                                          aniformer_kernels``.
====================================  ==================  =========================================================

The build switches of ``setup.py`` (``ANIFORMER_KERNELS_FORCE_CUDA``, ``ANIFORMER_KERNELS_SKIP_CUDA_BUILD``) are read
by the build alone and documented there.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The backend variable's name.
ENV_VAR = "ANIFORMER_KERNELS_BACKEND"
#: "1" rules out a JIT build of the CUDA extension.
SKIP_JIT_ENV = "ANIFORMER_KERNELS_SKIP_JIT_BUILD"
#: The attention's chunk-buffer bound in MiB.
WORKSPACE_ENV = "ANIFORMER_KERNELS_WORKSPACE_MIB"
#: The variables that change which kernels run, or how the work is cut into launches (a benchmark record names
#: those that are set).
KERNEL_CHOICE_VARS = (ENV_VAR, WORKSPACE_ENV)


def backend() -> str:
    """The raw value of ``ANIFORMER_KERNELS_BACKEND`` (``""`` when unset); the dispatcher parses it."""
    return os.environ.get(ENV_VAR, "")


def workspace_bytes(default: int) -> int:
    """``ANIFORMER_KERNELS_WORKSPACE_MIB`` in bytes, or ``default`` when it is unset or blank; a value that is not
    a positive whole number raises ValueError naming the variable."""
    raw = os.environ.get(WORKSPACE_ENV, "").strip()
    if not raw:
        return default
    mib = int(raw) if raw.isdigit() else 0
    if mib < 1:
        raise ValueError(f"{WORKSPACE_ENV} must be a positive whole number of MiB, got {raw!r}")
    return mib * 2**20


def skip_jit_build() -> bool:
    return os.environ.get(SKIP_JIT_ENV) == "1"


def cache_home() -> Path:
    """``$XDG_CACHE_HOME``, or ``~/.cache`` when it is unset or empty."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")


def interpret() -> bool:
    """Whether Triton runs its interpreter (``TRITON_INTERPRET=1``)."""
    return os.environ.get("TRITON_INTERPRET") == "1"
