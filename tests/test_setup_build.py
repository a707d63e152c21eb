"""setup.py's CUDA-extension logic, as far as a CPU machine can check it: the build decision under patched
conditions (torch missing, CPU torch, no toolkit, everything present, the two switches), the extension it would
declare, and real ``python setup.py --name`` runs (a pure-Python configuration; FORCE failing loudly). No install."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def setup_mod():
    spec = importlib.util.spec_from_file_location("aniformer_setup_under_test", ROOT / "setup.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # defines the functions; setup() runs only under __main__
    return mod


def probe(cuda="13.0", home="/opt/cuda"):
    return lambda: ("2.11.0", cuda, home)


def no_torch():
    raise ImportError("No module named 'torch'")


def test_builds_when_cuda_torch_and_toolkit(setup_mod):
    build, why = setup_mod.cuda_build_decision({}, probe())
    assert build and "13.0" in why and "/opt/cuda" in why


@pytest.mark.parametrize("torch_probe,expected", [
    (no_torch, "no-build-isolation"), (probe(cuda=None), "CPU build"), (probe(home=None), "no CUDA toolkit")])
def test_pure_python_when_something_is_missing(setup_mod, torch_probe, expected):
    build, why = setup_mod.cuda_build_decision({}, torch_probe)
    assert not build and expected in why
    with pytest.raises(RuntimeError, match=expected):
        setup_mod.cuda_build_decision({setup_mod.FORCE_ENV: "1"}, torch_probe)


def test_force_builds_when_possible(setup_mod):
    assert setup_mod.cuda_build_decision({setup_mod.FORCE_ENV: "1"}, probe())[0]


def test_skip_never_probes_torch(setup_mod):
    def must_not_run():
        raise AssertionError("probed torch despite the skip switch")
    assert setup_mod.cuda_build_decision({setup_mod.SKIP_ENV: "1"}, must_not_run) == (
        False, f"{setup_mod.SKIP_ENV}=1")
    assert not setup_mod.cuda_extension_kwargs({setup_mod.SKIP_ENV: "1"}, must_not_run)


def test_contradictory_or_malformed_switches(setup_mod):
    with pytest.raises(RuntimeError, match="contradict"):
        setup_mod.cuda_build_decision({setup_mod.FORCE_ENV: "1", setup_mod.SKIP_ENV: "1"}, probe())
    with pytest.raises(RuntimeError, match="expected 1 or 0"):
        setup_mod.cuda_build_decision({setup_mod.FORCE_ENV: "maybe"}, probe())
    assert not setup_mod.cuda_build_decision({setup_mod.FORCE_ENV: "0"}, probe(cuda=None))[0]


def test_declares_the_extension(setup_mod, monkeypatch):
    from torch.utils import cpp_extension
    monkeypatch.setattr(cpp_extension, "CUDA_HOME", "/opt/cuda")
    kwargs = setup_mod.cuda_extension_kwargs({}, probe())
    (ext,) = kwargs["ext_modules"]
    assert ext.name == "aniformer_kernels._C"
    assert all((ROOT / s).is_file() for s in ext.sources) and any(s.endswith(".cu") for s in ext.sources)
    assert kwargs["cmdclass"]["build_ext"] is cpp_extension.BuildExtension


def _setup_py(*args, **env):
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("ANIFORMER_KERNELS_")}
    full_env.update(env)
    return subprocess.run([sys.executable, "setup.py", *args], cwd=ROOT, env=full_env, capture_output=True,
                          text=True, timeout=120)


def test_setup_py_configures_pure_python_with_skip():
    res = _setup_py("--name", ANIFORMER_KERNELS_SKIP_CUDA_BUILD="1")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "aniformer-kernels"
    assert "not building the CUDA extension" in res.stderr


@pytest.mark.skipif(torch.version.cuda is not None, reason="needs a CPU build of torch")
def test_setup_py_force_fails_loudly_without_cuda():
    res = _setup_py("--name", ANIFORMER_KERNELS_FORCE_CUDA="1")
    assert res.returncode != 0
    assert "ANIFORMER_KERNELS_FORCE_CUDA=1 but the CUDA extension cannot be built" in res.stderr
    res = _setup_py("--name")
    assert res.returncode == 0 and "CPU build" in res.stderr, res.stderr


def _skip_if_built():
    try:
        from aniformer_kernels import _C  # noqa: F401
    except ImportError:
        return
    pytest.skip("the extension is built: nothing to JIT-build")


def test_skip_jit_build_switch(monkeypatch):
    """ANIFORMER_KERNELS_SKIP_JIT_BUILD=1: without a built aniformer_kernels._C the CUDA backend is unavailable with
    that reason, and no JIT build is attempted (cpp_extension.load would raise here)."""
    from torch.utils import cpp_extension

    from aniformer_kernels import config
    from aniformer_kernels.cuda import spadain as cs
    _skip_if_built()

    def no_build(*args, **kwargs):
        raise AssertionError("a JIT build was attempted")
    monkeypatch.setattr(cpp_extension, "load", no_build)
    monkeypatch.setenv(config.SKIP_JIT_ENV, "1")
    ext, reason = cs._load()
    assert ext is None and "is not built" in reason and "ANIFORMER_KERNELS_SKIP_JIT_BUILD=1" in reason


def test_extension_tests_skip_only_where_the_switch_rules_the_extension_out(monkeypatch):
    """The GPU run's rule (tests/conftest.py): a test of the CUDA extension (marker ``cuda_ext`` or a
    ``backend="cuda"`` parameter) is skipped only with ANIFORMER_KERNELS_SKIP_JIT_BUILD=1 and no built _C; without
    the switch it runs (and a failed JIT build fails it)."""
    from types import SimpleNamespace

    import conftest

    from aniformer_kernels import config
    _skip_if_built()
    monkeypatch.setenv(config.SKIP_JIT_ENV, "1")
    assert conftest._extension_ruled_out()
    for value in ("0", ""):
        monkeypatch.setenv(config.SKIP_JIT_ENV, value)
        assert not conftest._extension_ruled_out()
    monkeypatch.delenv(config.SKIP_JIT_ENV)
    assert not conftest._extension_ruled_out()

    def item(keywords=(), **params):
        return SimpleNamespace(keywords=set(keywords), callspec=SimpleNamespace(params=params) if params else None)
    assert conftest._needs_extension(item(["gpu", "cuda_ext"]))
    assert conftest._needs_extension(item(["gpu"], backend="cuda", dtype="bf16"))
    assert not conftest._needs_extension(item(["gpu"], backend="triton"))
    assert not conftest._needs_extension(item(["gpu"]))


def test_jit_build_says_so_first(tmp_path, monkeypatch):
    """Without a built extension, on a (simulated) CUDA machine with nvcc: a warning names the build folder and the
    switch before the JIT build starts, and the built module is returned; a second load from the cached build is
    quiet."""
    import warnings

    from torch.utils import cpp_extension

    from aniformer_kernels import config
    from aniformer_kernels.cuda import spadain as cs
    _skip_if_built()
    monkeypatch.delenv(config.SKIP_JIT_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(torch.version, "cuda", "13.0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(cpp_extension, "CUDA_HOME", "/opt/cuda")
    built = object()

    def fake_load(name, sources, build_directory, **kwargs):
        (Path(build_directory) / f"{name}.so").write_bytes(b"")
        return built
    monkeypatch.setattr(cpp_extension, "load", fake_load)
    with pytest.warns(UserWarning, match=r"JIT-building it once into .*ANIFORMER_KERNELS_SKIP_JIT_BUILD=1 skips"):
        assert cs._load() == (built, None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cs._load() == (built, None)
