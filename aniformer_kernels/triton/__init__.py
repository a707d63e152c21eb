"""Triton backend (priority 10). Each op module (``attention``, ``spadain``) registers itself with
:mod:`aniformer_kernels._dispatch` on import; the kernels live in private modules (``_flash``, ``_chunked*``,
``_pv_gluon``, ``_scaled_half``, ``_spadain_kernels``) behind plain-torch launchers, and every per-shape choice of the
attention is made in :mod:`.heuristics`."""
