"""Triton backend (priority 10). Each op module registers itself with :mod:`aniformer_kernels._dispatch` on import;
kernels live in private modules (``_flash``, ``_chunked``) behind plain-torch launchers."""
