"""Self-calibrating smoother (fusion/selfcal.py): the range-with-offset factor's Jacobians, offsets recovered on
noisy synthetic walks, what the walks cannot resolve named, and the site's offsets applied by localize."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, B, X
from selfcal_support import FOUR, OFFSETS_M

from calib.errors import InputError
from calib.records.measurement import UwbTable
from fusion.localize import RangeSource, measurements_for_tags
from fusion.selfcal import (
    DEFAULT_OFFSET_SIGMA_M,
    SelfCalConfig,
    SelfCalPrior,
    Walk,
    range_offset_factor,
    range_offset_residual,
    self_calibrate,
)
from fusion.site_offsets import apply_range_offsets
from fusion.smoother import SmootherConfig
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors, RangeMeasurements


def _numeric_jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    return np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(len(x))])


def test_residual_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        p, a, b, r = rng.normal(0, 5, 3), rng.normal(0, 5, 3), rng.normal(0, 0.3), rng.uniform(1, 10)
        _, jx, ja = range_offset_residual(p, a, b, r)
        np.testing.assert_allclose(jx, _numeric_jacobian(lambda x: range_offset_residual(x, a, b, r)[0], p),
                                   atol=1e-7)
        np.testing.assert_allclose(ja, _numeric_jacobian(lambda x: range_offset_residual(p, x, b, r)[0], a),
                                   atol=1e-7)
        jb = _numeric_jacobian(lambda x: np.array(range_offset_residual(p, a, x[0], r)[0]), np.array([b]))
        np.testing.assert_allclose(jb.reshape(-1), [1.0], atol=1e-7)


def test_factor_with_zero_offset_agrees_with_gtsam_range_factor() -> None:
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Point3(3.0, 4.0, 1.0))
    values.insert(A(0), gtsam.Point3(0.5, -1.0, 2.0))
    values.insert(B(0), np.zeros(1))
    custom = range_offset_factor(noise, X(0), A(0), B(0), 5.3)
    builtin = gtsam.RangeFactor3(X(0), A(0), 5.3, noise)
    assert custom.error(values) == pytest.approx(builtin.error(values), rel=1e-12)
    jc = custom.linearize(values).jacobian()[0]
    jb = builtin.linearize(values).jacobian()[0]
    np.testing.assert_allclose(jc[:, :6], jb, atol=1e-12)
    np.testing.assert_allclose(jc[:, 6], [10.0])  # d/db of the whitened residual: 1 / sigma
    values.update(B(0), np.array([0.2]))  # an offset adds to the predicted range
    e, _, _ = range_offset_residual(values.atPoint3(X(0)), values.atPoint3(A(0)), 0.2, 5.3)
    assert custom.error(values) == pytest.approx(0.5 * (e / 0.1) ** 2, rel=1e-12)


def _walk_with_offsets(seed: int, *, duration_s: float = 40.0, noise_m: float = 0.03) -> RangeMeasurements:
    w = synthetic_walk(shape="lemniscate", duration_s=duration_s, anchors=FOUR, noise_sigma_m=noise_m, seed=seed)
    m = w.meas
    return RangeMeasurements(m.t_s, m.anchor_idx, m.range_m + OFFSETS_M[m.anchor_idx], np.full(len(m), 0.05),
                             m.p_los)


def _prior(n: int = 4, *, sigma_m: float = DEFAULT_OFFSET_SIGMA_M) -> SelfCalPrior:
    return SelfCalPrior(offset_sigma_m=np.full(n, sigma_m), anchor_sigma_m=np.full(n, 0.02))


def test_offsets_are_recovered_jointly_with_a_2d_track() -> None:
    meas = _walk_with_offsets(0)
    cfg = SmootherConfig(height_m=1.2, covariance=False)
    res = self_calibrate([Walk(meas, cfg)], FOUR, _prior())
    np.testing.assert_allclose(res.total_offset_m, OFFSETS_M, atol=0.02)
    assert res.unresolved_offsets == () and np.all(res.offset_sigma_m < 0.7 * DEFAULT_OFFSET_SIGMA_M)
    truth = synthetic_walk(shape="lemniscate", duration_s=40.0, anchors=FOUR, seed=0)
    p_true = np.column_stack([np.interp(res.tracks[0].t_s, truth.t_truth_s, truth.p_truth_site[:, i])
                              for i in range(2)])
    assert np.sqrt(np.mean(np.sum((res.tracks[0].p_site[:, :2] - p_true) ** 2, axis=1))) < 0.05


def test_two_walks_share_the_offsets() -> None:
    cfg = SmootherConfig(height_m=1.2, covariance=False)
    res = self_calibrate([Walk(_walk_with_offsets(1, duration_s=20.0), cfg),
                          Walk(_walk_with_offsets(2, duration_s=20.0), cfg)], FOUR, _prior())
    assert len(res.tracks) == 2
    np.testing.assert_allclose(res.total_offset_m, OFFSETS_M, atol=0.02)
    assert res.n_ranges == int(res.n_informing.sum())


def test_nlos_ranges_do_not_inform_and_an_uninformed_offset_keeps_its_prior() -> None:
    meas = _walk_with_offsets(3)
    # The cascade calls every range of A3 NLoS: its NLoS class output (bias removed, a wide sigma).
    nlos = meas.anchor_idx == 2
    p = np.where(nlos, 0.1, 0.95)
    r = np.where(nlos, meas.range_m - OFFSETS_M[2], meas.range_m)
    meas = RangeMeasurements(meas.t_s, meas.anchor_idx, r, np.where(nlos, 0.3, meas.sigma_m), p)
    cfg = SmootherConfig(height_m=1.2, covariance=False)
    res = self_calibrate([Walk(meas, cfg)], FOUR, _prior(), config=SelfCalConfig(offset_spread_m=None))
    assert res.n_informing[2] == 0
    assert res.unresolved_offsets == ("A3",)
    assert res.offset_m[2] == 0.0 and res.offset_sigma_m[2] == DEFAULT_OFFSET_SIGMA_M
    np.testing.assert_allclose(res.total_offset_m[[0, 1, 3]], OFFSETS_M[[0, 1, 3]], atol=0.03)
    assert res.summary()["unresolved_offsets"] == ["A3"]


def test_site_offsets_are_subtracted_from_the_estimators_ranges() -> None:
    table = UwbTable.from_arrays(t=np.array([0.0, 0.1, 0.2]), anchor=np.array(["A1", "A2", "A9"]),
                                 range_m=np.array([5.0, 6.0, 7.0]))
    anchors = Anchors(("A1", "A2", "A9"), np.eye(3))
    np.testing.assert_allclose(apply_range_offsets(table.anchor, table.range_m, {"A1": 0.2, "A2": -0.1}),
                               [4.8, 6.1, 7.0])
    meas = measurements_for_tags(table, anchors, source=RangeSource(range_offsets_m={"A1": 0.2}))[0].meas
    np.testing.assert_allclose(meas.range_m, [4.8, 6.0, 7.0])


SIX = np.array([[0, 0, 2.5], [12, 0, 0.8], [12, 9, 2.8], [0, 9, 1.0], [6, -2, 3.0], [6, 11, 0.5]], dtype=float)


def _rigid_rms_m(p: np.ndarray, q: np.ndarray) -> float:
    """RMS distance between point sets (A, 3) after the best rotation and translation of p onto q (Kabsch)."""
    pc, qc = p - p.mean(axis=0), q - q.mean(axis=0)
    u, _, vt = np.linalg.svd(pc.T @ qc)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return float(np.sqrt(np.mean(np.sum((pc @ (u @ d @ vt) - qc) ** 2, axis=1))))


def test_refined_anchors_recover_the_layout_from_walks_at_three_heights() -> None:
    ids = tuple(f"A{i}" for i in range(6))
    offsets = np.array([0.25, 0.30, 0.22, 0.28, 0.26, 0.24])
    rng = np.random.default_rng(0)
    perturbed = SIX + rng.normal(0.0, 0.3 / np.sqrt(3), SIX.shape)  # 0.3 m RMS per anchor
    assert _rigid_rms_m(perturbed, SIX) > 0.2
    walks = []
    for k, (shape, h) in enumerate((("lemniscate", 1.2), ("rectangle", 0.6), ("circle", 1.8))):
        w = synthetic_walk(shape=shape, duration_s=40.0, anchors=Anchors(ids, SIX), noise_sigma_m=0.03,
                           seed=10 + k, height_m=h)
        m = w.meas
        meas = RangeMeasurements(m.t_s, m.anchor_idx, m.range_m + offsets[m.anchor_idx], np.full(len(m), 0.03),
                                 m.p_los)
        walks.append(Walk(meas, SmootherConfig(height_m=h, covariance=False)))
    prior = SelfCalPrior(offset_sigma_m=np.full(6, 0.5), anchor_sigma_m=np.full(6, 0.5), refine_anchors=True)
    res = self_calibrate(walks, Anchors(ids, perturbed), prior)
    assert _rigid_rms_m(res.p_anchors_site, SIX) <= 0.05
    # The offsets trade against the anchors' radial positions: 3.1 cm worst here (issue 15 asks 3 cm on hall-8).
    np.testing.assert_allclose(res.total_offset_m, offsets, atol=0.035)
    assert res.unresolved_anchors == ()
    moved = res.summary()["anchors_moved_m"]
    assert all(v > 0.0 for v in moved.values())


def test_an_offset_the_walk_cannot_tell_from_its_prior_is_held_there() -> None:
    """A2 has no offset left: its estimate lies within its sigma of 0, so it is held at 0 and named; the others,
    decimetres off 0, stay free. Without the gate A2 would take its noise."""
    meas = _walk_with_offsets(4)
    meas = RangeMeasurements(meas.t_s, meas.anchor_idx, meas.range_m - np.where(meas.anchor_idx == 1, OFFSETS_M[1], 0.0),
                             meas.sigma_m, meas.p_los)
    cfg = SmootherConfig(height_m=1.2, covariance=False)
    loose = self_calibrate([Walk(meas, cfg)], FOUR, _prior(),
                           config=SelfCalConfig(offset_spread_m=None, min_significance=0.0))
    assert loose.unresolved_offsets == () and loose.offset_m[1] != 0.0
    assert abs(loose.offset_m[1]) < loose.offset_sigma_m[1]  # what the gate tests (with the correlation widening)
    res = self_calibrate([Walk(meas, cfg)], FOUR, _prior(), config=SelfCalConfig(offset_spread_m=None))
    assert res.unresolved_offsets == ("A2",)
    assert res.offset_m[1] == 0.0 and res.offset_sigma_m[1] == DEFAULT_OFFSET_SIGMA_M
    np.testing.assert_allclose(res.total_offset_m[[0, 2, 3]], OFFSETS_M[[0, 2, 3]], atol=0.02)
    with pytest.raises(InputError, match="min_significance"):
        SelfCalConfig(min_significance=-1.0)


def test_a_walk_that_resolves_no_offset_gets_the_uncalibrated_track() -> None:
    """Every range called NLoS: nothing informs the offsets, so ``--self-calibrate`` changes nothing; with LoS
    ranges the track comes from the same smoother on the ranges less the offsets found."""
    from fusion.estimator import EstimatorOptions
    from fusion.estimators import localize
    from fusion.types import Height

    meas = _walk_with_offsets(5, duration_s=20.0)
    nlos = RangeMeasurements(meas.t_s, meas.anchor_idx, meas.range_m, meas.sigma_m, np.full(len(meas), 0.2))
    opts = EstimatorOptions(height=Height(1.2), smoother=SmootherConfig(covariance=False))
    with_sc = EstimatorOptions(height=Height(1.2), smoother=SmootherConfig(covariance=False),
                               self_calibration=_prior())
    plain = localize(nlos, FOUR, method="gtsam", options=opts)
    same = localize(nlos, FOUR, method="gtsam", options=with_sc)
    assert same.info["self_calibration"]["unresolved_offsets"] == list(FOUR.ids)
    np.testing.assert_array_equal(same.p_tag_site, plain.p_tag_site)
    los = localize(meas, FOUR, method="gtsam", options=with_sc)
    offsets = los.info["self_calibration"]["offsets_m"]
    corrected = RangeMeasurements(meas.t_s, meas.anchor_idx,
                                  meas.range_m - np.array([offsets[a] for a in FOUR.ids])[meas.anchor_idx],
                                  meas.sigma_m, meas.p_los)
    np.testing.assert_allclose(los.p_tag_site, localize(corrected, FOUR, method="gtsam", options=opts).p_tag_site,
                               atol=1e-5)  # the start fix is from the uncorrected ranges there
