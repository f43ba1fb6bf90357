"""The serial reader over real ptys with real pyserial: raw recording, bounded queue, unplug and re-plug."""

from __future__ import annotations

import os
import queue
import threading
import time

import pytest
from live_support import open_raw_pty, point_link, write_all

from app.live.serial_reader import SerialReader
from calib.io.recording import RecordingWriter, iter_recording


def _wait(cond, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met")
        time.sleep(0.005)


@pytest.fixture
def readers():
    started: list[SerialReader] = []
    yield started
    for r in started:
        r.stop()


def _reader(readers, port, q, **kw) -> SerialReader:
    kw.setdefault("backoff_initial_s", 0.02)
    kw.setdefault("backoff_max_s", 0.1)
    r = SerialReader(str(port), q, tag="T1", **kw)
    readers.append(r)
    r.start()
    return r


@pytest.fixture
def pty():
    """A raw pty (master, slave, slave's path), closed after the test."""
    fds = open_raw_pty()
    yield fds
    for fd in fds[:2]:
        try:
            os.close(fd)
        except OSError:
            pass  # the test closed it (an unplug)


def _recording_reader(tmp_path, readers, port, *, maxsize: int = 100, **kw):  # type: ignore[no-untyped-def]
    """A reader of ``port`` recording to ``r.uwb.log``, connected: (recorder, queue, reader)."""
    rec = RecordingWriter(tmp_path / "r.uwb.log")
    q: queue.Queue = queue.Queue(maxsize=maxsize)
    r = _reader(readers, port, q, recorder=rec, **kw)
    assert r.wait_connected(timeout_s=5)
    return rec, q, r


def _drain(q: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def test_every_line_is_recorded_raw_and_queued(tmp_path, readers, pty):
    master, slave, path = pty
    rec, q, r = _recording_reader(tmp_path, readers, path)
    lines = [b"R,1,A1,3.00,-80.00,-82.00", b"R,2,A2,4.00,-80.00,-82.00\r", b"\x00\xff\xfe junk \x80", b"", b"\r",
             b"from: 1A2B\t Range: 2.31 m\t RX power: -79.10 dBm"]
    # Split writes so that lines straddle reads, as they do on a real port.
    data = b"".join(x + b"\n" for x in lines)
    write_all(master, data[:7])
    time.sleep(0.02)
    write_all(master, data[7:])
    _wait(lambda: r.counters().lines == len(lines))
    got = _drain(q)
    assert [g.raw for g in got] == lines
    assert all(g.tag == "T1" for g in got)
    t = [g.t_host_s for g in got]
    assert t == sorted(t)
    r.stop()
    rec.close()
    assert [e.raw for e in iter_recording(rec.path)] == lines
    c = r.counters()
    assert (c.lines, c.bytes, c.drops, c.connects, c.disconnects) == (len(lines), len(data), 0, 1, 0)


def test_full_queue_drops_and_counts_but_records_everything(tmp_path, readers, pty):
    master, slave, path = pty
    rec, q, r = _recording_reader(tmp_path, readers, path, maxsize=5)
    lines = [f"R,{i},A1,3.00,-80.00,-82.00".encode() for i in range(200)]
    write_all(master, b"".join(x + b"\n" for x in lines))
    _wait(lambda: r.counters().lines == 200)
    c = r.counters()
    assert c.drops == 195 and q.qsize() == 5
    assert [g.raw for g in _drain(q)] == lines[:5]
    r.stop()
    rec.close()
    assert [e.raw for e in iter_recording(rec.path)] == lines


def test_unplug_records_the_cut_line_and_replug_at_the_same_path_reconnects(tmp_path, readers):
    link = tmp_path / "ttyUSB0"
    master, slave, path = open_raw_pty()
    point_link(link, path)
    rec = RecordingWriter(tmp_path / "r.uwb.log")
    q: queue.Queue = queue.Queue(maxsize=100)
    r = _reader(readers, link, q, recorder=rec)
    assert r.wait_connected(1, timeout_s=5)
    first = b"R,1,A1,3.00,-80.00,-82.00\r\nR,2,A1,3."
    write_all(master, first)
    _wait(lambda: r.counters().bytes == len(first))
    # Unplug: the device node disappears (the link dangles; a stale /dev/pts number may be reused by anyone), and
    # both ends of the pty go.
    point_link(link, str(tmp_path / "gone"))
    os.close(master)
    os.close(slave)
    _wait(lambda: r.counters().disconnects == 1)
    assert not r.counters().connected and r.counters().lines == 2
    time.sleep(0.15)  # a few failed reopen attempts against the vanished node
    master, slave, path = open_raw_pty()
    point_link(link, path)
    assert r.wait_connected(2, timeout_s=5)
    write_all(master, b"R,3,A1,3.10,-80.00,-82.00\n")
    _wait(lambda: r.counters().lines == 3)
    r.stop()
    rec.close()
    want = [b"R,1,A1,3.00,-80.00,-82.00\r", b"R,2,A1,3.", b"R,3,A1,3.10,-80.00,-82.00"]
    assert [e.raw for e in iter_recording(rec.path)] == want
    assert [g.raw for g in _drain(q)] == want
    c = r.counters()
    assert (c.connects, c.disconnects) == (2, 1)
    os.close(master)
    os.close(slave)


def test_port_absent_at_start_is_waited_for(tmp_path, readers):
    link = tmp_path / "ttyACM0"
    q: queue.Queue = queue.Queue(maxsize=10)
    r = _reader(readers, link, q)
    time.sleep(0.1)
    assert r.alive and r.counters().connects == 0
    master, slave, path = open_raw_pty()
    point_link(link, path)
    assert r.wait_connected(timeout_s=5)
    write_all(master, b"hello\n")
    _wait(lambda: q.qsize() == 1)
    assert q.get().raw == b"hello"
    r.stop()
    os.close(master)
    os.close(slave)


def test_stop_passes_on_a_fragment_and_bounds_a_line_without_end(tmp_path, readers, pty):
    master, slave, path = pty
    rec, q, r = _recording_reader(tmp_path, readers, path, max_line_bytes=16)
    write_all(master, b"x" * 40)
    _wait(lambda: r.counters().bytes == 40)
    r.stop()
    rec.close()
    assert [e.raw for e in iter_recording(rec.path)] == [b"x" * 16, b"x" * 16, b"x" * 8]
    assert r.counters().oversize == 2


def test_recording_is_fsynced_off_the_reader_thread_while_lines_come_and_while_the_port_is_quiet(
        tmp_path, readers, monkeypatch):
    synced: list[tuple[float, str]] = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append((time.monotonic(), threading.current_thread().name)),
                                                 real_fsync(fd))[1])
    master, slave, path = open_raw_pty()
    rec = RecordingWriter(tmp_path / "r.uwb.log", fsync_interval_s=0.2)
    r = _reader(readers, path, queue.Queue(maxsize=100), recorder=rec, read_timeout_s=0.02, sync_poll_s=0.02)
    assert r.wait_connected(timeout_s=5)
    for k in range(30):  # 0.6 s of lines: synced about every 0.2 s while they come
        write_all(master, b"a%d\n" % k)
        time.sleep(0.02)
    _wait(lambda: r.counters().lines == 30)
    assert len(synced) >= 2
    time.sleep(0.4)  # every line so far is synced by now
    n = len(synced)
    t_written = time.monotonic()
    write_all(master, b"b\n")  # one more, then the port stays quiet: it is synced within the interval
    _wait(lambda: len(synced) > n, timeout_s=2.0)
    _wait(lambda: r.counters().lines == 31)
    assert synced[n][0] - t_written <= 0.5
    # The fsync (milliseconds on a busy disk) never holds up the reader between a line's arrival and its hand-over.
    assert {name for _, name in synced} == {"record-sync-T1"}
    r.stop()
    rec.close()
    os.close(master)
    os.close(slave)
