"""User-facing errors: the CLI prints these as one line, without a traceback."""

from __future__ import annotations

from pathlib import Path


def first_line(exc: BaseException) -> str:
    """An exception's message, its first line only (a library's messages can run over many),
    or its type's name when it has none."""
    text = str(exc)
    return text.splitlines()[0] if text.strip() else type(exc).__name__


class ConquerError(Exception):
    """An error caused by input or environment, with a message meant for the user."""


class ConfigError(ConquerError):
    """A config file is missing, malformed, or has unknown keys / wrongly typed values."""


class DataError(ConquerError):
    """An input data file is unreadable or corrupt.

    The message names the file and, where it applies, the byte offset of the problem.
    """

    def __init__(self, message: str, path: str | Path | None = None, offset: int | None = None):
        self.path = None if path is None else str(path)
        self.offset = offset
        where = ""
        if self.path is not None:
            where = f"{self.path}"
            if offset is not None:
                where += f" at byte {offset}"
            where += ": "
        super().__init__(where + message)
        self.reason = message


class CacheMismatchError(ConquerError):
    """A cache was built with another voxel config or schema version."""
