"""pytest-benchmark: AniFormer inference and one training step (forward, MSE, backward, Adam), plain PyTorch vs
this library (``lib-patch``: ``patch()`` on the plain model; ``lib-<backend>``: ``aniformer.model.AniFormer``).

Regression tracking on a GPU: ``python -m pytest bench/test_bench_model.py --benchmark-autosave``, later
``--benchmark-compare --benchmark-compare-fail=median:10%``. GPU case: B = 2, T = 3, V = 6,890, width 1024, bf16,
10 rounds; without a GPU a tiny fp32 smoke case (width 32, V = 16; plain and the reference backend, 2 rounds).
Inference outputs are checked against the float64 model (a training step changes its weights, so it is not).
"""

import pytest

from bench import cases, harness
from bench.conftest import DEVICE, GPU, ROUNDS, WARMUP

pytestmark = pytest.mark.benchmark(timer=harness.synchronized_clock, group="model")

SHAPE = dict(dtype="bf16", B=2, T=3, V=6890, C=1024) if GPU else dict(dtype="fp32", B=1, T=2, V=16, C=32)
IMPLS = (["plain", "compile", "lib-patch", "lib-auto"] if GPU else ["plain", "lib-reference"])


@pytest.mark.parametrize("suite", ["model", "train"])
@pytest.mark.parametrize("impl_name", IMPLS)
def test_model(benchmark, impl_name, suite):
    case = cases.Case(suite, "infer" if suite == "model" else "train", **SHAPE)
    err = cases.benchmark_impl(benchmark, cases.ModelWorkload, case, DEVICE, impl_name,
                               rounds=ROUNDS, warmup_rounds=WARMUP)
    if suite == "model":
        assert err is not None and err <= harness.MODEL_ERR_TOL[case.dtype], f"{impl_name}: error {err} vs float64"
    else:
        assert err is None
