"""pytest-benchmark: SPAdaIN (+ReLU), forward and forward + backward, the eager comparator and every backend.

Regression tracking on a GPU: ``python -m pytest bench/test_bench_spadain.py --benchmark-autosave``, later
``--benchmark-compare --benchmark-compare-fail=median:10%``. GPU case: B = 2, T = 3, V = 6,890, C = 1024, bf16,
10 rounds; without a GPU a tiny fp32 smoke case (plain, reference, and auto on channels-last inputs, 2 rounds).
Outputs are checked against float64.
"""

import pytest

from bench import cases, harness
from bench.conftest import DEVICE, GPU, ROUNDS, WARMUP

pytestmark = pytest.mark.benchmark(timer=harness.synchronized_clock, group="spadain")

SHAPE = dict(dtype="bf16", B=2, T=3, V=6890, C=1024) if GPU else dict(dtype="fp32", B=1, T=2, V=16, C=16)
IMPLS = (["plain", "compile"] + [f"lib-{b}" for b in cases.LIB_BACKENDS] + ["lib-auto-cl"] if GPU
         else ["plain", "lib-reference", "lib-auto-cl"])


@pytest.mark.parametrize("pass_", ["fwd", "train"])
@pytest.mark.parametrize("impl_name", IMPLS)
def test_spadain(benchmark, impl_name, pass_):
    case = cases.Case("spadain", pass_, **SHAPE)
    err = cases.benchmark_impl(benchmark, cases.SpadainWorkload, case, DEVICE, impl_name,
                               rounds=ROUNDS, warmup_rounds=WARMUP)
    assert err is not None and err <= harness.ERR_TOL[case.dtype], f"{impl_name}: error {err} vs float64"
