"""pytest-benchmark: vertex attention, forward and forward + backward, every comparator and library backend.

Regression tracking on a GPU::

    python -m pytest bench/test_bench_attention.py --benchmark-autosave
    python -m pytest bench/test_bench_attention.py --benchmark-compare --benchmark-compare-fail=median:10%

The timer waits for the GPU (``synchronized_clock``); inputs rotate over two sets. On a GPU the case is the headline
(B = 2, T = 3, V = 6,890, C = 1024, bf16, 10 rounds); without one, a tiny fp32 case as a smoke test (plain and the
reference backend, and auto on channels-last inputs, 2 rounds). Each test also checks the output against the float64 reference.
"""

import pytest

from bench import cases, harness
from bench.conftest import DEVICE, GPU, ROUNDS, WARMUP

pytestmark = pytest.mark.benchmark(timer=harness.synchronized_clock, group="attention")

SHAPE = dict(dtype="bf16", B=2, T=3, V=6890, C=1024) if GPU else dict(dtype="fp32", B=1, T=2, V=16, C=16)
IMPLS = (["plain", "sdpa-efficient", "compile"] + [f"lib-{b}" for b in cases.LIB_BACKENDS] + ["lib-auto-cl"]
         if GPU
         else ["plain", "lib-reference", "lib-auto-cl"])


@pytest.mark.parametrize("pass_", ["fwd", "train"])
@pytest.mark.parametrize("impl_name", IMPLS)
def test_attention(benchmark, impl_name, pass_):
    case = cases.Case("attention", pass_, **SHAPE)
    err = cases.benchmark_impl(benchmark, cases.AttentionWorkload, case, DEVICE, impl_name,
                               rounds=ROUNDS, warmup_rounds=WARMUP)
    assert err is not None and err <= harness.ERR_TOL[case.dtype], f"{impl_name}: error {err} vs float64"
