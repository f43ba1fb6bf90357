"""Training labels from mocap (calib.labels, ``oluc calib labels``): synthetic takes, MILUV and RCV."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_mocap import motive_text

from app.cli import main
from calib.clock import ClockModel
from calib.errors import AlignmentError, InputError
from calib.labels import (
    AntennaTrack,
    LabelOptions,
    label_measurements,
    obstacle_boxes,
    resolve_rig,
    segments_blocked,
    site_with_survey,
)
from calib.measurement import UwbTable
from calib.mocap import MocapTake, motive_from_site, read_mocap
from calib.pose import PoseTrack
from calib.sim.radio import DEFAULT_PROFILE
from calib.sim.run import DEFAULT_RIG, simulate
from calib.site import Site, read_site, write_site
from calib.uwbcsv import read_measurements, read_uwb_csv, write_uwb_csv

RATE_HZ = 120.0
LEVER_TAG = np.array([0.10, -0.02, 0.05])
LEVER_ANCHOR = np.array([0.0, 0.0, 0.04])
OMEGA = np.array([0.3, -0.5, 0.8])  # rad/s, constant about a fixed axis: slerp between frames is then exact


def _uniform_pose(t: np.ndarray) -> PoseTrack:
    """Straight line at constant speed, constant rotation rate about a fixed axis, in closed form at times t."""
    p = np.array([-2.0, 1.0, 1.2]) + np.outer(t, [0.8, -0.3, 0.05])
    axis = OMEGA / np.linalg.norm(OMEGA)
    ang = np.linalg.norm(OMEGA) * t
    q = np.column_stack([np.outer(np.sin(ang / 2), axis), np.cos(ang / 2)])
    return PoseTrack(t, p, q)


def uniform_motion(duration_s: float) -> PoseTrack:
    """The uniform motion sampled at 120 Hz: linear + slerp interpolation between its frames is exact."""
    return _uniform_pose(np.arange(0.0, duration_s, 1.0 / RATE_HZ))


def exact_antenna(t: np.ndarray) -> np.ndarray:
    """The tag antenna of the uniform motion at any times, without interpolation."""
    return _uniform_pose(t).points_site(LEVER_TAG)


def anchor_track(p_body: np.ndarray, duration_s: float, *, jitter_m: float = 0.0, seed: int = 0) -> PoseTrack:
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    rng = np.random.default_rng(seed)
    p = np.tile(p_body, (len(t), 1)) + rng.normal(0.0, jitter_m, (len(t), 3))
    q = np.tile([0.0, 0.0, math.sin(0.2), math.cos(0.2)], (len(t), 1))
    return PoseTrack(t, p, q)


ANCHOR_BODIES = {"1": np.array([4.0, 4.0, 2.0]), "2": np.array([-4.0, 3.0, 2.2]), "3": np.array([0.5, -4.0, 1.8])}


def antenna_of_anchor(a: str) -> np.ndarray:
    q = np.array([[0.0, 0.0, math.sin(0.2), math.cos(0.2)]])
    return PoseTrack(np.zeros(1), ANCHOR_BODIES[a].reshape(1, 3), q).points_site(LEVER_ANCHOR)[0]


def uniform_take(duration_s: float = 10.0) -> tuple[MocapTake, Site]:
    bodies = {"Tag": uniform_motion(duration_s)}
    for a, p in ANCHOR_BODIES.items():
        bodies[f"Anchor{a}"] = anchor_track(p, duration_s)
    site = Site(
        anchors={"1": np.zeros(3), "2": np.zeros(3)},  # stale positions: the mocap survey must replace them
        lever_arms_m={"Tag": LEVER_TAG, **{f"Anchor{a}": LEVER_ANCHOR for a in ANCHOR_BODIES}},
    )
    return MocapTake(bodies), site


def uwb_at(t_mocap: np.ndarray, anchors: list[str], offset_s: float) -> UwbTable:
    return UwbTable.from_arrays(
        t=t_mocap + offset_s, anchor=anchors, range_m=np.full(len(t_mocap), 3.0),
    )


def test_true_range_is_exact_and_nothing_is_extrapolated() -> None:
    take, site = uniform_take(10.0)
    rng = np.random.default_rng(0)
    t_in = np.sort(rng.uniform(0.0, take.bodies["Tag"].t_s[-1], 300))
    t_out = np.array([-0.5, -0.01, 10.2, 12.0])  # before the take, after it
    t = np.sort(np.concatenate([t_in, t_out]))
    anchors = [str(1 + i % 3) for i in range(len(t))]
    labelled, report = label_measurements(uwb_at(t, anchors, 0.25), take, site,
        LabelOptions(time_offset_s=0.25, session="s1"))
    assert report.n_in == 304 and report.n_outside_mocap == 4 and report.n_in_gap == 0
    assert report.n_labelled == 300 == len(labelled)
    p_tag = exact_antenna(labelled.t_s - 0.25)
    p_anchor = np.array([antenna_of_anchor(a) for a in labelled.anchor])
    np.testing.assert_allclose(labelled.true_range_m, np.linalg.norm(p_tag - p_anchor, axis=1), atol=1e-9)
    assert set(labelled.group.tolist()) == {"s1/1", "s1/2", "s1/3"}
    assert np.all(labelled.nlos == 0)
    # The survey put the anchors' antennas where mocap saw them, not at site.toml's stale zeros.
    np.testing.assert_allclose(report.rig.anchors_site["1"], antenna_of_anchor("1"), atol=1e-12)


def test_samples_inside_long_mocap_gaps_are_dropped_and_counted() -> None:
    take, site = uniform_take(10.0)
    tag = take.bodies["Tag"]
    long_gap = (tag.t_s > 4.0) & (tag.t_s < 4.3)  # 0.3 s lost
    short_gap = (tag.t_s > 6.0) & (tag.t_s < 6.03)  # 3 frames lost: 33 ms, under the 50 ms default
    bodies = dict(take.bodies)
    bodies["Tag"] = tag.select(~(long_gap | short_gap))
    t = np.array([1.0, 4.1, 4.2, 4.25, 6.015, 8.0])
    labelled, report = label_measurements(
        uwb_at(t, ["1"] * 6, 0.0), MocapTake(bodies), site, LabelOptions(time_offset_s=0.0, nlos=1))
    assert report.n_in_gap == 3 and report.n_outside_mocap == 0
    np.testing.assert_allclose(labelled.t_s, [1.0, 6.015, 8.0])
    assert np.all(labelled.nlos == 1)
    # Inside the short gap the interpolation is still exact for this motion.
    p_anchor = antenna_of_anchor("1")
    np.testing.assert_allclose(
        labelled.true_range_m, np.linalg.norm(exact_antenna(labelled.t_s) - p_anchor, axis=1), atol=1e-9
    )
    with_limit, rep2 = label_measurements(
        uwb_at(t, ["1"] * 6, 0.0), MocapTake(bodies), site, LabelOptions(time_offset_s=0.0, max_gap_s=0.5))
    assert rep2.n_in_gap == 0 and len(with_limit) == 6


def test_binding_by_body_slash_tag_keys_and_explicit_bodies() -> None:
    duration = 5.0
    robot = uniform_motion(duration)
    take = MocapTake({"ifo001": robot, "pillar": anchor_track(np.array([1.0, 2.0, 3.0]), duration)})
    site = Site(
        anchors={"0": np.array([3.0, 3.0, 2.0])},
        lever_arms_m={"ifo001/10": np.array([0.13, -0.17, -0.05]), "ifo001/11": np.array([-0.17, 0.15, -0.05])},
    )
    t = np.array([1.0, 1.0, 2.0, 3.0])
    uwb = UwbTable.from_arrays(t=t, tag=["10", "11", "10", "11"], anchor=["0", "0", "9", "9"], range_m=np.ones(4))
    labelled, report = label_measurements(uwb, take, site,
        LabelOptions(time_offset_s=0.0, session="x", bodies={"9": "pillar"}))
    assert {k: v.body for k, v in report.rig.tags.items()} == {"10": "ifo001", "11": "ifo001"}
    np.testing.assert_allclose(report.rig.tags["11"].lever_arm_m, [-0.17, 0.15, -0.05])
    at = robot.interpolate(t)
    p10 = at.select(np.array([0])).points_site(np.array([0.13, -0.17, -0.05]))[0]
    p11 = at.select(np.array([1])).points_site(np.array([-0.17, 0.15, -0.05]))[0]
    assert labelled.true_range_m[0] == pytest.approx(np.linalg.norm(p10 - [3.0, 3.0, 2.0]), abs=1e-12)
    assert labelled.true_range_m[1] == pytest.approx(np.linalg.norm(p11 - [3.0, 3.0, 2.0]), abs=1e-12)
    # Two tags: groups carry the tag too.
    assert labelled.group.tolist() == ["x/10/0", "x/11/0", "x/10/9", "x/11/9"]
    assert report.rig.survey["9"].body == "pillar"


def test_unbound_radios_are_input_errors() -> None:
    take, site = uniform_take(3.0)
    uwb = uwb_at(np.array([1.0, 2.0]), ["1", "7"], 0.0)
    with pytest.raises(InputError, match="anchor '7'"):
        label_measurements(uwb, take, site, LabelOptions(time_offset_s=0.0))
    only_anchors = MocapTake({k: v for k, v in take.bodies.items() if k != "Tag"} | {"Extra": take.bodies["Tag"],
                                                                                        "Other": take.bodies["Tag"]})
    with pytest.raises(InputError, match="no mocap body for the tag"):
        label_measurements(uwb_at(np.array([1.0]), ["1"], 0.0), only_anchors, site, LabelOptions(time_offset_s=0.0))
    with pytest.raises(InputError, match="host time"):
        label_measurements(uwb_at(np.array([np.nan]), ["1"], 0.0), take, site, LabelOptions(time_offset_s=0.0))


def test_given_offset_without_overlap_is_an_alignment_error() -> None:
    take, site = uniform_take(3.0)
    with pytest.raises(AlignmentError, match="do not overlap"):
        label_measurements(uwb_at(np.array([1.0, 2.0]), ["1", "2"], 0.0), take, site, LabelOptions(time_offset_s=100.0))


def test_a_given_offset_that_disagrees_is_warned_about(caplog: pytest.LogCaptureFixture) -> None:
    take, site = uniform_take(10.0)
    t = np.linspace(1.0, 8.0, 200)
    # Ranges that are the true distances when the host clock runs 0.25 s ahead of mocap.
    d = np.linalg.norm(exact_antenna(t) - antenna_of_anchor("1"), axis=1)
    uwb = UwbTable.from_arrays(t=t + 0.25, anchor=["1"] * len(t), range_m=d + 0.1)
    _, good = label_measurements(uwb, take, site, LabelOptions(time_offset_s=0.25))
    assert good.agreement_fraction == 1.0 and "is the offset right" not in caplog.text
    _, bad = label_measurements(uwb, take, site,
        LabelOptions(time_offset_s=-1.75))  # 2 s off: the tag is 1.7 m elsewhere
    assert bad.agreement_fraction < 0.5 and "is the offset right" in caplog.text


def test_anchor_survey_goes_into_the_site_file(tmp_path: Path) -> None:
    take, site = uniform_take(3.0)
    bodies = dict(take.bodies)
    bodies["Anchor2"] = anchor_track(ANCHOR_BODIES["2"], 3.0, jitter_m=0.0005, seed=1)
    rig = resolve_rig(MocapTake(bodies), site, tag_ids=[""], anchor_ids=["1", "2", "3"])
    assert rig.survey["2"].spread_m < 0.003 and rig.survey["2"].n == len(bodies["Anchor2"])
    np.testing.assert_allclose(rig.anchors_site["2"], antenna_of_anchor("2"), atol=2e-4)
    write_site(site_with_survey(site, rig), tmp_path / "site.toml")
    back = read_site(tmp_path / "site.toml")
    assert sorted(back.anchors) == ["1", "2", "3"]
    np.testing.assert_allclose(back.anchors["3"], antenna_of_anchor("3"), atol=1e-12)
    np.testing.assert_allclose(back.lever_arms_m["Tag"], LEVER_TAG)


def test_nlos_from_obstacle_geometry() -> None:
    boxes = obstacle_boxes({
        "board": {"center": [0.0, 0.0, 1.0], "size": [0.02, 1.2, 2.0], "yaw_deg": 0.0, "material": "wood"},
        "turned": {"min": [5.0, -1.0, 0.0], "max": [6.0, 1.0, 2.0]},
    })
    p0 = np.array([[-1.0, 0.0, 1.0], [-1.0, 2.0, 1.0], [1.0, 0.0, 1.0], [4.0, 0.0, 1.0], [-1.0, 0.0, 3.0]])
    p1 = np.array([[1.0, 0.0, 1.0], [1.0, 2.0, 1.0], [2.0, 0.0, 1.0], [7.0, 0.5, 1.0], [1.0, 0.0, 3.0]])
    np.testing.assert_array_equal(segments_blocked(p0, p1, boxes), [True, False, False, True, False])
    # A board turned 90 degrees lies along x: the first segment now runs inside it, the second still misses.
    turned = obstacle_boxes({"b": {"center": [0.0, 0.0, 1.0], "size": [0.02, 1.2, 2.0], "yaw_deg": 90.0}})
    np.testing.assert_array_equal(segments_blocked(p0[:2], p1[:2], turned), [True, False])
    with pytest.raises(InputError, match="center_m and size_m"):
        obstacle_boxes({"x": {"radius": 1.0}})
    # The simulator's layout: a list of boxes (calib.sim.geometry.Box.to_toml); people move and are skipped.
    sim_style = obstacle_boxes({
        "boxes": [{"name": "board", "material": "wood", "center_m": [0.0, 0.0, 1.0], "size_m": [0.02, 1.2, 2.0],
                   "yaw_deg": 0.0}],
        "people": [{"name": "p1"}],
    })
    assert [b.name for b in sim_style] == ["board"]
    np.testing.assert_array_equal(segments_blocked(p0, p1, sim_style), [True, False, False, False, False])

    take, site = uniform_take(10.0)
    # The tag walks from x = -2 towards +x; a wall at x = 1 hides anchor 1 (x = 4) until the tag passes it (t > 3.75 s).
    site = Site(anchors=site.anchors, lever_arms_m=site.lever_arms_m,
                obstacles={"wall": {"center": [1.0, 2.0, 1.5], "size": [0.1, 8.0, 3.0]}})
    t = np.array([1.0, 2.0, 5.0, 8.0])
    labelled, _ = label_measurements(uwb_at(t, ["1"] * 4, 0.0), take, site,
        LabelOptions(time_offset_s=0.0, nlos="geometry"))
    np.testing.assert_array_equal(labelled.nlos, [1, 1, 0, 0])
    with pytest.raises(InputError, match="obstacles"):
        label_measurements(uwb_at(t, ["1"] * 4, 0.0), take, Site(anchors=site.anchors),
            LabelOptions(time_offset_s=0.0, nlos="geometry"))


def wander(duration_s: float, seed: int) -> PoseTrack:
    """A smooth random walk with a waved tag (for automatic clock alignment)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    x = np.zeros_like(t)
    y = np.zeros_like(t)
    for k in range(1, 10):
        x += rng.normal(0, 1.5 / k) * np.sin(2 * math.pi * k / 50.0 * t + rng.uniform(0, 6.3))
        y += rng.normal(0, 1.5 / k) * np.sin(2 * math.pi * k / 50.0 * t + rng.uniform(0, 6.3))
    p = np.column_stack([x + 0.15 * np.sin(2 * math.pi * t), y, 1.1 + 0.2 * np.sin(2 * math.pi * 0.7 * t)])
    ang = 0.8 * np.sin(2 * math.pi * 0.6 * t)
    q = np.column_stack([np.sin(ang / 2), np.zeros_like(t), np.zeros_like(t), np.cos(ang / 2)])
    return PoseTrack(t, p, q)


def test_auto_alignment_and_geometry_labels_with_a_wall() -> None:
    duration, offset_s = 90.0, 0.31
    tag = wander(duration, seed=8)
    bodies = {"Tag": tag} | {f"Anchor{a}": anchor_track(p, duration) for a, p in ANCHOR_BODIES.items()}
    # A wall across the room's east half: anchor 1 (x = 4, y = 4) is hidden whenever the tag is south of it.
    wall = {"center": [2.5, 1.5, 1.5], "size": [5.0, 0.1, 3.0]}
    site = Site(anchors={}, lever_arms_m={"Tag": LEVER_TAG, **{f"Anchor{a}": LEVER_ANCHOR for a in ANCHOR_BODIES}},
                obstacles={"boxes": [wall]})
    boxes = obstacle_boxes(site.obstacles)
    rng = np.random.default_rng(9)
    ts, an, rs = [], [], []
    for i, a in enumerate(ANCHOR_BODIES):
        tm = np.arange(1.0 + i / 30.0, duration - 1.0, 0.1)
        p = tag.interpolate(tm).points_site(LEVER_TAG)
        p_a = np.tile(antenna_of_anchor(a), (len(tm), 1))
        r = np.linalg.norm(p - p_a, axis=1) + 0.05 + rng.normal(0.0, 0.02, len(tm))
        r += np.where(segments_blocked(p, p_a, boxes), rng.uniform(0.3, 0.9, len(tm)), 0.0)  # excess delay
        ts.append(tm + offset_s)
        an += [a] * len(tm)
        rs.append(r)
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    uwb = UwbTable.from_arrays(t=t[order], anchor=np.asarray(an, dtype=object)[order], range_m=np.concatenate(rs)[order])
    labelled, report = label_measurements(uwb, MocapTake(bodies), site, LabelOptions(nlos="geometry", session="g"))
    est = report.clock
    assert abs(est.offset_s - offset_s) < 0.002 and abs(est.offset_s - offset_s) < 4 * est.offset_sigma_s
    assert 0.1 < labelled.nlos.mean() < 0.6  # some, not all, ranges are behind the wall
    true_nlos = segments_blocked(
        tag.interpolate(labelled.t_s - offset_s).points_site(LEVER_TAG),
        np.array([antenna_of_anchor(a) for a in labelled.anchor]), boxes,
    )
    assert np.mean(labelled.nlos == true_nlos) > 0.99


@pytest.mark.slow
def test_cli_labels_a_y_up_mm_motive_export_with_auto_offset(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    duration, offset_s, drift_ppm = 90.0, 0.42, 30.0
    tag = wander(duration, seed=3)
    lost = np.random.default_rng(4).random(len(tag)) < 0.03  # scattered lost frames
    anchors = {a: anchor_track(p, duration) for a, p in ANCHOR_BODIES.items()}
    bodies = {"Tag": tag}
    bodies.update({f"Anchor{a}": tr for a, tr in anchors.items()})
    files = {}
    for name, tr in bodies.items():
        p_m, q_m = motive_from_site(tr.p_site, tr.q_xyzw, up_axis="y")
        p_m = p_m * 1000.0  # millimetres
        if name == "Tag":
            p_m[lost], q_m[lost] = np.nan, np.nan
        files[name] = (p_m, q_m)
    (tmp_path / "mocap.csv").write_text(motive_text(tag.t_s, files, units="Millimeters", markers=False))
    site = Site(anchors={"1": np.zeros(3)}, lever_arms_m={"Tag": LEVER_TAG, "Anchor1": LEVER_ANCHOR,
                                                          "Anchor2": LEVER_ANCHOR, "Anchor3": LEVER_ANCHOR})
    write_site(site, tmp_path / "site.toml")
    rng = np.random.default_rng(5)
    rows_t, rows_a, rows_r, rows_true = [], [], [], []
    t0 = 45.0
    for i, a in enumerate(ANCHOR_BODIES):
        tm = np.arange(2.0 + i / 30.0, duration + 5.0, 0.1)  # the radio runs 5 s past the end of the take
        inside = tm < tag.t_s[-1]
        d = np.full(len(tm), 5.0)
        d[inside] = np.linalg.norm(tag.interpolate(tm[inside]).points_site(LEVER_TAG) - antenna_of_anchor(a), axis=1)
        rows_t.append(tm + offset_s + drift_ppm * 1e-6 * (tm - t0))
        rows_a += [a] * len(tm)
        rows_r.append(d + 0.08 + rng.normal(0.0, 0.02, len(tm)))
        rows_true.append(np.where(inside, d, np.nan))
    t_host = np.concatenate(rows_t)
    order = np.argsort(t_host, kind="stable")
    write_uwb_csv(UwbTable.from_arrays(t=t_host[order], anchor=np.asarray(rows_a, dtype=object)[order],
                                       range_m=np.concatenate(rows_r)[order]), tmp_path / "uwb.csv")
    true_by_t = dict(zip(t_host[order].tolist(), np.concatenate(rows_true)[order].tolist()))

    out = tmp_path / "labels.uwb.csv"
    rc = main(["calib", "labels", "--mocap", str(tmp_path / "mocap.csv"), "--uwb", str(tmp_path / "uwb.csv"),
               "--site", str(tmp_path / "site.toml"), "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    offset_at_t0 = summary["offset_s"] + summary["drift_ppm"] * 1e-6 * (t0 - summary["t0_s"])
    assert abs(offset_at_t0 - offset_s) < 0.002
    # 90 s pins the drift only to tens of ppm: it must lie within its own reported uncertainty.
    assert abs(summary["drift_ppm"] - drift_ppm) < 4 * summary["drift_sigma_ppm"] < 150.0
    assert summary["n_outside_mocap"] > 100  # the 5 s after the take, never extrapolated
    labelled = read_uwb_csv(out)
    assert len(labelled) == summary["n_labelled"]
    err = labelled.true_range_m - np.array([true_by_t[t] for t in labelled.t_s.tolist()])
    assert float(np.sqrt(np.mean(err**2))) < 0.002
    # The session is named after the run directory holding uwb.csv, with its parent.
    session = f"{tmp_path.parent.name}/{tmp_path.name}"
    assert set(labelled.group.tolist()) == {f"{session}/{a}" for a in ANCHOR_BODIES}
    surveyed = read_site(tmp_path / "labels.site.toml")
    np.testing.assert_allclose(surveyed.anchors["2"], antenna_of_anchor("2"), atol=1e-5)

    # A manual offset overrides; one that misses the take is a one-line error and exit 2.
    rc = main(["calib", "labels", "--mocap", str(tmp_path / "mocap.csv"), "--uwb", str(tmp_path / "uwb.csv"),
               "--site", str(tmp_path / "site.toml"), "--out", str(out), "--time-offset", "1000"])
    assert rc == 2
    err_text = capsys.readouterr().err
    assert "do not overlap" in err_text and len(err_text.strip().splitlines()) == 1


# --- simulator (calib.sim writes the same files a real rig writes) ------------------------------------------


def _sim_clock(run: Path) -> ClockModel:
    with open(run / "clock.toml", "rb") as fh:
        doc = tomllib.load(fh)
    return ClockModel(doc["offset_s"], doc["drift_ppm"], doc["t0_s"])


def _joined_diff(mine: UwbTable, truth: UwbTable) -> np.ndarray:
    """Per labelled range, our true range minus the simulator's (rows matched on host time and anchor)."""
    key = {(round(t, 6), a): v for t, a, v in zip(truth.t_s.tolist(), truth.anchor.tolist(),
                                                  truth.true_range_m.tolist())}
    return np.array([v - key[(round(t, 6), a)]
                     for t, a, v in zip(mine.t_s.tolist(), mine.anchor.tolist(), mine.true_range_m.tolist())])


def _cli_labels(run: Path, out: Path, capsys: pytest.CaptureFixture, *extra: str) -> tuple[dict, UwbTable]:
    rc = main(["calib", "labels", "--mocap", str(run / "mocap.csv"), "--uwb", str(run / "uwb.log"),
               "--site", str(run / "site.toml"), "--out", str(out), "--json", *extra])
    assert rc == 0
    return json.loads(capsys.readouterr().out), read_uwb_csv(out)


@pytest.mark.slow
def test_noiseless_simulation_is_labelled_exactly(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Our Motive reader against the simulator's writer (axes, units, lost frames, clock sign): with the radio and
    the rig noiseless, the clock comes back to microseconds and the labels to the simulator's own."""
    run = tmp_path / "run"
    simulate("lab-los", run, seed=3, minutes=2.0, profile=DEFAULT_PROFILE.noiseless(), rig=DEFAULT_RIG.noiseless())
    truth = read_uwb_csv(run / "labels.uwb.csv")
    injected = _sim_clock(run)
    summary, labelled = _cli_labels(run, tmp_path / "auto.uwb.csv", capsys)
    est = ClockModel(summary["offset_s"], summary["drift_ppm"], summary["t0_s"]).rebased(injected.t0_s)
    # What is left is the log's rounding: host stamps to 1 us, ranges to 1 mm.
    assert abs(est.offset_s - injected.offset_s) < 1e-4
    assert abs(est.drift_ppm - injected.drift_ppm) < 1.0
    assert summary["n_labelled"] == len(truth)  # noiseless: no lost frames, nothing dropped
    assert float(np.max(np.abs(_joined_diff(labelled, truth)))) < 1e-4
    # With the simulator's clock given, the labels are the simulator's to float precision.
    _, given = _cli_labels(run, tmp_path / "given.uwb.csv", capsys, "--clock", str(run / "clock.toml"))
    assert float(np.max(np.abs(_joined_diff(given, truth)))) < 1e-8
    # Its site names the anchors' bodies ([mocap] anchor_bodies): they were surveyed from mocap.
    site = read_site(run / "site.toml")
    assert sorted(summary["anchors_surveyed"]) == sorted(site.anchors)
    for a, p in summary["anchors_site"].items():
        np.testing.assert_allclose(p, site.anchors[a], atol=1e-9)


@pytest.mark.slow
def test_simulated_lab_los_acceptance(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Issue 4 acceptance on a 5-minute lab-los session (seed 1): the injected clock offset within 2 ms
    (mid-session, where the data pin it best) and within 4 sigma at the simulator's t0; the drift within 5 ppm and
    within 3 sigma of its own reported uncertainty; true ranges within 2 mm RMS of the simulator's labels.

    The alignment models each link's range bias as a function of the tag's pose from mocap (position, height,
    anchor direction in the tag frame) and of the received levels, and leaves out ranges whose first path was
    blocked (the carrier's body). Its drift sigma here is about 5 ppm: what remains is the white range noise and
    the noise of the reported levels (0.65 and 0.75 dB in the frozen profile, 2.5 cm per dB of the bias-to-level
    relation), which no bias model can take out. So 5 ppm is about one sigma: this seed meets it (-1.6 ppm), not
    every session will (test_simulated_lab_los_over_seeds)."""
    run = tmp_path / "run"
    simulate("lab-los", run, seed=1)
    injected = _sim_clock(run)
    # The rig's serial latency (the simulator's RigProfile: fixed part plus the exponential's mean) lies between
    # each measurement and its host stamp; it is no clock error, and no alignment can tell it from one.
    latency_s = DEFAULT_RIG.serial_latency_s + DEFAULT_RIG.serial_latency_jitter_s
    summary, labelled = _cli_labels(run, tmp_path / "auto.uwb.csv", capsys, "--latency", repr(latency_s))
    est = ClockModel(summary["offset_s"], summary["drift_ppm"], summary["t0_s"], summary["offset_sigma_s"],
                     summary["drift_sigma_ppm"])
    at_t0 = est.rebased(injected.t0_s)
    offset_err_ms = 1e3 * (at_t0.offset_s - injected.offset_s)
    mid_err_ms = 1e3 * (est.offset_s - injected.offset_at(est.t0_s))
    drift_err_ppm = est.drift_ppm - injected.drift_ppm
    truth = read_uwb_csv(run / "labels.uwb.csv")
    # The simulator labels each range with the distance at the exchange, the physically true range.
    rms_sim = float(np.sqrt(np.mean(_joined_diff(labelled, truth) ** 2)))
    # Given the simulator's own clock, the label engine reproduces its labels to the latency jitter.
    _, given = _cli_labels(run, tmp_path / "given.uwb.csv", capsys, "--clock", str(run / "clock.toml"),
                           "--latency", repr(latency_s))
    rms_given = float(np.sqrt(np.mean(_joined_diff(given, truth) ** 2)))
    print(f"lab-los seed 1: offset error {offset_err_ms:+.3f} ms at t0 (sd {1e3 * at_t0.offset_sigma_s:.3f}), "
          f"{mid_err_ms:+.3f} ms mid-session (sd {1e3 * est.offset_sigma_s:.3f}), drift error "
          f"{drift_err_ppm:+.3f} ppm (sd {est.drift_sigma_ppm:.3f}); true range RMS {1e3 * rms_sim:.3f} mm against "
          f"labels.uwb.csv ({1e3 * rms_given:.3f} mm with the simulator's clock); "
          f"{summary['n_labelled']} of {summary['n_in']} labelled, {summary['n_in_gap']} in mocap gaps")
    assert abs(mid_err_ms) < 2.0
    assert abs(offset_err_ms) < 4e3 * at_t0.offset_sigma_s
    assert abs(drift_err_ppm) < 5.0
    assert abs(drift_err_ppm) < 3 * est.drift_sigma_ppm and est.drift_sigma_ppm < 7.0
    assert rms_sim < 0.002
    assert summary["n_in_gap"] < 0.03 * summary["n_in"] and summary["n_outside_mocap"] == 0
    assert rms_given < 1e-3


@pytest.mark.slow
def test_simulated_lab_los_over_seeds(tmp_path: Path) -> None:
    """Issue 4 over ten 5-minute lab-los sessions (seeds 0-9), through label_measurements: every offset within
    2 ms mid-session, every true-range RMS under 2 mm, every drift error within 3 of its reported sigmas (the
    sigma is honest), and the drift errors' RMS under 7 ppm (measured 5.6; the alignment without the pose model
    gave 9.6 here). Half or more of the sessions meet 5 ppm (measured 6 of 10): with a drift sigma of about 5 ppm
    on this radio profile, all of them cannot (see test_simulated_lab_los_acceptance)."""
    latency_s = DEFAULT_RIG.serial_latency_s + DEFAULT_RIG.serial_latency_jitter_s
    rows = []
    for seed in range(10):
        run = tmp_path / f"s{seed}"
        simulate("lab-los", run, seed=seed)
        take = read_mocap(run / "mocap.csv", up_axis="y")  # the simulator's site says [mocap] up_axis = "Y"
        labelled, report = label_measurements(read_measurements(run / "uwb.log"), take, read_site(run / "site.toml"),
            LabelOptions(latency_s=latency_s))
        injected, est = _sim_clock(run), report.clock
        rms = float(np.sqrt(np.mean(_joined_diff(labelled, read_uwb_csv(run / "labels.uwb.csv")) ** 2)))
        rows.append((est.drift_ppm - injected.drift_ppm, est.drift_sigma_ppm,
                     1e3 * (est.offset_s - injected.offset_at(est.t0_s)), rms))
        print(f"lab-los seed {seed}: drift error {rows[-1][0]:+6.2f} ppm (sd {rows[-1][1]:.2f}), offset error "
              f"{rows[-1][2]:+.3f} ms mid-session, true range RMS {1e3 * rms:.2f} mm")
    drift, sigma, offset_ms, rms = (np.array(c) for c in zip(*rows))
    assert np.all(np.abs(offset_ms) < 2.0) and np.all(rms < 0.002)
    assert np.all(np.abs(drift) < 3 * sigma)
    assert float(np.sqrt(np.mean(drift**2))) < 7.0
    assert np.sum(np.abs(drift) < 5.0) >= 5


# --- real data -------------------------------------------------------------------------------------------------


def _miluv_vectors(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """MILUV's two-level YAML of "[x, y, z]" strings, read independently of the importer."""
    data = yaml.safe_load(path.read_text())
    return {g: {k: np.array(json.loads(v), dtype=float) for k, v in entries.items()} for g, entries in data.items()}


@pytest.mark.data
def test_miluv_gt_range_is_reproduced(miluv_dir: Path) -> None:
    """True ranges from the raw mocap.csv, tags.yaml lever arms and anchor set "0" match MILUV's gt_range."""
    anchors = _miluv_vectors(miluv_dir / "config" / "anchors.yaml")["0"]
    arms = _miluv_vectors(miluv_dir / "config" / "tags.yaml")
    diffs = []
    for robot_dir in sorted(miluv_dir.glob("*/ifo00*")):
        robot = robot_dir.name
        m = np.loadtxt(robot_dir / "mocap.csv", delimiter=",", skiprows=1)
        take = MocapTake({robot: PoseTrack(m[:, 0], m[:, 1:4], m[:, 4:8])})
        site = Site(anchors=anchors, lever_arms_m={f"{robot}/{t}": v for t, v in arms[robot].items()})
        with open(robot_dir / "uwb_range.csv", newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if r["to_id"] in anchors and r["from_id"] in arms[robot]]
        uwb = UwbTable.from_arrays(
            t=[float(r["timestamp"]) for r in rows], tag=[r["from_id"] for r in rows],
            anchor=[r["to_id"] for r in rows], range_m=[float(r["range_raw"]) for r in rows],
        )
        gt = np.array([float(r["gt_range"]) for r in rows])
        labelled, report = label_measurements(uwb, take, site, LabelOptions(time_offset_s=0.0, max_gap_s=0.1))
        keep = np.isin(uwb.t_s, labelled.t_s)
        assert report.n_labelled >= 0.95 * report.n_in
        diffs.append(labelled.true_range_m - gt[keep])
    d = np.concatenate(diffs)
    assert len(d) > 500
    rms = float(np.sqrt(np.mean(d**2)))
    print(f"MILUV: {len(d)} tag-anchor ranges, RMS(true_range_m - gt_range) = {rms * 1000:.4f} mm")
    assert rms < 0.005


@pytest.mark.data
@pytest.mark.slow
def test_miluv_import_then_cli_labels(miluv_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The same check through the project's MILUV importer and ``oluc calib labels`` (same clock: offset 0)."""
    assert main(["import", "miluv", str(miluv_dir), "--out", str(tmp_path / "miluv"), "--json"]) == 0
    capsys.readouterr()
    diffs = []
    for run in sorted((tmp_path / "miluv").glob("*/ifo00*")):
        out = tmp_path / f"{run.parent.name}_{run.name}.uwb.csv"
        rc = main(["calib", "labels", "--mocap", str(run), "--uwb", str(run), "--site", str(run / "site.toml"),
                   "--out", str(out), "--time-offset", "0", "--max-gap", "0.1", "--json"])
        assert rc == 0
        summary = json.loads(capsys.readouterr().out)
        imported = read_uwb_csv(run / "uwb.csv")  # true_range_m there is MILUV's gt_range
        labelled = read_uwb_csv(out)
        assert summary["n_labelled"] == len(imported) == len(labelled)
        np.testing.assert_array_equal(labelled.t_s, imported.t_s)
        diffs.append(labelled.true_range_m - imported.true_range_m)
        # One group per session and anchor (and tag, where the robot carried two).
        session = f"{run.parent.name}/{run.name}"
        expect = [f"{session}/{t}/{a}" if len(set(labelled.tag)) > 1 else f"{session}/{a}"
                  for t, a in zip(labelled.tag.tolist(), labelled.anchor.tolist())]
        assert labelled.group.tolist() == expect
    d = np.concatenate(diffs)
    rms = float(np.sqrt(np.mean(d**2)))
    print(f"MILUV via importer + CLI: {len(d)} ranges, RMS {rms * 1000:.4f} mm, median |diff| "
          f"{np.median(np.abs(d)) * 1000:.4f} mm")
    assert rms < 0.005


def _wall_s(text: str) -> float:
    return datetime.strptime(text, "%Y-%m-%d %H:%M:%S.%f").replace(tzinfo=timezone.utc).timestamp()


def _rcv_rows(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = list(reader)
    i = header.index("Position X")
    t = np.array([_wall_s(r[0]) for r in rows])
    return t, np.array([[float(v) for v in r[i:i + 7]] for r in rows])


@pytest.mark.data
@pytest.mark.slow
def test_rcv_tag_pose_matches_the_pose_stored_with_each_range(rcv_dir: Path) -> None:
    """The tag position interpolated from gt.csv at each range time matches the pose in anchor_N.csv."""
    diffs = []
    n_in = n_gap = 0
    for seq in sorted(rcv_dir.glob("sequence*")):
        t_gt, pose = _rcv_rows(seq / "gt.csv")
        ant = AntennaTrack("tag", PoseTrack(t_gt, pose[:, :3], pose[:, 3:]), np.zeros(3))
        for f in sorted(seq.glob("anchor_*.csv")):
            t, stored = _rcv_rows(f)
            p, ok = ant.positions_at(t, max_gap_s=0.05)  # the default of `oluc calib labels`
            n_in += len(t)
            n_gap += int((~ok).sum())
            diffs.append(np.linalg.norm(p[ok] - stored[ok, :3], axis=1))
    d = np.concatenate(diffs)
    rms = float(np.sqrt(np.mean(d**2)))
    print(f"RCV: {len(d)} of {n_in} ranges ({n_gap} in gt gaps > 0.05 s), RMS position difference {rms * 1000:.3f} mm")
    assert n_gap < 0.01 * n_in
    assert rms < 0.005
