"""Recordings (``*.uwb.log``): every received line, prefixed with the host receive time (BRIEF sec. 2).

Format per line: ``<t_host_s> <bytes as received>\\n``. The bytes may hold CR, NUL and non-UTF-8 bytes, so the
file is handled as bytes. The writer appends and flushes each line as it arrives, and fsyncs at least once a
second, so a crash loses nothing already received.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np

from calib.appender import Appender, AppendStatus
from calib.atomic import make_dirs, output_error, output_errors
from calib.errors import InputError
from calib.measurement import UwbTable
from calib.protocol import BadLine, Reading, parse_line, readings_to_columns

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecordedLine:
    t_host_s: float
    raw: bytes  # exactly as received, line ending included where it came


def iter_recording(path: str | Path) -> list[RecordedLine]:
    """Every line of a recording. A malformed time prefix is an InputError naming the line."""
    path_s = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path_s) from None
    out: list[RecordedLine] = []
    pos = 0
    lineno = 0
    while pos < len(data):
        lineno += 1
        end = data.find(b"\n", pos)
        if end < 0:
            # The recorder ends every entry with \n; a missing one means the recorder died mid-write. Keep it.
            log.warning("%s:%d: last entry has no line end (recorder stopped mid-write)", path_s, lineno)
            end = len(data)
        entry = data[pos:end]
        pos = end + 1
        sp = entry.find(b" ")
        if sp <= 0:
            raise InputError("entry lacks '<t_host_s> ' prefix", path=path_s, line=lineno, column="t")
        try:
            t = float(entry[:sp].decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise InputError(f"host time {entry[:sp][:20]!r} is not a number", path=path_s, line=lineno, column="t") from None
        if not math.isfinite(t):
            raise InputError("host time is not finite", path=path_s, line=lineno, column="t")
        if out and t < out[-1].t_host_s:
            raise InputError("host time goes backwards", path=path_s, line=lineno, column="t")
        out.append(RecordedLine(t, entry[sp + 1 :]))
    return out


@dataclass
class ParseStats:
    good: int = 0
    bad: Counter = field(default_factory=Counter)

    @property
    def n_bad(self) -> int:
        return sum(self.bad.values())


def parse_recorded(lines: list[RecordedLine]) -> tuple[list[float], list[Reading], ParseStats]:
    stats = ParseStats()
    times: list[float] = []
    readings: list[Reading] = []
    for rl in lines:
        try:
            r = parse_line(rl.raw)
        except BadLine as exc:
            stats.bad[exc.reason] += 1
            continue
        stats.good += 1
        times.append(rl.t_host_s)
        readings.append(r)
    return times, readings, stats


def read_recording(path: str | Path, *, tag: str = "") -> UwbTable:
    """A recording as a UwbTable: ``t`` is the host time, ``t_dev_ms`` the tag's. Bad lines are counted and logged."""
    lines = iter_recording(path)
    times, readings, stats = parse_recorded(lines)
    if stats.n_bad:
        log.info("%s: %d line(s) not readings (%s)", path, stats.n_bad, dict(stats.bad))
    cols = readings_to_columns(readings)
    table = UwbTable.from_arrays(t=np.asarray(times, dtype=np.float64), source=str(path), **cols)
    if tag:
        table = table.with_columns(tag=np.full(len(table), tag, dtype=object))
    return table


class RecordingWriter:
    """Appends received lines to a recording: flushed per line, fsynced at least once a second.

    ``retry=True`` (the live tracker): a full disk never raises; what cannot be written is held in memory, exactly,
    and retried with every later line and every :meth:`sync_if_due` (:class:`calib.appender.Appender`); ``status()``
    tells what happened. Without it a write error raises OSError."""

    def __init__(self, path: str | Path, *, fsync_interval_s: float = 1.0, retry: bool = False) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise output_error(OSError(errno.EISDIR, "is a directory"), self.path)
        make_dirs(self.path.parent, shown=self.path)
        with output_errors(self.path):
            self._appender = Appender(self.path) if retry else None
            self._fh = None if retry else open(self.path, "ab", buffering=0)
        self._fsync_interval_s = fsync_interval_s
        self._last_sync = time.monotonic()
        self._unsynced = False
        self.lines_written = 0

    def write(self, t_host_s: float, raw: bytes, *, sync: bool = True) -> None:
        """Append one entry. ``sync=False``: never fsync here; the caller then calls :meth:`sync_if_due` (from any
        thread) at least once an interval, e.g. to keep the fsync off a latency-critical path."""
        # One write call per entry: a reader never sees half a prefix, and a kill -9 loses at most that entry.
        entry = f"{t_host_s:.6f} ".encode("ascii") + raw + b"\n"
        if self._appender is not None:
            self._appender.append(entry)
        else:
            self._fh.write(entry)
        self.lines_written += 1
        self._unsynced = True
        if sync:
            self.sync_if_due()

    def sync_if_due(self) -> None:
        """fsync what was written since the last sync once the interval has passed. A reader calls it while the
        port is quiet too, so the last lines before a pause reach the disk within the interval."""
        now = time.monotonic()
        if self._appender is not None:
            # The port may stay quiet while the disk fills and frees: the unwritten lines go out from here too.
            self._appender.retry()
        if self._unsynced and now - self._last_sync >= self._fsync_interval_s:
            if self._appender is not None:
                self._unsynced = False
                self._appender.sync()
                self._last_sync = now
                return
            # Cleared before the fsync: an entry written meanwhile by another thread marks the file again.
            self._unsynced = False
            try:
                os.fsync(self._fh.fileno())
            except OSError:
                self._unsynced = True
                raise
            self._last_sync = now

    def status(self) -> AppendStatus | None:
        """With ``retry``: what was written, failed, is pending or was lost; else None."""
        return None if self._appender is None else self._appender.status()

    def close(self) -> None:
        if self._appender is not None:
            self._appender.close()
            return
        if not self._fh.closed:
            os.fsync(self._fh.fileno())
            self._fh.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
