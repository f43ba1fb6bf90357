"""Red team of the live path's CPU savings (branch live1): `oluc track` on a pty as a hostile user drives it. Each
test pins a promise of the README's "What OLUC promises" table that one of them broke."""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from live_support import LatestRangesLS, make_site, open_raw_pty, stopped, synthetic_walk, unread, write_all
from test_live_track_pty import StderrWatch, _entries, _wait_for

import app.commands.track as track_cmd
from app.cli import main
from app.live.pipeline import TagPipeline, TagUpdate
from app.live.secondary import SecondaryBudget
from app.live.serial_reader import ReceivedLine, SerialReader
from app.live.wiring import smoother_factory
from calib.io.protocol import with_checksum
from calib.io.recording import iter_recording
from calib.io.site import Site, TagSpec
from calib.records.correction import Correction

SITE_3 = Site({"A1": np.array([0.0, 0.0, 2.0]), "A2": np.array([8.0, 0.0, 2.2]), "A3": np.array([4.0, 7.0, 2.1])})
TRACK = [sys.executable, "-m", "app.cli", "-v", "track"]


def _track(tmp_path: Path, send, *, extra: tuple[str, ...] = ()):  # type: ignore[no-untyped-def]
    """``oluc track`` (smoother on) on a pty: ``send(master_fd)`` writes and returns the lines sent (before their
    LF); once all are recorded, Ctrl-C. (the final stats, the recording's entries, stderr)."""
    make_site(tmp_path / "site.toml")
    rec = tmp_path / "t.uwb.log"
    master, slave, path = open_raw_pty()
    cmd = TRACK + ["--port", path, "--site", str(tmp_path / "site.toml"), "--model", "raw", "--record", str(rec),
                   "--out", str(tmp_path / "t.csv"), "--no-viewer", "--json", *extra]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    watch = StderrWatch(proc)
    with stopped(proc, lambda: (master, slave)):
        watch.wait_connection(1)  # pyserial empties the port as it opens it: nothing before
        sent = send(master)
        _wait_for(lambda: _entries(rec) >= len(sent), "recording incomplete", watch)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, "\n".join(watch.lines[-30:])
    (stats,) = json.loads(stdout)["tags"].values()
    return stats, iter_recording(rec), watch.lines


def _thinned(t_host_s: list[float], anchors: list[str]) -> int:
    """How many ranges the secondary worker's thinning leaves out, from their host times alone (its own rule)."""
    gap_s = (1.0 / SecondaryBudget().max_anchor_hz) * (1.0 - 1e-6)
    last: dict[str, float] = {}
    n = 0
    for t, a in zip(t_host_s, anchors):
        if a in last and 0.0 <= t - last[a] < gap_s:
            n += 1
        else:
            last[a] = t
    return n


def test_a_burst_counts_the_ranges_the_smoother_shed(tmp_path):
    # 180 lines in one write: the secondary worker feeds the smoother at most 20 ranges a second of each anchor
    # (by host time) and sheds the rest. `track` shares one worker among its tags: what it sheds must still reach
    # each tag's stats ("shed"; the summary's "secondary estimators shed N ranges"), or a tag's smoothed track
    # thins out with nothing to say why.
    lines = synthetic_walk(minutes=0.1, seed=5).lines

    def send(master: int) -> list[bytes]:
        write_all(master, b"".join(ln + b"\n" for ln in lines))
        return lines

    stats, entries, _ = _track(tmp_path, send)
    assert [e.raw for e in entries] == lines
    assert stats["good"] == len(lines) == 180
    n_thinned = _thinned([e.t_host_s for e in entries], [e.raw.split(b",")[2].decode() for e in entries])
    assert n_thinned > 100
    assert stats["shed"] >= n_thinned


@pytest.mark.slow
def test_the_last_epoch_of_a_walk_is_smoothed_at_ctrl_c(tmp_path):
    # A walk of 20 rounds of the 3 anchors, 5 a second (slower than the worker thins: it sheds nothing), the last
    # cut short: Ctrl-C comes before A3's range. That epoch is as good as any the smoother closes when the next one
    # opens; left open at the end it was neither smoothed nor counted, and --out lost the walk's last position.
    walk = synthetic_walk(minutes=20 / 600.0, seed=6)
    lines = walk.lines[:-1]
    n_epochs = len(walk.t_s)
    assert n_epochs == 20

    def send(master: int) -> list[bytes]:
        for k in range(n_epochs):
            write_all(master, b"".join(ln + b"\n" for ln in lines[3 * k:3 * k + 3]))
            time.sleep(0.2)
        return lines

    stats, entries, _ = _track(tmp_path, send)
    assert [e.raw for e in entries] == lines
    assert stats["shed"] > 0 or stats["smoothed"] == n_epochs
    assert _entries(tmp_path / "t.csv") - 1 == stats["smoothed"]


@pytest.mark.slow
def test_a_wall_clock_stepped_back_neither_freezes_host_times_nor_starves_the_smoother(tmp_path, monkeypatch, capsys,
                                                                                      caplog):
    # The host's clock steps back an hour mid-walk (NTP, a user). Host times must stay non-decreasing (the
    # recording's rule), but held at the last one until the clock catches up they froze: every line of the next
    # hour got one time, the secondary worker's thinning (by host time) shed all their ranges, and the smoothed
    # track stopped. 20 rounds at 5 a second, the clock stepped back after the 10th.
    caplog.set_level(logging.INFO, logger="app.live.serial_reader")
    walk = synthetic_walk(minutes=20 / 600.0, seed=8)
    offset_s = [0.0]
    monkeypatch.setattr(track_cmd, "SerialReader", functools.partial(
        SerialReader, clock=lambda: time.time() + offset_s[0]))
    make_site(tmp_path / "site.toml")
    master, slave, path = open_raw_pty()
    rec = tmp_path / "t.uwb.log"
    failure: list[BaseException] = []

    def tag_side() -> None:
        try:
            deadline = time.monotonic() + 30
            while not any("connected to" in r.getMessage() for r in list(caplog.records)):
                if time.monotonic() > deadline:
                    raise TimeoutError("the port never opened")
                time.sleep(0.01)
            for k in range(20):
                if k == 10:
                    offset_s[0] = -3600.0
                write_all(master, b"".join(ln + b"\n" for ln in walk.lines[3 * k:3 * k + 3]))
                time.sleep(0.2)
            while _entries(rec) < len(walk.lines):
                if time.monotonic() > deadline:
                    raise TimeoutError("lines never recorded")
                time.sleep(0.01)
        except BaseException as exc:  # reported on the main thread
            failure.append(exc)
        finally:
            os.kill(os.getpid(), signal.SIGINT)

    side = threading.Thread(target=tag_side, daemon=True)
    side.start()
    try:
        rc = main(["-v", "track", "--port", path, "--site", str(tmp_path / "site.toml"), "--model", "raw", "--record",
                   str(rec), "--out", str(tmp_path / "t.csv"), "--no-viewer", "--json"])
    finally:
        side.join(10)
        os.close(master)
        os.close(slave)
    assert not failure, failure
    assert rc == 0
    entries = iter_recording(rec)
    assert [e.raw for e in entries] == walk.lines
    t_round_s = np.array([e.t_host_s for e in entries[::3]])
    # 0.2 s apart, before the step and after (frozen, the 9 after it were 0; a loaded machine may read two at once)
    assert (np.diff(t_round_s) > 0.1).sum() >= 17
    (stats,) = json.loads(capsys.readouterr().out)["tags"].values()
    assert stats["shed"] > 0 or stats["smoothed"] == 20


@dataclass(frozen=True)
class _CannotCorrectA2:
    """A model short of a feature for anchor A2's ranges: NaN for them (they feed only the raw-range estimate)."""

    name: str = "no-a2"

    def correct(self, *, anchor, measured) -> Correction:  # type: ignore[no-untyped-def]
        r = np.where(anchor == "A2", np.nan, measured["range_m"])
        return Correction(np.ones(len(r)), r, np.full(len(r), 0.1))

    def correct_one(self, anchor: str, range_m: float, rss_dbm: float, fppl_dbm: float,
                    ) -> tuple[float, float, float]:
        return 1.0, math.nan if anchor == "A2" else range_m, 0.1


def test_every_range_that_closes_a_smoother_epoch_wakes_the_worker_though_an_anchor_cannot_be_corrected():
    # A model that cannot correct A2's ranges: they still go to the secondary worker (for the raw-range estimate)
    # but not to the smoother. Counted as answers in the wake rule, they made it wake at A4 (every anchor
    # answered) while the smoother's epoch (A1, A3, A4) stayed open until the next A1, which woke nothing: each
    # smoothed estimate then waited for the worker's poll (up to 50 ms) instead of coming at once.
    anchors = {"A1": (0.0, 0.0, 2.0), "A2": (8.0, 0.0, 2.2), "A3": (4.0, 7.0, 2.1), "A4": (8.0, 7.0, 2.4)}
    site = Site({a: np.array(p) for a, p in anchors.items()}, tags={"T1": TagSpec(1.1)})
    items: list = []
    updates: list[TagUpdate] = []
    p = TagPipeline("T1", queue.Queue(), site=site, corrector=_CannotCorrectA2(), estimator=LatestRangesLS(),
                    raw_estimator=LatestRangesLS(), smoother=smoother_factory(site)("T1"),
                    secondary_submit=items.append, sinks=[updates.append])
    p_tag = np.array([3.0, 2.0, 1.1])
    for k in range(30):
        for j, a in enumerate(anchors):
            r = float(np.linalg.norm(site.anchors[a] - p_tag))
            raw = with_checksum(f"R,{100 * k + 20 * j},{a},{r:.2f},-80.00,-82.00").encode()
            p.process(ReceivedLine("T1", 10.0 + 0.1 * k + 0.02 * j, time.perf_counter(), raw))
    closing = []
    for item in items:  # the worker's steps, in order: which ranges gave a smoothed estimate
        n = len(updates)
        p.secondary(item)
        # After the start's catch-up: the smoother starts once it holds a second of ranges and then smooths that
        # backlog an epoch per range, whichever range it is (rounds 0-14 here).
        if any(u.smoothed is not None for u in updates[n:]) and item.update.line.t_host_s >= 11.5:
            closing.append(item)
    assert len(closing) >= 12
    assert all(item.wake for item in closing), [item.anchor for item in closing if not item.wake]


class _StuckSmoother:
    """A smoother whose update blocks until released; records whether it was flushed (and while stuck)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.in_update = threading.Event()
        self.flushed_while_stuck = False
        self.flushed = False

    def update(self, m, prior):  # type: ignore[no-untyped-def]
        self.in_update.set()
        self.release.wait(10.0)
        return None

    def flush(self) -> list:
        self.flushed = True
        self.flushed_while_stuck = not self.release.is_set()
        return []


def test_a_stuck_smoother_is_not_flushed_from_another_thread_at_stop():
    # The end-of-walk flush runs on the stopping thread once the worker has stopped; a worker stuck past the stop's
    # timeout still holds the smoother (GTSAM's, not thread-safe): no flush then.
    sm = _StuckSmoother()
    p = TagPipeline("T1", queue.Queue(), site=SITE_3, corrector=_CannotCorrectA2(), estimator=LatestRangesLS(),
                    smoother=sm, secondary_budget=SecondaryBudget())
    p.start()
    try:
        raw = with_checksum("R,0,A1,3.00,-80.00,-82.00").encode()
        p.lines.put(ReceivedLine("T1", 10.0, time.perf_counter(), raw))
        assert sm.in_update.wait(5.0)
        p.stop(timeout_s=0.2)
        assert not sm.flushed_while_stuck
    finally:
        sm.release.set()


class _HeldRecorder:
    """A recording that holds its first write until released (a disk stalling); keeps what it was given."""

    path = Path("held.uwb.log")

    def __init__(self) -> None:
        self.raws: list[bytes] = []
        self.in_first = threading.Event()
        self.release = threading.Event()

    def write(self, t_host_s: float, raw: bytes, *, sync: bool = True) -> None:
        if not self.raws:
            self.in_first.set()
            self.release.wait(10.0)
        self.raws.append(raw)

    def sync_if_due(self) -> None: ...


def test_lines_the_port_already_holds_at_ctrl_c_are_recorded():
    # Ctrl-C while the reader is busy (here its first line's write stalls): the 50 lines behind it have reached
    # the port (the kernel holds them) before the stop. They are received: the reader takes them before it
    # closes the port, rather than leave the loop at once and lose them.
    master, slave, path = open_raw_pty()
    rec = _HeldRecorder()
    out: queue.Queue[ReceivedLine] = queue.Queue()
    reader = SerialReader(path, out, tag="T1", recorder=rec)  # type: ignore[arg-type]
    lines = synthetic_walk(minutes=17 / 600.0, seed=9).lines[:51]
    try:
        reader.start()
        assert reader.wait_connected(timeout_s=10.0)
        write_all(master, lines[0] + b"\n")
        assert rec.in_first.wait(10.0)
        write_all(master, b"".join(ln + b"\n" for ln in lines[1:]))
        wait_queued(slave, sum(len(ln) + 1 for ln in lines[1:]))
        stopper = threading.Thread(target=reader.stop)
        stopper.start()
        time.sleep(0.2)  # the stop is under way (cancel_read sent) before the reader gets back to its port
        rec.release.set()
        stopper.join(10.0)
    finally:
        rec.release.set()
        reader.stop()
        os.close(master)
        os.close(slave)
    assert rec.raws == lines
    assert out.qsize() == len(lines)


def wait_queued(slave_fd: int, n_bytes: int, timeout_s: float = 10.0) -> None:
    """Until the pty's input queue holds ``n_bytes`` (what was written has reached the port)."""
    deadline = time.monotonic() + timeout_s
    while unread(slave_fd) < n_bytes:
        if time.monotonic() > deadline:
            raise TimeoutError(f"only {unread(slave_fd)} of {n_bytes} bytes reached the port")
        time.sleep(0.002)
