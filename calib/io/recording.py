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
from io import FileIO
from pathlib import Path
from types import TracebackType
from typing import Iterator

import numpy as np

from calib.errors import InputError
from calib.io.appender import Appender, AppendStatus
from calib.io.atomic import make_dirs, output_error, output_errors
from calib.io.linescan import REGISTERS, Block, PrefixProblem, scan_block
from calib.io.protocol import BadLine, Banner, Reading, parse_line
from calib.records.measurement import COLUMNS, UwbTable

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RecordedLine:
    t_host_s: float
    raw: bytes  # exactly as received, line ending included where it came


# A recording is read in blocks of whole lines of about this size: memory stays a few blocks above the result.
BLOCK_BYTES = 4 << 20
# The reason counted for a last entry without its line end: the recorder stopped inside that write (killed, disk
# full), so its last field may be cut short ("4.25" -> "4.") and the line is no reading.
CUT_REASON = "cut (last entry has no line end)"


def _blocks(path: str | Path, block_bytes: int = BLOCK_BYTES) -> Iterator[tuple[int, bytes, bool]]:
    """(first line number, bytes, ends in a line end) of consecutive blocks of whole lines; the last may be cut."""
    path_s = str(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path_s) from None
    line, carry = 1, b""
    with fh:
        while True:
            try:
                chunk = fh.read(block_bytes)
            except OSError as exc:
                raise InputError(f"cannot read: {exc.strerror}", path=path_s) from None
            if not chunk:
                break
            data = carry + chunk if carry else chunk
            cut = data.rfind(b"\n") + 1
            carry = data[cut:]
            if cut:
                yield line, data[:cut], True
                line += data.count(b"\n", 0, cut)
    if carry:
        yield line, carry, False


def _entries(data: bytes, path_s: str, line: int, prev_t_s: float) -> Iterator[tuple[int, float, bytes]]:
    """(line, host time, raw) of each entry of ``data``; a malformed time prefix is an InputError naming the line."""
    pos = 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        if end < 0:
            end = len(data)
        entry = data[pos:end]
        pos = end + 1
        sp = entry.find(b" ")
        if sp <= 0:
            raise InputError("entry lacks '<t_host_s> ' prefix", path=path_s, line=line, column="t")
        try:
            t = float(entry[:sp].decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise InputError(f"host time {entry[:sp][:20]!r} is not a number", path=path_s, line=line, column="t") from None
        if not math.isfinite(t):
            raise InputError("host time is not finite", path=path_s, line=line, column="t")
        if t < prev_t_s:
            raise InputError("host time goes backwards", path=path_s, line=line, column="t")
        prev_t_s = t
        yield line, t, entry[sp + 1 :]
        line += 1


def _warn_cut(path_s: str, line: int) -> None:
    # The recorder ends every entry with \n; a missing one means the recorder died mid-write.
    log.warning("%s:%d: last entry has no line end (recorder stopped mid-write)", path_s, line)


def iter_recording(path: str | Path) -> list[RecordedLine]:
    """Every line of a recording, a last one cut mid-write included. A malformed time prefix is an InputError
    naming the line."""
    path_s = str(path)
    out: list[RecordedLine] = []
    prev_t_s = -math.inf
    for first, data, whole in _blocks(path):
        for line, t, raw in _entries(data, path_s, first, prev_t_s):
            out.append(RecordedLine(t, raw))
            prev_t_s = t
            if not whole:
                _warn_cut(path_s, line)
    return out


@dataclass
class ParseStats:
    good: int = 0
    bad: Counter = field(default_factory=Counter)
    banners: int = 0  # device greetings (calib.io.protocol.Banner): not readings, not faults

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
        except Banner:
            stats.banners += 1
            continue
        except BadLine as exc:
            stats.bad[exc.reason] += 1
            continue
        stats.good += 1
        times.append(rl.t_host_s)
        readings.append(r)
    return times, readings, stats


def _block(data: bytes, path_s: str, line: int, prev_t_s: float) -> Block:
    try:
        return scan_block(data, prev_t_s)
    except PrefixProblem:
        for _ in _entries(data, path_s, line, prev_t_s):
            pass  # raises the InputError that names the line
        raise RuntimeError(f"{path_s}:{line}: the columnar and the exact reader disagree on a time prefix") from None


def scan_recording(path: str | Path, *, tag: str = "") -> tuple[UwbTable, ParseStats]:
    """A recording as a UwbTable (``t`` the host time, ``t_dev_ms`` the tag's) and the count of good and bad lines,
    read block-wise and column-wise: memory about the table's size, well under 3x the file's."""
    path_s = str(path)
    blocks: list[Block] = []
    stats = ParseStats()
    prev_t_s = -math.inf
    for first, data, whole in _blocks(path):
        if not whole:
            for line, t, _ in _entries(data, path_s, first, prev_t_s):
                _warn_cut(path_s, line)
                stats.bad[CUT_REASON] += 1
            break
        b = _block(data, path_s, first, prev_t_s)
        if b.first_bad is not None and not stats.n_bad:
            # The first bad line by its number and field, once: the rest are counted.
            log.info("%s:%d: not a reading (%s); bad lines are counted and skipped", path_s,
                        first + b.first_bad[0], b.first_bad[1])
        prev_t_s = b.last_t_s
        stats.good += len(b.range_m)
        stats.bad.update(b.bad)
        stats.banners += b.banners
        blocks.append(b)
    if stats.n_bad:
        log.info("%s: %d line(s) not readings (%s)", path_s, stats.n_bad, dict(stats.bad))
    cols = _join(blocks, tag)
    return UwbTable({k: cols[k] for k in COLUMNS if k in cols}, {}, path_s), stats


def _join(blocks: list[Block], tag: str) -> dict[str, np.ndarray]:
    """The blocks' columns end to end; each column's parts are dropped once joined, to keep the peak low."""
    lengths = [len(b.range_m) for b in blocks]
    cols: dict[str, np.ndarray] = {}
    for attr, key in (("t_host_s", "t"), ("t_dev_ms", "t_dev_ms"), ("anchor", "anchor"), ("range_m", "range_m"),
                      ("rss_dbm", "rss_dbm"), ("fppl_dbm", "fppl_dbm")):
        parts = [getattr(b, attr) for b in blocks]
        for b in blocks:
            setattr(b, attr, None)
        cols[key] = np.concatenate(parts) if parts else np.zeros(0, dtype=object if key == "anchor" else np.float64)
        del parts
    if any(b.registers is not None for b in blocks):
        regs = np.concatenate([b.registers if b.registers is not None else np.full((n, 6), np.nan)
                               for b, n in zip(blocks, lengths)])
        for i, name in enumerate(REGISTERS):
            cols[name] = np.ascontiguousarray(regs[:, i])
    if any(b.tag is not None for b in blocks):
        # A gateway's T lines name their tag; the port's own lines (R, D, arduino) are the tag given, if any.
        cols["tag"] = np.concatenate([b.tag if b.tag is not None else np.full(n, "", dtype=object)
                                      for b, n in zip(blocks, lengths)])
        if tag:
            cols["tag"][cols["tag"] == ""] = tag
    elif tag:
        cols["tag"] = np.full(len(cols["range_m"]), tag, dtype=object)
    return cols


class RecordingWriter:
    """Appends received lines to a recording: flushed per line, fsynced at least once a second.

    ``retry=True`` (the live tracker): a full disk never raises; what cannot be written is held in memory, exactly,
    and retried with every later line and every :meth:`sync_if_due` (:class:`calib.io.appender.Appender`); ``status()``
    tells what happened. Without it a write error raises OSError."""

    def __init__(self, path: str | Path, *, fsync_interval_s: float = 1.0, retry: bool = False) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise output_error(OSError(errno.EISDIR, "is a directory"), self.path)
        make_dirs(self.path.parent, shown=self.path)
        with output_errors(self.path):
            # Exactly one of the two: the retrying appender, or the file written straight through.
            self._sink: Appender | FileIO = Appender(self.path) if retry else open(self.path, "ab", buffering=0)
        self._fsync_interval_s = fsync_interval_s
        self._last_sync = time.monotonic()
        self._unsynced = False
        self.lines_written = 0

    def write(self, t_host_s: float, raw: bytes, *, sync: bool = True) -> None:
        """Append one entry. ``sync=False``: never fsync here; the caller then calls :meth:`sync_if_due` (from any
        thread) at least once an interval, e.g. to keep the fsync off a latency-critical path."""
        # One write call per entry: a reader never sees half a prefix, and a kill -9 loses at most that entry.
        entry = f"{t_host_s:.6f} ".encode("ascii") + raw + b"\n"
        if isinstance(self._sink, Appender):
            self._sink.append(entry)
        else:
            self._sink.write(entry)
        self.lines_written += 1
        self._unsynced = True
        if sync:
            self.sync_if_due()

    def sync_if_due(self) -> None:
        """fsync what was written since the last sync once the interval has passed. A reader calls it while the
        port is quiet too, so the last lines before a pause reach the disk within the interval."""
        now = time.monotonic()
        sink = self._sink
        if isinstance(sink, Appender):
            # The port may stay quiet while the disk fills and frees: the unwritten lines go out from here too.
            sink.retry()
        if self._unsynced and now - self._last_sync >= self._fsync_interval_s:
            if isinstance(sink, Appender):
                self._unsynced = False
                sink.sync()
                self._last_sync = now
                return
            # Cleared before the fsync: an entry written meanwhile by another thread marks the file again.
            self._unsynced = False
            try:
                os.fsync(sink.fileno())
            except OSError:
                self._unsynced = True
                raise
            self._last_sync = now

    def status(self) -> AppendStatus | None:
        """With ``retry``: what was written, failed, is pending or was lost; else None."""
        return self._sink.status() if isinstance(self._sink, Appender) else None

    def close(self) -> None:
        sink = self._sink
        if isinstance(sink, Appender):
            sink.close()
            return
        if not sink.closed:
            os.fsync(sink.fileno())
            sink.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
