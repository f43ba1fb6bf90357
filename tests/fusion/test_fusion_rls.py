"""RLS (paper eqs. 3-5) and the range conditioning in front of it."""

from __future__ import annotations

import dataclasses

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


# --- the scalar RLS against filterpy (issue 19): same estimates to 1e-9, same rejections, same order ---

def _spiky(walk, *, frac=0.05, seed=2, jump_at=None):
    """The walk's ranges with gross spikes, a few too-short ones, and (``jump_at``) one anchor's ranges off for
    good from there, so that the gate, its lost-track widening and every conditioning rule fire."""
    rng = np.random.default_rng(seed)
    r = walk.meas.range_m.copy()
    spikes = rng.random(len(r)) < frac
    r[spikes] += rng.uniform(2.0, 8.0, spikes.sum())
    r[rng.random(len(r)) < 0.01] = 0.0
    if jump_at is not None:
        r[(walk.meas.anchor_idx == 0) & (walk.meas.t_s > jump_at)] += 1.5
    sigma = np.where(rng.random(len(r)) < 0.5, walk.meas.sigma_m, 2 * walk.meas.sigma_m)
    return RangeMeasurements(walk.meas.t_s, walk.meas.anchor_idx, r, sigma, walk.meas.p_los)


_COND_ALL = ConditioningConfig(min_range_m=0.05, max_range_m=14.0, max_rate_mps=3.0, max_consecutive_rejects=4,
                               smoothing_window=3, smoothing_max_gap_s=0.25)
_CONFIGS = [
    RlsConfig(height_m=1.2),
    RlsConfig(height_m=1.2, output_epoch_s=0.0, gate_sigma=2.0, max_gate_rejects=3),
    RlsConfig(height_m=1.2, gate_sigma=3.0, max_gate_rejects=2, conditioning=_COND_ALL, process_psd_m2_s=0.3),
    RlsConfig(gate_sigma=3.0, max_gate_rejects=3, conditioning=_COND_ALL),  # 3-D
    RlsConfig(gate_sigma=None, output_epoch_s=0.5),  # 3-D, gate off
]


def _same_result(fast, ref):
    np.testing.assert_allclose(fast.estimate.p_site, ref.estimate.p_site, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.estimate.cov_site, ref.estimate.cov_site, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.estimate.t_s, ref.estimate.t_s)
    np.testing.assert_array_equal(fast.accepted, ref.accepted)
    assert list(fast.rejected.items()) == list(ref.rejected.items())


@pytest.mark.parametrize("cfg", _CONFIGS, ids=range(len(_CONFIGS)))
def test_run_matches_filterpy_reference(cfg):
    from fusion.rls_filterpy import FilterpyRls

    walk = synthetic_walk(shape="lemniscate", duration_s=40.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=4)
    meas = _spiky(walk, jump_at=25.0)
    fast, ref = Rls(ANCHORS, config=cfg).run(meas), FilterpyRls(ANCHORS, config=cfg).run(meas)
    _same_result(fast, ref)
    assert ref.rejected.get(REJECT_GATE, 0) > 0 or cfg.gate_sigma is None
    if cfg.conditioning is _COND_ALL:
        assert {REJECT_LOW, REJECT_RATE} <= set(ref.rejected)


def test_run_matches_filterpy_with_a_height_profile_and_a_fix_given():
    from fusion.rls_filterpy import FilterpyRls
    from fusion.types import HeightProfile

    walk = synthetic_walk(shape="rectangle", duration_s=20.0, anchors=ANCHORS, noise_sigma_m=0.05, seed=6)
    cfg = RlsConfig(height_profile=HeightProfile(np.array([0.0, 10.0, 20.0]), np.array([1.0, 1.6, 1.1])),
                    gate_sigma=2.5, max_gate_rejects=3)
    meas = _spiky(walk, seed=7)
    fix = multilaterate(ANCHORS.p_site, np.linalg.norm(ANCHORS.p_site - walk.p_truth_site[300], axis=1),
                        height_m=1.0)
    fix = dataclasses.replace(fix, t_start_s=3.0)  # the ranges before 3 s are "before_fix"
    fast = Rls(ANCHORS, config=cfg).run(meas, fix=fix)
    _same_result(fast, FilterpyRls(ANCHORS, config=cfg).run(meas, fix=fix))
    assert fast.rejected["before_fix"] == int(np.searchsorted(meas.t_s, 3.0)) and REJECT_GATE in fast.rejected


def test_filterpy_reference_refuses_a_range_picker():
    """The reference takes the ranges as given: a picker (the class-aware RLS's) has nothing to be checked against."""
    from fusion.rls_filterpy import FilterpyRls

    walk = synthetic_walk(shape="rectangle", duration_s=5.0, anchors=ANCHORS, noise_sigma_m=0.05, seed=6)
    with pytest.raises(ValueError, match="no range picker"):
        FilterpyRls(ANCHORS, config=RlsConfig(height_m=1.2)).run(walk.meas, picker=lambda used: lambda *a: (0.0, 1.0))


@pytest.mark.parametrize("cfg", [_CONFIGS[2], _CONFIGS[3]], ids=["2d", "3d"])
def test_update_matches_filterpy_step_by_step(cfg):
    """The live path: update() one range at a time gives the reference's states and steps, gate counts
    included."""
    from fusion.rls_filterpy import FilterpyRls

    walk = synthetic_walk(shape="rectangle", duration_s=12.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=8)
    meas = _spiky(walk, frac=0.1, jump_at=6.0)
    fast, ref = Rls(ANCHORS, config=cfg), FilterpyRls(ANCHORS, config=cfg)
    fix = multilaterate(ANCHORS.p_site, np.linalg.norm(ANCHORS.p_site - walk.p_truth_site[0], axis=1),
                        height_m=cfg.height_m)
    s_fast = s_ref = fast.initial_state(0.0, fix)
    kinds = set()
    for k in range(len(meas)):
        args = (float(meas.t_s[k]), int(meas.anchor_idx[k]), float(meas.range_m[k]), float(meas.sigma_m[k]))
        s_fast, st_fast = fast.update(s_fast, *args)
        s_ref, st_ref = ref.update(s_ref, *args)
        np.testing.assert_allclose(s_fast.x, s_ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(s_fast.cov, s_ref.cov, rtol=0, atol=1e-9)
        assert s_fast.t_s == s_ref.t_s and s_fast.gate_rejects == s_ref.gate_rejects
        assert (st_fast.accepted, st_fast.rejected) == (st_ref.accepted, st_ref.rejected)
        np.testing.assert_allclose([st_fast.innovation_m, st_fast.innovation_sigma_m],
                                   [st_ref.innovation_m, st_ref.innovation_sigma_m], rtol=1e-9, atol=1e-9)
        assert s_fast.conditioning == s_ref.conditioning
        kinds.add(st_ref.rejected)
    assert {None, REJECT_GATE, REJECT_RATE} <= kinds


@pytest.mark.parametrize("cfg", [_CONFIGS[2], _CONFIGS[3]], ids=["2d", "3d"])
def test_the_tracker_gives_update_s_states_range_for_range(cfg):
    """RlsTracker (the live path's filter kept in floats) against Rls.update: the same state after every range,
    gate counts, conditioning and the 2-D height included."""
    from fusion.rls import RlsTracker

    walk = synthetic_walk(shape="rectangle", duration_s=12.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=8)
    meas = _spiky(walk, frac=0.1, jump_at=6.0)
    rls = Rls(ANCHORS, config=cfg)
    fix = multilaterate(ANCHORS.p_site, np.linalg.norm(ANCHORS.p_site - walk.p_truth_site[0], axis=1),
                        height_m=cfg.height_m)
    state = rls.initial_state(0.0, fix)
    tracker = RlsTracker(rls, state)
    for k in range(len(meas)):
        args = (float(meas.t_s[k]), int(meas.anchor_idx[k]), float(meas.range_m[k]), float(meas.sigma_m[k]))
        state, _ = rls.update(state, *args)
        tracker.update(*args)
        np.testing.assert_array_equal(tracker.position(), rls.position(state))
        np.testing.assert_array_equal(tracker.cov_site(), rls.cov_site(state))
        got = tracker.state()
        assert got.t_s == state.t_s and got.gate_rejects == state.gate_rejects
        assert got.conditioning == state.conditioning
    with pytest.raises(InputError, match="sigma_m"):
        tracker.update(float(meas.t_s[-1]) + 0.01, int(meas.anchor_idx[-1]), float(meas.range_m[-1]), 0.0)


def test_condition_arrays_matches_the_stepwise_conditioner():
    from fusion.conditioning import REASONS, condition_arrays

    rng = np.random.default_rng(3)
    n = 3000
    t = np.cumsum(rng.exponential(0.05, n))
    t = np.sort(np.round(t, 2))  # repeated stamps too
    idx = rng.integers(0, 3, n)
    r = 5.0 + np.cumsum(rng.normal(0, 0.05, n))
    bad = rng.random(n) < 0.08
    r[bad] += rng.uniform(-6.0, 12.0, bad.sum())
    for cfg in (_COND_ALL, ConditioningConfig(), ConditioningConfig(max_range_m=9.0, min_range_m=1.0),
                ConditioningConfig(smoothing_window=4, smoothing_max_gap_s=0.1)):
        cond = RangeConditioner(3, config=cfg)
        state = cond.initial_state()
        want_r, want_code = [], []
        for k in range(n):
            state, res = cond.step(state, float(t[k]), int(idx[k]), float(r[k]))
            want_r.append(r[k] if res.range_m is None else res.range_m)
            want_code.append(REASONS.index(res.rejected))
        got_r, got_code = condition_arrays(t, idx, r, n_anchors=3, config=cfg)
        np.testing.assert_array_equal(got_code, want_code)
        np.testing.assert_array_equal(got_r, want_r)


def _group_epochs_loop(t, idx, epoch_s):
    """group_epochs as it was written before it was vectorised (issue 19): the reference."""
    span = epoch_s * (1.0 - 1e-9)
    of, starts, seen, e, t_first = np.empty(len(t), dtype=np.int64), [], set(), -1, -np.inf
    for k in range(len(t)):
        tk = float(t[k])
        new = k == 0 or (tk - t_first >= span if epoch_s > 0 else tk > t_first)
        if not new and idx is not None and epoch_s > 0 and int(idx[k]) in seen:
            new = True
        if new:
            e, t_first, seen = e + 1, tk, set()
            starts.append(k)
        if idx is not None:
            seen.add(int(idx[k]))
        of[k] = e
    return of, np.asarray(starts + [len(t)])


@pytest.mark.parametrize("epoch_s", [0.0, 0.1, 0.35])
def test_group_epochs_matches_the_loop_it_replaced(epoch_s):
    from fusion.types import group_epochs

    rng = np.random.default_rng(11)
    t = np.sort(np.round(np.cumsum(rng.exponential(0.03, 2000)), 2))
    idx = rng.integers(0, 4, len(t))
    for anchor_idx in (idx, None):
        ep = group_epochs(t, anchor_idx, epoch_s=epoch_s)
        of, start = _group_epochs_loop(t, anchor_idx, epoch_s)
        np.testing.assert_array_equal(ep.of_meas, of)
        np.testing.assert_array_equal(ep.start, start)
        np.testing.assert_allclose(ep.t_s, [t[a:b].mean() for a, b in zip(start[:-1], start[1:])], rtol=1e-12)
    assert len(group_epochs(t[:0], idx[:0], epoch_s=epoch_s)) == 0
