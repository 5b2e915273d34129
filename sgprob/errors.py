"""Exceptions raised by sgprob.

Every problem with user input (a file, a field, an argument) is reported as a subclass of
:class:`SgprobError`, so that callers - and the command line - can catch one type and show a
one-line message. Library bugs are left to surface as ordinary Python exceptions.
"""

from __future__ import annotations

from os import PathLike


class SgprobError(Exception):
    """Base class of every error that sgprob reports about its input."""


class FormatError(SgprobError, ValueError):
    """A file or an in-memory document does not follow its format.

    The message names the file and, where known, the line (text formats) or the field
    (JSON, NPZ), e.g. ``walk.amc:812: bone 'lfemur' expects 3 values, got 2``.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | PathLike | None = None,
        line: int | None = None,
        field: str | None = None,
    ):
        self.path = None if path is None else str(path)
        self.line = line
        self.field = field
        self.reason = message
        super().__init__(self._render())

    def _render(self) -> str:
        where = self.path or "<input>"
        if self.line is not None:
            where = f"{where}:{self.line}"
        if self.field is not None:
            where = f"{where}: field '{self.field}'"
        return f"{where}: {self.reason}"


class InputError(SgprobError, ValueError):
    """An argument has the wrong shape, value or type (not a file problem)."""


class DataNotFoundError(SgprobError, FileNotFoundError):
    """A motion-capture file could not be found locally, in the cache, or downloaded."""
