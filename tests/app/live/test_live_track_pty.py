"""Acceptance: ``oluc track`` driven through a pty with real pyserial.

Five minutes of a walk (10 Hz x 3 anchors), replayed at 30x (10 s), with garbage bytes, a bad checksum, a cut-off line, a bad
number, an empty line, and the port unplugged (mid-line) and re-plugged at the same path. Every good line must be
processed, the bad ones counted exactly, and the recording must hold every line sent, byte for byte.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from live_support import make_site, open_raw_pty, point_link, stopped, synthetic_walk, wait_drained, write_all
from scipy.spatial import cKDTree

from calib.io.protocol import with_checksum
from calib.io.recording import iter_recording
from calib.io.trajectory import read_trajectory

# The estimator is the app's own (fusion's RLS, wired in app.live.wiring).
TRACK = [sys.executable, "-m", "app.cli", "-v", "track"]
SPEEDUP = 30.0  # the walk's 30 lines/s are sent this many times faster


class StderrWatch:
    """Collects a child's stderr on a thread; waits for the reader's 'connected ... (connection N)' lines."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._pump, args=(proc,), daemon=True)
        self._t.start()

    def _pump(self, proc: subprocess.Popen) -> None:
        for raw in proc.stderr:  # type: ignore[union-attr]
            s = raw.decode(errors="replace").rstrip("\n")
            self.lines.append(s)
            self._q.put(s)

    def wait_connection(self, n: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        pat = re.compile(rf"connected to .* \(connection {n}\)")
        while time.monotonic() < deadline:
            try:
                if pat.search(self._q.get(timeout=0.1)):
                    return
            except queue.Empty:
                continue
        raise TimeoutError(f"no connection {n}; stderr:\n" + "\n".join(self.lines[-30:]))


def _entries(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def _rows(path: Path) -> int:
    return max(_entries(path) - 1, 0)


def _wait_for(cond, what: str, watch: StderrWatch, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}; stderr:\n" + "\n".join(watch.lines[-30:]))
        time.sleep(0.01)


@pytest.mark.slow
def test_track_through_a_pty_processes_every_good_line_and_records_every_line(tmp_path):
    make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=5.0, rate_hz=10.0, seed=7)
    assert len(walk.lines) == 9000
    link = tmp_path / "ttyUSB0"
    rec, out = tmp_path / "walk.uwb.log", tmp_path / "walk.csv"

    # What goes down the wire, in order; each entry is one line's bytes before its LF (CR kept).
    good = [ln + (b"\r" if i % 5 else b"") for i, ln in enumerate(walk.lines)]  # most end in CRLF, println-style
    faults = {
        1000: b"\x00\xff\xfe\x13 garbage \x80\x81",                              # format
        2000: with_checksum("R,200000,A1,3.21,-80.00,-82.00")[:-2].encode() + b"00\r",  # checksum
        3000: b"R,300000,A2,4.1\r",                                               # format: cut-off line
        3500: b"R,350000,A3,x.yz,-80.00,-82.00",                                  # number
        6000: b"\r",                                                              # empty
    }
    unplug_at, fragment = 4500, b"R,450000,A2,4."                                 # format: cut by the unplug
    assert with_checksum("R,200000,A1,3.21,-80.00,-82.00")[-2:] != "00"

    master, slave, path = open_raw_pty()
    point_link(link, path)
    # No smoother: its lag is in host seconds, and 30x crams 30 times the epochs into it (see test_live_wiring for
    # the smoother on a real-time walk).
    cmd = TRACK + ["--port", str(link), "--site", str(tmp_path / "site.toml"), "--model", "raw",
                   "--record", str(rec), "--out", str(out), "--no-viewer", "--no-smoother", "--json"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    watch = StderrWatch(proc)
    sent: list[bytes] = []
    with stopped(proc, lambda: (master, slave)):
        watch.wait_connection(1)
        n_good = 0
        t_start = time.perf_counter()
        for i, line in enumerate(good):
            if i in faults:
                write_all(master, faults[i] + b"\n")
                sent.append(faults[i])
            if i == unplug_at:
                write_all(master, fragment)
                sent.append(fragment)
                # Unplug mid-line: the tag's node vanishes, then both ends of its pty go.
                wait_drained(slave)
                t_unplug = time.perf_counter()
                point_link(link, str(tmp_path / "gone"))
                os.close(master)
                os.close(slave)
                time.sleep(0.3)  # unplugged for a moment: the reader retries against nothing
                master, slave, path = open_raw_pty()
                point_link(link, path)
                watch.wait_connection(2)
                t_start += time.perf_counter() - t_unplug
            # 30x real time. Faster would only test the machine: past what the app keeps up with, a full queue
            # drops lines by design.
            delay_s = t_start + n_good / (SPEEDUP * 30.0) - time.perf_counter()
            if delay_s > 0.002:
                time.sleep(delay_s)
            write_all(master, line + b"\n")
            sent.append(line)
            n_good += 1
            if n_good % 300 == 0 and _rows(out) > 0:
                # On a loaded machine, let the app catch up rather than fill its queue (once the estimators have
                # started; before that they make no estimates to wait for).
                _wait_for(lambda: _rows(out) >= n_good - 1500, "estimates fell behind", watch)
        _wait_for(lambda: _entries(rec) >= len(sent), "recording incomplete", watch)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, "\n".join(watch.lines[-30:])

    # The recording holds every line sent, unchanged, in order.
    entries = iter_recording(rec)
    assert [e.raw for e in entries] == sent
    t = np.array([e.t_host_s for e in entries])
    assert (np.diff(t) >= 0).all()

    (stats,) = json.loads(stdout)["tags"].values()
    assert stats["lines"] == len(sent) == 9000 + len(faults) + 1
    assert stats["good"] == 9000
    assert stats["bad"] == {"format": 3, "checksum": 1, "number": 1, "empty": 1}
    assert (stats["drops"], stats["reconnects"], stats["errors"], stats["unknown_anchor"]) == (0, 1, 0, 0)

    # Every good line was turned into an estimate and appended to --out, but for the RLS's start: it multilaterates
    # over the first round of the 3 anchors and starts from that fix at the range that completes the next round.
    n_start = 2 * 3 - 1
    traj = read_trajectory(out)
    assert len(traj) == stats["estimates"] == 9000 - n_start
    # The estimates follow the walked ellipse. A sanity bound only: host times are compressed 30x and, on a loaded
    # machine, lines arrive in bursts, which a filter with time-based process noise tracks with lag (compare by
    # path, not time). test_live_wiring checks accuracy on real-time stamps.
    d, _ = cKDTree(walk.p_site[:, :2]).query(traj.p_site[:, :2])
    assert np.median(d) < 0.3 and np.percentile(d, 95) < 1.5
