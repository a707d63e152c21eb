"""pytest-benchmark over the suite's workloads: vertex attention and SPAdaIN (forward, and forward + backward) and
the AniFormer model (inference, and one training step: forward, MSE, backward, Adam), every comparator and library
backend.

Regression tracking on a GPU::

    python -m pytest tests/test_bench_suites.py --benchmark-autosave
    python -m pytest tests/test_bench_suites.py --benchmark-compare --benchmark-compare-fail=median:10%

The timer waits for the GPU (``synchronized_clock``); inputs rotate over two sets. On a GPU each case is the
headline (B = 2, T = 3, V = 6,890, C = 1024, bf16, 10 rounds); without one, a tiny fp32 case as a smoke test (plain,
the reference backend and, for the ops, auto on channels-last inputs; 2 rounds). Each op test and each inference
test also checks its output against the float64 reference (a training step changes the model's weights, so its
output is not checked).
"""

import pytest
import torch

from bench import cases, harness

GPU = torch.cuda.is_available()
DEVICE = torch.device("cuda" if GPU else "cpu")
ROUNDS, WARMUP = (10, 2) if GPU else (2, 1)

OP_SHAPE = dict(dtype="bf16", B=2, T=3, V=6890, C=1024) if GPU else dict(dtype="fp32", B=1, T=2, V=16, C=16)
MODEL_SHAPE = dict(dtype="bf16", B=2, T=3, V=6890, C=1024) if GPU else dict(dtype="fp32", B=1, T=2, V=16, C=32)
LIB = [f"lib-{b}" for b in cases.LIB_BACKENDS] + ["lib-auto-cl"]
ATTENTION_IMPLS = ["plain", "sdpa-efficient", "compile"] + LIB if GPU else ["plain", "lib-reference", "lib-auto-cl"]
SPADAIN_IMPLS = ["plain", "compile"] + LIB if GPU else ["plain", "lib-reference", "lib-auto-cl"]
MODEL_IMPLS = ["plain", "compile", "lib-patch", "lib-auto"] if GPU else ["plain", "lib-reference"]


@pytest.fixture(autouse=True, scope="module")
def _one_cpu_thread():
    # Timing on a small shared CPU is noise with several threads; one keeps the smoke runs steady.
    with harness.cpu_threads(None if GPU else 1):
        yield


@pytest.mark.benchmark(timer=harness.synchronized_clock, group="attention")
@pytest.mark.parametrize("pass_", ["fwd", "train"])
@pytest.mark.parametrize("impl_name", ATTENTION_IMPLS)
def test_attention(benchmark, impl_name, pass_):
    case = cases.Case("attention", pass_, **OP_SHAPE)
    err = cases.benchmark_impl(benchmark, cases.AttentionWorkload, case, DEVICE, impl_name,
                               rounds=ROUNDS, warmup_rounds=WARMUP)
    assert err is not None and err <= harness.ERR_TOL[case.dtype], f"{impl_name}: error {err} vs float64"


@pytest.mark.benchmark(timer=harness.synchronized_clock, group="spadain")
@pytest.mark.parametrize("pass_", ["fwd", "train"])
@pytest.mark.parametrize("impl_name", SPADAIN_IMPLS)
def test_spadain(benchmark, impl_name, pass_):
    case = cases.Case("spadain", pass_, **OP_SHAPE)
    err = cases.benchmark_impl(benchmark, cases.SpadainWorkload, case, DEVICE, impl_name,
                               rounds=ROUNDS, warmup_rounds=WARMUP)
    assert err is not None and err <= harness.ERR_TOL[case.dtype], f"{impl_name}: error {err} vs float64"


@pytest.mark.benchmark(timer=harness.synchronized_clock, group="model")
@pytest.mark.parametrize("suite", ["model", "train"])
@pytest.mark.parametrize("impl_name", MODEL_IMPLS)
def test_model(benchmark, impl_name, suite):
    case = cases.Case(suite, "infer" if suite == "model" else "train", **MODEL_SHAPE)
    err = cases.benchmark_impl(benchmark, cases.ModelWorkload, case, DEVICE, impl_name,
                               rounds=ROUNDS, warmup_rounds=WARMUP)
    if suite == "model":
        assert err is not None and err <= harness.MODEL_ERR_TOL[case.dtype], f"{impl_name}: error {err} vs float64"
    else:
        assert err is None
