"""The benchmark suite: ``python -m bench {attention,spadain,model,train,all}`` (see ``bench/__main__.py``),
the pytest-benchmark file ``tests/test_bench_suites.py``; results go to ``./bench-results/<gpu>/`` (or ``--out``).

Without a CUDA device the Triton backends can only run under Triton's interpreter, whose switch must be set
before ``aniformer_kernels`` (and with it every kernel module) is first imported; as in ``tests/conftest.py``,
that is done here, so the CPU mode of the suite exercises the same backends as the CPU tests.
"""

import os

import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")
