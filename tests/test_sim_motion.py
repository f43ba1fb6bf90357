"""Pedestrian motion: speeds, turns, closed loops, the tag in hand, quaternions."""

from __future__ import annotations

import numpy as np
import pytest

from calib.sim.motion import (
    MAX_SPEED_MPS,
    MIN_SPEED_MPS,
    WalkStyle,
    lemniscate,
    path_length_m,
    random_waypoints,
    rotation_zyx,
    rounded_polygon,
    stadium,
    walk_path,
)


def _walking(walk, style: WalkStyle) -> np.ndarray:
    # Past the standing still and the 1 m/s^2 start and stop at both ends.
    t = walk.t_s
    return (t > style.stand_s + 1.5) & (t < t[-1] - style.stand_s - 1.5)


@pytest.mark.parametrize("shape", ["rectangle", "line", "lemniscate"])
def test_a_loop_walk_keeps_to_walking_speeds_and_ends_where_it_began(shape):
    path = {
        "rectangle": rounded_polygon([(0, 0), (8, 0), (8, 5), (0, 5)], radius_m=0.6),
        "line": stadium((0, 0), (10, 0)),
        "lemniscate": lemniscate((0, 0), half_length_m=4.5, half_width_m=2.0),
    }[shape]
    style = WalkStyle()
    walk = walk_path(path, duration_s=300.0, rate_hz=30.0, style=style, rng=np.random.default_rng(0), closed=True)
    assert len(walk.t_s) == 300 * 30 + 1 and walk.t_s[-1] == pytest.approx(300.0)
    v = walk.speed_mps[_walking(walk, style)]
    assert v.min() >= MIN_SPEED_MPS - 0.02 and v.max() <= MAX_SPEED_MPS + 0.02
    assert 0.85 < np.median(v) < 1.15
    np.testing.assert_allclose(walk.p_body_site[0], walk.p_body_site[-1], atol=1e-9)
    np.testing.assert_allclose(walk.p_tag_site[0], walk.p_tag_site[-1], atol=0.5)  # the hand still moves a little


def test_turns_are_slower_than_straights():
    path = rounded_polygon([(0, 0), (10, 0), (10, 6), (0, 6)], radius_m=0.5)
    style = WalkStyle(speed_log_sd=0.0, wander_m=0.0)
    walk = walk_path(path, duration_s=200.0, rate_hz=50.0, style=style, rng=np.random.default_rng(1), closed=True)
    p, v = walk.p_body_site, walk.speed_mps
    near_corner = np.min([np.hypot(p[:, 0] - x, p[:, 1] - y) for x, y in [(0, 0), (10, 0), (10, 6), (0, 6)]], axis=0)
    ok = _walking(walk, style)
    assert np.median(v[ok & (near_corner < 0.6)]) < np.median(v[ok & (near_corner > 2.0)]) - 0.2


def test_random_walk_stays_in_its_area_and_turns_naturally():
    rng = np.random.default_rng(2)
    area = (1.0, 7.0, 1.0, 5.0)
    path = random_waypoints(rng, area_xy=area, length_m=300.0)
    assert path_length_m(path) >= 300.0
    style = WalkStyle()
    walk = walk_path(path, duration_s=150.0, rate_hz=60.0, style=style, rng=rng, closed=False)
    p = walk.p_body_site
    assert p[:, 0].min() > area[0] - 0.5 and p[:, 0].max() < area[1] + 0.5
    v = walk.speed_mps[_walking(walk, style)]
    assert v.min() >= MIN_SPEED_MPS - 0.02 and v.max() <= MAX_SPEED_MPS + 0.02
    # Heading changes smoothly: no more than a U-turn's worth per 0.1 s.
    dpsi = np.abs(np.diff(walk.heading_rad)) * 60.0
    assert dpsi.max() < np.pi / 0.1 / 2


def test_the_tag_is_in_front_at_hand_height_and_waves():
    style = WalkStyle(hand_forward_m=0.35, hand_right_m=0.15, hand_height_m=1.15, tilt_deg=30.0, yaw_deg=40.0)
    path = rounded_polygon([(0, 0), (8, 0), (8, 5), (0, 5)], radius_m=0.6)
    walk = walk_path(path, duration_s=60.0, rate_hz=60.0, style=style, rng=np.random.default_rng(3), closed=True)
    rel = walk.p_tag_site - walk.p_body_site
    fwd = rel[:, 0] * np.cos(walk.heading_rad) + rel[:, 1] * np.sin(walk.heading_rad)
    assert np.all(np.hypot(rel[:, 0], rel[:, 1]) >= 0.28 - 1e-9)
    assert np.median(fwd) == pytest.approx(0.35, abs=0.05)
    assert np.median(walk.p_tag_site[:, 2]) == pytest.approx(1.15, abs=0.03)
    # The antenna axis (body z) tilts as the hand waves; rotations stay proper.
    tilt = np.degrees(np.arccos(np.clip(walk.r_tag_site[:, 2, 2], -1, 1)))
    assert tilt.max() > 20.0
    np.testing.assert_allclose(np.linalg.det(walk.r_tag_site), 1.0, atol=1e-12)


def test_rotation_zyx_is_yaw_after_pitch_after_roll():
    rng = np.random.default_rng(4)
    yaw, pitch, roll = rng.uniform(-np.pi, np.pi, (3, 50))

    def axis_rotation(axis: int, a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        i, j = [k for k in range(3) if k != axis]
        m = np.eye(3)
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        return m if axis != 1 else m.T  # about y the sine's sign flips: z x = y

    r = rotation_zyx(yaw, pitch, roll)
    for k in range(50):
        want = axis_rotation(2, yaw[k]) @ axis_rotation(1, pitch[k]) @ axis_rotation(0, roll[k])
        np.testing.assert_allclose(r[k], want, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


def test_rounded_polygon_closes_and_keeps_its_length():
    p = rounded_polygon([(0, 0), (8, 0), (8, 5), (0, 5)], radius_m=0.6)
    np.testing.assert_array_equal(p[0], p[-1])
    assert path_length_m(p) == pytest.approx(26.0 - 4 * 0.6 * (2 - np.pi / 2), abs=1e-3)


def test_too_short_a_walk_is_refused():
    with pytest.raises(ValueError, match="too short"):
        walk_path(stadium((0, 0), (5, 0)), duration_s=6.0, rate_hz=10.0, style=WalkStyle(),
                  rng=np.random.default_rng(0), closed=True)
