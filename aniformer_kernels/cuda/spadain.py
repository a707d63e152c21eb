"""Fused SPAdaIN (+ReLU) through the CUDA C++ extension (``csrc/spadain.cu``, ``csrc/spadain_bindings.cpp``).

The extension is ``aniformer_kernels._C`` when setup.py built it (a CUDA toolkit and a CUDA build of torch at
install time). Otherwise, on a machine with a CUDA device, a CUDA build of torch and nvcc, the same sources are
built once with ``torch.utils.cpp_extension.load`` into ``$XDG_CACHE_HOME/aniformer_kernels/`` (default
``~/.cache``), in a folder keyed by the torch and CUDA versions and a hash of the sources, and loaded from there
afterwards (unless ``ANIFORMER_KERNELS_SKIP_JIT_BUILD=1``). :func:`load_extension` says why neither worked; the
dispatcher reports that reason.

Two ops: ``spadain`` and ``spadain_dual`` (two parameter sets on one normalisation of x: the residual block's
spadain1 and spadain_res), the same kernels with the set count as a template parameter. Kernel design, grid and
numerics: see the header of ``csrc/spadain.cu``. The launchers here make x and the upstream gradients contiguous (a
copy only for strided inputs), convert cond and the parameters (small) to contiguous float32, sum the kernel's
per-(b, c) parameter-gradient partials over B, and cast the gradients back to the inputs' dtypes.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from typing import Optional, Tuple

import torch

from .. import _dispatch, config
from .._ops import define_spadain_op, like_fake, param_grads

_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
MAX_COND_CHANNELS = 8  # kMaxCondChannels in csrc/spadain.h
_SOURCES = ("spadain_bindings.cpp", "spadain.cu")
_CSRC = Path(__file__).resolve().parents[2] / "csrc"

_ext = None
_ext_error: Optional[str] = None
_ext_tried = False


def _jit_build_dir() -> Path:
    digest = hashlib.sha256()
    for name in _SOURCES + ("spadain.h",):
        digest.update((_CSRC / name).read_bytes())
    base = config.cache_home() / "aniformer_kernels"
    tag = f"torch{torch.__version__}-cuda{torch.version.cuda}-{digest.hexdigest()[:12]}".replace("+", "_")
    return base / tag


def _load() -> Tuple[object, Optional[str]]:
    try:
        from .. import _C  # built by setup.py
        return _C, None
    except ImportError as exc:
        not_built = f"aniformer_kernels._C is not built ({exc})"
    if config.skip_jit_build():
        return None, f"{not_built}, and {config.SKIP_JIT_ENV}=1 rules out a JIT build"
    if torch.version.cuda is None:
        return None, f"{not_built}, and torch {torch.__version__} is a CPU build (no JIT build possible)"
    if not torch.cuda.is_available():
        return None, f"{not_built}, and no CUDA device is visible"
    from torch.utils import cpp_extension
    if cpp_extension.CUDA_HOME is None:
        return None, f"{not_built}, and no CUDA toolkit (nvcc) was found for a JIT build"
    if not all((_CSRC / name).is_file() for name in _SOURCES):
        return None, f"{not_built}, and the sources are not at {_CSRC} (a wheel install ships none)"
    build_dir = _jit_build_dir()
    build_dir.mkdir(parents=True, exist_ok=True)
    if not (build_dir / "aniformer_kernels_C.so").is_file():   # say so before minutes of nvcc; a cached build is quiet
        warnings.warn(f"aniformer_kernels: {not_built}; JIT-building it once into {build_dir} (minutes of nvcc). "
                      f"{config.SKIP_JIT_ENV}=1 skips the build (SPAdaIN then runs its Triton kernels).", stacklevel=2)
    try:
        ext = cpp_extension.load(
            name="aniformer_kernels_C", sources=[str(_CSRC / n) for n in _SOURCES], build_directory=str(build_dir),
            extra_cflags=["-O3"], extra_cuda_cflags=["-O3", "--expt-relaxed-constexpr"], verbose=False)
    except Exception as exc:  # noqa: BLE001 - a failed build makes the backend unavailable, with the reason
        return None, f"{not_built}, and the JIT build in {build_dir} failed: {type(exc).__name__}: {exc}"
    return ext, None


def load_extension():
    """The extension module (built or JIT-built), or None; the reason is :func:`extension_error`."""
    global _ext, _ext_error, _ext_tried
    if not _ext_tried:
        _ext_tried = True
        _ext, _ext_error = _load()
    return _ext


def extension_error() -> Optional[str]:
    load_extension()
    return _ext_error


def _available() -> Optional[str]:
    if not torch.cuda.is_available():
        return "no CUDA device"
    return extension_error()


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.float32).contiguous()


def _fwd(x, cond, wg, bg, wb, bb, eps: float, relu: bool):
    y, mean, rstd = load_extension().spadain_fwd(x.contiguous(), _f32(cond), _f32(wg), _f32(bg), _f32(wb), _f32(bb),
                                                 float(eps), bool(relu), 0)
    return like_fake(y, x), mean, rstd


def _fwd_dual(x, cond, wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2, eps: float, relu: bool):
    params = [_f32(t) for t in (wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2)]
    y1, y2, mean, rstd = load_extension().spadain_dual_fwd(x.contiguous(), _f32(cond), *params, float(eps),
                                                           bool(relu), 0)
    return like_fake(y1, x), like_fake(y2, x), mean, rstd


def _bwd_sets(grads, x, cond, sets, mean, rstd, relu: bool, need_cond_grad: bool):
    """``(dx, dcond, *per-set parameter gradients)`` for one parameter set (``spadain_bwd``) or two
    (``spadain_dual_bwd``: one dx through both outputs, the two sets' partials side by side)."""
    ext = load_extension()
    dual = len(sets) == 2
    args = (*(g.contiguous() for g in grads), x.contiguous(), _f32(cond), *(_f32(t) for p in sets for t in p),
            mean.contiguous(), rstd.contiguous(), bool(relu))
    dx, part = (ext.spadain_dual_bwd if dual else ext.spadain_bwd)(*args, 0)
    Cc = cond.shape[1]
    # (C, sets * (2 Cc + 2)): per set dwg | dwb | dbg | dbb, split into separate copies (custom-op outputs may not
    # alias).
    sums = part.sum(dim=0)
    out = []
    for i, p in enumerate(sets):
        out += param_grads(sums[:, i * (2 * Cc + 2):(i + 1) * (2 * Cc + 2)], p)
    if need_cond_grad:
        dcond = (ext.spadain_dual_dcond if dual else ext.spadain_dcond)(*args)
        dcond = like_fake(dcond.to(cond.dtype), cond)
    else:
        dcond = cond.new_empty((0,))
    return (like_fake(dx, x), dcond, *out)


def _bwd(grad_y, x, cond, wg, bg, wb, bb, mean, rstd, relu: bool, need_cond_grad: bool):
    return _bwd_sets([grad_y], x, cond, [(wg, bg, wb, bb)], mean, rstd, relu, need_cond_grad)


def _bwd_dual(grad_y1, grad_y2, x, cond, wg1, bg1, wb1, bb1, wg2, bg2, wb2, bb2, mean, rstd, relu: bool,
              need_cond_grad: bool):
    return _bwd_sets([grad_y1, grad_y2], x, cond, [(wg1, bg1, wb1, bb1), (wg2, bg2, wb2, bb2)], mean, rstd, relu,
                     need_cond_grad)


def supports(x, cond, *args) -> Optional[str]:
    """None when the CUDA kernels can run these inputs, else the reason."""
    if x.device.type != "cuda":
        return f"x is on {x.device}, not a CUDA device"
    if x.dtype not in _DTYPES:
        return f"dtype {x.dtype} not supported (float32, float16, bfloat16)"
    if cond.shape[1] > MAX_COND_CHANNELS:
        return f"cond has {cond.shape[1]} channels; the CUDA kernels take at most {MAX_COND_CHANNELS}"
    if cond.shape[1] < 1:  # the extension rejects cond without channels
        return "cond has 0 channels; the CUDA kernels need at least 1"
    if x.shape[0] > 65535:  # grid y = B (the extension rejects more)
        return f"batch size {x.shape[0]} exceeds the CUDA grid's y limit of 65535"
    if x.numel() >= 2 ** 31:
        return "x has 2**31 or more elements (32-bit offsets)"
    return None


#: Above this V, float32 inputs with C >= 1024 go to the Triton kernels under ``auto`` (see :func:`defer`).
TRITON_FP32_LONG_V = 16384


def defer(x, cond, *args) -> Optional[str]:
    """Why ``auto`` should leave these inputs to the Triton kernels, or None. The CUDA kernels read and write
    contiguous (B, C, V) rows, so a permuted x (e.g. channels-last) costs them a copy in and a copy out, which the
    Triton kernels (any strides, outputs in x's layout) do not make; and long float32 rows of many channels ran
    faster in Triton (the one measured shape where it won)."""
    if not x.is_contiguous():
        return "x is not contiguous (the CUDA kernels would copy it in and the output back; triton reads it in place)"
    if x.dtype == torch.float32 and x.shape[1] >= 1024 and x.shape[2] > TRITON_FP32_LONG_V:
        # Measured on the H100 (B = 6, bench/spadain_gpu.py, forward + backward through autograd): float32, C = 1024,
        # V = 27,554: triton 1.053 + 2.525 ms against cuda 1.143 + 2.933; C = 512 there was a tie (2.181 vs 2.185);
        # every other benchmark shape (bf16 all, float32 up to V = 6,890) went to cuda.
        return (f"float32 with C >= 1024 and V > {TRITON_FP32_LONG_V}: the Triton kernels measured faster "
                "(H100, C = 1024, V = 27,554: 3.58 vs 4.08 ms forward + backward)")
    return None


spadain_cuda = define_spadain_op("cuda", _fwd, _bwd)
spadain_dual_cuda = define_spadain_op("cuda", _fwd_dual, _bwd_dual, sets=2)

_dispatch.register("spadain", "cuda", spadain_cuda, priority=20, available=_available, supports=supports,
                   defer=defer)
# The dual takes the single op's limits and reasons to defer (a permuted x would cost it a copy in and two copies
# out). Measured on the H100 (bench/spadain_gpu.py --pairs, bf16, B = 6, eager forward / backward ms): faster than
# or tied with the Triton dual at every shape, by far at V = 27,554 (C = 1024: 1.51 / 3.20 against 1.53 / 6.06;
# C = 256, V = 6,890: 0.27 / 1.09 against 0.24 / 1.06), so it takes the single op's priority.
_dispatch.register("spadain_dual", "cuda", spadain_dual_cuda, priority=20, available=_available,
                   supports=supports, defer=defer)
