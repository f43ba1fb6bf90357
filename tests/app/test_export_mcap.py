"""``oluc export mcap`` and ``oluc track --mcap``: poses with covariance and the anchor scene, read back with the
``mcap`` reader and decoded from the file's own schemas (as Foxglove does)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from live_support import make_site, open_raw_pty, point_link, stopped, synthetic_walk, write_all
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from app.cli import main, run_captured
from calib.errors import OutputError
from calib.io.mcapfile import ANCHOR_TOPIC, POSE_TYPE, SCENE_SCHEMA_NAME, UNKNOWN_ROTATION_VAR, McapTrajectoryWriter
from calib.io.site import read_site
from calib.io.trajectory import Trajectory, read_trajectory, write_trajectory


def _records_so_far(fh) -> Iterator[tuple[Schema, Channel, Message]]:
    """The messages of a file still being written (no summary, no footer yet), front to back up to its end."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    try:
        for rec in StreamReader(fh).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                yield schemas[ch.schema_id], ch, rec
    except EndOfFile:
        return


def read_mcap(path: Path, *, streaming: bool = False) -> dict[str, list[tuple[int, object]]]:
    """{topic: [(log_time_ns, decoded message)]}: CDR through a typestore built from the file's ros2msg schemas,
    JSON as parsed. ``streaming``: read front to back up to where the file ends (one still being written)."""
    store = get_typestore(Stores.EMPTY)
    out: dict[str, list[tuple[int, object]]] = {}
    with open(path, "rb") as fh:
        messages = _records_so_far(fh) if streaming else make_reader(fh).iter_messages()
        for schema, channel, message in messages:
            if channel.message_encoding == "cdr":
                assert schema.encoding == "ros2msg"
                if schema.name not in store.types:
                    store.register(get_types_from_msg(schema.data.decode(), schema.name))
                msg = store.deserialize_cdr(message.data, schema.name)
            else:
                assert (channel.message_encoding, schema.encoding, schema.name) == ("json", "jsonschema",
                                                                                    SCENE_SCHEMA_NAME)
                msg = json.loads(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    return out


def _poses(msgs: list[tuple[int, object]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(log times ns, header stamps ns, positions (N, 3), covariances (N, 36))."""
    log_ns = np.array([t for t, _ in msgs])
    stamp_ns = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in msgs])
    p = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for _, m in msgs])
    cov = np.array([m.pose.covariance for _, m in msgs])
    assert all(m.header.frame_id == "site" for _, m in msgs)
    assert all((m.pose.pose.orientation.w, m.pose.pose.orientation.x) == (1.0, 0.0) for _, m in msgs)
    return log_ns, stamp_ns, p, cov


@pytest.fixture
def two_tag_traj(tmp_path: Path) -> Path:
    rng = np.random.default_rng(4)
    n = 60
    t = np.round(np.sort(rng.uniform(10.0, 40.0, n)), 6)
    cov = rng.uniform(0.001, 0.05, (n, 3))
    cov[7] = np.nan  # an estimator that gave no covariance for this one
    tags = np.array(["T1", "T-2"] * (n // 2), dtype=object)
    path = tmp_path / "traj.csv"
    write_trajectory(Trajectory(t, rng.uniform(0.0, 9.0, (n, 3)), cov, tags), path)
    return path


def test_export_reads_back_poses_covariance_and_scene(two_tag_traj: Path, tmp_path: Path) -> None:
    site = make_site(tmp_path / "site.toml")
    info = json.loads(run_captured(["export", "mcap", str(two_tag_traj), "--site", str(tmp_path / "site.toml"),
                                    "--out", str(tmp_path / "f.mcap"), "--json"]))
    traj = read_trajectory(two_tag_traj)
    assert info == {"messages": 61, "poses": 60, "topics": ["/oluc/T_2/pose", "/oluc/T1/pose", ANCHOR_TOPIC]}
    with open(tmp_path / "f.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary.statistics.message_count == 61
    assert {s.name for s in summary.schemas.values()} == {POSE_TYPE, SCENE_SCHEMA_NAME}
    got = read_mcap(tmp_path / "f.mcap")
    for tag, topic in (("T1", "/oluc/T1/pose"), ("T-2", "/oluc/T_2/pose")):
        sel = traj.for_tag(tag)
        log_ns, stamp_ns, p, cov = _poses(got[topic])
        want_ns = np.round(sel.t_s * 1e9).astype(np.int64)
        np.testing.assert_array_equal(log_ns, want_ns)
        np.testing.assert_array_equal(stamp_ns, want_ns)
        np.testing.assert_array_equal(p, sel.p_site)
        known = np.isfinite(sel.cov_site).all(axis=1)
        np.testing.assert_array_equal(cov[known][:, [0, 7, 14]], sel.cov_site[known])
        np.testing.assert_array_equal(cov[known][:, [21, 28, 35]], UNKNOWN_ROTATION_VAR)
        assert np.all(cov[~known][:, 0] == -1.0) and np.all(cov[~known][:, 1:] == 0.0)
    assert (~np.isfinite(traj.cov_site).all(axis=1)).sum() == 1
    ((t_scene, scene),) = got[ANCHOR_TOPIC]
    assert t_scene == round(traj.t_s[0] * 1e9)
    entities = {e["id"]: e for e in scene["entities"]}
    assert set(entities) == {f"anchor/{a}" for a in site.anchors}
    for a, p in site.anchors.items():
        (sphere,) = entities[f"anchor/{a}"]["spheres"]
        pos = sphere["pose"]["position"]
        np.testing.assert_array_equal([pos["x"], pos["y"], pos["z"]], p)
        assert entities[f"anchor/{a}"]["texts"][0]["text"] == a


def test_export_of_a_simulated_walks_track(tmp_path: Path) -> None:
    run = tmp_path / "walk"
    run_captured(["simulate", "venue-line", "--minutes", "0.5", "--seed", "2", "--out", str(run)])
    run_captured(["localize", str(run), "--site", str(run / "site.toml"), "--method", "gtsam", "--out",
                  str(tmp_path / "g.csv")])
    run_captured(["export", "mcap", str(tmp_path / "g.csv"), "--out", str(tmp_path / "g.mcap")])
    traj = read_trajectory(tmp_path / "g.csv")
    got = read_mcap(tmp_path / "g.mcap")
    assert set(got) == {"/oluc/pose"}  # no --site: no scene
    log_ns, _, p, cov = _poses(got["/oluc/pose"])
    assert len(log_ns) == len(traj) > 100
    np.testing.assert_array_equal(p, traj.p_site)
    np.testing.assert_array_equal(cov[:, [0, 7, 14]], traj.cov_site)


def test_export_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_trajectory(Trajectory(np.array([-1.0, 0.5]), np.zeros((2, 3))), tmp_path / "neg.csv")
    assert main(["export", "mcap", str(tmp_path / "neg.csv"), "--out", str(tmp_path / "f.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "neg.csv column 't'" in err
    (tmp_path / "bad.csv").write_text("t,x,y\n1,2,3\n")
    assert main(["export", "mcap", str(tmp_path / "bad.csv"), "--out", str(tmp_path / "f.mcap")]) == 2
    assert "column 'z'" in capsys.readouterr().err
    tags = np.array(["T-1", "T_1"], dtype=object)
    write_trajectory(Trajectory(np.array([1.0, 2.0]), np.zeros((2, 3)), tag=tags), tmp_path / "tags.csv")
    assert main(["export", "mcap", str(tmp_path / "tags.csv"), "--out", str(tmp_path / "f.mcap")]) == 2
    assert "tags 'T-1' and 'T_1' would share the topic /oluc/T_1/pose" in capsys.readouterr().err
    assert not (tmp_path / "f.mcap").exists()


def _rows(path: Path) -> int:
    return max(path.read_bytes().count(b"\n") - 1, 0) if path.exists() else 0


def _wait(cond, what: str, proc: subprocess.Popen, stderr: list[str], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"{what}: " + "\n".join(stderr[-30:]))
        time.sleep(0.02)


def _collect(proc: subprocess.Popen) -> list[str]:
    """The child's stderr lines, gathered on a thread."""
    lines: list[str] = []

    def pump() -> None:
        for raw in proc.stderr:  # type: ignore[union-attr]
            lines.append(raw.decode(errors="replace").rstrip("\n"))

    threading.Thread(target=pump, daemon=True).start()
    return lines


def test_track_records_the_mcap_live(tmp_path: Path) -> None:
    """Each estimate is in the MCAP as soon as it is in --out (readable front to back while tracking), and the
    closed file holds exactly the trajectory's estimates and the site's anchors."""
    make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=0.1, rate_hz=10.0, seed=3)
    master, slave, pty_path = open_raw_pty()
    link = tmp_path / "ttyUSB0"
    point_link(link, pty_path)
    out, mc = tmp_path / "t.csv", tmp_path / "t.mcap"
    cmd = [sys.executable, "-m", "app.cli", "-v", "track", "--port", str(link), "--site", str(tmp_path / "site.toml"),
           "--model", "raw", "--record", str(tmp_path / "t.uwb.log"), "--out", str(out), "--mcap", str(mc),
           "--no-viewer", "--no-smoother"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stderr = _collect(proc)
    with stopped(proc, lambda: (master, slave)):
        _wait(lambda: any("(connection 1)" in ln for ln in stderr), "no connection", proc, stderr)
        half = len(walk.lines) // 2
        for line in walk.lines[:half]:
            write_all(master, line + b"\n")
            time.sleep(0.002)
        n_half = half - (2 * 3 - 1)  # the RLS starts from the fix that completes its second round of 3 anchors
        _wait(lambda: _rows(out) == n_half, "first half not tracked", proc, stderr)
        # while tracking goes on (no summary, no footer yet), every estimate so far is in the file
        _wait(lambda: len(read_mcap(mc, streaming=True).get("/oluc/T1/pose", [])) == n_half, "MCAP behind", proc,
              stderr, timeout_s=5.0)
        for line in walk.lines[half:]:
            write_all(master, line + b"\n")
            time.sleep(0.002)
        _wait(lambda: _rows(out) >= len(walk.lines) - 5, "second half not tracked", proc, stderr)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    assert proc.returncode == 0
    traj = read_trajectory(out)
    got = read_mcap(mc)
    log_ns, _, p, cov = _poses(got["/oluc/T1/pose"])
    np.testing.assert_array_equal(log_ns, np.round(traj.t_s * 1e9).astype(np.int64))
    np.testing.assert_array_equal(p, traj.p_site)
    known = np.isfinite(traj.cov_site).all(axis=1)
    np.testing.assert_array_equal(cov[known][:, [0, 7, 14]], traj.cov_site[known])
    anchors = read_site(tmp_path / "site.toml").anchors
    assert {e["id"] for e in got[ANCHOR_TOPIC][0][1]["entities"]} == {f"anchor/{a}" for a in anchors}


def test_live_mcap_never_replaces_a_file(tmp_path: Path) -> None:
    (tmp_path / "old.mcap").write_bytes(b"an earlier recording")
    with pytest.raises(OutputError, match="old.mcap: exists; an MCAP file cannot be appended to"):
        McapTrajectoryWriter(tmp_path / "old.mcap", anchors=None)
    assert (tmp_path / "old.mcap").read_bytes() == b"an earlier recording"
