"""RLS (paper eqs. 3-5) and the range conditioning in front of it."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InputError
from fusion.conditioning import REJECT_HIGH, REJECT_LOW, REJECT_RATE, ConditioningConfig, RangeConditioner, condition
from fusion.multilateration import multilaterate
from fusion.rls import REJECT_GATE, Rls, RlsConfig
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors, RangeMeasurements

ANCHORS = Anchors(("A1", "A2", "A3", "A4"),
                  np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [6.0, 10.0, 2.8], [0.5, 9.0, 0.4]]))


def _errors(est, walk):
    truth = np.column_stack([np.interp(est.t_s, walk.t_truth_s, walk.p_truth_site[:, k]) for k in range(3)])
    return np.linalg.norm(est.p_site - truth, axis=1)


def _static(p, *, n_rounds=30, noise=0.0, seed=0, anchors=ANCHORS):
    rng = np.random.default_rng(seed)
    a = len(anchors)
    t = np.repeat(np.arange(n_rounds) * 0.1, a) + np.tile(np.arange(a) * 0.002, n_rounds)
    idx = np.tile(np.arange(a), n_rounds)
    r = np.linalg.norm(anchors.p_site[idx] - p, axis=1) + rng.normal(0, 1, len(t)) * noise
    return RangeMeasurements.create(t_s=t, anchor_idx=idx, range_m=r, sigma_m=max(noise, 0.01))


def test_update_follows_eqs_3_to_5():
    rls = Rls(ANCHORS, config=RlsConfig(height_m=1.0, process_psd_m2_s=0.0, gate_sigma=None))
    fix = multilaterate(ANCHORS.p_site, np.array([6.0, 7.0, 8.0, 9.0]), height_m=1.0)
    s0 = rls.initial_state(0.0, fix)
    x0, cov0 = s0.x.copy(), s0.cov.copy()
    z, sigma = 5.0, 0.2
    s1, step = rls.update(s0, 0.0, 1, z, sigma)
    model = rls.models[1]
    h = model.jacobian(x0)
    k_gain = cov0 @ h.T / (h @ cov0 @ h.T + sigma**2)
    np.testing.assert_allclose(s1.x, x0 + (k_gain * (z - model.evaluate(x0))).ravel(), rtol=1e-12)  # eq. 3
    np.testing.assert_allclose(s1.cov, (np.eye(2) - k_gain @ h) @ cov0, atol=1e-12)  # eq. 5
    assert step.accepted and step.innovation_m == pytest.approx(z - model.evaluate(x0))
    # The state passed in is untouched: update returns a new one.
    np.testing.assert_array_equal(s0.x, x0)
    np.testing.assert_array_equal(s0.cov, cov0)


def test_process_noise_grows_covariance_with_time():
    rls = Rls(ANCHORS, config=RlsConfig(height_m=1.0, process_psd_m2_s=2.0))
    fix = multilaterate(ANCHORS.p_site, np.array([6.0, 7.0, 8.0, 9.0]), height_m=1.0)
    s0 = rls.initial_state(0.0, fix)
    s1 = rls.predict(s0, 0.5)
    np.testing.assert_allclose(s1.cov - s0.cov, np.eye(2) * 1.0)
    assert s1.t_s == 0.5


@pytest.mark.parametrize("height", [1.2, None])
def test_noiseless_static_tag_converges_to_truth(height):
    p = np.array([4.0, 6.0, 1.2])
    res = Rls(ANCHORS, config=RlsConfig(height_m=height)).run(_static(p))
    np.testing.assert_allclose(res.estimate.p_site[-1], p, atol=1e-4)
    assert res.accepted.all()


def test_noiseless_walk_has_near_zero_error():
    walk = synthetic_walk(shape="rectangle", duration_s=30.0, anchors=ANCHORS, noise_sigma_m=0.0)
    res = Rls(ANCHORS, config=RlsConfig(height_m=1.2)).run(walk.meas)
    e = _errors(res.estimate, walk)
    assert np.sqrt(np.mean(e**2)) < 0.01
    assert res.estimate.cov_site is not None and res.estimate.cov_site.shape == (len(res.estimate), 3, 3)


def test_noisy_walk_error_and_covariance_are_consistent():
    walk = synthetic_walk(shape="lemniscate", duration_s=60.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=3)
    res = Rls(ANCHORS, config=RlsConfig(height_m=1.2)).run(walk.meas)
    e = _errors(res.estimate, walk)
    rmse = np.sqrt(np.mean(e**2))
    assert 0.02 < rmse < 0.2
    # The covariance is of the right size: mean squared error within a factor 3 of its trace.
    tr = np.mean(np.trace(res.estimate.cov_site, axis1=1, axis2=2))
    assert tr / 3 < rmse**2 < tr * 3


def test_innovation_gate_rejects_an_outlier_and_recovers():
    p = np.array([4.0, 6.0, 1.2])
    meas = _static(p, n_rounds=20)
    r = meas.range_m.copy()
    r[41] += 5.0  # one gross outlier
    bad = RangeMeasurements(meas.t_s, meas.anchor_idx, r, meas.sigma_m, meas.p_los)
    res = Rls(ANCHORS, config=RlsConfig(height_m=1.2)).run(bad)
    assert res.rejected == {REJECT_GATE: 1} and not res.accepted[41]
    np.testing.assert_allclose(res.estimate.p_site[-1], p, atol=1e-3)
    off = Rls(ANCHORS, config=RlsConfig(height_m=1.2, gate_sigma=None)).run(bad)
    assert off.accepted.all()
    # The tag really is elsewhere (e.g. after a dropout): after max_gate_rejects rejections in a row the filter
    # widens itself, takes the ranges and converges there.
    p2 = np.array([8.0, 3.0, 1.2])
    jump = _static(p2, n_rounds=20)
    both = RangeMeasurements(np.concatenate([meas.t_s[:40], jump.t_s[40:]]),
                             np.concatenate([meas.anchor_idx[:40], jump.anchor_idx[40:]]),
                             np.concatenate([meas.range_m[:40], jump.range_m[40:]]),
                             meas.sigma_m, meas.p_los)
    res2 = Rls(ANCHORS, config=RlsConfig(height_m=1.2, max_gate_rejects=3, process_psd_m2_s=0.01)).run(both)
    np.testing.assert_allclose(res2.estimate.p_site[-1], p2, atol=1e-2)
    assert res2.accepted[-12:].all()


def test_gate_counts_rejections_per_anchor():
    """Two anchors' ranges hold the filter at the old spot while the third anchor's say where the tag went: the
    third is taken after max_gate_rejects of its own ranges in a row, though the others pass in between."""
    p = np.array([4.0, 6.0, 1.2])
    meas = _static(p, n_rounds=40)
    moved = _static(np.array([6.5, 6.0, 1.2]), n_rounds=40)
    a0 = meas.anchor_idx == 0
    late = np.arange(len(meas)) >= 30
    r = np.where(a0 & late, moved.range_m, meas.range_m)
    res = Rls(ANCHORS, config=RlsConfig(height_m=1.2, max_gate_rejects=4, process_psd_m2_s=0.01)).run(
        RangeMeasurements(meas.t_s, meas.anchor_idx, r, meas.sigma_m, meas.p_los))
    taken = res.accepted[a0 & late]
    assert not taken[:3].any() and taken.sum() >= len(taken) // 4


def test_conditioner_moving_average_and_gap():
    cond = RangeConditioner(1, config=ConditioningConfig(smoothing_window=3, smoothing_max_gap_s=1.0))
    s = cond.initial_state()
    out = []
    for t, r in [(0.0, 1.0), (0.1, 2.0), (0.2, 3.0), (0.3, 4.0), (5.0, 10.0)]:
        s, res = cond.step(s, t, 0, r)
        out.append(res.range_m)
    assert out == [1.0, 1.5, 2.0, 3.0, 10.0]  # a gap restarts the average


def test_conditioner_rejections_and_lockout_recovery():
    cfg = ConditioningConfig(min_range_m=0.05, max_range_m=50.0, max_rate_mps=3.0, rate_margin_m=0.2,
                             max_consecutive_rejects=3)
    cond = RangeConditioner(2, config=cfg)
    s = cond.initial_state()
    s, r = cond.step(s, 0.0, 0, 0.0)
    assert r.rejected == REJECT_LOW
    s, r = cond.step(s, 0.0, 0, 80.0)
    assert r.rejected == REJECT_HIGH
    s, r = cond.step(s, 0.0, 0, 5.0)
    assert r.range_m == 5.0
    s, r = cond.step(s, 0.1, 0, 5.4)  # 0.4 m in 0.1 s: within 3 m/s x 0.1 s + 0.2 m
    assert r.range_m == 5.4
    s, r = cond.step(s, 0.2, 1, 9.0)  # another anchor keeps its own history
    assert r.range_m == 9.0
    seen = []
    for k in range(3):  # the range really jumped: rejected twice, then accepted
        s, r = cond.step(s, 0.3 + 0.1 * k, 0, 8.0)
        seen.append(r.rejected)
    assert seen == [REJECT_RATE, REJECT_RATE, None]
    with pytest.raises(InputError):
        ConditioningConfig(smoothing_window=0)


def test_conditioning_on_and_off_measured_on_spiky_walk():
    walk = synthetic_walk(shape="rectangle", duration_s=60.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=5)
    rng = np.random.default_rng(1)
    r = walk.meas.range_m.copy()
    spikes = rng.random(len(r)) < 0.03
    r[spikes] += rng.uniform(3.0, 8.0, spikes.sum())
    meas = RangeMeasurements(walk.meas.t_s, walk.meas.anchor_idx, r, walk.meas.sigma_m, walk.meas.p_los)
    base = RlsConfig(height_m=1.2, gate_sigma=None)
    off = Rls(ANCHORS, config=base).run(meas)
    rej = Rls(ANCHORS, config=RlsConfig(height_m=1.2, gate_sigma=None, conditioning=ConditioningConfig(
        max_rate_mps=3.0))).run(meas)
    both = Rls(ANCHORS, config=RlsConfig(height_m=1.2, gate_sigma=None, conditioning=ConditioningConfig(
        max_rate_mps=3.0, smoothing_window=3))).run(meas)
    e_off, e_rej, e_both = (np.sqrt(np.mean(_errors(x.estimate, walk) ** 2)) for x in (off, rej, both))
    assert e_rej < 0.5 * e_off
    assert e_both < e_off
    assert rej.rejected[REJECT_RATE] >= 0.8 * spikes.sum()
    kept, report = condition(meas, n_anchors=len(ANCHORS), config=ConditioningConfig(max_rate_mps=3.0))
    assert len(kept) == int(report.kept.sum()) == len(meas) - report.rejected[REJECT_RATE]


def test_rls_rejects_bad_input():
    with pytest.raises(InputError):
        RlsConfig(process_psd_m2_s=-1.0)
    with pytest.raises(InputError):
        Rls(ANCHORS).run(RangeMeasurements.create(t_s=[], anchor_idx=[], range_m=[], sigma_m=0.1))
