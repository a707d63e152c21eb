"""AniFormer (Chen et al., BMVC 2021): the model, built on the ops of :mod:`aniformer_kernels`.

``AniFormer(...)(driving (N, T, 3, Vd), target (N, 3, Vt)) -> (N, T, 3, Vt)``; ``from_public_checkpoint`` loads a
checkpoint of the public code into it (``convert_public_state_dict`` maps the keys only).

The names are resolved on first use (PEP 562), so ``import aniformer.data`` or the CLI's ``--help`` do not pay for
importing ``aniformer_kernels`` and its GPU backends.
"""

_EXPORTS = {
    "AniFormer": "model",
    "convert_public_state_dict": "convert",
    "from_public_checkpoint": "convert",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'aniformer' has no attribute {name!r}")
    from importlib import import_module
    value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
