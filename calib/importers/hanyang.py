"""Hanyang outdoor UWB set (cucudasluv/UWB-dataset): static files -> labelled UWB CSVs, walks -> run directories.

Static: ``Static_measurements/{LOS,NLOS}/height_<h>cm/<d>m.csv``, one anchor-tag pair per file, anchor at height h,
tag at 1.00 m, horizontal distance d: truth = sqrt(d^2 + (h - 1.0)^2). The files are logger dumps, not clean CSV:
a 6-line summary footer, header-only files, a NUL line, an all-empty row, a -inf row, and text of other log lines
spliced into a few cells. A line is dropped only for those known reasons (each counted); a spliced cell in a
register column is emptied (counted, row kept: range and powers are intact); anything else is an InputError.
Output: one CSV per class (the published LOS/NLOS split), ``group`` = the file, ``t`` = the logger's Unix time in s
(the files follow one another on one host clock, so a class file ordered by time keeps ``t`` non-decreasing).

Dynamic: ``Dynamic_measurements/{LOS,NLOS}/Trajectory_{A,B}/Case_N/`` with ``A<id>.csv`` per anchor (ROS topic dump,
``%time`` ns), ``trajectory.csv`` (RTK truth, ns, z relative to the tag's 1.0 m), ``LS.csv`` and ``ESKF.csv`` (the
authors' estimates, absolute z). Every stream shares one clock; a run's times become seconds since its earliest
sample. The authors' protocol (their localization_error_analysis.py) is kept: evaluation window from the truth
path, truth samples with |z| >= 0.5 m dropped, truth at z + 1.0 m.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from calib.atomic import make_dirs
from calib.csvtext import read_records
from calib.errors import InputError
from calib.importers import ImportReport
from calib.measurement import UwbTable, concat
from calib.site import Site, TagSpec, write_site
from calib.trajectory import Trajectory, write_trajectory
from calib.uwbcsv import write_uwb_csv

log = logging.getLogger(__name__)

PRF_MHZ = 64.0
TAG_HEIGHT_M = 1.0  # static tag height, and the height the RTK z is relative to in the walks
TRUTH_Z_LIMIT_M = 0.5  # the authors drop truth samples with |z| >= this
TAG_ID = "T1"
BASELINES = ("LS", "ESKF")

# Dropped-line reasons, as counted in ImportReport.dropped.
FOOTER = "summary footer"
HEADER_ONLY = "header-only file"
NUL_LINE = "NUL line"
BLANK = "blank row"
NEG_INF = "-inf value"
TRUTH_Z = "truth sample |z| >= 0.5 m"

_STATIC_REQUIRED = {"timestamp": "t", "Distance": "range_m", "RSSI(dBm)": "rss_dbm", "RSSI_fp(dBm)": "fppl_dbm"}
_STATIC_REGISTERS = {
    "FirstPathAmp1": "fp_ampl1",
    "FirstPathAmp2": "fp_ampl2",
    "FirstPathAmp3": "fp_ampl3",
    "Max Growth CIR": "cir_pwr",
    "Rx Preamble Count": "rxpacc",
}
_STATIC_EXTRAS = {"Standard Noise": "std_noise"}
_STATIC_CONSTANTS = {"anchor_id": "anchor", "Channel": "channel"}  # one value per file
_FOOTER_RE = re.compile(r"^(Distance|RSSI\(dBm\)|RSSI_fp\(dBm\)) (Mean|Std),")
_HEIGHT_RE = re.compile(r"^height_(\d+(?:\.\d+)?)cm$")
_DIST_RE = re.compile(r"^(\d+(?:\.\d+)?)m\.csv$")
_CLASSES = {"LOS": 0, "NLOS": 1}


@dataclass(frozen=True)
class StaticCleaning:
    """What cleaning one or more static files did.

    dropped: lines left out, by reason. spliced: cells holding text of another log line, by column, in rows that
    were kept: a register or noise cell is emptied, a per-file constant (anchor id, channel) comes from the other rows.
    """

    dropped: Counter
    spliced: Counter

    def __add__(self, other: "StaticCleaning") -> "StaticCleaning":
        return StaticCleaning(self.dropped + other.dropped, self.spliced + other.spliced)


@dataclass(frozen=True)
class StaticLink:
    """Geometry from a static file's path. Lengths in metres."""

    nlos: int
    anchor_height_m: float
    horizontal_m: float

    @property
    def true_range_m(self) -> float:
        return math.hypot(self.horizontal_m, self.anchor_height_m - TAG_HEIGHT_M)


def parse_static_path(path: str | Path) -> StaticLink:
    """``.../{LOS,NLOS}/height_<h>cm/<d>m.csv`` -> class, anchor height, horizontal distance."""
    p = Path(path)
    cls, height, dist = p.parent.parent.name, _HEIGHT_RE.match(p.parent.name), _DIST_RE.match(p.name)
    if cls not in _CLASSES or height is None or dist is None:
        raise InputError("not a static file name of the form {LOS,NLOS}/height_<h>cm/<d>m.csv", path=p)
    return StaticLink(_CLASSES[cls], float(height.group(1)) / 100.0, float(dist.group(1)))


def _float_cell(cell: str) -> float | None:
    try:
        return float(cell)
    except ValueError:
        return None


def _split(text: str) -> list[str]:
    return text.split(",") if '"' not in text else next(csv.reader(io.StringIO(text)))


def _format_cell(v: float) -> str:
    """An integral float as an integer (``12.0`` -> ``12``), else its repr."""
    return str(int(v)) if v == int(v) else repr(v)


def _clean_static_row(
    row: list[float | None], plan: list[tuple[str, int, str, str]], cells: list[str], path: str, line: int,
    spliced: Counter,
) -> list[float] | None:
    """A row with a bad cell: None to drop it (-inf), else the row with spliced cells set to NaN."""
    out: list[float] = []
    drop = False
    for v, (name, j, _, role) in zip(row, plan):
        if v is not None and math.isfinite(v):
            out.append(v)
            continue
        if v == -math.inf and role in ("required", "register"):
            drop = True  # a power the radio could not compute: the row carries no usable signal
            out.append(math.nan)
            continue
        if v is None and role == "required":
            raise InputError(f"'{cells[j].strip()}' is not a number", path=path, line=line, column=name)
        if v is not None and role in ("required", "register"):
            raise InputError(f"'{cells[j].strip()}' is not a finite number", path=path, line=line, column=name)
        spliced[name] += 1  # register/noise: emptied; constant: the file's other rows give it
        out.append(math.nan)
    return None if drop else out


_Plan = list[tuple[str, int, str, str]]  # (file column, index, destination, role)


def _static_plan(header: list[str], path: str) -> _Plan:
    """Which file column goes where, and in which role (the roles decide what a bad cell does, see StaticCleaning)."""
    idx: dict[str, int] = {}
    for name in (*_STATIC_REQUIRED, *_STATIC_REGISTERS, *_STATIC_EXTRAS, *_STATIC_CONSTANTS):
        if name not in header:
            raise InputError("required column is missing from the header", path=path, line=1, column=name)
        idx[name] = header.index(name)
    plan = [(name, idx[name], dst, "required") for name, dst in _STATIC_REQUIRED.items()]
    plan += [(name, idx[name], dst, "register") for name, dst in _STATIC_REGISTERS.items()]
    plan += [(name, idx[name], dst, "extra") for name, dst in _STATIC_EXTRAS.items()]
    plan += [(name, idx[name], dst, "constant") for name, dst in _STATIC_CONSTANTS.items()]
    return plan


def _static_rows(
    lines: list[str], plan: _Plan, n_fields: int, path: str, dropped: Counter, spliced: Counter,
) -> tuple[NDArray[np.float64], list[int]]:
    """The plan's columns of every usable data row (NUL lines, footers, blank rows and -inf rows dropped and
    counted, other bad cells emptied where their role allows), and the file line of each."""
    jidx = [j for _, j, _, _ in plan]
    rows: list[list[float]] = []
    kept_lines: list[int] = []
    nan_row = [math.nan] * len(plan)
    for lineno, raw_line in enumerate(lines[1:], start=2):
        if "\x00" in raw_line:
            dropped[NUL_LINE] += 1
            continue
        text = raw_line.rstrip("\r")
        if text[:1].isalpha() and _FOOTER_RE.match(text):
            dropped[FOOTER] += 1
            continue
        if not text.replace(",", "").strip():
            dropped[BLANK] += 1
            continue
        cells = _split(text)
        if len(cells) != n_fields:
            raise InputError(f"expected {n_fields} fields, found {len(cells)}", path=path, line=lineno)
        try:
            rows.append([float(cells[j]) for j in jidx])
        except ValueError:
            rows.append(nan_row)  # cleaned below with the rows holding inf or nan
        kept_lines.append(lineno)
    arr = np.array(rows, dtype=np.float64).reshape(-1, len(plan))
    keep = np.ones(len(arr), dtype=bool)
    for i in np.flatnonzero(~np.all(np.isfinite(arr), axis=1)).tolist():
        line = kept_lines[i]
        cells = _split(lines[line - 1].rstrip("\r"))
        cleaned = _clean_static_row([_float_cell(cells[j].strip()) for j in jidx], plan, cells, path, line, spliced)
        if cleaned is None:
            dropped[NEG_INF] += 1
            keep[i] = False
        else:
            arr[i] = cleaned
    return arr[keep], [ln for ln, k in zip(kept_lines, keep) if k]


def _static_constants(cols: list[NDArray], plan: _Plan, kept_lines: list[int], path: str) -> dict[str, str]:
    """The value of each column that must hold one value per file (anchor id, channel), as text; "" for no rows."""
    n = len(kept_lines)
    const: dict[str, str] = {}
    for k, (name, _, _, role) in enumerate(plan):
        if role != "constant":
            continue
        vals, first = np.unique(cols[k], return_index=True)
        good = np.isfinite(vals)
        order = np.argsort(first[good])
        seen = {float(v): kept_lines[int(f)] for v, f in zip(vals[good][order], first[good][order])}
        if len(seen) > 1:
            (a, la), (b, lb) = list(seen.items())[:2]
            raise InputError(
                f"one static pair per file, but {_format_cell(b)} follows {_format_cell(a)} (line {la})",
                path=path, line=lb, column=name,
            )
        if n and not seen:
            raise InputError("no row gives a usable value", path=path, column=name)
        const[name] = _format_cell(next(iter(seen))) if seen else ""
    return const


def read_hanyang_static(path: str | Path, *, group: str | None = None) -> tuple[UwbTable, StaticCleaning]:
    """One static file, cleaned: (table, what was dropped or emptied). The table may have 0 rows.

    ``group`` defaults to the file's ``{LOS,NLOS}/height_<h>cm/<d>m``. Raises InputError (file, line, column)
    for a missing column, a ragged row, a non-number in the time, range or power columns, NaN or +inf, or a file
    whose rows name two different anchors.
    """
    p = Path(path)
    path_s = str(p)
    link = parse_static_path(p)
    if group is None:
        group = f"{p.parent.parent.name}/{p.parent.name}/{p.stem}"
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path_s) from None
    # latin-1 maps every byte, so a NUL or a stray byte reaches the checks below instead of failing the decode.
    lines = raw.decode("latin-1").split("\n")
    if lines and lines[-1] == "":
        lines.pop()  # the final line terminator
    if not lines:
        raise InputError("empty file: a header row is required", path=path_s, line=1)
    dropped: Counter = Counter()
    spliced: Counter = Counter()
    header = [h.strip() for h in lines[0].rstrip("\r").split(",")]
    plan = _static_plan(header, path_s)
    arr, kept_lines = _static_rows(lines, plan, len(header), path_s, dropped, spliced)
    cols = [arr[:, k] for k in range(len(plan))]
    values = {dst: cols[k] for k, (_, _, dst, role) in enumerate(plan) if role in ("required", "register")}
    extras = {
        dst: ["" if not math.isfinite(v) else _format_cell(v) for v in cols[k].tolist()]
        for k, (_, _, dst, role) in enumerate(plan) if role == "extra"
    }
    n = len(values["range_m"])
    if len(lines) == 1:
        dropped[HEADER_ONLY] += 1
    const = _static_constants(cols, plan, kept_lines, path_s)
    t = np.asarray(values["t"])
    if n > 1 and np.any(np.diff(t) < 0):
        k = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        raise InputError("time goes backwards", path=path_s, line=kept_lines[k], column="timestamp")
    table = UwbTable.from_arrays(
        anchor=np.full(n, const["anchor_id"], dtype=object),
        true_range_m=np.full(n, link.true_range_m),
        nlos=np.full(n, link.nlos, dtype=np.int8),
        group=np.full(n, group, dtype=object),
        prf_mhz=np.full(n, PRF_MHZ),
        extra={**extras, "channel": [const["Channel"]] * n},
        source=path_s,
        **{k: np.asarray(v, dtype=np.float64) for k, v in values.items()},
    )
    return table, StaticCleaning(dropped, spliced)


def static_files(src: str | Path) -> list[Path]:
    """Every ``Static_measurements/{LOS,NLOS}/height_*cm/*m.csv`` under the published folder, sorted."""
    root = Path(src) / "Static_measurements"
    if not root.is_dir():
        raise InputError("no Static_measurements folder", path=src)
    return sorted(p for cls in _CLASSES for p in (root / cls).glob("height_*cm/*.csv"))


def read_hanyang_static_all(src: str | Path) -> tuple[dict[str, UwbTable], StaticCleaning]:
    """All static files: ({"los": table, "nlos": table}, cleaning totals). Rows in time order within a class.

    Raises InputError when two files of one class overlap in time (their rows could not share one clock).
    """
    per_class: dict[int, list[UwbTable]] = {0: [], 1: []}
    total = StaticCleaning(Counter(), Counter())
    for path in static_files(src):
        table, cleaning = read_hanyang_static(path)
        total = total + cleaning
        if len(table):
            per_class[parse_static_path(path).nlos].append(table)
    out: dict[str, UwbTable] = {}
    for cls, tables in per_class.items():
        name = "nlos" if cls else "los"
        if not tables:
            raise InputError(f"no static {name.upper()} file holds data", path=src)
        tables.sort(key=lambda tb: float(tb.t_s[0]))
        for a, b in zip(tables, tables[1:]):
            if b.t_s[0] < a.t_s[-1]:
                raise InputError(f"overlaps {a.source} in time", path=b.source, line=2, column="timestamp")
        out[name] = concat(tables)
        out[name] = UwbTable(out[name].columns, out[name].extra, f"{src} static {name.upper()}")
    return out, total


# ---- dynamic runs ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DynamicRun:
    """One walk on its host clock. t in s since ``epoch_unix_ns``; positions in the authors' local frame, m.

    reference: the authors' RMSD_results.txt, {"LS": {"rmse_3d_m": .., "rmse_2d_m": ..}, "ESKF": {...}}.
    truth_dropped: truth samples left out by the authors' |z| rule.
    powers_missing: UWB rows whose RSS or FPPL was -inf in the file (kept, the power left empty).
    """

    name: str
    epoch_unix_ns: int
    uwb: UwbTable
    site: Site
    truth: Trajectory
    baselines: dict[str, Trajectory]
    reference: dict[str, dict[str, float]]
    truth_dropped: int
    powers_missing: int


def run_name(run_dir: str | Path) -> str:
    """``.../{LOS,NLOS}/Trajectory_{A,B}/Case_N`` -> ``<los|nlos>_<A|B>_case<N>``."""
    p = Path(run_dir)
    m_case, m_traj = re.match(r"^Case_(\d+)$", p.name), re.match(r"^Trajectory_([AB])$", p.parent.name)
    cls = p.parent.parent.name
    if m_case is None or m_traj is None or cls not in _CLASSES:
        raise InputError("not a run folder of the form {LOS,NLOS}/Trajectory_{A,B}/Case_N", path=p)
    return f"{cls.lower()}_{m_traj.group(1)}_case{m_case.group(1)}"


@dataclass(frozen=True)
class _Table:
    path: str
    header: list[str]
    rows: list[list[str]]
    lines: list[int]  # the file line of each row

    def col(self, name: str) -> int:
        if name not in self.header:
            raise InputError("required column is missing from the header", path=self.path, line=1, column=name)
        return self.header.index(name)

    def cells(self, name: str) -> list[str]:
        j = self.col(name)
        return [cells[j].strip() for cells in self.rows]

    def _fail(self, name: str, values: list[str], ok: np.ndarray, what: str) -> InputError:
        i = int(np.flatnonzero(~ok)[0])
        return InputError(f"'{values[i]}' is not {what}", path=self.path, line=self.lines[i], column=name)

    def numbers(self, name: str, *, neg_inf_missing: bool = False) -> np.ndarray:
        """A float column; with ``neg_inf_missing`` a ``-inf`` (a power the radio could not compute) becomes NaN."""
        values = self.cells(name)
        try:
            out = np.array(values, dtype=np.float64)
        except ValueError:
            ok = np.array([_float_cell(v) is not None for v in values])
            raise self._fail(name, values, ok, "a number") from None
        if neg_inf_missing:
            out[out == -np.inf] = np.nan
            ok = np.isfinite(out) | np.array([v.lower() == "-inf" for v in values])
        else:
            ok = np.isfinite(out)
        if not np.all(ok):
            raise self._fail(name, values, ok, "a finite number")
        return out

    def ns(self, name: str) -> np.ndarray:
        """A nanosecond timestamp column as int64 (exact for integers, rounded for ``1.7e+18`` floats)."""
        values = self.cells(name)
        try:
            out = np.array([int(v) for v in values], dtype=np.int64)
        except ValueError:
            try:
                as_float = np.array(values, dtype=np.float64)
            except ValueError:
                ok = np.array([_float_cell(v) is not None for v in values])
                raise self._fail(name, values, ok, "a timestamp in ns") from None
            ok = np.isfinite(as_float) & (np.abs(as_float) < 2.0**63)
            if not np.all(ok):
                raise self._fail(name, values, ok, "a timestamp in ns")
            out = np.rint(as_float).astype(np.int64)
        d = np.diff(out)
        if np.any(d < 0):
            k = int(np.flatnonzero(d < 0)[0])
            raise InputError("time goes backwards", path=self.path, line=self.lines[k + 1], column=name)
        return out


def _read_table(path: Path) -> _Table:
    header, records = read_records(path, ())
    if not records:
        raise InputError("no data rows", path=path, line=2)
    return _Table(str(path), header, [cells for _, cells in records], [line for line, _ in records])


def evaluation_window_ns(
    t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, *, trajectory: Literal["A", "B"], path: str | None = None
) -> tuple[int, int]:
    """The authors' window on the truth path (every sample, before the |z| rule), as truth timestamps in ns.

    A: from the first sample with x > 49.3 and y > -5 to the first after it with x <= 12 and y > 3.4.
    B: from the first with x < 8.6 and y < -7 to the first after it with x > 8.6 and y < -7.
    """
    if trajectory == "A":
        start, end = (x > 49.3) & (y > -5), (x <= 12) & (y > 3.4)
    elif trajectory == "B":
        start, end = (x < 8.6) & (y < -7), (x > 8.6) & (y < -7)
    else:
        raise InputError(f"unknown trajectory '{trajectory}' (A or B)", path=path)
    i0 = np.flatnonzero(start)
    if len(i0) == 0:
        raise InputError(f"no truth sample opens trajectory {trajectory}'s evaluation window", path=path, column="x")
    # The authors test the end rule on the start sample too (the same loop iteration).
    i1 = np.flatnonzero(end[i0[0]:])
    if len(i1) == 0:
        raise InputError(f"no truth sample closes trajectory {trajectory}'s evaluation window", path=path, column="x")
    return int(t_ns[i0[0]]), int(t_ns[i0[0] + i1[0]])


_RMSD_RE = re.compile(r"^(\w+) RMSE(_2d)?:\s*(\S+)(?:\s*m)?\s*$")


def read_rmsd_results(path: str | Path) -> dict[str, dict[str, float]]:
    """The authors' ``RMSD_results.txt``: {"LS": {"rmse_3d_m": .., "rmse_2d_m": ..}, "ESKF": {...}}."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=p) from None
    out: dict[str, dict[str, float]] = {}
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        m = _RMSD_RE.match(line.strip())
        if m is None:
            raise InputError("expected '<method> RMSE[_2d]: <metres>'", path=p, line=lineno)
        v = _float_cell(m.group(3))
        if v is None or not math.isfinite(v):
            raise InputError(f"'{m.group(3)}' is not a finite number", path=p, line=lineno, column=m.group(1))
        out.setdefault(m.group(1), {})["rmse_2d_m" if m.group(2) else "rmse_3d_m"] = v
    if not out:
        raise InputError("no RMSE lines", path=p)
    return out


def _seconds(t_ns: np.ndarray, epoch_ns: int) -> np.ndarray:
    return (t_ns - epoch_ns).astype(np.float64) / 1e9


def _anchor_file(path: Path) -> tuple[str, np.ndarray, _Table]:
    """(anchor id, position (3,) m, table) of one ``A<id>.csv``; the anchor must not move within the run."""
    tab = _read_table(path)
    j_id = tab.col("field.id")
    ids = {cells[j_id].strip() for cells in tab.rows}
    want = path.stem[1:]
    if ids != {want}:
        bad = next(i for i, c in enumerate(tab.rows) if c[j_id].strip() != want)
        raise InputError(
            f"'{tab.rows[bad][j_id]}' is not anchor {want} of the file name", path=path, line=tab.lines[bad],
            column="field.id",
        )
    pos = np.column_stack([tab.numbers(f"field.{ax}") for ax in "xyz"])
    moved = np.flatnonzero(np.any(pos != pos[0], axis=1))
    if len(moved):
        raise InputError(f"anchor {want} moves within the run", path=path, line=tab.lines[int(moved[0])],
                         column="field.x")
    return want, pos[0], tab


def read_hanyang_dynamic_run(run_dir: str | Path) -> DynamicRun:
    """One walk, on seconds since its earliest sample (UWB, truth or estimate). Nothing is written."""
    run = Path(run_dir)
    name = run_name(run)
    trajectory: Literal["A", "B"] = "A" if run.parent.name.endswith("A") else "B"
    anchor_paths = sorted(run.glob("A*.csv"), key=lambda p: (len(p.stem), p.stem))
    anchor_paths = [p for p in anchor_paths if re.match(r"^A\d+$", p.stem)]
    if not anchor_paths:
        raise InputError("no anchor file A<id>.csv", path=run)
    anchors = [_anchor_file(p) for p in anchor_paths]
    truth_tab = _read_table(run / "trajectory.csv")
    base_tabs = {b: _read_table(run / f"{b}.csv") for b in BASELINES}

    uwb_ns = {aid: tab.ns("%time") for aid, _, tab in anchors}
    truth_ns = truth_tab.ns("timestamp")
    base_ns = {b: tab.ns("timestamp") for b, tab in base_tabs.items()}
    epoch = min(int(v[0]) for v in (*uwb_ns.values(), truth_ns, *base_ns.values()))

    parts = []
    for aid, _, tab in anchors:
        n = len(tab.rows)
        parts.append(UwbTable.from_arrays(
            t=_seconds(uwb_ns[aid], epoch),
            anchor=np.full(n, aid, dtype=object),
            range_m=tab.numbers("field.distanceFromTag"),
            rss_dbm=tab.numbers("field.rssi", neg_inf_missing=True),
            fppl_dbm=tab.numbers("field.rssi_fp", neg_inf_missing=True),
            prf_mhz=np.full(n, PRF_MHZ),
            # The publisher's header stamp, beside the bag's receive time: their gap is the host's own latency.
            extra={"t_stamp_s": [repr(float(v)) for v in _seconds(tab.ns("field.stamp"), epoch)]},
        ))
    uwb = concat(parts)
    uwb = uwb.select(np.argsort(uwb.t_s, kind="stable"))
    uwb = UwbTable(uwb.columns, uwb.extra, str(run))

    tx, ty, tz = (truth_tab.numbers(c) for c in ("x", "y", "z"))
    w0, w1 = evaluation_window_ns(truth_ns, tx, ty, trajectory=trajectory, path=truth_tab.path)
    keep = np.abs(tz) < TRUTH_Z_LIMIT_M
    truth = Trajectory(
        _seconds(truth_ns[keep], epoch),
        np.column_stack([tx[keep], ty[keep], tz[keep] + TAG_HEIGHT_M]),
    )
    baselines = {
        b: Trajectory(_seconds(base_ns[b], epoch), np.column_stack([tab.numbers(c) for c in ("x", "y", "z")]))
        for b, tab in base_tabs.items()
    }
    site = Site(
        anchors={aid: pos for aid, pos, _ in anchors},
        frame="local",
        tags={TAG_ID: TagSpec(TAG_HEIGHT_M)},
        eval_window_s=(float(_seconds(np.array([w0]), epoch)[0]), float(_seconds(np.array([w1]), epoch)[0])),
        extra={"source": {
            "dataset": "hanyang",
            "run": "/".join(run.parts[-3:]),
            "epoch_unix_ns": epoch,
            "eval_rule": f"trajectory {trajectory}, authors' localization_error_analysis.py",
        }},
    )
    rmsd = run / "RMSD_results.txt"
    reference = read_rmsd_results(rmsd) if rmsd.exists() else {}
    missing = int(np.sum(~np.isfinite(uwb.rss_dbm) | ~np.isfinite(uwb.fppl_dbm)))
    return DynamicRun(name, epoch, uwb, site, truth, baselines, reference, int(np.sum(~keep)), missing)


def dynamic_run_dirs(src: str | Path) -> list[Path]:
    root = Path(src) / "Dynamic_measurements"
    if not root.is_dir():
        raise InputError("no Dynamic_measurements folder", path=src)
    return sorted(p for cls in _CLASSES for p in (root / cls).glob("Trajectory_*/Case_*") if p.is_dir())


def write_dynamic_run(run: DynamicRun, out_dir: str | Path) -> list[Path]:
    """Write the run directory: uwb.csv, site.toml, truth.csv, baselines/<name>.csv."""
    d = Path(out_dir)
    paths = [d / "uwb.csv", d / "site.toml", d / "truth.csv"]
    write_uwb_csv(run.uwb, paths[0])
    write_site(run.site, paths[1])
    write_trajectory(run.truth, paths[2])
    for b, traj in run.baselines.items():
        p = d / "baselines" / f"{b}.csv"
        write_trajectory(traj, p)
        paths.append(p)
    return paths


def import_dataset(src: Path, out: Path) -> ImportReport:
    """Static: ``static_los.uwb.csv``, ``static_nlos.uwb.csv``. Walks: ``dynamic/<los|nlos>_<A|B>_case<N>/``."""
    src, out = Path(src), Path(out)
    report = ImportReport("hanyang")
    make_dirs(out)
    tables, cleaning = read_hanyang_static_all(src)
    for name, table in tables.items():
        path = out / f"static_{name}.uwb.csv"
        write_uwb_csv(table, path)
        report.written.append(path)
        report.rows[path.name] = len(table)
    report.dropped.update(cleaning.dropped)
    if cleaning.spliced:
        report.notes.append(
            "static cells with text of another log line spliced in (row kept): "
            + ", ".join(f"{k} {v}" for k, v in sorted(cleaning.spliced.items()))
        )
    log.info("hanyang static: %s dropped, %s spliced", dict(cleaning.dropped), dict(cleaning.spliced))
    for run_dir in dynamic_run_dirs(src):
        run = read_hanyang_dynamic_run(run_dir)
        log.info("hanyang %s: %d UWB rows, %d truth samples (%d dropped by |z|)", run.name, len(run.uwb),
                 len(run.truth), run.truth_dropped)
        paths = write_dynamic_run(run, out / "dynamic" / run.name)
        report.written += paths
        report.rows[f"dynamic/{run.name}/uwb.csv"] = len(run.uwb)
        report.dropped[TRUTH_Z] += run.truth_dropped
        if run.powers_missing:
            report.notes.append(
                f"dynamic/{run.name}: {run.powers_missing} row(s) with a -inf power kept, the power left empty"
            )
    return report
