"""The expected failures of the application: each carries one line naming the file or argument and the problem.

The ``aniformer`` command prints such a failure as ``aniformer <command>: error: <message>`` and exits with status 1
(no traceback unless ``--debug``); so it does with ``OSError``, ``ValueError``, ``KeyError`` and
``FloatingPointError``, which the loaders and the model raise for bad files and shapes.
"""

from __future__ import annotations


class AniformerError(Exception):
    """Base of the application's own expected failures."""


class RunDirectoryError(AniformerError):
    """The output folder of a run (or of an animation) is in use: it holds a run, a concurrent run holds its lock,
    or it holds files the command did not write."""


def refuse_unowned_outputs(out: str, entries, owned, writer: str, earlier: str, overwrite: bool) -> None:
    """RunDirectoryError when the ``entries`` of folder ``out`` hold a file that ``owned(entry)`` rejects (naming up
    to three; ``writer``: who writes the folder, e.g. "animate"), or, without ``overwrite``, any earlier output
    (``earlier`` describes it, e.g. "an earlier animation (12 files)")."""
    foreign = [e for e in entries if not owned(e)]
    if foreign:
        raise RunDirectoryError(f"{out} holds files {writer} did not write ({', '.join(foreign[:3])}"
                                f"{', ...' if len(foreign) > 3 else ''}): choose a new or empty --out")
    if entries and not overwrite:
        raise RunDirectoryError(f"{out} holds {earlier}: replace it with --overwrite or choose another --out")


class CheckpointError(AniformerError, ValueError):
    """A checkpoint that cannot be used: unreadable, damaged (its checksum does not match), not a training
    checkpoint, holding non-finite weights, or contradicting the flags of a resumed run."""


class DivergedError(AniformerError, FloatingPointError):
    """Training produced a non-finite loss or non-finite weights; the last good checkpoint is kept."""
