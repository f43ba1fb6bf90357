"""``oluc replay`` (direct and through a pty) and ``oluc track`` with several tags, in-process."""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import threading
import time

import numpy as np
import pytest
from live_support import LatestRangesLS, make_site, open_raw_pty, stopped, synthetic_walk, write_all

import app.commands.replay as replay_cmd
import app.commands.track as track_cmd
from app.cli import main
from app.commands.track import recording_paths
from app.live.replay import DirectFeeder, ReplayClock
from calib.io.recording import RecordedLine, RecordingWriter, iter_recording
from calib.io.trajectory import read_trajectory


@pytest.fixture
def test_estimator(monkeypatch):
    """Both commands on the small test estimator, so these tests pin the live path and not fusion's numbers."""
    factory = lambda site: (lambda tag: LatestRangesLS())  # noqa: E731
    for cmd in (replay_cmd, track_cmd):  # the tags' estimators and their raw-range ones
        monkeypatch.setattr(cmd, "banked_estimator_factory", factory)
    # No smoother: --out then holds the per-range estimates, one per good line.
    monkeypatch.setattr(replay_cmd, "smoother_factory", lambda site, **kw: None)
    monkeypatch.setattr(track_cmd, "smoother_factory", lambda site, **kw: None)


def _recording(path, walk, *, faults: bool = True) -> list[bytes]:
    raws = [ln + b"\r" for ln in walk.lines]
    times = list(walk.line_t_s + 1000.0)
    if faults:
        for k, junk in ((50, b"\x00\xffjunk"), (120, b"R,1,A1,3.")):
            raws.insert(k, junk)
            times.insert(k, times[k - 1])
    with RecordingWriter(path) as w:
        for t, raw in zip(times, raws):
            w.write(t, raw)
    return raws


def test_replay_direct_and_via_pty_make_the_same_estimates(tmp_path, capsys, test_estimator):
    make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=0.25)
    _recording(tmp_path / "walk.uwb.log", walk)
    common = ["--site", str(tmp_path / "site.toml"), "--model", "raw", "--no-viewer", "--json"]
    assert main(["replay", str(tmp_path / "walk.uwb.log"), "--speed", "inf", "--out", str(tmp_path / "d.csv")]
                + common) == 0
    direct = json.loads(capsys.readouterr().out)
    assert main(["replay", str(tmp_path / "walk.uwb.log"), "--speed", "10", "--via-pty",
                 "--out", str(tmp_path / "p.csv")] + common) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # one JSON object, nothing else on stdout
    via_pty = json.loads(out)
    for s in (direct["tags"]["T1"], via_pty["tags"]["T1"]):
        assert (s["lines"], s["good"], s["bad"], s["drops"]) == (452, 450, {"format": 2}, 0)
    d, p = read_trajectory(tmp_path / "d.csv"), read_trajectory(tmp_path / "p.csv")
    assert len(d) == len(p) == 448
    np.testing.assert_allclose(p.p_site, d.p_site)  # the same lines in the same order
    # Direct replay keeps the recorded host times; through the pty they are re-stamped on the recording's timeline.
    rec_t = np.array([e.t_host_s for e in iter_recording(tmp_path / "walk.uwb.log")])
    assert d.t_s[0] >= rec_t[0] and d.t_s[-1] == pytest.approx(rec_t[-1])
    # At 10x a 10 ms scheduling hiccup is 0.1 s of recording; the feeder catches up after one, so most lines are
    # stamped close to their recorded time.
    assert np.median(np.abs(p.t_s - d.t_s)) < 0.25 and (np.diff(p.t_s) >= 0).all()


def test_replay_accepts_a_run_directory_and_paces_by_speed(tmp_path, capsys, test_estimator):
    run = tmp_path / "run"
    run.mkdir()
    make_site(run / "site.toml")
    _recording(run / "uwb.log", synthetic_walk(minutes=0.04), faults=False)  # 2.4 s of recording
    t0 = time.perf_counter()
    assert main(["replay", str(run), "--site", str(run / "site.toml"), "--model", "raw", "--speed", "4",
                 "--no-viewer"]) == 0
    elapsed = time.perf_counter() - t0
    assert 2.3 / 4 <= elapsed < 2.3 / 4 + 3.0
    assert "72 lines, 72 good" in capsys.readouterr().out


def test_direct_feeder_pacing_and_replay_clock():
    lines = [RecordedLine(100.0 + 0.1 * k, b"x") for k in range(6)]
    q: queue.Queue = queue.Queue()
    f = DirectFeeder(lines, q, tag="T1", speed=2.0)
    t0 = time.perf_counter()
    f.start()
    assert f.done.wait(5)
    assert time.perf_counter() - t0 >= 0.5 / 2.0 - 0.01
    got = [q.get_nowait() for _ in range(6)]
    assert [g.t_host_s for g in got] == [ln.t_host_s for ln in lines]
    clock = ReplayClock(100.0, 10.0)
    assert clock() == 100.0
    clock.start()
    time.sleep(0.05)
    assert 100.4 <= clock() < 102.0


@pytest.mark.parametrize("argv, message", [
    (["--speed", "inf", "--via-pty"], "finite --speed"),
    (["--speed", "0"], "--speed must be > 0"),
])
def test_replay_rejects_bad_speeds(tmp_path, capsys, argv, message):
    make_site(tmp_path / "site.toml")
    _recording(tmp_path / "r.uwb.log", synthetic_walk(minutes=0.01), faults=False)
    rc = main(["replay", str(tmp_path / "r.uwb.log"), "--site", str(tmp_path / "site.toml"), "--model", "raw",
               "--no-viewer"] + argv)
    assert rc == 2 and message in capsys.readouterr().err


def test_replay_names_a_missing_recording_and_a_missing_model(tmp_path, capsys):
    make_site(tmp_path / "site.toml")
    site = ["--site", str(tmp_path / "site.toml"), "--no-viewer"]
    assert main(["replay", str(tmp_path / "nope.uwb.log"), "--model", "raw"] + site) == 2
    assert "nope.uwb.log" in capsys.readouterr().err
    _recording(tmp_path / "r.uwb.log", synthetic_walk(minutes=0.01), faults=False)
    assert main(["replay", str(tmp_path / "r.uwb.log"), "--model", str(tmp_path / "m.npz")] + site) == 2
    assert "m.npz" in capsys.readouterr().err


def test_recording_paths_one_file_per_tag():
    assert recording_paths("x/walk.uwb.log", ["T1"]) == {"T1": __import__("pathlib").Path("x/walk.uwb.log")}
    paths = recording_paths("x/walk.uwb.log", ["T1", "T2"])
    assert {k: str(v) for k, v in paths.items()} == {"T1": "x/walk.T1.uwb.log", "T2": "x/walk.T2.uwb.log"}
    assert str(recording_paths(None, ["T1"], now_s=0.0)["T1"]).startswith("oluc-track-19")


def test_track_two_tags_independently_then_ctrl_c(tmp_path, capsys, caplog, test_estimator):
    """Two tags on two ptys; one of them also sends junk. Ctrl-C (SIGINT to this process) ends the run cleanly."""
    make_site(tmp_path / "site.toml")
    walks = {"T1": synthetic_walk(minutes=0.1, seed=1), "T2": synthetic_walk(minutes=0.15, seed=2)}
    ptys = {t: open_raw_pty() for t in walks}
    rec = tmp_path / "walk.uwb.log"
    argv = ["track", "--port", ptys["T1"][2], "--port", ptys["T2"][2], "--site", str(tmp_path / "site.toml"),
            "--model", "raw", "--record", str(rec), "--out", str(tmp_path / "walk.csv"), "--no-viewer", "--json"]
    recs = {t: tmp_path / f"walk.{t}.uwb.log" for t in walks}
    n_sent = {"T1": len(walks["T1"].lines), "T2": len(walks["T2"].lines) + 1}
    failure: list[BaseException] = []

    def tag_side() -> None:
        try:
            deadline = time.monotonic() + 20
            # The readers flush their input when they open the port: wait until both say they hold it.
            while sum("connected to" in r.getMessage() for r in list(caplog.records)) < 2:
                if time.monotonic() > deadline:
                    raise TimeoutError("ports never opened")
                time.sleep(0.01)
            for t, walk in walks.items():
                data = b"".join(ln + b"\r\n" for ln in walk.lines) + (b"\xde\xad\r\n" if t == "T2" else b"")
                write_all(ptys[t][0], data)
            while any(_entries(recs[t]) < n_sent[t] for t in walks):
                if time.monotonic() > deadline:
                    raise TimeoutError("lines never recorded")
                time.sleep(0.01)
        except BaseException as exc:  # reported on the main thread
            failure.append(exc)
        finally:
            os.kill(os.getpid(), signal.SIGINT)

    helper = threading.Thread(target=tag_side)
    helper.start()
    with caplog.at_level(logging.INFO, logger="app.live.serial_reader"):
        rc = main(argv)
    helper.join()
    for master, slave, _ in ptys.values():
        os.close(master)
        os.close(slave)
    assert not failure, failure
    assert rc == 0
    stats = {s["tag"]: s for s in json.loads(capsys.readouterr().out)["tags"].values()}
    assert stats["T1"]["good"] == len(walks["T1"].lines) and stats["T1"]["n_bad"] == 0
    assert stats["T2"]["good"] == len(walks["T2"].lines) and stats["T2"]["bad"] == {"format": 1}
    traj = read_trajectory(tmp_path / "walk.csv")
    for t in walks:
        assert len(traj.for_tag(t)) == stats[t]["estimates"] == len(walks[t].lines) - 2
        assert [e.raw for e in iter_recording(recs[t])][: len(walks[t].lines)] == [ln + b"\r" for ln in
                                                                                  walks[t].lines]


def _entries(path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def test_replay_with_the_viewer_stays_up_until_ctrl_c(tmp_path):
    """The real command in a child process: viewer on a free port, the end of the recording, then SIGINT."""
    import subprocess
    import sys

    make_site(tmp_path / "site.toml")
    _recording(tmp_path / "walk.uwb.log", synthetic_walk(minutes=0.1), faults=False)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "replay", str(tmp_path / "walk.uwb.log"), "--site", str(tmp_path / "site.toml"),
         "--model", "raw", "--speed", "inf", "--viewer-port", "0"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    with stopped(proc):
        err = b""
        deadline = time.monotonic() + 60
        while b"the viewer stays up" not in err:
            line = proc.stderr.readline()
            if not line or time.monotonic() > deadline:
                raise AssertionError("replay never finished: " + err.decode(errors="replace"))
            err += line
        assert b"viewer at http://127.0.0.1:" in err
        proc.send_signal(signal.SIGINT)
        out, rest = proc.communicate(timeout=30)
    assert proc.returncode == 0, (err + rest).decode(errors="replace")
    assert out.decode().startswith("T1: 180 lines, 180 good")  # the summary, after the Ctrl-C


def test_replay_json_with_the_viewer_exits_when_the_replay_ends_and_keeps_stdout_clean(tmp_path):
    import subprocess
    import sys

    make_site(tmp_path / "site.toml")
    _recording(tmp_path / "walk.uwb.log", synthetic_walk(minutes=0.1), faults=False)
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "replay", str(tmp_path / "walk.uwb.log"), "--site", str(tmp_path / "site.toml"),
         "--model", "raw", "--speed", "inf", "--viewer-port", "0", "--json"],
        cwd=tmp_path, capture_output=True, timeout=90)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")
    assert b"viewer at http://127.0.0.1:" in proc.stderr and b"stays up" not in proc.stderr
    doc = json.loads(proc.stdout)  # the viewer's banner went to stderr: stdout is the one JSON object
    assert doc["interrupted"] is False and doc["tags"]["T1"]["good"] == 180


def test_a_session_freezes_the_start_up_objects_out_of_the_collector_while_it_runs():
    import gc

    from app.live.session import LiveSession

    session = LiveSession(pipelines=[], sources=[])
    assert gc.get_freeze_count() == 0
    session.start()
    try:
        # A full collection then scans only what the run made, not the ~100k objects of the start-up.
        assert gc.get_freeze_count() > 1000
    finally:
        session.close()
    assert gc.get_freeze_count() == 0
