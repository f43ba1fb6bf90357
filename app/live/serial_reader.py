"""One reader thread per serial port: lines in, each recorded raw before anything parses it, pushed into a bounded
queue without ever blocking.

The reader owns the port. When the port vanishes (USB unplug: pyserial raises SerialException or OSError) it records
the fragment of a line it was holding, closes the port and reopens it with exponential backoff until it is back.
The recording's periodic fsync (milliseconds on a busy disk) runs on a thread of its own, never between a line's
arrival and its hand-over.
"""

from __future__ import annotations

import logging
import os
import queue
import select
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import serial

from app.live._throttle import Throttle
from calib.io.recording import RecordingWriter

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ReceivedLine:
    """One line as it came off a port.

    raw: the bytes before the terminating LF (a CR before it is kept), or a fragment cut off by a disconnect.
    t_host_s: host receive time, s (the time the recording stores; non-decreasing per port).
    t_rx_perf_s: ``time.perf_counter()`` at receipt, s, for latency.
    anchor: for an anchor-side port (``--anchor-port A1=DEV``), the anchor whose device the port is; "" for a tag's
    or a gateway's port. ``tag`` is then the port's label, not a tag.
    """

    tag: str
    t_host_s: float
    t_rx_perf_s: float
    raw: bytes
    anchor: str = ""


@dataclass(frozen=True, slots=True)
class SourceCounters:
    """What a line source has done so far. ``connects`` counts successful opens (1 + reconnects)."""

    lines: int = 0
    bytes: int = 0
    drops: int = 0
    connects: int = 0
    disconnects: int = 0
    oversize: int = 0  # runs of bytes without a line end, cut at max_line_bytes
    record_errors: int = 0
    connected: bool = False


@dataclass(frozen=True, slots=True)
class ReaderTiming:
    """A reader's waits, s: the port's read timeout, how often the recording's fsync is checked, the reconnect
    backoff (doubling from initial to max)."""

    read_timeout_s: float = 0.1
    sync_poll_s: float = 0.1
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 < self.backoff_initial_s <= self.backoff_max_s:
            raise ValueError("need 0 < backoff_initial_s <= backoff_max_s")
        if not self.sync_poll_s > 0.0:
            raise ValueError("sync_poll_s must be > 0")


class SerialPort(Protocol):
    """The part of ``serial.Serial`` the reader uses."""

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def cancel_read(self) -> None: ...

    def close(self) -> None: ...


PortOpener = Callable[[str, int, float], SerialPort]


_DRAIN_READS = 16  # at the stop, at most this many reads of what the port holds
_READ_MAX_BYTES = 65536  # one read takes all a port holds (a 115200 baud port brings 11.5 kB a second)


def _posix_fds(ser: SerialPort) -> tuple[int | None, int | None]:
    """A pyserial POSIX port's file descriptor and the pipe its ``cancel_read`` writes to; (None, None) for any
    other port (other platforms, the tests' fakes), which is read through ``read``."""
    abort = getattr(ser, "pipe_abort_read_r", None)
    fileno = getattr(ser, "fileno", None)
    if not isinstance(ser, serial.Serial) or not isinstance(abort, int) or fileno is None:
        return None, None
    try:
        return int(fileno()), abort
    except (OSError, ValueError, AttributeError, serial.SerialException):
        return None, None


def open_pyserial(port: str, baud: int, timeout_s: float) -> SerialPort:
    # exclusive: a flock on the device, so that a second reader (another tracker, a terminal program using the same
    # lock) cannot take half the bytes; the tracker's lock file (app.live.port_lock) names the holder.
    return serial.Serial(port, baud, timeout=timeout_s, exclusive=True)


class SerialReader:
    """Reads ``port`` on its own thread until ``stop()``.

    Every line goes first to ``recorder`` (when given), then into ``out`` with ``put_nowait``: when the queue is full
    the line is dropped and counted, the port is never left unread. ``clock`` stamps host receive times. With a
    recorder, a second thread checks every ``sync_poll_s`` whether the recording's fsync is due and does it there.
    """

    def __init__(
        self,
        port: str,
        out: "queue.Queue[ReceivedLine]",
        *,
        tag: str,
        anchor: str = "",
        baud: int = 115200,
        recorder: RecordingWriter | None = None,
        clock: Callable[[], float] = time.time,
        read_timeout_s: float = 0.1,
        sync_poll_s: float = 0.1,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 2.0,
        max_line_bytes: int = 4096,
        open_port: PortOpener = open_pyserial,
    ) -> None:
        self._opt = ReaderTiming(read_timeout_s, sync_poll_s, backoff_initial_s, backoff_max_s)
        if max_line_bytes < 1:
            raise ValueError("max_line_bytes must be >= 1")
        self._max_line_bytes = max_line_bytes
        self.port, self.tag, self.anchor, self.baud = port, tag, anchor, baud
        self._out = out
        self._recorder = recorder
        self._clock = clock
        self._open_port = open_port
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._ser: SerialPort | None = None
        self._buf = bytearray()
        self._last_t_host_s = -float("inf")
        self._last_mono_s = 0.0  # time.monotonic() at the last host time
        self._drop_log = Throttle(1.0)
        self._record_log = Throttle(1.0)
        self._lines = self._bytes = self._drops = 0
        self._connects = self._disconnects = self._oversize = self._record_errors = 0
        self._thread = threading.Thread(target=self._run, name=f"serial-{tag}", daemon=True)
        self._sync_thread = (None if recorder is None else
                             threading.Thread(target=self._sync_loop, name=f"record-sync-{tag}", daemon=True))

    # -- control ---------------------------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()
        if self._sync_thread is not None:
            self._sync_thread.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Stop reading and wait for the thread. A fragment without its line end is recorded and passed on."""
        self._stop.set()
        with self._cond:
            if self._ser is not None:
                try:
                    self._ser.cancel_read()
                except (serial.SerialException, OSError):
                    pass  # the port is going away anyway; the read times out within read_timeout_s
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        if self._sync_thread is not None and self._sync_thread.is_alive():
            self._sync_thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def wait_connected(self, connects: int = 1, *, timeout_s: float | None = None) -> bool:
        """Block until the port has been opened ``connects`` times in all (and is open). False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._connects >= connects and self._ser is not None, timeout_s)

    def counters(self) -> SourceCounters:
        return SourceCounters(
            self._lines, self._bytes, self._drops, self._connects, self._disconnects, self._oversize,
            self._record_errors, self._ser is not None,
        )

    # -- thread ----------------------------------------------------------------------------------------------------

    def _run(self) -> None:
        backoff_s = self._opt.backoff_initial_s
        failing_since_log = False
        while not self._stop.is_set():
            try:
                ser = self._open_port(self.port, self.baud, self._opt.read_timeout_s)
            except (serial.SerialException, OSError, ValueError) as exc:
                # Log the first failure of a streak only: an unplugged tag would otherwise fill the log.
                if not failing_since_log:
                    log.warning("%s: cannot open %s (%s); retrying", self.tag, self.port, exc)
                    failing_since_log = True
                self._stop.wait(backoff_s)
                backoff_s = min(2.0 * backoff_s, self._opt.backoff_max_s)
                continue
            backoff_s = self._opt.backoff_initial_s
            failing_since_log = False
            with self._cond:
                self._ser = ser
                self._connects += 1
                self._cond.notify_all()
            log.info("%s: connected to %s (connection %d)", self.tag, self.port, self._connects)
            lost: Exception | None = None
            try:
                self._read_until_lost(ser)
            except (serial.SerialException, OSError) as exc:
                lost = exc
            finally:
                self._flush_fragment()
                with self._cond:
                    self._ser = None
                    if lost is not None and not self._stop.is_set():
                        self._disconnects += 1
                    self._cond.notify_all()
                try:
                    ser.close()
                except (serial.SerialException, OSError):
                    pass  # closing a port that has vanished may fail; there is nothing left to release
            if lost is not None and not self._stop.is_set():
                log.warning("%s: lost %s (%s); reconnecting", self.tag, self.port, lost)

    def _read_until_lost(self, ser: SerialPort) -> None:
        fd, abort = _posix_fds(ser)
        if fd is not None and abort is not None:
            self._select_until_lost(fd, abort)
            return
        while not self._stop.is_set():
            # Block for the first byte (up to the read timeout), then take whatever else has arrived: a line is
            # handed on as soon as its LF is in, not after a fixed-size read fills up.
            chunk = ser.read(ser.in_waiting or 1)
            if chunk:
                self._feed(chunk)

    def _select_until_lost(self, fd: int, abort: int) -> None:
        """pyserial's POSIX port read as :meth:`_read_until_lost` reads any port, in one wait and one read a
        line: wait for the port (or ``cancel_read``'s pipe, up to the read timeout), then take all it holds.
        ``read(in_waiting or 1)`` took two of each, and pyserial's loop around them, per line: the reader's
        CPU at a tag's 80 lines/s was mostly that."""
        timeout_s = self._opt.read_timeout_s
        while not self._stop.is_set():
            ready, _, _ = select.select([fd, abort], [], [], timeout_s)
            if abort in ready:
                os.read(abort, 1000)  # cancel_read: stop() is waking us
                continue
            if not ready:
                continue
            try:
                chunk = os.read(fd, _READ_MAX_BYTES)
            except (BlockingIOError, InterruptedError):
                continue  # ready, yet nothing after all: wait again, as pyserial does
            if not chunk:  # pyserial's own rule: ready but empty is a port that has gone
                raise serial.SerialException("device reports readiness to read but returned no data "
                                             "(device disconnected or multiple access on port?)")
            self._feed(chunk)
        self._drain(fd)

    def _drain(self, fd: int) -> None:
        """At the stop: what the port already holds has been received (the kernel has it), so it is recorded
        too; a few reads of all it holds, not a chase after a port that keeps sending."""
        for _ in range(_DRAIN_READS):
            ready, _, _ = select.select([fd], [], [], 0.0)
            if not ready:
                return
            try:
                chunk = os.read(fd, _READ_MAX_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            if not chunk:
                return
            self._feed(chunk)

    def _feed(self, chunk: bytes) -> None:
        t_host_s = self._host_time()
        t_perf_s = time.perf_counter()
        self._bytes += len(chunk)
        buf = self._buf
        buf += chunk
        start = 0
        while (nl := buf.find(b"\n", start)) >= 0:
            self._emit(bytes(buf[start:nl]), t_host_s, t_perf_s)
            start = nl + 1
        del buf[:start]
        # A stream without line ends (wrong baud rate, noise) must not grow the buffer without bound.
        while len(buf) > self._max_line_bytes:
            self._oversize += 1
            self._emit(bytes(buf[: self._max_line_bytes]), t_host_s, t_perf_s)
            del buf[: self._max_line_bytes]

    def _flush_fragment(self) -> None:
        if self._buf:
            fragment = bytes(self._buf)
            self._buf.clear()
            self._emit(fragment, self._host_time(), time.perf_counter())

    def _host_time(self) -> float:
        # Recordings require non-decreasing host times; a wall clock stepped back (NTP, a user) must not break
        # that, nor freeze them until it catches up (an hour's lines at one time, the smoother's ranges all shed):
        # while it is behind, they go on from the last one by the monotonic clock.
        t, mono_s = self._clock(), time.monotonic()
        if t < self._last_t_host_s:
            t = self._last_t_host_s + max(mono_s - self._last_mono_s, 0.0)
        self._last_t_host_s, self._last_mono_s = t, mono_s
        return t

    def _emit(self, raw: bytes, t_host_s: float, t_perf_s: float) -> None:
        if self._recorder is not None:
            try:
                self._recorder.write(t_host_s, raw, sync=False)
            except OSError as exc:
                with self._cond:  # the sync thread counts fsync failures into the same counter
                    self._record_errors += 1
                if (n := self._record_log.tick()) is not None:
                    log.error("%s: cannot write the recording %s (%s; %d more failures)",
                              self.tag, self._recorder.path, exc, n)
        self._lines += 1
        try:
            self._out.put_nowait(ReceivedLine(self.tag, t_host_s, t_perf_s, raw, self.anchor))
        except queue.Full:
            self._drops += 1
            if self._drop_log.tick() is not None:
                log.warning("%s: processing is behind, dropped a line (%d drops in all)", self.tag, self._drops)

    def _sync_loop(self) -> None:
        """fsync the recording once its interval has passed, while lines come and while the port is quiet, until the
        reader has ended; then once more, after the last line it recorded. os.fsync releases the GIL, so the reader
        and the pipeline run on while the disk works."""
        while not self._stop.wait(self._opt.sync_poll_s):
            self._sync_recorder()
        self._thread.join(5.0)  # the reader records the fragment it held as it stops
        self._sync_recorder()

    def _sync_recorder(self) -> None:
        if self._recorder is None:
            return
        try:
            self._recorder.sync_if_due()
        except OSError as exc:
            with self._cond:
                self._record_errors += 1
            if self._record_log.tick() is not None:
                log.error("%s: cannot sync the recording %s (%s)", self.tag, self._recorder.path, exc)
