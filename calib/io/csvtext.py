"""Reading a headed CSV file as text and rows, with the project's one-line errors (file, line, column)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Sequence

from calib.errors import InputError
from calib.io.inputfile import open_regular

Records = list[tuple[int, list[str]]]  # (file line, cells) per data row


def finite_float(cell: str, *, path: str, line: int, column: str) -> float:
    """A cell as a finite float; InputError naming the line and column when it is no number or not finite."""
    try:
        value = float(cell)
    except ValueError:
        raise InputError(f"'{cell}' is not a number", path=path, line=line, column=column) from None
    if not math.isfinite(value):
        raise InputError(f"'{cell}' is not a finite number", path=path, line=line, column=column)
    return value


def read_text(path: str | Path, *, kind: str = "CSV") -> str:
    """The file as UTF-8 text (a BOM is dropped). NUL bytes, undecodable bytes and I/O errors are InputErrors;
    ``kind`` names the format in the NUL message."""
    path_s = str(path)
    try:
        with open_regular(path) as fh:
            raw = fh.read()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path_s) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError("not UTF-8 text", path=path_s, line=raw[: exc.start].count(b"\n") + 1) from None
    if "\x00" in text:
        raise InputError(f"NUL byte in a {kind} file", path=path_s, line=text[: text.index("\x00")].count("\n") + 1)
    return text


def read_rows(
    path: str | Path, required: Sequence[str], *, empty_message: str = "empty file: a header row is required"
) -> tuple[str, list[str], Records]:
    """The text, the header (stripped names) and every row after it with its file line, as the csv module splits
    them (rows of any width, blank ones as ``[]``); every ``required`` column must be in the header."""
    path_s = str(path)
    text = read_text(path)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise InputError(empty_message, path=path_s, line=1) from None
    except csv.Error as exc:
        raise InputError(f"malformed CSV: {exc}", path=path_s, line=1) from None
    for name in required:
        if name not in header:
            raise InputError("required column is missing from the header", path=path_s, line=1, column=name)
    try:
        records = [(reader.line_num, cells) for cells in reader]
    except csv.Error as exc:
        raise InputError(f"malformed CSV: {exc}", path=path_s, line=reader.line_num) from None
    return text, header, records


def read_records(
    path: str | Path, required: Sequence[str], *, empty_message: str = "empty file: a header row is required"
) -> tuple[list[str], Records]:
    """Header (stripped names) and every data row with its file line. Every row must have the header's width;
    every ``required`` column must be in the header."""
    _, header, records = read_rows(path, required, empty_message=empty_message)
    for line, cells in records:
        if len(cells) != len(header):
            msg = "blank line inside the data" if not cells else f"expected {len(header)} fields, found {len(cells)}"
            raise InputError(msg, path=str(path), line=line)
    return header, records
