"""Simulated run directories: every file loads through the project's readers, the Motive export follows its
documented layout, a noiseless run is exact, a seed fixes every byte, and the scenarios behave as described."""

from __future__ import annotations

import csv
import io
import tomllib
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from calib.clockfile import read_clock
from calib.mocap import read_motive_csv
from calib.recording import iter_recording
from calib.sim.radio import DEFAULT_PROFILE
from calib.sim.run import DEFAULT_RIG, Clock, simulate
from calib.sim.scenarios import get_scenario, scenario_names
from calib.site import read_site
from calib.trajectory import read_trajectory
from calib.uwbcsv import read_measurements, read_uwb_csv

SHORT = {
    "lab-los": 1.0, "lab-nlos": 1.0, "lab-stationary": 2.0, "venue-line-1": 1.0, "venue-rectangle-2": 1.0,
    "venue-lemniscate-3": 1.0, "office-loop": 1.0,
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sim")
    for name, minutes in SHORT.items():
        simulate(name, root / name, seed=3, minutes=minutes)
    return {name: root / name for name in SHORT}


def _clock(run: Path) -> Clock:
    with open(run / "clock.toml", "rb") as fh:
        doc = tomllib.load(fh)
    assert set(doc) == {"offset_s", "drift_ppm", "t0_s"}
    # the project's reader (calib labels --clock) reads what the simulator wrote, to the bit
    read = read_clock(run / "clock.toml")
    assert (read.offset_s, read.drift_ppm, read.t0_s) == (doc["offset_s"], doc["drift_ppm"], doc["t0_s"])
    return Clock(doc["offset_s"], doc["drift_ppm"], doc["t0_s"])


def _plain_motive(path: Path) -> dict:
    """The Motive export read with the csv module alone, following the layout in calib/mocap.py write_motive_csv."""
    rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"), newline="")))
    info = dict(zip(rows[0][0::2], rows[0][1::2]))
    assert rows[1] == []
    kinds, names, ids, comps, axes = rows[2], rows[3], rows[4], rows[5], rows[6]
    assert kinds[:2] == ["", "Type"] and names[:2] == ["", "Name"] and ids[:2] == ["", "ID"] and comps[:2] == ["", ""]
    assert axes[:2] == ["Frame", "Time (Seconds)"]
    bodies: dict[str, dict] = {}
    for col in range(2, len(kinds), 8):
        assert kinds[col : col + 8] == ["Rigid Body"] * 8
        assert len(set(names[col : col + 8])) == 1 and len(set(ids[col : col + 8])) == 1
        assert comps[col : col + 8] == ["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"]
        assert axes[col : col + 8] == ["X", "Y", "Z", "W", "X", "Y", "Z", ""]
        bodies[names[col]] = {"col": col, "id": ids[col]}
    data = rows[7:]
    frames = np.array([int(r[0]) for r in data])
    times = np.array([float(r[1]) for r in data])
    for name, b in bodies.items():
        c = b["col"]
        cells = [r[c : c + 8] for r in data]
        lost = np.array([all(x == "" for x in cell) for cell in cells])
        assert all(all(x != "" for x in cell) for cell, gone in zip(cells, lost) if not gone)
        vals = np.array([[float(x) for x in cell] if not gone else [np.nan] * 8 for cell, gone in zip(cells, lost)])
        q, p_motive, mme = vals[:, :4], vals[:, 4:7], vals[:, 7]
        b.update(lost=lost, q=q, mme=mme, p_site=np.column_stack([p_motive[:, 0], -p_motive[:, 2], p_motive[:, 1]]))
    return {"info": info, "frames": frames, "t_s": times, "bodies": bodies}


@pytest.mark.parametrize("name", list(SHORT))
def test_every_file_loads_through_the_project_readers(runs, name):
    run = runs[name]
    sc = get_scenario(name)
    log_table = read_measurements(run)
    labels = read_uwb_csv(run / "labels.uwb.csv")
    site = read_site(run / "site.toml")
    truth = read_trajectory(run / "truth.csv")
    clock = _clock(run)
    assert site.anchor_ids() == ["A1", "A2", "A3"] and len(labels) > 100
    assert set(np.unique(labels.anchor)) == {"A1", "A2", "A3"}
    # The labels are the log as read, plus the truth.
    np.testing.assert_array_equal(labels.t_s, log_table.t_s)
    np.testing.assert_array_equal(labels.range_m, log_table.range_m)
    np.testing.assert_array_equal(labels.rss_dbm, log_table.rss_dbm)
    np.testing.assert_array_equal(labels.fppl_dbm, log_table.fppl_dbm)
    np.testing.assert_array_equal(labels.t_dev_ms, log_table.t_dev_ms)
    assert np.all(np.isfinite(labels.true_range_m)) and set(np.unique(labels.nlos)) <= {0, 1}
    assert np.all(np.diff(labels.t_s) >= 0) and np.all(np.diff(labels.t_dev_ms) > 0)
    # Truth is on the host clock, over the whole session.
    assert truth.t_s[0] == pytest.approx(clock.offset_s, abs=1e-9)
    assert labels.t_s[0] > truth.t_s[0] and labels.t_s[-1] < truth.t_s[-1]
    assert (run / "mocap.csv").exists() == sc.mocap
    if sc.mocap:
        take = read_motive_csv(run / "mocap.csv")
        assert set(take.bodies) == {"Tag", "Anchor1", "Anchor2", "Anchor3"} and take.frame_rate_hz == 120.0
        for i, a in enumerate(site.anchor_ids()):
            np.testing.assert_allclose(take.bodies[f"Anchor{i + 1}"].p_site[0], site.anchors[a], atol=1e-9)
        assert site.extra["mocap"]["anchor_bodies"] == {"A1": "Anchor1", "A2": "Anchor2", "A3": "Anchor3"}
    if site.eval_window_s is not None:
        assert truth.t_s[0] < site.eval_window_s[0] < site.eval_window_s[1] < truth.t_s[-1]


def test_the_motive_export_follows_its_layout(runs):
    run = runs["venue-line-1"]
    m = _plain_motive(run / "mocap.csv")
    info = m["info"]
    assert info["Format Version"] == "1.23" and info["Capture Frame Rate"] == "120.000000"
    assert info["Rotation Type"] == "Quaternion" and info["Length Units"] == "Meters"
    assert info["Coordinate Space"] == "Global" and int(info["Total Exported Frames"]) == len(m["frames"])
    np.testing.assert_array_equal(m["frames"], np.arange(len(m["frames"])))
    np.testing.assert_allclose(m["t_s"], m["frames"] / 120.0, atol=1e-10)
    bodies = m["bodies"]
    assert list(bodies) == ["Tag", "Anchor1", "Anchor2", "Anchor3"]
    assert [b["id"] for b in bodies.values()] == ["1", "2", "3", "4"]
    tag = bodies["Tag"]
    assert 0 < tag["lost"].sum() < 0.05 * len(tag["lost"])  # occluded now and then: empty cells
    assert not any(b["lost"].any() for n, b in bodies.items() if n != "Tag")
    ok = ~tag["lost"]
    np.testing.assert_allclose(np.linalg.norm(tag["q"][ok], axis=1), 1.0, atol=1e-9)
    assert np.all((tag["mme"][ok] > 0) & (tag["mme"][ok] < 0.002))
    # Y is up: the tag at hand height; the pivot is the antenna the truth follows (within Motive's jitter).
    truth = read_trajectory(run / "truth.csv")
    assert np.allclose(truth.t_s, _clock(run).to_host(m["t_s"]), atol=1e-9)
    assert 0.9 < np.median(tag["p_site"][ok, 2]) < 1.5
    assert np.abs(tag["p_site"][ok] - truth.p_site[ok]).max() < 0.0015
    site = read_site(run / "site.toml")
    np.testing.assert_allclose(bodies["Anchor2"]["p_site"][0], site.anchors["A2"], atol=1e-10)


def test_a_noiseless_run_gives_true_ranges_equal_to_mocap_distances(tmp_path):
    run = tmp_path / "exact"
    simulate("venue-line-1", run, seed=5, minutes=1.0, profile=DEFAULT_PROFILE.noiseless(), rig=DEFAULT_RIG.noiseless())
    m = _plain_motive(run / "mocap.csv")
    labels = read_uwb_csv(run / "labels.uwb.csv")
    tag = m["bodies"]["Tag"]
    assert not tag["lost"].any()
    t_mocap = _clock(run).to_mocap(labels.t_s)
    p_tag = np.column_stack([np.interp(t_mocap, m["t_s"], tag["p_site"][:, k]) for k in range(3)])
    p_anc = np.array([m["bodies"][f"Anchor{a[1:]}"]["p_site"][0] for a in labels.anchor])
    d_mocap = np.linalg.norm(p_anc - p_tag, axis=1)
    assert np.abs(labels.true_range_m - d_mocap).max() < 1e-9
    # The reported range is the true one to the 1 mm the tag prints.
    assert np.abs(labels.range_m - labels.true_range_m).max() <= 0.0005 + 1e-12
    assert labels.nlos.sum() > 0  # blocked paths too: the noiseless radio adds nothing for them


def test_a_seed_fixes_every_byte(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for d, seed in ((a, 11), (b, 11), (c, 12)):
        simulate("lab-nlos", d, seed=seed, minutes=0.5)
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for name in names:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "uwb.log").read_bytes() != (c / "uwb.log").read_bytes()


def test_rerunning_into_a_directory_replaces_its_files(tmp_path):
    simulate("venue-line-1", tmp_path, seed=1, minutes=0.5)
    first = (tmp_path / "uwb.log").read_bytes()
    simulate("office-loop", tmp_path, seed=1, minutes=0.5)
    assert not (tmp_path / "mocap.csv").exists()
    simulate("venue-line-1", tmp_path, seed=1, minutes=0.5)
    assert (tmp_path / "uwb.log").read_bytes() == first


def test_the_serial_log_is_what_the_firmware_prints(runs):
    lines = iter_recording(runs["venue-line-1"] / "uwb.log")
    assert lines[0].raw.startswith(b"OLUC")  # the greeting: not a reading
    body = [ln.raw for ln in lines[1:]]
    assert all(r.startswith(b"R,") and r.endswith(b"\r") and r[-4:-3] == b"*" for r in body)
    fields = body[0].rstrip(b"\r").split(b"*")[0].split(b",")
    assert len(fields) == 6 and len(fields[3].split(b".")[1]) == 3 and len(fields[4].split(b".")[1]) == 2
    # 10 Hz per anchor: three anchors in turn.
    t = np.array([ln.t_host_s for ln in lines[1:]])
    assert np.median(np.diff(t)) == pytest.approx(1.0 / 30.0, rel=0.02)
    stationary = iter_recording(runs["lab-stationary"] / "uwb.log")
    assert all(ln.raw.startswith(b"D,") for ln in stationary[1:])


def test_venue_walks_switch_between_los_and_nlos_with_different_biases(runs):
    for name in ("venue-line-1", "venue-rectangle-2", "venue-lemniscate-3"):
        labels = read_uwb_csv(runs[name] / "labels.uwb.csv")
        nlos = labels.nlos == 1
        for a in ("A1", "A2", "A3"):
            x = labels.nlos[labels.anchor == a]
            assert 0.03 < x.mean() < 0.97, (name, a)
            assert np.abs(np.diff(x)).sum() >= 5, (name, a)  # in one minute
        bias, pm = labels.bias_m, labels.pm_db
        assert np.median(bias[nlos]) > np.median(bias[~nlos]) + 0.1
        assert np.median(pm[nlos]) > np.median(pm[~nlos]) + 2.0


def test_lab_walks_los_mostly_clear_nlos_mostly_blocked(runs):
    los = read_uwb_csv(runs["lab-los"] / "labels.uwb.csv").nlos
    nlos = read_uwb_csv(runs["lab-nlos"] / "labels.uwb.csv").nlos
    # Nothing stands in the lab for lab-los; only the walker's own body now and then.
    assert los.mean() < 0.2 and nlos.mean() > 0.4


def test_the_office_loop_ends_where_it_started(runs):
    truth = read_trajectory(runs["office-loop"] / "truth.csv")
    # The walker stands on the same spot; the tag in the hand is within a few centimetres of where it was.
    assert np.linalg.norm(truth.p_site[0] - truth.p_site[-1]) < 0.12
    assert np.linalg.norm(truth.p_site[0, :2] - truth.p_site[len(truth) // 2, :2]) > 1.0
    speed = np.linalg.norm(np.diff(truth.p_site[:, :2], axis=0), axis=1) / np.diff(truth.t_s)
    assert speed.max() < 1.8  # walking at most 1.5 m/s, the hand swinging a little on top


def test_the_stationary_set_is_labelled_by_tape(runs):
    run = runs["lab-stationary"]
    labels = read_uwb_csv(run / "labels.uwb.csv")
    site = read_site(run / "site.toml")
    assert sorted(site.points, key=lambda k: int(k[1:])) == [f"P{i}" for i in range(1, 13)]
    assert set(labels.nlos.tolist()) == {0, 1}  # the boards block some links: a static set with both classes
    groups = np.unique(labels.group)
    assert len(groups) == 36 and all("|" in g for g in groups)
    # The true range is the tape's, a centimetre or two from where the tripod stood.
    exact = np.array([float(v) for v in labels.extra["exact_range_m"]])
    err = labels.true_range_m - exact
    assert 0.003 < np.std(err) < 0.04
    # Registers travel in the log and give the powers.
    assert labels.has("cir_pwr") and labels.has("rxpacc")


def test_scenario_names_and_repeats():
    names = scenario_names()
    for walk in ("line", "rectangle", "lemniscate"):
        assert {f"venue-{walk}-{r}" for r in (1, 2, 3)} <= set(names)
        assert get_scenario(f"venue-{walk}").name == f"venue-{walk}-1"
    assert get_scenario("venue-line-2").repeat == 2
    with pytest.raises(ValueError, match="unknown scenario"):
        get_scenario("venue-line-4")


def test_repeats_share_the_venue_but_not_the_walk(tmp_path):
    simulate("venue-line-1", tmp_path / "r1", seed=0, minutes=0.5)
    simulate("venue-line-2", tmp_path / "r2", seed=0, minutes=0.5)
    s1, s2 = read_site(tmp_path / "r1" / "site.toml"), read_site(tmp_path / "r2" / "site.toml")
    assert {k: v.tolist() for k, v in s1.anchors.items()} == {k: v.tolist() for k, v in s2.anchors.items()}
    assert s1.obstacles == s2.obstacles
    t1, t2 = read_trajectory(tmp_path / "r1" / "truth.csv"), read_trajectory(tmp_path / "r2" / "truth.csv")
    assert not np.allclose(t1.p_site, t2.p_site)


def test_cli_simulates_and_rejects_bad_arguments(tmp_path, capsys):
    assert main(["simulate", "venue-line-2", "--out", str(tmp_path / "v"), "--seed", "4", "--minutes", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "venue-line-2" in out and (tmp_path / "v" / "mocap.csv").exists()
    assert main(["simulate", "venue-square", "--out", str(tmp_path / "x")]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert main(["simulate", "lab-los", "--out", str(tmp_path / "y"), "--minutes", "0.1"]) == 2
    assert "--minutes" in capsys.readouterr().err
