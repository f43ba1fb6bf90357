"""The hall-8 scenario: a 30 x 20 m hall with shelving and 8 anchors, many tag carriers at once shadowing each
other's links, a gateway's T lines, one schedule for every tag."""

from __future__ import annotations

import numpy as np
import pytest

from calib.recording import scan_recording
from calib.sim.geometry import blockage, cylinder_crossing, segment_distance_xy
from calib.sim.motion import aisle_waypoints
from calib.sim.radio import DEFAULT_PROFILE
from calib.sim.run import DEFAULT_RIG, _draw_clocks, _prepare, _schedule, simulate
from calib.sim.scenarios import HALL_SIZE_M, get_scenario
from calib.site import read_site
from calib.trajectory import read_trajectory
from calib.uwbcsv import read_uwb_csv

TAG_HEIGHT_M = 1.15


@pytest.fixture(scope="module")
def hall3(tmp_path_factory):
    run = tmp_path_factory.mktemp("hall") / "h3"
    simulate("hall-8", run, seed=5, minutes=0.5, tags=3)
    return run


def _footprint_contains(box, xy: np.ndarray, margin_m: float) -> np.ndarray:
    c, s = np.cos(np.radians(box.yaw_deg)), np.sin(np.radians(box.yaw_deg))
    rel = xy - np.asarray(box.center_m[:2])
    u = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])
    half = np.asarray(box.size_m[:2]) / 2.0 + margin_m
    return np.all(np.abs(u) <= half, axis=1)


def test_the_hall_has_8_anchors_on_its_walls_and_shelving_inside():
    sc = get_scenario("hall-8")
    assert len(sc.anchors_m) == 8 and sc.max_tags > 1 and not sc.mocap
    w, h = HALL_SIZE_M
    assert (w, h) == (30.0, 20.0)
    p = np.array(list(sc.anchors_m.values()))
    assert np.all((p[:, 0] >= 0) & (p[:, 0] <= w) & (p[:, 1] >= 0) & (p[:, 1] <= h))
    # On the walls (within half a metre), at heights that differ (z observable).
    wall_m = np.minimum.reduce([p[:, 0], w - p[:, 0], p[:, 1], h - p[:, 1]])
    assert np.all(wall_m <= 0.5) and np.ptp(p[:, 2]) > 0.2
    assert len(sc.boxes) >= 4 and {b.material for b in sc.boxes} == {"shelving"}
    for b in sc.boxes:
        corners = np.array(b.center_m[:2]) + np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * 0.5 * max(
            b.size_m[:2])
        assert np.all((corners >= 0) & (corners <= [w, h]))


def test_shelving_blocks_links_across_the_rows_and_not_along_the_aisles():
    sc = get_scenario("hall-8")
    anchors = sc.anchors_m
    tag = np.array([[3.0, 6.75, TAG_HEIGHT_M]] * 3)  # in the west end aisle, between two rows' ends
    ends = np.array([anchors["A8"], anchors["A1"], anchors["A4"]])  # west wall, south-west corner, east wall
    b = blockage(DEFAULT_PROFILE, tag, ends, sc.boxes, [])
    assert b.nlos.tolist() == [False, False, True]
    assert b.fp_loss_db[2] > 10.0 and b.excess_m[2] > 0.0
    # A range over a row next to the anchor clears it (the anchor is high); one over a row next to the tag does not.
    near_anchor = blockage(DEFAULT_PROFILE, np.array([[15.0, 17.5, TAG_HEIGHT_M]]), np.array([anchors["A6"]]),
                           sc.boxes, [])
    assert not near_anchor.nlos[0]


def test_aisle_walks_stay_off_the_shelving():
    sc = get_scenario("hall-8")
    xs, ys = sc.aisles_xy
    rng = np.random.default_rng(2)
    for _ in range(5):
        path = aisle_waypoints(rng, xs, ys, length_m=200.0)
        length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
        assert 199.0 <= length <= 201.0
        # The hand holds the tag about 0.4 m from the body's ground point: the body keeps that much clear.
        for box in sc.boxes:
            assert not _footprint_contains(box, path, 0.4).any(), box.name


def test_culling_rays_far_from_a_body_changes_nothing():
    rng = np.random.default_rng(0)
    n = 4000
    p0 = np.column_stack([rng.uniform(0, 30, n), rng.uniform(0, 20, n), rng.uniform(0.8, 1.6, n)])
    p1 = np.column_stack([rng.uniform(0, 30, n), rng.uniform(0, 20, n), rng.uniform(2.0, 3.0, n)])
    c = np.column_stack([rng.uniform(0, 30, n), rng.uniform(0, 20, n)])
    prof = DEFAULT_PROFILE
    got = blockage(prof, p0, p1, (), [c])
    torso, a_t = cylinder_crossing(p0, p1, c, radius_m=prof.torso_radius_m, z_top_m=prof.torso_top_m)
    head, a_h = cylinder_crossing(p0, p1, c, radius_m=prof.head_radius_m, z_top_m=prof.head_top_m,
                                  z_bottom_m=prof.torso_top_m)
    np.testing.assert_array_equal(got.fp_loss_db, prof.body_fp_loss_db_per_m * (torso + head))
    np.testing.assert_array_equal(got.excess_m, np.maximum(a_t, a_h))
    assert 0 < got.nlos.sum() < n
    d = segment_distance_xy(p0[:, :2], p1[:, :2], c)
    assert not got.nlos[d > prof.torso_radius_m].any()


def test_the_schedule_ranges_every_tag_with_every_anchor_at_the_rate():
    rig = DEFAULT_RIG
    clocks = _draw_clocks(rig, np.random.default_rng(1))
    ex = _schedule(61.0, [(1.0, 60.5)], 50, 8, clocks, rig, np.random.default_rng(2))
    span_s = 59.5
    # 50 tags x 8 anchors x 10 Hz: 4,000 exchanges a second on one port.
    assert len(ex) / span_s == pytest.approx(4000.0, rel=0.01)
    counts = np.bincount(ex.tag_idx * 8 + ex.anchor_idx, minlength=400)
    assert counts.min() >= counts.max() - 1
    assert np.all(np.diff(ex.t_host_s) >= 0)
    # Each tag's exchanges come in its own slots: the same tag never ranges twice within one slot.
    for k in (0, 49):
        t = ex.t_range_s[ex.tag_idx == k]
        assert np.all(np.diff(t) > 0)


def test_another_carriers_body_blocks_a_link():
    sc = get_scenario("hall-8")
    pr = _prepare(sc, seed=1, duration_s=60.0, n_tags=6, rig=DEFAULT_RIG)
    geo, ex = pr.geometry, pr.exchanges
    n_tags = 6
    by_shelf = blockage(DEFAULT_PROFILE, geo.p_tag, geo.p_anc, sc.boxes, []).nlos
    by_body = np.array([blockage(DEFAULT_PROFILE, geo.p_tag, geo.p_anc, (), [geo.people_xy[j]]).nlos
                        for j in range(n_tags)])
    own = by_body[ex.tag_idx, np.arange(len(ex))]
    others = (by_body.sum(axis=0) - own) > 0
    # Links whose only obstacle is another carrier's body: they exist, and the simulator labels them NLoS.
    only_other = others & ~own & ~by_shelf
    assert only_other.sum() > 20
    from calib.sim.run import _measure_run

    m = _measure_run(pr, DEFAULT_PROFILE, DEFAULT_RIG, source="x", entries=False)
    nlos = m.links.block.nlos
    assert nlos[only_other].all()
    assert not nlos[~others & ~own & ~by_shelf].any()
    assert nlos[by_shelf].all()


def test_a_multi_tag_run_is_t_lines_with_truth_and_labels_per_tag(hall3):
    table, stats = scan_recording(hall3 / "uwb.log")
    assert stats.bad == {"format": 1} or sum(stats.bad.values()) <= 3  # the greeting, and corrupt lines
    assert set(table.tag.tolist()) == {"T1", "T2", "T3"}
    raw = (hall3 / "uwb.log").read_bytes().split(b"\n")
    assert raw[1].split(b" ", 1)[1].startswith(b"T,")
    lab = read_uwb_csv(hall3 / "labels.uwb.csv")
    assert set(lab.tag.tolist()) == {"T1", "T2", "T3"}
    # The labels are the log's readings, tag by tag.
    assert len(lab) == len(table)
    assert lab.tag.tolist() == table.tag.tolist() and np.array_equal(lab.range_m, table.range_m)
    assert 0.2 < lab.nlos.mean() < 0.9
    truth = read_trajectory(hall3 / "truth.csv")
    assert set(truth.tag.tolist()) == {"T1", "T2", "T3"}
    # Each walks their own way.
    p = [truth.for_tag(t).p_site for t in ("T1", "T2", "T3")]
    n = min(len(q) for q in p)
    assert min(np.mean(np.linalg.norm(p[i][:n] - p[j][:n], axis=1)) for i, j in ((0, 1), (0, 2), (1, 2))) > 2.0
    site = read_site(hall3 / "site.toml")
    assert set(site.tags) == {"T1", "T2", "T3"} and len(site.anchors) == 8
    # Every tag ranges with every anchor at about 10 Hz (dropouts aside) over the 29 s logged.
    per = np.bincount(np.unique(lab.tag, return_inverse=True)[1])
    assert np.all(per > 0.4 * 8 * 10 * 29)


def test_a_seed_fixes_every_byte_of_a_multi_tag_run(tmp_path, hall3):
    simulate("hall-8", tmp_path / "again", seed=5, minutes=0.5, tags=3)
    for name in ("uwb.log", "labels.uwb.csv", "truth.csv", "site.toml"):
        assert (tmp_path / "again" / name).read_bytes() == (hall3 / name).read_bytes(), name


def test_one_tag_in_the_hall_prints_r_lines(tmp_path):
    simulate("hall-8", tmp_path / "one", seed=5, minutes=0.5)
    line = (tmp_path / "one" / "uwb.log").read_bytes().split(b"\n")[1]
    assert line.split(b" ", 1)[1].startswith(b"R,")
    assert "tag" not in read_uwb_csv(tmp_path / "one" / "labels.uwb.csv").columns


def test_tags_beyond_the_scenario_are_refused(tmp_path):
    with pytest.raises(ValueError, match="1 to"):
        simulate("lab-los", tmp_path / "x", seed=0, minutes=0.5, tags=2)
