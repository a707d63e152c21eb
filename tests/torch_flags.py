"""Set a torch backend flag for a block and restore it (pytest 9.2's monkeypatch cannot: these flags are properties
of a module object, not entries of its __dict__, so its undo tries to delete them)."""

import contextlib

import torch


@contextlib.contextmanager
def matmul_tf32(enabled: bool):
    old = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = old
