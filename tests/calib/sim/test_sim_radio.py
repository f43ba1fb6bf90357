"""The simulator's radio model and obstacle geometry: each mechanism on its own, registers against powers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib.records import dw1000
from calib.sim.geometry import Box, blockage, box_chords_m, box_from_corners, cylinder_crossing
from calib.sim.radio import (
    APS011_PRF64_500MHZ_CM,
    DEFAULT_PROFILE,
    Blockage,
    FieldValues,
    LinkGeometry,
    level_bias_m,
    measure,
    pattern_loss_db,
    reported_level_dbm,
)


def _geom(d: np.ndarray, *, u_tag=(1.0, 0.0, 0.0), u_anchor=(1.0, 0.0, 0.0), h=(1.2, 2.0)) -> LinkGeometry:
    n = len(d)
    return LinkGeometry(
        range_m=d, u_tag_body=np.tile(u_tag, (n, 1)), u_anchor_body=np.tile(u_anchor, (n, 1)),
        h_tag_m=np.full(n, h[0]), h_anchor_m=np.full(n, h[1]), d_horizontal_m=np.sqrt(np.maximum(d**2 - 0.64, 0)),
    )


def test_pattern_loss_front_back_and_axis():
    u = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
    loss = pattern_loss_db(u, axis_loss_db=10.0, back_loss_db=6.0)
    np.testing.assert_allclose(loss, [0.0, 6.0, 10.0, 3.0])


def test_reported_level_inverts_the_arduino_correction():
    true = np.linspace(-100.0, -60.0, 81)
    rep = reported_level_dbm(true, 64)
    assert np.all(rep <= true + 1e-12) and np.all(np.diff(rep) > 0)
    back = np.where(rep > dw1000.HIGH_POWER_KNEE_DBM, rep + (rep + 88.0) * dw1000.HIGH_POWER_K[64], rep)
    np.testing.assert_allclose(back, true, atol=1e-9)


def test_level_bias_follows_the_aps011_table_and_is_flat_beyond():
    np.testing.assert_allclose(level_bias_m(np.array([-93.0, -77.0, -61.0]), 64), [0.081, 0.0, -0.11])
    np.testing.assert_allclose(level_bias_m(np.array([-120.0, -40.0]), 64),
                               [APS011_PRF64_500MHZ_CM[0] / 100, APS011_PRF64_500MHZ_CM[-1] / 100])


def test_noiseless_profile_reports_the_true_range_even_through_obstacles():
    prof = DEFAULT_PROFILE.noiseless()
    d = np.linspace(0.5, 25.0, 400)
    block = Blockage(np.linspace(0.0, 30.0, 400), np.full(400, 0.3), np.ones(400, dtype=bool))
    out = measure(prof, _geom(d), block, FieldValues.zeros(400), np.random.default_rng(1))
    np.testing.assert_array_equal(out.range_m, d)
    assert out.received.all() and not out.outlier.any()


def test_registers_give_exactly_the_reported_powers():
    rng = np.random.default_rng(2)
    n = 3000
    d = rng.uniform(0.5, 25.0, n)
    block = Blockage(rng.uniform(0, 25, n) * (rng.random(n) < 0.5), np.zeros(n), rng.random(n) < 0.5)
    fields = FieldValues(*rng.standard_normal((4, n)))
    out = measure(DEFAULT_PROFILE, _geom(d), block, fields, rng)
    prf = np.full(n, 64.0)
    np.testing.assert_array_equal(out.rss_dbm, dw1000.rss_dbm(out.cir_pwr, out.rxpacc, prf))
    np.testing.assert_array_equal(
        out.fppl_dbm, dw1000.fppl_dbm(out.fp_ampl1, out.fp_ampl2, out.fp_ampl3, out.rxpacc, prf)
    )
    for reg in (out.fp_ampl1, out.fp_ampl2, out.fp_ampl3, out.cir_pwr, out.rxpacc):
        assert np.all(reg == np.round(reg)) and reg.min() >= 0 and reg.max() <= 65535
    assert 16 <= out.rxpacc.min() and out.rxpacc.max() <= DEFAULT_PROFILE.rxpacc_max


def test_blocking_the_first_path_raises_pm_and_delays_the_range():
    prof = DEFAULT_PROFILE
    n = 4000
    d = np.full(n, 6.0)
    rng_fields = np.random.default_rng(3)
    fields = FieldValues(*rng_fields.standard_normal((4, n)))
    clear = measure(prof, _geom(d), Blockage.clear(n), fields, np.random.default_rng(4))
    loss = 15.0
    blocked = measure(prof, _geom(d), Blockage(np.full(n, loss), np.zeros(n), np.ones(n, dtype=bool)), fields,
                      np.random.default_rng(4))
    pm_rise = np.median(blocked.rss_dbm - blocked.fppl_dbm) - np.median(clear.rss_dbm - clear.fppl_dbm)
    # PM rises by the part of the loss the total power does not see.
    assert pm_rise == pytest.approx((1.0 - prof.nlos_total_fraction) * loss, abs=0.6)
    assert np.median(blocked.fppl_dbm) < np.median(blocked.rss_dbm) - 6.0
    assert np.median(blocked.range_m - d) > np.median(clear.range_m - d) + 0.15


def test_a_seed_fixes_the_output_and_another_seed_changes_it():
    n = 500
    d = np.linspace(1, 20, n)
    args = (DEFAULT_PROFILE, _geom(d), Blockage.clear(n), FieldValues.zeros(n))
    a = measure(*args, np.random.default_rng(7))
    b = measure(*args, np.random.default_rng(7))
    c = measure(*args, np.random.default_rng(8))
    for f in dataclasses.fields(a):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    assert not np.array_equal(a.range_m, c.range_m)


def test_weak_first_paths_drop_out():
    n = 4000
    d = np.full(n, 10.0)
    loud = measure(DEFAULT_PROFILE, _geom(d), Blockage.clear(n), FieldValues.zeros(n), np.random.default_rng(5))
    faint = measure(DEFAULT_PROFILE, _geom(d), Blockage(np.full(n, 40.0), np.zeros(n), np.ones(n, dtype=bool)),
                    FieldValues.zeros(n), np.random.default_rng(5))
    assert loud.received.mean() > 0.97
    assert faint.received.mean() < 0.5


def test_profile_rejects_nonsense():
    with pytest.raises(ValueError, match="prf_mhz"):
        dataclasses.replace(DEFAULT_PROFILE, prf_mhz=32)
    with pytest.raises(ValueError, match="outlier_prob"):
        dataclasses.replace(DEFAULT_PROFILE, outlier_prob=1.5)
    with pytest.raises(ValueError, match="unknown material"):
        DEFAULT_PROFILE.material("cheese")


# Geometry.

def test_box_chord_straight_oblique_and_missed():
    wall = Box("w", "drywall", (0.0, 0.0, 1.0), (4.0, 0.1, 2.0))
    p0 = np.array([[0.0, -2.0, 1.0], [-1.0, -2.0, 1.0], [0.0, -2.0, 2.5], [0.0, -2.0, 1.0]])
    p1 = np.array([[0.0, 2.0, 1.0], [1.0, 2.0, 1.0], [0.0, 2.0, 2.5], [0.0, -0.5, 1.0]])
    chord = box_chords_m(p0, p1, [wall])[:, 0]
    np.testing.assert_allclose(chord, [0.1, 0.1 * np.hypot(2, 4) / 4, 0.0, 0.0], atol=1e-12)


def test_rotated_box_from_corners_matches_its_segment():
    b = box_from_corners("b", "plywood", (0.0, 0.0), (3.0, 3.0), thickness_m=0.02, height_m=2.0)
    assert b.yaw_deg == pytest.approx(45.0)
    # A ray perpendicular to the board through its middle crosses 2 cm of it.
    chord = box_chords_m(np.array([[0.0, 3.0, 1.0]]), np.array([[3.0, 0.0, 1.0]]), [b])
    assert chord[0, 0] == pytest.approx(0.02, abs=1e-9)


def test_cylinder_chord_and_detour():
    c = np.zeros((3, 2))
    p0 = np.array([[-2.0, 0.0, 1.0], [-2.0, 0.5, 1.0], [-2.0, 0.0, 1.0]])
    p1 = np.array([[2.0, 0.0, 1.0], [2.0, 0.5, 1.0], [2.0, 0.0, 1.9]])
    chord, excess = cylinder_crossing(p0, p1, c, radius_m=0.2, z_top_m=1.45)
    assert chord[0] == pytest.approx(0.4)
    assert chord[1] == 0.0 and excess[1] == 0.0
    # Through the centre: two tangents and the arc between them.
    r, a = 0.2, 2.0
    t = np.sqrt(a * a - r * r)
    arc = np.pi - 2.0 * np.arccos(r / a)
    assert excess[0] == pytest.approx(2 * t + r * arc - 2 * a, rel=1e-9)
    # Rising over the shoulder: it crosses the torso only below 1.45 m, and the way over the top is shorter.
    assert 0.0 < chord[2] < 0.4 and excess[2] < excess[0]


def test_blockage_labels_a_path_nlos_only_when_something_is_in_it():
    prof = DEFAULT_PROFILE
    wall = Box("w", "concrete", (0.0, 0.0, 1.5), (4.0, 0.15, 3.0))
    p_tag = np.array([[0.0, -3.0, 1.2], [5.0, -3.0, 1.2], [0.0, -3.0, 1.2]])
    p_anc = np.array([[0.0, 3.0, 2.0], [5.0, 3.0, 2.0], [3.0, -3.0, 1.3]])
    person = np.array([[9.0, 9.0], [9.0, 9.0], [1.5, -3.0]])
    b = blockage(prof, p_tag, p_anc, [wall], [person])
    assert b.nlos.tolist() == [True, False, True]
    mat = prof.material("concrete")
    chord = 0.15 * np.hypot(6.0, 0.8) / 6.0
    assert b.fp_loss_db[0] == pytest.approx(mat.fp_loss_db_per_m * chord, rel=1e-9)
    assert b.excess_m[0] == pytest.approx(chord * (np.sqrt(mat.eps_r) - 1.0), rel=1e-9)
    assert b.fp_loss_db[1] == 0.0 and b.excess_m[1] == 0.0
    assert b.fp_loss_db[2] > 10.0 and b.excess_m[2] > 0.0
