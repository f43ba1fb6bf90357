"""GTSAM smoother: its factors against the measurement model, a small problem pinned against an independent solver,
noiseless and noisy walks, robust kernels, fixed-lag against batch, marginal covariances."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, V, X
from scipy.optimize import least_squares

from calib.errors import InputError
from fusion.multilateration import multilaterate
from fusion.range_model import AnchorRange
from fusion.rls import Rls, RlsConfig
from fusion.smoother import (
    FactorBuilder,
    FixedLagSmoother,
    SmootherConfig,
    _chain_ordering,
    _optimize,
    smooth_batch,
    smooth_fixed_lag,
)
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors, HeightProfile, RangeMeasurements, group_epochs

ANCHORS = Anchors(("A1", "A2", "A3", "A4"),
                  np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [6.0, 10.0, 2.8], [0.5, 9.0, 0.4]]))
THREE = Anchors(ANCHORS.ids[:3], ANCHORS.p_site[:3])


def _rmse(est, walk):
    truth = np.column_stack([np.interp(est.t_s, walk.t_truth_s, walk.p_truth_site[:, k]) for k in range(3)])
    return float(np.sqrt(np.mean(np.sum((est.p_site - truth) ** 2, axis=1))))


def test_range_factor_matches_the_measurement_model():
    """The graph's range factor (RangeFactor3 to a pinned anchor) has the RLS model's error and Jacobian."""
    fb = FactorBuilder(ANCHORS, SmootherConfig(robust="none"))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    fb.add_anchors(graph, values)
    x = np.array([3.3, -2.1, 1.4])
    values.insert(X(0), gtsam.Point3(*x))
    sigma, z = 0.25, 9.0
    g = gtsam.NonlinearFactorGraph()
    fb.add_epoch(g, 0, np.array([2]), np.array([z]), np.array([sigma]), t_s=0.0)
    factor = g.at(0)
    model = AnchorRange(ANCHORS.p_site[2])
    np.testing.assert_allclose(factor.unwhitenedError(values), [model.evaluate(x) - z], rtol=1e-12)
    lin = factor.linearize(values)
    jac, b = lin.jacobian()
    keys = list(lin.keys())
    cols = keys.index(X(0)) * 3
    np.testing.assert_allclose(jac[:, cols:cols + 3], model.jacobian(x) / sigma, rtol=1e-9)
    np.testing.assert_allclose(b, [-(model.evaluate(x) - z) / sigma], rtol=1e-9)


def test_height_prior_holds_only_z():
    fb = FactorBuilder(ANCHORS, SmootherConfig(height_m=1.1, height_sigma_m=0.01))
    g = gtsam.NonlinearFactorGraph()
    fb.add_epoch(g, 0, np.zeros(0, np.int64), np.zeros(0), np.zeros(0), t_s=0.0)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Point3(5.0, -7.0, 1.3))
    jac, b = g.at(0).linearize(values).jacobian()
    np.testing.assert_allclose(jac, np.diag([0.0, 0.0, 100.0]), atol=1e-12)
    np.testing.assert_allclose(b, [0.0, 0.0, -20.0], atol=1e-9)


def _small_problem():
    rng = np.random.default_rng(7)
    p = np.array([[3.0, 4.0, 1.0], [3.4, 4.1, 1.1], [3.9, 4.3, 1.0], [4.5, 4.2, 0.9]])
    t = np.repeat(np.arange(4) * 0.5, 4)
    idx = np.tile(np.arange(4), 4)
    r = np.linalg.norm(p[np.repeat(np.arange(4), 4)] - ANCHORS.p_site[idx], axis=1)
    r = r + rng.normal(0, 0.05, len(r))
    sig = np.tile([0.05, 0.1, 0.05, 0.2], 4)
    return RangeMeasurements.create(t_s=t, anchor_idx=idx, range_m=r, sigma_m=sig), p


def test_small_problem_pinned_against_scipy():
    """Batch LM (random walk, no kernel) equals an independent least-squares solve of the same cost, and its
    marginal covariances equal the inverse Gauss-Newton Hessian of that cost."""
    meas, p_true = _small_problem()
    cfg = SmootherConfig(motion="random_walk", robust="none", walk_speed_mps=1.0, epoch_s=0.1,
                         first_sigma_m=10.0, relative_error_tol=1e-12)
    fix = multilaterate(ANCHORS.p_site, meas.range_m[:4], sigma_m=meas.sigma_m[:4])
    res = smooth_batch(meas, ANCHORS, config=cfg, fix=fix, initial_p_site=np.tile(fix.p_site, (4, 1)))
    assert len(res.estimate) == 4

    def residuals(v):
        x = v.reshape(4, 3)
        out = [(x[0] - fix.p_site) / 10.0]
        for k in range(1, 4):
            out.append((x[k] - x[k - 1]) / (1.0 * 0.5))
        pred = np.linalg.norm(x[np.repeat(np.arange(4), 4)] - ANCHORS.p_site[meas.anchor_idx], axis=1)
        out.append((pred - meas.range_m) / meas.sigma_m)
        return np.concatenate(out)

    sol = least_squares(residuals, np.tile(fix.p_site, 4), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    # The anchors are variables held by a 0.1 mm prior, not constants: they give a little (micrometres).
    np.testing.assert_allclose(res.estimate.p_site, sol.x.reshape(4, 3), atol=1e-5)
    hess_inv = np.linalg.inv(sol.jac.T @ sol.jac)
    for k in range(4):
        np.testing.assert_allclose(res.estimate.cov_site[k], hess_inv[3 * k:3 * k + 3, 3 * k:3 * k + 3],
                                   rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(res.estimate.p_site, p_true, atol=0.25)
    assert res.error_final < res.error_initial


@pytest.mark.parametrize("motion", ["random_walk", "constant_velocity"])
@pytest.mark.parametrize("height", [1.2, None])
def test_noiseless_walk_gives_near_zero_error(motion, height):
    walk = synthetic_walk(shape="lemniscate", duration_s=20.0, anchors=ANCHORS, noise_sigma_m=0.0, stagger_s=0.0)
    cfg = SmootherConfig(height_m=height, motion=motion, robust="none", covariance=False)
    res = smooth_batch(walk.meas, ANCHORS, config=cfg)
    assert _rmse(res.estimate, walk) < 2e-3
    if height is not None:
        np.testing.assert_allclose(res.estimate.p_site[:, 2], height, atol=1e-6)
    if motion == "constant_velocity":
        assert res.velocity_site is not None and res.velocity_site.shape == (len(res.estimate), 3)
        v_true = np.gradient(walk.p_truth_site, walk.t_truth_s, axis=0)
        v_at = np.column_stack([np.interp(res.estimate.t_s, walk.t_truth_s, v_true[:, k]) for k in range(3)])
        np.testing.assert_allclose(res.velocity_site[5:-5], v_at[5:-5], atol=0.05)


def test_known_height_that_changes_with_time():
    """Coplanar anchors (z unobservable near their plane): a height profile makes it 2-D, for RLS and smoother."""
    flat = Anchors(("A", "B", "C", "D"), np.array([[0.7, 0.8, 0.57], [-0.7, 0.8, 0.55], [-0.7, -0.7, 0.57],
                                                   [0.8, -0.7, 0.58]]))
    t = (np.arange(300)[:, None] * 0.1 + np.arange(4)[None, :] * 0.002).reshape(-1)
    idx = np.tile(np.arange(4), 300)
    z = 1.2 + 0.5 * np.sin(0.2 * t)
    p = np.column_stack([1.5 * np.cos(0.1 * t), 1.5 * np.sin(0.1 * t), z])
    r = np.linalg.norm(p - flat.p_site[idx], axis=1)
    meas = RangeMeasurements.create(t_s=t, anchor_idx=idx, range_m=r, sigma_m=0.01)
    prof = HeightProfile(t, z)
    sm = smooth_batch(meas, flat, config=SmootherConfig(height_profile=prof, robust="none"))
    rl = Rls(flat, config=RlsConfig(height_profile=prof)).run(meas)
    for est in (sm.estimate, rl.estimate):
        truth = np.column_stack([np.interp(est.t_s, t, p[:, k]) for k in range(3)])
        np.testing.assert_allclose(est.p_site[:, 2], truth[:, 2], atol=2e-3)
        assert np.sqrt(np.mean(np.sum((est.p_site - truth) ** 2, axis=1))) < 0.01
    with pytest.raises(InputError):
        HeightProfile(np.array([1.0, 0.0]), np.array([1.0, 1.0]))


def test_smoother_beats_rls_on_a_noisy_walk():
    walk = synthetic_walk(shape="rectangle", duration_s=60.0, anchors=THREE, noise_sigma_m=0.1, seed=11)
    rls = Rls(THREE, config=RlsConfig(height_m=1.2)).run(walk.meas)
    sm = smooth_batch(walk.meas, THREE, config=SmootherConfig(height_m=1.2))
    e_rls, e_sm = _rmse(rls.estimate, walk), _rmse(sm.estimate, walk)
    assert e_sm < 0.7 * e_rls


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_robust_kernels_resist_nlos_outliers(kernel):
    walk = synthetic_walk(shape="rectangle", duration_s=40.0, anchors=ANCHORS, noise_sigma_m=0.05,
                          nlos_fraction=0.15, nlos_bias_m=1.5, seed=4)
    plain = smooth_batch(walk.meas, ANCHORS, config=SmootherConfig(height_m=1.2, robust="none", covariance=False))
    robust = smooth_batch(walk.meas, ANCHORS, config=SmootherConfig(height_m=1.2, robust=kernel, covariance=False))
    assert _rmse(robust.estimate, walk) < 0.6 * _rmse(plain.estimate, walk)


def test_class_sigma_beats_one_sigma_when_nlos_is_known():
    """A noise model per measurement: NLoS ranges given a wide sigma hurt less than under one shared sigma."""
    walk = synthetic_walk(shape="lemniscate", duration_s=40.0, anchors=ANCHORS, noise_sigma_m=0.05,
                          nlos_fraction=0.3, nlos_bias_m=0.6, seed=8)
    m = walk.meas
    per_class = RangeMeasurements(m.t_s, m.anchor_idx, m.range_m, np.where(walk.nlos, 0.6, 0.05),
                                  np.where(walk.nlos, 0.0, 1.0))
    shared = RangeMeasurements(m.t_s, m.anchor_idx, m.range_m, np.full(len(m), 0.2), m.p_los)
    cfg = SmootherConfig(height_m=1.2, robust="none", covariance=False)
    e_class = _rmse(smooth_batch(per_class, ANCHORS, config=cfg).estimate, walk)
    e_shared = _rmse(smooth_batch(shared, ANCHORS, config=cfg).estimate, walk)
    assert e_class < 0.7 * e_shared


def test_fixed_lag_equals_batch_when_the_lag_holds_everything():
    walk = synthetic_walk(shape="rectangle", duration_s=8.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=2)
    cfg = SmootherConfig(height_m=1.2, lag_s=1000.0, robust="none")
    batch = smooth_batch(walk.meas, ANCHORS, config=cfg)
    live = smooth_fixed_lag(walk.meas, ANCHORS, config=cfg, fix=batch.fix)
    np.testing.assert_allclose(live.estimate.p_site[-1], batch.estimate.p_site[-1], atol=2e-3)
    np.testing.assert_allclose(live.estimate.cov_site[-1], batch.estimate.cov_site[-1], rtol=0.05, atol=1e-6)
    np.testing.assert_array_equal(live.estimate.t_s, batch.estimate.t_s)


@pytest.mark.parametrize("motion", ["random_walk", "constant_velocity"])
def test_fixed_lag_runs_past_its_window(motion):
    walk = synthetic_walk(shape="lemniscate", duration_s=30.0, anchors=THREE, noise_sigma_m=0.1, seed=6)
    cfg = SmootherConfig(height_m=1.2, lag_s=2.0, motion=motion)
    live = smooth_fixed_lag(walk.meas, THREE, config=cfg)
    rls = Rls(THREE, config=RlsConfig(height_m=1.2)).run(walk.meas)
    assert len(live.estimate) == 300 and np.all(live.update_s > 0)
    assert _rmse(live.estimate, walk) < 1.1 * _rmse(rls.estimate, walk)
    assert np.all(np.linalg.eigvalsh(live.estimate.cov_site[:, :2, :2]) > 0)


def test_marginal_covariances_are_consistent():
    """Normalised estimation error squared averages about 2 (x, y) over a noisy walk."""
    walk = synthetic_walk(shape="rectangle", duration_s=60.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=9)
    res = smooth_batch(walk.meas, ANCHORS, config=SmootherConfig(height_m=1.2, robust="none",
                                                                  motion="random_walk"))
    est = res.estimate
    truth = np.column_stack([np.interp(est.t_s, walk.t_truth_s, walk.p_truth_site[:, k]) for k in range(2)])
    d = est.p_site[:, :2] - truth
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(est.cov_site[:, :2, :2]), d)
    assert 1.0 < np.mean(nees) < 4.0
    assert np.all(est.cov_site[:, 2, :] == 0.0)


def test_config_validation():
    with pytest.raises(InputError):
        SmootherConfig(motion="jerk")  # type: ignore[arg-type]
    with pytest.raises(InputError):
        SmootherConfig(robust="tukey")  # type: ignore[arg-type]
    with pytest.raises(InputError):
        SmootherConfig(lag_s=0.0)
    with pytest.raises(InputError):
        smooth_batch(RangeMeasurements.create(t_s=[], anchor_idx=[], range_m=[], sigma_m=0.1), ANCHORS)
    meas, _ = _small_problem()
    with pytest.raises(InputError, match="initial_p_site"):
        smooth_batch(meas, ANCHORS, initial_p_site=np.zeros((2, 3)))


@pytest.mark.parametrize("motion", ["random_walk", "constant_velocity"])
def test_epochs_with_one_time_stamp_stay_well_posed(motion):
    """Lines read in one go share a receive time: two epochs at one time must not make the motion prior singular."""
    walk = synthetic_walk(shape="rectangle", duration_s=10.0, anchors=ANCHORS, noise_sigma_m=0.05, seed=12)
    m = walk.meas
    t = m.t_s.copy()
    t[40:48] = t[40]  # two rounds stamped alike
    meas = RangeMeasurements(t, m.anchor_idx, m.range_m, m.sigma_m, m.p_los)
    cfg = SmootherConfig(height_m=1.2, motion=motion)
    batch = smooth_batch(meas, ANCHORS, config=cfg)
    live = smooth_fixed_lag(meas, ANCHORS, config=cfg)
    for est in (batch.estimate, live.estimate):
        assert np.all(np.isfinite(est.p_site)) and _rmse(est, walk) < 0.1


@pytest.mark.parametrize("motion", ["random_walk", "constant_velocity"])
@pytest.mark.parametrize("height", ["fixed", "profile", "none"])
def test_bulk_walk_graph_equals_the_per_epoch_factors(motion, height):
    """add_walk (the batch's bulk build) makes the factors add_epoch and add_motion make epoch by epoch: the same
    count and the same error at any values, shared time stamps (a clamped step) included."""
    walk = synthetic_walk(shape="lemniscate", duration_s=6.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=3)
    m = walk.meas
    rng = np.random.default_rng(5)
    sigma = rng.uniform(0.05, 0.3, len(m))
    t = m.t_s.copy()
    t[20:28] = t[20]
    meas = RangeMeasurements(t, m.anchor_idx, m.range_m, sigma, m.p_los)
    prof = HeightProfile(np.array([0.0, 6.0]), np.array([1.0, 1.6]))
    cfg = SmootherConfig(motion=motion, height_m=1.2 if height == "fixed" else None,
                         height_profile=prof if height == "profile" else None)
    fb = FactorBuilder(ANCHORS, cfg)
    ep = group_epochs(meas.t_s, meas.anchor_idx, epoch_s=cfg.epoch_s)
    bulk = gtsam.NonlinearFactorGraph()
    fb.add_walk(bulk, ep, meas)
    each = gtsam.NonlinearFactorGraph()
    for k in range(len(ep)):
        lo, hi = ep.start[k], ep.start[k + 1]
        fb.add_epoch(each, k, meas.anchor_idx[lo:hi], meas.range_m[lo:hi], meas.sigma_m[lo:hi], t_s=float(ep.t_s[k]))
        if k:
            fb.add_motion(each, k - 1, float(ep.t_s[k - 1]), k, float(ep.t_s[k]))
    assert bulk.size() == each.size()
    for _ in range(3):
        values = gtsam.Values()
        for j in range(len(ANCHORS)):
            values.insert(A(j), ANCHORS.p_site[j] + rng.normal(0, 0.01, 3))
        for k in range(len(ep)):
            values.insert(X(k), rng.normal(5.0, 3.0, 3))
            if cfg.motion == "constant_velocity":
                values.insert(V(k), rng.normal(0.0, 1.0, 3))
        np.testing.assert_allclose(bulk.error(values), each.error(values), rtol=1e-9)


@pytest.mark.parametrize("velocity", [False, True])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 64, 1001])
def test_chain_ordering_holds_every_variable_once(n, velocity):
    order = _chain_ordering(n, velocity=velocity, n_anchors=3)
    keys = [order.at(i) for i in range(order.size())]
    expected = {X(k) for k in range(n)} | ({V(k) for k in range(n)} if velocity else set()) | {A(j) for j in range(3)}
    assert len(keys) == len(expected) and set(keys) == expected
    assert keys[-3:] == [A(0), A(1), A(2)]


def _two_anchor_problem(start):
    """A tag ranged from two anchors 10 m apart, z held at 0: from near the anchors' baseline a Gauss-Newton step
    overshoots by metres and raises the error."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for j, p in enumerate(([0.0, 0.0, 0.0], [10.0, 0.0, 0.0])):
        graph.add(gtsam.PriorFactorPoint3(A(j), np.array(p), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
        values.insert(A(j), np.array(p))
        graph.add(gtsam.RangeFactor3(X(0), A(j), float(np.hypot(5.0, 5.0)), gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    graph.add(gtsam.PriorFactorPoint3(X(0), np.zeros(3), gtsam.noiseModel.Diagonal.Precisions(np.array([0, 0, 1e6]))))
    values.insert(X(0), np.asarray(start, dtype=np.float64))
    return graph, values


def test_solver_hands_over_to_levenberg_marquardt_when_a_step_fails():
    ordering = gtsam.Ordering([X(0), A(0), A(1)])
    cfg = SmootherConfig(batch_solver="gauss-newton")
    graph, values = _two_anchor_problem([5.0, 0.1, 0.0])
    gn = gtsam.GaussNewtonOptimizer(graph, values, gtsam.GaussNewtonParams())
    gn.optimize()
    assert gn.error() > graph.error(values)  # the case this test is about: Gauss-Newton alone makes it worse
    result, iterations, err0, err1 = _optimize(graph, values, ordering, cfg)
    np.testing.assert_allclose(result.atPoint3(X(0)), [5.0, 5.0, 0.0], atol=1e-6)
    assert err0 == pytest.approx(graph.error(values)) and err1 < 1e-9 and iterations >= 2
    # A singular system (one range, nothing else on x, y): Gauss-Newton raises, Levenberg-Marquardt's damping copes.
    single = gtsam.NonlinearFactorGraph()
    single.add(graph.at(0))
    single.add(graph.at(1))
    one = gtsam.Values()
    one.insert(A(0), np.zeros(3))
    one.insert(X(0), np.array([1.0, 2.0, 0.5]))
    result, _, _, err1 = _optimize(single, one, gtsam.Ordering([X(0), A(0)]), cfg)
    assert np.linalg.norm(result.atPoint3(X(0))) == pytest.approx(np.hypot(5.0, 5.0), abs=1e-6) and err1 < 1e-9


def test_solver_keeps_gauss_newton_when_it_converges():
    graph, values = _two_anchor_problem([4.0, 3.0, 0.0])
    cfg = SmootherConfig(batch_solver="gauss-newton")
    result, iterations, err0, err1 = _optimize(graph, values, gtsam.Ordering([X(0), A(0), A(1)]), cfg)
    params = gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(SmootherConfig().relative_error_tol)
    gn = gtsam.GaussNewtonOptimizer(graph, values, params)
    np.testing.assert_allclose(result.atPoint3(X(0)), gn.optimize().atPoint3(X(0)), atol=1e-12)
    assert iterations == gn.iterations() and err1 < err0
    # the default is the Levenberg-Marquardt: the same answer here
    assert SmootherConfig().batch_solver == "levenberg-marquardt"
    lm, _, _, _ = _optimize(graph, values, gtsam.Ordering([X(0), A(0), A(1)]), SmootherConfig())
    np.testing.assert_allclose(lm.atPoint3(X(0)), result.atPoint3(X(0)), atol=1e-6)
    with pytest.raises(InputError, match="batch solver"):
        SmootherConfig(batch_solver="newton")  # type: ignore[arg-type]


def test_fixed_lag_velocities_need_no_relinearisation():
    """Relinearising only positions and anchors (velocities enter linear factors only) gives the estimates that
    relinearising every variable at the same threshold gives."""
    walk = synthetic_walk(shape="lemniscate", duration_s=20.0, anchors=THREE, noise_sigma_m=0.1, seed=6)
    cfg = SmootherConfig(height_m=1.2, lag_s=2.0)
    fix = smooth_batch(walk.meas, THREE, config=SmootherConfig(height_m=1.2, covariance=False)).fix
    new = FixedLagSmoother(THREE, config=cfg, fix=fix)
    every = FixedLagSmoother(THREE, config=cfg, fix=fix)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(FixedLagSmoother.RELINEARIZE_POSITION_M)
    params.relinearizeSkip = 1
    every._smoother = gtsam.IncrementalFixedLagSmoother(cfg.lag_s, params)
    m = walk.meas.select(walk.meas.t_s >= fix.t_start_s)
    ep = group_epochs(m.t_s, m.anchor_idx, epoch_s=cfg.epoch_s)
    sizes = []
    for k in range(len(ep)):
        lo, hi = ep.start[k], ep.start[k + 1]
        args = (float(ep.t_s[k]), m.anchor_idx[lo:hi], m.range_m[lo:hi], m.sigma_m[lo:hi])
        a, b = new.update(*args), every.update(*args)
        np.testing.assert_allclose(a.p_site, b.p_site, atol=1e-9)
        np.testing.assert_allclose(a.cov_site, b.cov_site, atol=1e-12)
        assert a.update_cpu_s > 0
        sizes.append(new._smoother.getFactors().size())
    # Marginalised factors' slots are reused: the graph stays the window's size, not the walk's.
    assert len(ep) > 150 and max(sizes[150:]) <= sizes[100] + 10
