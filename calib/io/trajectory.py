"""Trajectory CSV (``t,x,y,z`` [+ ``cov_xx,cov_yy,cov_zz``] [+ ``tag``]) and the TUM export for evo."""

from __future__ import annotations

import csv
import errno
import io
import math
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.io.appender import Appender, AppendStatus
from calib.io.atomic import atomic_file, make_dirs, output_error, output_errors
from calib.io.csvblocks import cut_reason, warn_cut
from calib.io.csvtext import finite_float, read_rows

_COV = ("cov_xx", "cov_yy", "cov_zz")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """t_s: (N,) float64, s, host clock, non-decreasing. p_site: (N, 3) float64, metres, site frame.
    cov_site: (N, 3) float64 diagonal position covariance, m^2, or None. tag: (N,) str or None."""

    t_s: NDArray[np.float64]
    p_site: NDArray[np.float64]
    cov_site: NDArray[np.float64] | None = None
    tag: NDArray | None = None

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if self.p_site.shape != (n, 3):
            raise ValueError(f"p_site must be ({n}, 3), got {self.p_site.shape}")
        if self.cov_site is not None and self.cov_site.shape != (n, 3):
            raise ValueError(f"cov_site must be ({n}, 3), got {self.cov_site.shape}")
        if self.tag is not None and len(self.tag) != n:
            raise ValueError("tag must have one entry per sample")

    def __len__(self) -> int:
        return len(self.t_s)

    def select(self, index: NDArray) -> "Trajectory":
        return Trajectory(
            self.t_s[index], self.p_site[index],
            None if self.cov_site is None else self.cov_site[index],
            None if self.tag is None else self.tag[index],
        )

    def for_tag(self, tag: str) -> "Trajectory":
        return self if self.tag is None else self.select(self.tag == tag)


def read_trajectory(path: str | Path) -> Trajectory:
    """A trajectory CSV. Bad input is an InputError naming file, line and column; a last row cut short (no line
    end, see :mod:`calib.io.csvblocks`: e.g. a tracker stopped by a full disk mid-row) is dropped with a warning."""
    path_s = str(path)
    text, header, records = read_rows(path, ("t", "x", "y", "z"), empty_message="empty file: header 't,x,y,z' required")
    parser = _RowParser(path_s, header)
    unterminated = not text.endswith(("\n", "\r"))
    for line, cells in records[:-1]:
        parser.add(line, cells)
    if records:
        (parser.add_last if unterminated else parser.add)(*records[-1])
    return parser.trajectory()


class _RowParser:
    def __init__(self, path_s: str, header: list[str]) -> None:
        self.path = path_s
        self.header = header
        self.idx = {n: header.index(n) for n in header}
        self.has_cov = all(c in self.idx for c in _COV)
        self.has_tag = "tag" in self.idx
        self.num_cols = ["t", "x", "y", "z"] + (list(_COV) if self.has_cov else [])
        self.t: list[float] = []
        self.p: list[list[float]] = []
        self.cov: list[list[float]] = []
        self.tags: list[str] = []
        self.last_t: dict[str, float] = {}

    def add_last(self, line: int, cells: list[str]) -> None:
        """The file's last row, which has no line end: dropped with a warning where it looks cut or is bad."""
        if not cells or all(c.strip() == "" for c in cells):
            return
        n = len(self.header)
        numeric_last = 0 < len(cells) <= n and self.header[len(cells) - 1] in self.num_cols
        why = cut_reason(cells, n, numeric_last)
        if why is None:
            try:
                self.add(line, cells)
                return
            except InputError as exc:
                why = f"fails its checks ({exc.reason})"
        warn_cut(self.path, line, why)

    def add(self, line: int, cells: list[str]) -> None:
        path_s = self.path
        if not cells or all(c.strip() == "" for c in cells):
            return
        if len(cells) != len(self.header):
            raise InputError(f"expected {len(self.header)} fields, found {len(cells)}", path=path_s, line=line)
        vals = {}
        for name in self.num_cols:
            cell = cells[self.idx[name]].strip()
            if cell == "" and name in _COV:
                vals[name] = math.nan  # an estimator that gave no covariance for this sample
                continue
            vals[name] = finite_float(cell, path=path_s, line=line, column=name)
        tag = cells[self.idx["tag"]].strip() if self.has_tag else ""
        if tag in self.last_t and vals["t"] < self.last_t[tag]:
            raise InputError("time goes backwards", path=path_s, line=line, column="t")
        self.last_t[tag] = vals["t"]
        self.t.append(vals["t"])
        self.p.append([vals["x"], vals["y"], vals["z"]])
        if self.has_cov:
            self.cov.append([vals[c] for c in _COV])
        self.tags.append(tag)

    def trajectory(self) -> Trajectory:
        return Trajectory(
            np.asarray(self.t, dtype=np.float64),
            np.asarray(self.p, dtype=np.float64).reshape(-1, 3),
            np.asarray(self.cov, dtype=np.float64).reshape(-1, 3) if self.has_cov else None,
            np.asarray(self.tags, dtype=object) if self.has_tag else None,
        )



def read_truth(path: str | Path) -> Trajectory:
    """A truth trajectory: at least two rows, since estimates are scored against it interpolated."""
    truth = read_trajectory(path)
    if len(truth) < 2:
        raise InputError(f"truth needs at least two rows to interpolate, has {len(truth)}", path=str(path))
    return truth

def _header(traj_has_cov: bool, traj_has_tag: bool) -> list[str]:
    return ["t", "x", "y", "z"] + (list(_COV) if traj_has_cov else []) + (["tag"] if traj_has_tag else [])


def _row(t: float, p: NDArray, cov: NDArray | None, tag: str | None) -> list[str]:
    row = [repr(float(t))] + [repr(float(v)) for v in p]
    if cov is not None:
        row += ["" if not math.isfinite(v) else repr(float(v)) for v in cov]
    if tag is not None:
        row.append(str(tag))
    return row


def write_trajectory(traj: Trajectory, path: str | Path) -> None:
    with atomic_file(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(_header(traj.cov_site is not None, traj.tag is not None))
        for i in range(len(traj)):
            w.writerow(_row(
                traj.t_s[i], traj.p_site[i],
                None if traj.cov_site is None else traj.cov_site[i],
                None if traj.tag is None else traj.tag[i],
            ))


def _tum_lines(t_s: NDArray, p_site: NDArray) -> list[str]:
    return [f"{t:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} 0 0 0 1\n" for t, p in zip(t_s.tolist(), p_site.tolist())]


def write_tum(traj: Trajectory, path: str | Path) -> None:
    """TUM format ``t tx ty tz qx qy qz qw`` (identity orientation: UWB gives no attitude)."""
    with atomic_file(path, "w", newline="") as fh:
        fh.writelines(_tum_lines(traj.t_s, traj.p_site))


def write_evo_pair(out_dir: str | Path, t_s: NDArray, p_est_site: NDArray, p_ref_site: NDArray, *,
                   source: str | Path | None = None) -> tuple[Path, Path]:
    """``out_dir/estimate.tum`` and ``out_dir/reference.tum``: the scored estimates and the truth at their times,
    row for row, so that ``evo_ape tum reference.tum estimate.tum`` (no alignment) pairs each estimate with its own
    truth and its RMSE is the 3-D RMSE. evo pairs poses by nearest time stamp: two estimates whose stamps are equal
    as written (1 us) would pair with one truth, so they are an error naming ``source`` (the estimate file)."""
    times = [f"{t:.6f}" for t in t_s.tolist()]
    for i in range(1, len(times)):
        if times[i] == times[i - 1]:
            raise InputError(f"two scored estimates share the time stamp {times[i]} s; evo pairs poses by time and "
                             "cannot tell them apart (score one tag with --tag)", path=source, column="t")
    out = Path(out_dir)
    make_dirs(out, shown=out)
    est_path, ref_path = out / "estimate.tum", out / "reference.tum"
    for path, p in ((est_path, p_est_site), (ref_path, p_ref_site)):
        with atomic_file(path, "w", newline="") as fh:
            fh.writelines(_tum_lines(t_s, p))
    return est_path, ref_path


class TrajectoryWriter:
    """Appends estimates as they are made (``--out`` of track/replay): one flushed line each.

    ``retry=True`` (the live tracker): a full disk never raises; whole rows only, held in memory while they cannot
    be written and retried with every later row (:class:`calib.io.appender.Appender`); ``status()`` tells what
    happened. Without it a write error raises OSError."""

    def __init__(self, path: str | Path, *, with_cov: bool = True, with_tag: bool = True,
                 retry: bool = False) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise output_error(OSError(errno.EISDIR, "is a directory"), self.path)
        make_dirs(self.path.parent, shown=self.path)
        new = not self.path.exists() or self.path.stat().st_size == 0
        with output_errors(self.path):
            self._appender = Appender(self.path) if retry else None
            # With retry, rows are formatted into a string and appended as whole rows.
            self._fh = io.StringIO() if retry else open(self.path, "a", encoding="utf-8", newline="")
        self._w = csv.writer(self._fh, lineterminator="\n")
        self._with_cov, self._with_tag = with_cov, with_tag
        if new:
            self._w.writerow(_header(with_cov, with_tag))
            self._flush()

    def _flush(self) -> None:
        if self._appender is None:
            self._fh.flush()
            return
        assert isinstance(self._fh, io.StringIO)
        row = self._fh.getvalue()
        self._fh.seek(0)
        self._fh.truncate()
        self._appender.append(row.encode("utf-8"))

    def write(self, t_s: float, p_site: NDArray, cov_site: NDArray | None = None, tag: str = "") -> None:
        row = _row(t_s, p_site, None, tag if self._with_tag else None)
        if self._with_cov:
            cov = ["", "", ""] if cov_site is None else [repr(float(v)) for v in cov_site]
            row[4:4] = cov
        self._w.writerow(row)
        self._flush()

    def status(self) -> AppendStatus | None:
        """With ``retry``: what was written, failed, is pending or was lost; else None."""
        return None if self._appender is None else self._appender.status()

    def close(self) -> None:
        if self._appender is not None:
            self._appender.close()
        self._fh.close()

    def __enter__(self) -> "TrajectoryWriter":
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
