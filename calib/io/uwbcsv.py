"""UWB CSV reader and writer (BRIEF sec. 2), and the one entry point that reads any measurement file."""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.io.atomic import write_text_atomic
from calib.io.csvblocks import (
    Fields,
    TextBlock,
    check_text,
    column_cells,
    cut_reason,
    floats,
    loadtxt_columns,
    open_bytes,
    split_fields,
    strings,
    text_blocks,
    warn_cut,
)
from calib.io.csvtext import finite_float
from calib.records import dw1000
from calib.records.measurement import COLUMNS, DERIVED_COLUMNS, ColumnSpec, UwbTable

log = logging.getLogger(__name__)


# Value limits per column, beyond the finiteness every number needs (what a DW1000 can report: calib.records.dw1000).
LIMITS: dict[str, tuple[float, float, str]] = {
    "range_m": (*dw1000.CSV_RANGE_M_LIMITS, "m"),
    "rss_dbm": (*dw1000.POWER_DBM_LIMITS, "dBm"),
    "fppl_dbm": (*dw1000.POWER_DBM_LIMITS, "dBm"),
    "rxpacc": (dw1000.RXPACC_MIN, math.inf, ""),
    **{name: (0.0, math.inf, "") for name in ("fp_ampl1", "fp_ampl2", "fp_ampl3", "cir_pwr")},
}


def _parse_float(cell: str, *, path: str, line: int, column: str) -> float:
    value = finite_float(cell, path=path, line=line, column=column)
    limits = LIMITS.get(column)
    if limits is not None and not limits[0] <= value <= limits[1]:
        lo, hi, unit = limits
        what = f"[{lo:g}, {hi:g}]{' ' + unit if unit else ''}" if math.isfinite(hi) else f">= {lo:g}"
        raise InputError(f"'{cell}' is out of {what}: not a value a DW1000 reports", path=path, line=line,
                         column=column)
    return value


class _RowError(Exception):
    def __init__(self, err: InputError) -> None:
        self.err = err


def read_uwb_csv(path: str | Path, *, drop_bad_rows: bool = False, text: str | None = None) -> UwbTable:
    """Read a UWB CSV file.

    Raises InputError naming file, line and column for a missing required column, a non-number, NaN or inf, a
    value out of what a DW1000 reports (:data:`LIMITS`), a missing required value, a label other than 0/1, a ragged
    row, or ``t`` going backwards for one tag. With ``drop_bad_rows`` bad rows are dropped instead and their count is
    logged as a warning. A last row cut short (no line end; see :mod:`calib.io.csvblocks`) is dropped with a warning.
    ``text`` reads from a string instead of the file (``path`` still names it in messages).
    Read block-wise and column-wise: memory about the table's size plus a few blocks.
    """
    path_s = str(path)
    data = None
    if text is not None:
        try:
            data = text.encode("utf-8")
        except UnicodeEncodeError:  # lone surrogates: only the exact reader takes such a string
            reader = _Reader(path_s, drop_bad_rows)
            reader.exact_text(text, 1, terminated=text.endswith(("\n", "\r")))
            return reader.finish()
    fh = open_bytes(path) if data is None else None
    with fh if fh is not None else contextlib.nullcontext():
        check_text(path_s, fh, data)
        reader = _Reader(path_s, drop_bad_rows)
        for block in text_blocks(fh, data):
            reader.feed(block)
        return reader.finish()


class _Reader:
    """State of one read: header, the per-tag last time, the columns read so far."""

    def __init__(self, path_s: str, drop_bad_rows: bool) -> None:
        self.path = path_s
        self.drop = drop_bad_rows
        self.header: list[str] | None = None
        self.dropped = 0
        self.last_t: dict[str, tuple[float, int]] = {}
        self.parts: list[dict[str, np.ndarray]] = []
        self.exact_rest: list[bytes] = []  # from the first block with a quote on, read by the exact reader
        self.exact_from: tuple[int, bool] | None = None

    # -- header --------------------------------------------------------------------------------------------------

    def set_header(self, header: list[str]) -> None:
        path_s = self.path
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
        self.header = header
        self.ncol = len(header)
        self.known = [(i, n) for i, n in enumerate(header) if n in COLUMNS]
        self.extra = [(i, n) for i, n in enumerate(header) if n not in COLUMNS and n not in DERIVED_COLUMNS]
        self.tag_idx = header.index("tag") if "tag" in seen else None
        self.t_idx = header.index("t") if "t" in seen else None

    # -- blocks --------------------------------------------------------------------------------------------------

    def feed(self, block: TextBlock) -> None:
        if self.exact_from is not None or not block.plain:
            if self.exact_from is None:
                self.exact_from = (block.line, False)
            self.exact_rest.append(block.data)
            return
        data, line = block.data, block.line
        if line == 1:
            if data.startswith(b"\xef\xbb\xbf"):
                data = data[3:]
            if not data:
                return  # no header: finish() says the file is empty
            cut = data.find(b"\n") + 1 or len(data)
            head = data[:cut].decode("utf-8").rstrip("\r\n")
            self.set_header(head.split(",") if head else [])
            data, line = data[cut:], 2
        tail = b""
        if block.final and not block.terminated:
            cut = data.rfind(b"\n") + 1
            data, tail = data[:cut], data[cut:]
        if data:
            self._whole_lines(data, line)
        if tail:
            self._rows([(line + data.count(b"\n"), tail.decode("utf-8").split(","))], last_cut=True)

    def _whole_lines(self, data: bytes, line: int) -> None:
        fields = split_fields(data, self.ncol, line)
        cols = _fast_columns(self, fields) if fields is not None else None
        if cols is not None:
            self.parts.append(cols)
            return
        rows = csv.reader(io.StringIO(data.decode("utf-8"), newline=""))
        self._rows(((line + rows.line_num - 1, cells) for cells in rows), last_cut=False)

    def exact_text(self, text: str, line: int, *, terminated: bool) -> None:
        """Rows of ``text`` (from file line ``line``) by the csv module: quoted fields may span lines."""
        if text.startswith("\ufeff") and line == 1:
            text = text[1:]
        reader = csv.reader(io.StringIO(text, newline=""))
        try:
            if self.header is None:
                try:
                    self.set_header(next(reader))
                except StopIteration:
                    raise InputError("empty file: a header row is required", path=self.path, line=1) from None
            rows = ((line + reader.line_num - 1, cells) for cells in reader)
            self._rows(_mark_last(rows, not terminated), last_cut=True)
        except csv.Error as exc:
            raise InputError(f"malformed CSV: {exc}", path=self.path, line=line + max(reader.line_num - 1, 0)) from None

    def finish(self) -> UwbTable:
        if self.exact_from is not None:
            start, _ = self.exact_from
            data = b"".join(self.exact_rest)
            self.exact_rest = []
            self.exact_text(data.decode("utf-8"), start, terminated=data.endswith((b"\n", b"\r")))
        if self.header is None:
            raise InputError("empty file: a header row is required", path=self.path, line=1)
        if self.dropped:
            log.warning("%s: dropped %d bad row(s) on request", self.path, self.dropped)
        return _table(self).derive_powers()

    # -- the exact row rules ---------------------------------------------------------------------------------------

    def _rows(self, rows, *, last_cut: bool) -> None:
        """Rows by the exact rules. With ``last_cut`` a row given as (line, cells, True) is the file's last and
        has no line end: it is dropped as cut (with a warning) where it looks cut or fails a check."""
        values: dict[str, list] = {n: [] for _, n in self.known}
        extras: dict[str, list[str]] = {n: [] for _, n in self.extra}
        for item in rows:
            line, cells = item[0], item[1]
            unterminated = last_cut and (len(item) == 2 or item[2])
            if unterminated:
                row = self._last_row(cells, line)
                if row is None:
                    continue
                got, ext = row
            else:
                try:
                    got, ext = self._row(cells, line)
                    failed = None
                except _RowError as exc:
                    if self.drop:
                        self.dropped += 1
                        continue
                    failed = exc.err
                if failed is not None:
                    # Raised outside the handler: inside it, the error's context would be the _RowError that holds
                    # it, a cycle that Dask's and multiprocessing's traceback pickling recurse on without end.
                    raise failed
            for (_, name), v in zip(self.known, got):
                values[name].append(v)
            for (_, name), v in zip(self.extra, ext):
                extras[name].append(v)
            if len(values["range_m"]) >= _ROWS_PER_PART:  # Python lists cost ~4x numpy's memory: flush often
                self.parts.append(_lists_to_columns(values, extras))
                values = {n: [] for n in values}
                extras = {n: [] for n in extras}
        self.parts.append(_lists_to_columns(values, extras))

    def _last_row(self, cells: list[str], line: int):
        assert self.header is not None  # rows are read only once the header is
        numeric_last = len(cells) <= self.ncol and COLUMNS.get(self.header[len(cells) - 1] if cells else "",
                                                               _NO_SPEC).kind == "float"
        why = cut_reason(cells, self.ncol, numeric_last)
        if why is None:
            try:
                return self._row(cells, line)
            except _RowError as exc:
                why = f"fails its checks ({exc.err.reason})"
        warn_cut(self.path, line, why)
        return None

    def _row(self, cells: list[str], line: int) -> tuple[list, list[str]]:
        path_s = self.path
        if not cells or (len(cells) == 1 and cells[0].strip() == ""):
            raise _RowError(InputError("blank line inside the data", path=path_s, line=line))
        if len(cells) != self.ncol:
            raise _RowError(InputError(f"expected {self.ncol} fields, found {len(cells)}", path=path_s, line=line))
        row: list = []
        for i, name in self.known:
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
        if self.t_idx is not None and cells[self.t_idx].strip() != "":
            t = float(cells[self.t_idx])
            tag = cells[self.tag_idx].strip() if self.tag_idx is not None else ""
            prev = self.last_t.get(tag)
            if prev is not None and t < prev[0]:
                raise _RowError(InputError(f"time goes backwards ({t!r} s after {prev[0]!r} s on line {prev[1]})",
                                           path=path_s, line=line, column="t"))
            self.last_t[tag] = (t, line)
        return row, [cells[i] for i, _ in self.extra]


_NO_SPEC = ColumnSpec("str")
_ROWS_PER_PART = 65536


def _mark_last(rows: Iterator[tuple[int, list[str]]], flag: bool) -> Iterator[tuple[int, list[str], bool]]:
    """The rows, the last one marked with ``flag`` (whether it is an unterminated last row)."""
    prev = None
    for row in rows:
        if prev is not None:
            yield prev[0], prev[1], False
        prev = row
    if prev is not None:
        yield prev[0], prev[1], flag


_DTYPES = {"float": np.float64, "label": np.int8, "str": object}


def _lists_to_columns(values: dict[str, list], extras: dict[str, list[str]]) -> dict[str, np.ndarray]:
    cols = {n: np.asarray(v, dtype=_DTYPES[COLUMNS[n].kind]).reshape(-1) for n, v in values.items()}
    cols.update({f"extra:{n}": np.asarray(v, dtype=object).reshape(-1) for n, v in extras.items()})
    return cols


def _table(reader: _Reader) -> UwbTable:
    """The parts end to end; each column's parts are dropped once joined, to keep the peak low."""
    parts = reader.parts
    cols: dict[str, np.ndarray] = {}
    keys = [n for _, n in reader.known] + [f"extra:{n}" for _, n in reader.extra]
    for key in keys:
        chunks = [p.pop(key) for p in parts]
        kind = COLUMNS[key].kind if key in COLUMNS else "str"
        cols[key] = np.concatenate(chunks) if chunks else np.zeros(0, dtype=_DTYPES[kind])
        del chunks
    known = {n: cols[n] for n in COLUMNS if n in cols}
    extra = {n: cols[f"extra:{n}"] for _, n in reader.extra}
    return UwbTable(known, extra, reader.path)


def _fast_columns(reader: _Reader, f: Fields) -> dict[str, np.ndarray] | None:
    """The columns of a block of plain rows, or None where any row breaks a rule (the exact reader says which).
    Advances the per-tag last time only when the block is accepted."""
    cols: dict[str, np.ndarray] = {}
    bad = np.zeros(len(f), dtype=np.bool_)
    tags = None
    ncol = reader.ncol
    float_cols = [i for i, name in reader.known if COLUMNS[name].kind == "float"]
    grid = loadtxt_columns(f.data, float_cols, len(f))
    for i, name in reader.known:
        spec = COLUMNS[name]
        if spec.kind == "float":
            if grid is not None:
                v = np.ascontiguousarray(grid[:, float_cols.index(i)])
                ok = np.isfinite(v)
            else:
                v, ok = floats(f, i, ncol)
            bad |= ~ok if spec.required else ~ok & (f.column_width(i) != 0)
            if name in LIMITS:
                lo, hi, _ = LIMITS[name]
                with np.errstate(invalid="ignore"):
                    bad |= ok & ~((v >= lo) & (v <= hi))
            cols[name] = v
        elif spec.kind == "label":
            try:
                cols[name] = np.fromiter(map(_LABELS.__getitem__, column_cells(f, i)), dtype=np.int8, count=len(f))
            except KeyError:
                return None
        else:
            arr, codes, names = strings(f, i, ncol, strip=True)
            if spec.required and "" in names:
                bad |= arr == ""
            cols[name] = arr
            if name == "tag":
                tags = (np.array(names, dtype=object), codes)
    if bad.any():
        return None
    for i, name in reader.extra:
        cols[f"extra:{name}"] = strings(f, i, ncol, strip=False)[0]
    if "t" in cols:
        updates = _time_updates(reader, f, cols["t"], tags)
        if updates is None:
            return None
        reader.last_t.update(updates)
    return cols


_LABELS = {b"": -1, b"0": 0, b"1": 1}


def _time_updates(reader: _Reader, f: Fields, t: np.ndarray, tags: tuple[np.ndarray, np.ndarray] | None):
    """Per tag, the block's last (time, line), or None where a tag's time goes backwards (within the block or from
    the blocks before)."""
    idx = np.flatnonzero(~np.isnan(t))
    if len(idx) == 0:
        return {}
    names, code = tags if tags is not None else (np.array([""], dtype=object), np.zeros(len(t), dtype=np.int64))
    cc = code[idx]
    order = np.lexsort((idx, cc))
    rows, tt, cc = idx[order], t[idx][order], cc[order]
    same = cc[1:] == cc[:-1]
    if np.any(same & (tt[1:] < tt[:-1])):
        return None
    firsts = np.concatenate([[0], np.flatnonzero(~same) + 1])
    lasts = np.concatenate([np.flatnonzero(~same), [len(cc) - 1]])
    updates: dict[str, tuple[float, int]] = {}
    for g0, g1 in zip(firsts.tolist(), lasts.tolist()):
        tag = names[cc[g0]]
        prev = reader.last_t.get(tag)
        if prev is not None and tt[g0] < prev[0]:
            return None
        updates[tag] = (float(tt[g1]), f.first_line + int(rows[g1]))
    return updates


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


def measurement_file(path: str | Path) -> Path:
    """The measurement file at ``path``: the file itself, or a run directory's ``uwb.csv`` or ``uwb.log``."""
    p = Path(path)
    if p.is_dir():
        for name in ("uwb.csv", "uwb.log"):
            if (p / name).exists():
                return p / name
        raise InputError("run directory holds neither uwb.csv nor uwb.log", path=p)
    return p


def scan_measurements(path: str | Path, **kwargs) -> tuple[UwbTable, dict[str, int] | None]:
    """Like :func:`read_measurements`, with the count of bad lines per reason where the file is a recording."""
    p = measurement_file(path)
    if p.suffix == ".log":
        from calib.io.recording import scan_recording

        table, stats = scan_recording(p)
        return table, dict(stats.bad)
    return read_uwb_csv(p, **kwargs), None


def read_measurements(path: str | Path, **kwargs) -> UwbTable:
    """Read any measurement file: a UWB CSV, a recording (``*.log``), or a run directory."""
    return scan_measurements(path, **kwargs)[0]
