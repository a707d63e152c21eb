"""Host-side integer helpers of the Triton launchers.

``triton.cdiv`` is a ``constexpr_function`` since triton 3.6: called from Python it goes through the JIT's call
path, ~7 us a call on this project's CPUs against ~0.1 us for the arithmetic. The launchers call it per chunk and
per launch (grids, splits, wave fill), and in eager mode that host time adds to the forward. An eager C = 512
forward with the Gluon PV step took 1.97 ms on an H100, where its CUDA graph took 1.58 ms (twenty-fifth session).
"""


def cdiv(a: int, b: int) -> int:
    """Ceil of a / b for Python ints (b > 0)."""
    return -(-a // b)
