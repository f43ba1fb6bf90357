"""calib.io.appender: a full disk (ENOSPC injected) never loses, drops or interleaves an entry; the live writers on it."""

from __future__ import annotations

import errno
import logging
import os

import pytest

from calib.io.appender import Appender
from calib.io.recording import RecordingWriter, iter_recording
from calib.io.trajectory import TrajectoryWriter, read_trajectory

_os_write = os.write


class FullDisk:
    """os.write for a disk with ``free`` bytes left: short writes, then ENOSPC, until ``free`` is raised."""

    def __init__(self, free: int) -> None:
        self.free = free
        self.calls = 0

    def __call__(self, fd: int, data) -> int:
        self.calls += 1
        if self.free <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = _os_write(fd, bytes(data[: self.free]))
        self.free -= n
        return n


def entries(n: int) -> list[bytes]:
    return [f"{k:06d} entry {'x' * (k % 7)}\n".encode() for k in range(n)]


def test_a_full_disk_keeps_the_unwritten_tail_and_catches_up_byte_for_byte(tmp_path, caplog):
    disk = FullDisk(free=100)
    app = Appender(tmp_path / "f.log", write=disk)
    data = entries(50)
    with caplog.at_level(logging.WARNING, logger="calib.io.appender"):
        ok = [app.append(e) for e in data[:30]]
        assert ok[0] and not ok[-1]
        # The file holds a prefix of the bytes, in order, cut where the disk filled (half an entry).
        assert b"".join(data[:30]).startswith((tmp_path / "f.log").read_bytes())
        st = app.status()
        assert st.failures > 0 and st.pending_entries > 0 and st.entries == 30 and "space" in st.error
        disk.free = 10**6  # space again
        assert all(app.append(e) for e in data[30:])
        assert app.close().complete
    assert (tmp_path / "f.log").read_bytes() == b"".join(data)
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "f.log" in errors[0].getMessage()  # said once, not per entry


def test_closed_on_a_full_disk_it_counts_what_is_lost_and_ends_on_a_whole_entry(tmp_path):
    disk = FullDisk(free=250)
    app = Appender(tmp_path / "f.log", write=disk)
    data = entries(40)
    for e in data:
        app.append(e)
    st = app.close()
    kept = (tmp_path / "f.log").read_bytes()
    n_kept = kept.count(b"\n")
    assert kept == b"".join(data[:n_kept]) and len(kept) <= 250  # the half entry at the end was cut off
    assert st.lost_entries == 40 - n_kept and not st.complete


def test_entries_beyond_the_memory_cap_are_refused_and_counted(tmp_path):
    app = Appender(tmp_path / "f.log", write=FullDisk(free=0), max_pending_bytes=100)
    for e in entries(30):
        app.append(e)
    st = app.status()
    assert st.pending_bytes <= 100 and st.entries + st.lost_entries == 30 and st.lost_entries > 0


def test_the_live_recording_and_trajectory_survive_a_full_disk(tmp_path, monkeypatch):
    disk = FullDisk(free=300)
    monkeypatch.setattr(os, "write", disk)  # the default writer, as the app uses it
    rec = RecordingWriter(tmp_path / "r.uwb.log", retry=True)
    traj = TrajectoryWriter(tmp_path / "t.csv", retry=True)
    lines = [f"R,{k},A1,3.{k:02d},-80.00,-82.00".encode() for k in range(60)]
    for k, raw in enumerate(lines):
        rec.write(100.0 + k, raw, sync=False)
        traj.write(100.0 + k, [1.0, 2.0, 1.1], None, tag="T1")
        if k == 40:
            disk.free = 10**6
    rec.sync_if_due()
    assert rec.status().complete and traj.status().complete and rec.status().failures > 0
    rec.close()
    traj.close()
    assert [e.raw for e in iter_recording(tmp_path / "r.uwb.log")] == lines
    assert len(read_trajectory(tmp_path / "t.csv")) == 60


def test_without_retry_a_write_error_still_raises(tmp_path):
    rec = RecordingWriter(tmp_path / "r.uwb.log")

    class Full:
        def write(self, _):
            raise OSError(errno.ENOSPC, "No space left on device")

    rec._sink = Full()
    with pytest.raises(OSError, match="space"):
        rec.write(1.0, b"x")
