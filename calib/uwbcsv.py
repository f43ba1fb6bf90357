"""UWB CSV reader and writer (BRIEF sec. 2), and the one entry point that reads any measurement file."""

from __future__ import annotations

import csv
import io
import logging
import math
from pathlib import Path
from typing import Iterable

import numpy as np

from calib.atomic import write_text_atomic
from calib.errors import InputError
from calib.measurement import COLUMNS, DERIVED_COLUMNS, UwbTable

log = logging.getLogger(__name__)


def _parse_float(cell: str, *, path: str, line: int, column: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise InputError(f"'{cell}' is not a number", path=path, line=line, column=column) from None
    if not math.isfinite(value):
        raise InputError(f"'{cell}' is not a finite number", path=path, line=line, column=column)
    return value


class _RowError(Exception):
    def __init__(self, err: InputError) -> None:
        self.err = err


def read_uwb_csv(path: str | Path, *, drop_bad_rows: bool = False, text: str | None = None) -> UwbTable:
    """Read a UWB CSV file.

    Raises InputError naming file, line and column for a missing required column, a non-number, NaN or inf,
    a missing required value, a label other than 0/1, a ragged row, or ``t`` going backwards for one tag.
    With ``drop_bad_rows`` bad rows are dropped instead and their count is logged as a warning.
    ``text`` reads from a string instead of the file (``path`` still names it in messages).
    """
    path_s = str(path)
    if text is None:
        try:
            with open(path, "rb") as fh:
                raw = fh.read()
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror}", path=path_s) from None
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            line = raw[: exc.start].count(b"\n") + 1
            raise InputError("not UTF-8 text", path=path_s, line=line) from None
    if "\x00" in text:
        line = text[: text.index("\x00")].count("\n") + 1
        raise InputError("NUL byte in a CSV file", path=path_s, line=line)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        raise InputError("empty file: a header row is required", path=path_s, line=1) from None
    except csv.Error as exc:
        raise InputError(f"malformed CSV: {exc}", path=path_s, line=1) from None
    header = [h.strip() for h in header]
    seen: set[str] = set()
    for name in header:
        if name == "":
            raise InputError("empty column name in the header", path=path_s, line=1)
        if name in seen:
            raise InputError("duplicate column in the header", path=path_s, line=1, column=name)
        seen.add(name)
    for name, spec in COLUMNS.items():
        if spec.required and name not in seen:
            raise InputError("required column is missing from the header", path=path_s, line=1, column=name)

    known = [(i, n) for i, n in enumerate(header) if n in COLUMNS]
    extra = [(i, n) for i, n in enumerate(header) if n not in COLUMNS and n not in DERIVED_COLUMNS]
    values: dict[str, list] = {n: [] for _, n in known}
    extras: dict[str, list[str]] = {n: [] for _, n in extra}
    last_t: dict[str, tuple[float, int]] = {}
    tag_idx = header.index("tag") if "tag" in seen else None
    t_idx = header.index("t") if "t" in seen else None
    dropped = 0
    ncol = len(header)

    def parse_row(cells: list[str], line: int) -> tuple[list, list[str]]:
        if len(cells) != ncol:
            raise _RowError(InputError(f"expected {ncol} fields, found {len(cells)}", path=path_s, line=line))
        row: list = []
        for i, name in known:
            cell = cells[i].strip()
            spec = COLUMNS[name]
            if cell == "":
                if spec.required:
                    raise _RowError(InputError("required value is empty", path=path_s, line=line, column=name))
                row.append(math.nan if spec.kind == "float" else (-1 if spec.kind == "label" else ""))
            elif spec.kind == "float":
                try:
                    row.append(_parse_float(cell, path=path_s, line=line, column=name))
                except InputError as exc:
                    raise _RowError(exc) from None
            elif spec.kind == "label":
                if cell not in ("0", "1"):
                    raise _RowError(InputError(f"'{cell}' is not 0 or 1", path=path_s, line=line, column=name))
                row.append(int(cell))
            else:
                row.append(cell)
        return row, [cells[i] for i, _ in extra]

    line = 1
    try:
        for cells in reader:
            line = reader.line_num
            if not cells or (len(cells) == 1 and cells[0].strip() == ""):
                if drop_bad_rows:
                    dropped += 1
                    continue
                raise InputError("blank line inside the data", path=path_s, line=line)
            try:
                row, ext = parse_row(cells, line)
                if t_idx is not None and cells[t_idx].strip() != "":
                    t = float(cells[t_idx])
                    tag = cells[tag_idx].strip() if tag_idx is not None else ""
                    prev = last_t.get(tag)
                    if prev is not None and t < prev[0]:
                        raise _RowError(
                            InputError(
                                f"time goes backwards ({t!r} s after {prev[0]!r} s on line {prev[1]})",
                                path=path_s, line=line, column="t",
                            )
                        )
                    last_t[tag] = (t, line)
            except _RowError as exc:
                if drop_bad_rows:
                    dropped += 1
                    continue
                raise exc.err from None
            for (_, name), v in zip(known, row):
                values[name].append(v)
            for (_, name), v in zip(extra, ext):
                extras[name].append(v)
    except csv.Error as exc:
        raise InputError(f"malformed CSV: {exc}", path=path_s, line=reader.line_num or line) from None

    if dropped:
        log.warning("%s: dropped %d bad row(s) on request", path_s, dropped)
    table = UwbTable.from_arrays(extra=extras, source=path_s, **values)
    return table.derive_powers()


def _fmt_float(x: float) -> str:
    return "" if not math.isfinite(x) else repr(float(x))


def write_uwb_csv(table: UwbTable, path: str | Path) -> None:
    """Write a UWB CSV: known columns in canonical order, then extras. Missing values are empty cells."""
    text = format_uwb_csv(table)
    write_text_atomic(path, text)


def format_uwb_csv(table: UwbTable) -> str:
    names = [n for n in COLUMNS if n in table.columns]
    extra_names = list(table.extra)
    rng = table.range_m
    if not np.all(np.isfinite(rng)):
        bad = int(np.flatnonzero(~np.isfinite(rng))[0])
        raise InputError(f"row {bad}: range_m must be a finite number", path=table.source, column="range_m")
    formatted: list[list[str]] = []
    for name in names:
        arr = table.columns[name]
        kind = COLUMNS[name].kind
        if kind == "float":
            formatted.append([_fmt_float(v) for v in arr.tolist()])
        elif kind == "label":
            formatted.append(["" if v < 0 else str(int(v)) for v in arr.tolist()])
        else:
            formatted.append([str(v) for v in arr.tolist()])
    for name in extra_names:
        formatted.append([str(v) for v in table.extra[name].tolist()])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names + extra_names)
    if formatted and len(table):
        w.writerows(zip(*formatted))
    return buf.getvalue()


def read_measurements(path: str | Path, **kwargs) -> UwbTable:
    """Read any measurement file: a UWB CSV, a recording (``*.log``), or a run directory."""
    p = Path(path)
    if p.is_dir():
        for name in ("uwb.csv", "uwb.log"):
            if (p / name).exists():
                return read_measurements(p / name, **kwargs)
        raise InputError("run directory holds neither uwb.csv nor uwb.log", path=p)
    if p.suffix == ".log":
        from calib.recording import read_recording

        return read_recording(p)
    return read_uwb_csv(p, **kwargs)


def read_many(paths: Iterable[str | Path]) -> list[UwbTable]:
    return [read_measurements(p) for p in paths]
