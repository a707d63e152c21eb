"""CUDA C++ backend: kernels in ``csrc/``, built into ``aniformer_kernels._C`` by setup.py or JIT-built on first use
(see :mod:`aniformer_kernels.cuda.spadain`)."""
