"""The launchers' host-side integer helpers give triton's values (they replace its constexpr_functions on the host
path, see aniformer_kernels/triton/_host.py)."""

import triton

from aniformer_kernels.triton._host import cdiv, next_power_of_2


def test_helpers_match_triton():
    assert [next_power_of_2(n) for n in range(70_000)] == [triton.next_power_of_2(n) for n in range(70_000)]
    pairs = [(a, b) for a in range(0, 5_000, 7) for b in (1, 2, 3, 16, 32, 64, 100, 128, 132, 8192)]
    assert [cdiv(a, b) for a, b in pairs] == [triton.cdiv(a, b) for a, b in pairs]

