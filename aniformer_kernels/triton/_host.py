"""Host-side integer helpers of the Triton launchers.

``triton.cdiv`` and ``triton.next_power_of_2`` are ``constexpr_function``s since triton 3.6: called from Python
they go through the JIT's call path, ~7 us a call on this project's CPUs against ~0.1 us for the arithmetic. The
launchers call them per chunk and per launch (grids, splits, wave fill, block sizes), and in eager mode that host
time adds to the forward (an eager C = 512 forward with the Gluon PV step on an H100: 1.97 ms with the triton
helpers and uncached plans, 1.63 ms with these, 1.58 ms as a CUDA graph).
"""


def cdiv(a: int, b: int) -> int:
    """Ceil of a / b for Python ints (b > 0)."""
    return -(-a // b)


def next_power_of_2(n: int) -> int:
    """The smallest power of two >= n for n >= 1 (``triton.next_power_of_2``'s value, also a constexpr_function)."""
    return n if n <= 1 else 1 << (n - 1).bit_length()
