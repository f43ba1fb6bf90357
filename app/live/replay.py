"""Feeding a recording back into the live path at ``speed`` times real time.

- :class:`DirectFeeder` puts the recorded lines straight into a pipeline's queue, with their recorded host times.
- :class:`PtyFeeder` writes them into a pseudo-terminal; a :class:`~app.live.serial_reader.SerialReader` reads the
  other end with real pyserial, exactly as it reads a tag. The reader stamps receive times itself: a
  :class:`ReplayClock` maps them back onto the recording's timeline, so estimates keep comparable times.
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import queue
import re
import threading
import time
import tty
from collections import Counter
from pathlib import Path
from typing import Callable, Iterator, Sequence

from app.live.serial_reader import ReceivedLine, SerialReader, SourceCounters
from calib.errors import InputError
from calib.io.recording import RecordedLine, iter_recording

log = logging.getLogger(__name__)


def load_recording(path: str | Path) -> tuple[Path, list[RecordedLine]]:
    """The recording at ``path``: a ``*.uwb.log`` file, or a run directory holding ``uwb.log``."""
    p = Path(path)
    if p.is_dir():
        p = p / "uwb.log"
        if not p.is_file():
            raise InputError("run directory has no uwb.log recording", path=path)
    lines = iter_recording(p)
    if not lines:
        raise InputError("recording holds no lines", path=p)
    return p, lines


ANCHOR_RECORDING = re.compile(r"\.anchor-([^./]+)\.uwb\.log$")  # <stem>.anchor-A1.uwb.log: anchor A1's port


def recording_anchor(path: str | Path) -> str:
    """The anchor whose port a recording is (``oluc track --anchor-port`` names the file ``<stem>.anchor-<A>.uwb.log``),
    "" for a tag's or a gateway's recording."""
    m = ANCHOR_RECORDING.search(Path(path).name)
    return "" if m is None else m.group(1)


def check_speed(speed: float, *, via_pty: bool) -> float:
    if not speed > 0.0 or math.isnan(speed):
        raise InputError(f"--speed must be > 0, got {speed:g}")
    if via_pty and math.isinf(speed):
        raise InputError("--via-pty needs a finite --speed: a pty carries no timestamps, receipt times are mapped "
                         "back onto the recording's timeline at that speed")
    return speed


class ReplayClock:
    """Host time for lines replayed at ``speed``: the recording's first time plus ``speed`` times the wall time
    since ``start()``. Before ``start()`` it reads the recording's first time."""

    def __init__(self, t0_s: float, speed: float) -> None:
        self._t0_s = t0_s
        self._speed = speed
        self._perf0_s: float | None = None

    def start(self) -> None:
        self._perf0_s = time.perf_counter()

    def __call__(self) -> float:
        if self._perf0_s is None:
            return self._t0_s
        return self._t0_s + (time.perf_counter() - self._perf0_s) * self._speed


class _Paced:
    """The wall-clock schedule of a recording at ``speed``: due time of each line after ``start``."""

    def __init__(self, lines: Sequence[RecordedLine], speed: float, t0_s: float | None = None) -> None:
        self.lines = lines
        self.speed = speed
        # t0_s: the time of the replay's start, shared by the recordings of several ports replayed together
        self.t0_s = t0_s if t0_s is not None else (lines[0].t_host_s if lines else 0.0)

    def batches(self, stop: threading.Event) -> Iterator[Sequence[RecordedLine]]:
        """Yield runs of lines that are due, sleeping (interruptibly) until each run is."""
        perf0 = time.perf_counter()
        i, n = 0, len(self.lines)
        while i < n and not stop.is_set():
            if math.isinf(self.speed):
                j = min(n, i + 256)
            else:
                now_rel = (time.perf_counter() - perf0) * self.speed
                due = self.lines[i].t_host_s - self.t0_s
                if due > now_rel:
                    stop.wait((due - now_rel) / self.speed)
                    continue
                j = i + 1
                while j < n and self.lines[j].t_host_s - self.t0_s <= now_rel:
                    j += 1
            yield self.lines[i:j]
            i = j


class DirectFeeder:
    """Puts recorded lines into ``out`` (blocking when it is full: a file can wait, a port cannot). ``ports``, when
    given, is each line's port (label, anchor), for the lines of several recordings merged on their host times."""

    def __init__(self, lines: Sequence[RecordedLine], out: "queue.Queue[ReceivedLine]", *, tag: str,
                 speed: float = 1.0, anchor: str = "", t0_s: float | None = None,
                 ports: Sequence[tuple[str, str]] | None = None) -> None:
        if ports is not None and len(ports) != len(lines):
            raise ValueError(f"ports: {len(ports)} for {len(lines)} lines")
        self.tag = tag
        self.anchor = anchor
        self._ports = ports
        self._paced = _Paced(lines, speed, t0_s)
        self._out = out
        self._stop = threading.Event()
        self.done = threading.Event()
        self._lines = self._bytes = 0
        self._lines_of: Counter[str] = Counter()
        self._started = False
        self._thread = threading.Thread(target=self._run, name=f"replay-{tag}", daemon=True)

    def start(self) -> None:
        if not self._started:  # the ports of a merged replay share one feeder: each starts it
            self._started = True
            self._thread.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def counters(self, label: str | None = None) -> SourceCounters:
        n = self._lines if label is None else self._lines_of[label]
        return SourceCounters(lines=n, bytes=self._bytes, connects=1, connected=not self.done.is_set())

    def _run(self) -> None:
        try:
            i = 0
            for batch in self._paced.batches(self._stop):
                for rl in batch:
                    tag, anchor = (self.tag, self.anchor) if self._ports is None else self._ports[i]
                    i += 1
                    while not self._stop.is_set():
                        try:
                            self._out.put(ReceivedLine(tag, rl.t_host_s, time.perf_counter(), rl.raw, anchor),
                                          timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    else:
                        return
                    self._lines += 1
                    self._lines_of[tag] += 1
                    self._bytes += len(rl.raw) + 1
        finally:
            self.done.set()


def merge_recordings(recordings: Sequence[tuple[tuple[str, str], Sequence[RecordedLine]]],
                     ) -> tuple[list[RecordedLine], list[tuple[str, str]]]:
    """The lines of several ports' recordings in host-time order (stable: a port's own order kept), with each
    line's port (label, anchor)."""
    tagged = heapq.merge(*([(rl.t_host_s, k, i, rl) for i, rl in enumerate(lines)]
                           for k, (_, lines) in enumerate(recordings)))
    lines, ports = [], []
    for _, k, _, rl in tagged:
        lines.append(rl)
        ports.append(recordings[k][0])
    return lines, ports


class PtyFeeder:
    """Writes recorded lines, each with its LF, into a pty's master side; ``slave_path`` is the port to read.

    ``ready`` is polled before the first write: pyserial discards pending input when it opens a port, so writing
    before the reader has the port open would lose lines.
    """

    def __init__(self, lines: Sequence[RecordedLine], *, speed: float, clock: ReplayClock | None = None,
                 ready: Callable[[float], bool] | None = None, ready_timeout_s: float = 10.0,
                 t0_s: float | None = None) -> None:
        self._paced = _Paced(lines, speed, t0_s)
        self._clock = clock
        self._ready = ready
        self._ready_timeout_s = ready_timeout_s
        self._master_fd, self._slave_fd = os.openpty()
        # Raw from the start: until pyserial configures the port, the line discipline would echo and turn CR into LF.
        tty.setraw(self._slave_fd)
        self.slave_path = os.ttyname(self._slave_fd)
        self._stop = threading.Event()
        self.done = threading.Event()
        self.lines_written = 0
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="replay-pty", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def close(self) -> None:
        for fd in (self._master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass  # already closed

    def _run(self) -> None:
        try:
            if self._ready is not None and not self._ready(self._ready_timeout_s):
                self.error = f"the reader did not open {self.slave_path} within {self._ready_timeout_s:g} s"
                log.error("replay: %s", self.error)
                return
            if self._clock is not None:
                self._clock.start()
            for batch in self._paced.batches(self._stop):
                data = b"".join(rl.raw + b"\n" for rl in batch)
                view = memoryview(data)
                while view:
                    view = view[os.write(self._master_fd, view):]
                self.lines_written += len(batch)
        except OSError as exc:
            self.error = f"writing to {self.slave_path} failed: {exc}"
            log.error("replay: %s", self.error)
        finally:
            self.done.set()


class DirectSource:
    """A recording fed straight into a pipeline queue (``LineSource``). ``feeder`` and ``label``: one port's view
    of a feeder that several ports' recordings share, merged on their host times (see :func:`merge_recordings`)."""

    def __init__(self, lines: Sequence[RecordedLine], out: "queue.Queue[ReceivedLine]", *, tag: str,
                 speed: float, anchor: str = "", t0_s: float | None = None,
                 feeder: DirectFeeder | None = None) -> None:
        self._feeder = feeder or DirectFeeder(lines, out, tag=tag, speed=speed, anchor=anchor, t0_s=t0_s)
        self._label = None if feeder is None else tag
        self.n_lines = len(lines)

    def start(self) -> None:
        self._feeder.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        self._feeder.stop(timeout_s=timeout_s)

    def counters(self) -> SourceCounters:
        return self._feeder.counters(self._label)

    def finished(self) -> bool:
        return self._feeder.done.is_set()


class PtyReplaySource:
    """A recording written into a pty and read back by a real :class:`SerialReader` (``LineSource``)."""

    def __init__(self, lines: Sequence[RecordedLine], out: "queue.Queue[ReceivedLine]", *, tag: str,
                 speed: float, anchor: str = "", t0_s: float | None = None) -> None:
        t0 = lines[0].t_host_s if t0_s is None else t0_s
        self.clock = ReplayClock(t0, speed)
        self._feeder = PtyFeeder(lines, speed=speed, clock=self.clock, ready=self._reader_ready, t0_s=t0)
        self.reader = SerialReader(self._feeder.slave_path, out, tag=tag, anchor=anchor, clock=self.clock,
                                   read_timeout_s=0.05)
        self.n_lines = len(lines)

    def _reader_ready(self, timeout_s: float) -> bool:
        return self.reader.wait_connected(timeout_s=timeout_s)

    @property
    def error(self) -> str | None:
        return self._feeder.error

    def start(self) -> None:
        self.reader.start()
        self._feeder.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        self._feeder.stop(timeout_s=timeout_s)
        self.reader.stop(timeout_s=timeout_s)
        self._feeder.close()

    def counters(self) -> SourceCounters:
        return self.reader.counters()

    def finished(self) -> bool:
        # Counted by the reader, not by the pty's queue: bytes written to a pty master reach the queue a moment
        # later, so an empty queue right after the last write does not mean the reader has them.
        if not self._feeder.done.is_set():
            return False
        return self._feeder.error is not None or self.reader.counters().lines >= self._feeder.lines_written
