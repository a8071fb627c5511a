"""Errors that reach the user as one line: what went wrong, where, and what to do.

Command-line tools catch :class:`LhdynError` and print ``lhdyn: error: <where>: <what> (<hint>)`` with
exit code 2, never a traceback. The policy: input from the user (flags, files, bags, datasets, checkpoints)
is checked where it is parsed and refused with a subclass below; any other exception (a ``ValueError`` of a
NumPy shape, a ``KeyError``) is a bug and reaches the user with its traceback.
"""
from __future__ import annotations


class LhdynError(Exception):
    """A user-facing failure. ``where`` is a file, topic or parameter; ``hint`` says what to do."""

    exit_code = 2

    def __init__(self, what: str, where: str | None = None, hint: str | None = None):
        self.what = what
        self.where = where
        self.hint = hint
        super().__init__(self.line())

    def line(self) -> str:
        text = f"{self.where}: {self.what}" if self.where else self.what
        if self.hint:
            text += f" ({self.hint})"
        return text


class DataError(LhdynError):
    """Bad or unusable input data: a bag, a CSV file, a dataset directory.

    ``where`` names the file and, when known, the topic: ``flight.mcap [/odom]``.
    """

    def __init__(self, what: str, path=None, topic: str | None = None, hint: str | None = None):
        where = None
        if path is not None:
            where = str(path) + (f" [{topic}]" if topic else "")
        elif topic:
            where = topic
        self.path = path
        self.topic = topic
        super().__init__(what, where, hint)


class ModelError(LhdynError):
    """A missing, corrupt or incompatible model checkpoint."""


class TrainingError(LhdynError):
    """Training cannot go on (non-finite loss, empty split, ...)."""


class UsageError(LhdynError):
    """A bad command-line argument or option value; ``where`` names the flag (``--rate``)."""
