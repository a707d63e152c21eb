"""Build script. Pure Python by default; the CUDA extension in csrc/ is built when a CUDA toolkit and a CUDA build
of torch are present (or when forced). See the README's "Building the CUDA extension" for the switches.

Switches (environment variables, value "1"):
    ANIFORMER_KERNELS_FORCE_CUDA       build aniformer_kernels._C or fail the install, saying why it cannot
    ANIFORMER_KERNELS_SKIP_CUDA_BUILD  never build it (a pure-Python install; the CUDA backend can still JIT-build)
Without either, the extension is built exactly when torch is importable in the build environment (use
``pip install --no-build-isolation``), torch is a CUDA build and a CUDA toolkit (nvcc) is found; otherwise the
install is pure Python and says why on stderr."""

import os
import sys

from setuptools import find_packages, setup

FORCE_ENV = "ANIFORMER_KERNELS_FORCE_CUDA"
SKIP_ENV = "ANIFORMER_KERNELS_SKIP_CUDA_BUILD"
# Distinct basenames: setuptools names object files after them.
CUDA_SOURCES = ["csrc/spadain_bindings.cpp", "csrc/spadain.cu"]
TRITON = "triton>=3.6,<4; platform_system == 'Linux'"


def _flag(env, name):
    value = env.get(name, "").strip().lower()
    if value in ("", "0", "false", "no", "off"):
        return False
    if value in ("1", "true", "yes", "on"):
        return True
    raise RuntimeError(f"{name}={env[name]!r}: expected 1 or 0")


def cuda_build_decision(env=None, torch_probe=None):
    """``(build, reason)``: whether to build the CUDA extension, and why (or why not).

    ``torch_probe`` returns ``(torch_version, torch_cuda_version_or_None, cuda_home_or_None)`` and raises
    ImportError when torch is not importable; the default imports torch. Raises RuntimeError when
    ANIFORMER_KERNELS_FORCE_CUDA=1 and the extension cannot be built, or when both switches are set.
    """
    env = os.environ if env is None else env
    force, skip = _flag(env, FORCE_ENV), _flag(env, SKIP_ENV)
    if force and skip:
        raise RuntimeError(f"{FORCE_ENV}=1 and {SKIP_ENV}=1 contradict each other")
    if skip:
        return False, f"{SKIP_ENV}=1"
    try:
        torch_version, cuda_version, cuda_home = (torch_probe or _probe_torch)()
    except ImportError as exc:
        why = (f"torch is not importable in the build environment ({exc}); "
               "use pip install --no-build-isolation to build against the installed torch")
    else:
        if cuda_version is None:
            why = f"torch {torch_version} is a CPU build"
        elif cuda_home is None:
            why = f"no CUDA toolkit found (torch {torch_version} is built for CUDA {cuda_version}; set CUDA_HOME)"
        else:
            return True, f"torch {torch_version} with CUDA {cuda_version}, toolkit at {cuda_home}"
    if force:
        raise RuntimeError(f"{FORCE_ENV}=1 but the CUDA extension cannot be built: {why}")
    return False, why


def _probe_torch():
    import torch
    from torch.utils.cpp_extension import CUDA_HOME
    return torch.__version__, torch.version.cuda, CUDA_HOME


def cuda_extension_kwargs(env=None, torch_probe=None):
    """The ``ext_modules``/``cmdclass`` arguments of setup(): empty for a pure-Python install."""
    build, reason = cuda_build_decision(env, torch_probe)
    print(f"aniformer-kernels: {'building' if build else 'not building'} the CUDA extension: {reason}",
          file=sys.stderr)
    if not build:
        return {}
    from torch.utils.cpp_extension import BuildExtension, CUDAExtension
    ext = CUDAExtension(
        name="aniformer_kernels._C", sources=CUDA_SOURCES,
        extra_compile_args={"cxx": ["-O3"], "nvcc": ["-O3", "--expt-relaxed-constexpr"]})
    return {"ext_modules": [ext], "cmdclass": {"build_ext": BuildExtension}}


def main():
    setup(
        name="aniformer-kernels",
        version="0.1.0",
        description="Fused GPU kernels (vertex attention with head dims up to 1024, SPAdaIN) and the AniFormer model",
        # bench/ is the source checkout's benchmark suite (`python -m bench` from the repository root), not an
        # installed package: a top-level name that generic would shadow others.
        packages=find_packages(include=["aniformer_kernels", "aniformer_kernels.*", "aniformer", "aniformer.*"]),
        python_requires=">=3.9",
        # The tested range: torch 2.11 (GPU results) to 2.13 (CPU CI); triton 3.6 (GPU results) to the newest 3.x
        # (CPU CI, interpreter). A CPU user needs no triton: its backend is then simply unavailable.
        install_requires=[
            "torch>=2.11",
            "numpy",
            "warp-lang>=1.5",
            "tqdm",
            "matplotlib",
            "h5py",
            "trimesh",
        ],
        extras_require={
            "gpu": [TRITON],
            "test": ["pytest", "pytest-benchmark", "pytest-xdist", TRITON],
            "smpl": ["smplx"],
        },
        entry_points={"console_scripts": ["aniformer=aniformer.cli:main"]},
        **cuda_extension_kwargs(),
    )


if __name__ == "__main__":
    main()
