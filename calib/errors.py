"""The one exception hierarchy of OLUC.

Every error a user can cause derives from :class:`OlucError`; the CLI turns it into one line on stderr and exit 2.
"""

from __future__ import annotations

from pathlib import Path


class OlucError(Exception):
    """Base of every error OLUC raises on purpose."""


class InputError(OlucError, ValueError):
    """Bad input data: names the file and, where known, the line and column."""

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        line: int | None = None,
        column: str | None = None,
    ) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        self.column = column
        self.reason = message
        super().__init__(self._format())

    def _format(self) -> str:
        where = ""
        if self.path is not None:
            where = self.path
            if self.line is not None:
                where += f":{self.line}"
        if self.column is not None:
            where += f"{' ' if where else ''}column '{self.column}'"
        return f"{where}: {self.reason}" if where else self.reason


class ConfigError(InputError):
    """A bad configuration file (``site.toml``, ``clock.toml``): names the file, the line where known, and the key.

    An :class:`InputError` too, so that callers catching bad input keep working; ``column`` holds the key.
    """

    def __init__(self, message: str, *, path: str | Path | None = None, line: int | None = None,
                 key: str | None = None) -> None:
        self.key = key
        super().__init__(message, path=path, line=line, column=key)

    def _format(self) -> str:
        where = "" if self.path is None else self.path + ("" if self.line is None else f":{self.line}")
        if self.key is not None:
            where += f"{' ' if where else ''}key '{self.key}'"
        return f"{where}: {self.reason}" if where else self.reason


class ModelError(OlucError):
    """A model file that is corrupt, of another version, or does not fit the data."""


class AlignmentError(OlucError):
    """Two streams (mocap and UWB) that do not overlap or do not agree."""


class OutputError(OlucError):
    """An output that cannot be written: a read-only or full file system, no permission, a directory where a file
    is wanted or the reverse, or a directory the command may not replace. Names the path the user gave."""

    def __init__(self, reason: str, *, path: str | Path) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")
