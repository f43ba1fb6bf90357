"""Helpers for the tests that corrupt a file and check where the reader's InputError points."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Callable

import pytest

from calib.errors import InputError


def source_rows(path: Path) -> list[dict[str, str]]:
    """A source CSV's rows, by the csv module, keyed by its header."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def set_cell(path: Path, line: int, column: str, value: str) -> None:
    """Rewrite one cell of a CSV: file line ``line`` (1 = the header), the column named ``column``."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    rows[line - 1][rows[0].index(column)] = value
    with open(path, "w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)


def edit_line(path: Path, line: int, old: str, new: str) -> None:
    """Replace ``old`` by ``new`` in file line ``line`` (1-based) of a text file, which must hold it."""
    lines = path.read_text().splitlines(keepends=True)
    assert old in lines[line - 1], (path, line, old)
    lines[line - 1] = lines[line - 1].replace(old, new)
    path.write_text("".join(lines))


def replace_line(path: Path, line: int, text: str) -> None:
    """Put ``text`` in place of file line ``line`` (1-based) of a text file."""
    lines = path.read_text().splitlines(keepends=True)
    lines[line - 1] = text + "\n"
    path.write_text("".join(lines))


def refusal(
    read: Callable[..., object], *args: object, match: str | None = None
) -> tuple[str | None, int | None, str | None]:
    """Where ``read(*args)`` raises its InputError (whose message matches ``match``, if given): (path, line,
    column)."""
    with pytest.raises(InputError, match=match) as info:
        read(*args)
    return info.value.path, info.value.line, info.value.column
