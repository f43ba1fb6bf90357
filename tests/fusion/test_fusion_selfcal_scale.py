"""The self-calibrating smoother's site-wide range scale (fusion/selfcal.py): the range-with-scale factor's
Jacobians against finite differences, a scale recovered with the offsets on a synthetic walk of known height, a
walk without one leaving it held at the prior (and the offsets as without it), and the site's scale applied."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, B, K, X
from selfcal_support import FOUR, OFFSETS_M

from calib.records.measurement import UwbTable
from fusion.localize import RangeSource, measurements_for_tags
from fusion.selfcal import (
    SelfCalConfig,
    SelfCalPrior,
    Walk,
    range_scale_factor,
    range_scale_residual,
    self_calibrate,
)
from fusion.site_offsets import apply_range_offsets
from fusion.smoother import SmootherConfig
from fusion.synthetic import synthetic_walk
from fusion.types import RangeMeasurements

CFG_2D = SmootherConfig(height_m=1.2, covariance=False)


def _numeric_jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    return np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(len(x))])


def test_scale_residual_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        p, a = rng.normal(0, 5, 3), rng.normal(0, 5, 3)
        b, k, r = rng.normal(0, 0.3), rng.normal(0, 0.05), rng.uniform(1, 10)
        _, jx, ja, jk = range_scale_residual(p, a, b, k, r)
        np.testing.assert_allclose(jx, _numeric_jacobian(lambda x: range_scale_residual(x, a, b, k, r)[0], p),
                                   atol=1e-7)
        np.testing.assert_allclose(ja, _numeric_jacobian(lambda x: range_scale_residual(p, x, b, k, r)[0], a),
                                   atol=1e-7)
        num_k = _numeric_jacobian(lambda x: np.array(range_scale_residual(p, a, b, x[0], r)[0]), np.array([k]))
        np.testing.assert_allclose(num_k.reshape(-1), [jk], atol=1e-6)
        num_b = _numeric_jacobian(lambda x: np.array(range_scale_residual(p, a, x[0], k, r)[0]), np.array([b]))
        np.testing.assert_allclose(num_b.reshape(-1), [1.0], atol=1e-7)


@pytest.mark.parametrize("with_offset", [False, True])
def test_scale_factor_linearises_as_its_residual_and_is_a_range_factor_at_scale_one(with_offset: bool) -> None:
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Point3(3.0, 4.0, 1.0))
    values.insert(A(0), gtsam.Point3(0.5, -1.0, 2.0))
    values.insert(K(0), np.zeros(1))
    values.insert(B(0), np.zeros(1))
    factor = range_scale_factor(noise, X(0), A(0), B(0) if with_offset else None, K(0), 5.3)
    builtin = gtsam.RangeFactor3(X(0), A(0), 5.3, noise)
    assert factor.error(values) == pytest.approx(builtin.error(values), rel=1e-12)
    values.update(K(0), np.array([0.04]))
    values.update(B(0), np.array([0.2]))
    e, jx, ja, jk = range_scale_residual(values.atPoint3(X(0)), values.atPoint3(A(0)),
                                         0.2 if with_offset else 0.0, 0.04, 5.3)
    assert factor.error(values) == pytest.approx(0.5 * (e / 0.1) ** 2, rel=1e-12)
    jac = factor.linearize(values).jacobian()[0]
    want = np.concatenate([jx, ja, [jk], [1.0] if with_offset else []]) / 0.1
    np.testing.assert_allclose(jac.reshape(-1), want, atol=1e-9)


def _walk(seed: int, scale: float, *, duration_s: float = 60.0, noise_m: float = 0.03) -> RangeMeasurements:
    """Ranges of one round at one instant: with the anchors answering 2 ms apart (the simulator's default) while
    the tag walks 1 m/s, one position per round misplaces the later ones by 2-6 mm, and the scale, nearly
    degenerate with the offsets' common part, buys that back as k + 0.011 (at 3 mm noise, 6 of its sigmas)."""
    w = synthetic_walk(shape="lemniscate", duration_s=duration_s, anchors=FOUR, noise_sigma_m=noise_m, seed=seed,
                       stagger_s=0.0)
    m = w.meas
    return RangeMeasurements(m.t_s, m.anchor_idx, scale * m.range_m + OFFSETS_M[m.anchor_idx],
                             np.full(len(m), 1.5 * noise_m), m.p_los)


def _prior() -> SelfCalPrior:
    return SelfCalPrior(offset_sigma_m=np.full(4, 0.5), anchor_sigma_m=np.full(4, 0.02))


def test_a_scale_is_recovered_with_the_offsets_where_the_height_is_known() -> None:
    meas = _walk(0, 1.05, noise_m=0.01)
    res = self_calibrate([Walk(meas, CFG_2D)], FOUR, _prior(), config=SelfCalConfig(range_scale=True))
    assert not res.unresolved_scale
    assert 0 < res.scale_sigma < 0.005
    np.testing.assert_allclose(res.total_scale, 1.05, atol=2 * res.scale_sigma)
    np.testing.assert_allclose(res.total_offset_m, OFFSETS_M, atol=0.03)
    summary = res.summary()
    assert summary["range_scale"] == pytest.approx(dict(zip(FOUR.ids, res.total_scale.tolist())))
    assert summary["unresolved_range_scale"] is False
    held = self_calibrate([Walk(meas, CFG_2D)], FOUR, _prior())  # default: the scale is not estimated
    assert np.all(held.total_scale == 1.0) and np.max(np.abs(held.total_offset_m - OFFSETS_M)) > 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_walk_without_a_scale_keeps_it_at_the_prior_and_its_offsets(seed: int) -> None:
    meas = _walk(seed, 1.0)
    res = self_calibrate([Walk(meas, CFG_2D)], FOUR, _prior(), config=SelfCalConfig(range_scale=True))
    base = self_calibrate([Walk(meas, CFG_2D)], FOUR, _prior())
    assert res.unresolved_scale and res.scale_error == 0.0 and res.scale_sigma == pytest.approx(0.1)
    np.testing.assert_allclose(res.total_offset_m, base.total_offset_m, atol=1e-4)  # re-solved from another start


def test_a_site_scale_already_divided_out_is_compounded_into_the_totals() -> None:
    meas = _walk(0, 1.05, noise_m=0.01)
    # The site already says 1.02 and 0.1 m: the graph sees (raw - 0.1) / 1.02 and estimates what remains.
    seen = RangeMeasurements(meas.t_s, meas.anchor_idx, (meas.range_m - 0.1) / 1.02, meas.sigma_m, meas.p_los)
    prior = SelfCalPrior(offset_sigma_m=np.full(4, 0.5), anchor_sigma_m=np.full(4, 0.02),
                         site_offset_m=np.full(4, 0.1), site_scale=np.full(4, 1.02))
    res = self_calibrate([Walk(seen, CFG_2D)], FOUR, prior, config=SelfCalConfig(range_scale=True))
    np.testing.assert_allclose(res.total_scale, 1.05, atol=0.005)
    np.testing.assert_allclose(res.total_offset_m, OFFSETS_M, atol=0.03)


def test_the_site_scale_is_divided_out_after_the_offset_for_every_range_the_estimators_take() -> None:
    anchor = np.array(["A1", "A2", "A1"])
    r = np.array([2.0, 3.0, 4.0])
    np.testing.assert_allclose(apply_range_offsets(anchor, r, {"A1": 0.2}, {"A1": 1.1, "A2": 0.9}),
                               [1.8 / 1.1, 3.0 / 0.9, 3.8 / 1.1])
    table = UwbTable.from_arrays(t=np.array([0.0, 0.1, 0.2]), anchor=anchor, range_m=r)
    (inp,) = measurements_for_tags(table, FOUR, source=RangeSource(range_offsets_m={"A1": 0.2},
                                                                    range_scales={"A1": 1.1, "A2": 0.9}))
    np.testing.assert_allclose(inp.meas.range_m, [1.8 / 1.1, 3.0 / 0.9, 3.8 / 1.1])
