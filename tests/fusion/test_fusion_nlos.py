"""Class-aware ranges (fusion.nlos, fusion.mixture_factor, fusion.smoother_nlos, the -nlos estimators): the
max-mixture factor's Jacobian against finite differences and against RangeFactor3, the link chain's posterior
against brute-force enumeration, and the estimators on a walk whose links are blocked in spells."""

from __future__ import annotations

import itertools
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, X

from calib.errors import InputError
from calib.records.correction import mixture
from fusion.estimator import EstimatorOptions
from fusion.estimators import METHODS, localize
from fusion.mixture_factor import RangeHypotheses, chosen, max_mixture_factor
from fusion.nlos import (
    EmStop,
    Hypotheses,
    LinkFilter,
    LinkRates,
    NlosConfig,
    _forward_backward,
    _forward_backward_counts,
    learn_link_rates,
    link_posterior,
    link_posterior_rates,
    on_sigma_grid,
    switch_probability,
    weighted_ranges,
)
from fusion.smoother import SmootherConfig
from fusion.synthetic import blocked_walk
from fusion.types import Height

TAG = np.array([1.0, 2.0, 1.2])
ANCHOR = np.array([4.0, -1.0, 2.5])


def _values(tag: np.ndarray, anchor: np.ndarray) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), gtsam.Point3(*tag))
    v.insert(A(0), gtsam.Point3(*anchor))
    return v


def _jacobians(factor: gtsam.NonlinearFactor, tag: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """(rows, 6) whitened Jacobian of the linearised factor, tag then anchor columns."""
    a, _ = factor.linearize(_values(tag, anchor)).jacobian()
    return np.asarray(a)


def _numerical(factor: gtsam.NonlinearFactor, tag: np.ndarray, anchor: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for which in range(6):
        d = np.zeros(6)
        d[which] = eps
        plus = factor.whitenedError(_values(tag + d[:3], anchor + d[3:]))
        minus = factor.whitenedError(_values(tag - d[:3], anchor - d[3:]))
        cols.append((np.asarray(plus) - np.asarray(minus)) / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("measured_excess_m", [-0.05, 0.02, 0.6, 2.5])
@pytest.mark.parametrize("p_los", [0.9, 0.4, 0.05])
def test_max_mixture_jacobian_matches_finite_differences(measured_excess_m: float, p_los: float) -> None:
    h = float(np.linalg.norm(TAG - ANCHOR))
    r = h + measured_excess_m
    hyp = RangeHypotheses(p_los, r - 0.02, 0.05, r - 0.5, 0.25)
    f = max_mixture_factor(X(0), A(0), hyp)
    np.testing.assert_allclose(_jacobians(f, TAG, ANCHOR), _numerical(f, TAG, ANCHOR), atol=1e-6)


def test_max_mixture_degenerates_to_the_builtin_range_factor() -> None:
    """All weight on LoS: the same whitened error and Jacobian as RangeFactor3 (and zero second row)."""
    h = float(np.linalg.norm(TAG - ANCHOR))
    for r in (h - 0.3, h + 0.1, h + 1.5):
        hyp = RangeHypotheses(1.0, r, 0.07, r - 0.4, 0.3)
        mm = max_mixture_factor(X(0), A(0), hyp)
        ref = gtsam.RangeFactor3(X(0), A(0), r, gtsam.noiseModel.Isotropic.Sigma(1, 0.07))
        vals = _values(TAG, ANCHOR)
        assert mm.whitenedError(vals)[0] == pytest.approx(ref.whitenedError(vals)[0], abs=1e-12)
        assert mm.whitenedError(vals)[1] == pytest.approx(0.0, abs=1e-12)
        jm, jr = _jacobians(mm, TAG, ANCHOR), _jacobians(ref, TAG, ANCHOR)
        np.testing.assert_allclose(jm[:1], jr, atol=1e-12)
        np.testing.assert_allclose(jm[1], 0.0, atol=1e-12)


def test_max_mixture_picks_nlos_for_a_long_range_and_los_near_the_geometry() -> None:
    h = 5.0
    assert chosen(RangeHypotheses(0.7, h + 0.8, 0.05, h + 0.3, 0.3), h) == 1
    assert chosen(RangeHypotheses(0.3, h + 0.01, 0.05, h - 0.4, 0.3), h) == 0


def _brute_force(q: list[float], switch: list[float]) -> list[float]:
    """p(LoS) per step by summing over every state sequence (1 = LoS), evidence q / (1 - q), start 1/2."""
    n = len(q)
    num, den = [0.0] * n, 0.0
    for states in itertools.product((1, 0), repeat=n):
        w = 0.5
        for k, s in enumerate(states):
            if k:
                w *= switch[k] if s != states[k - 1] else 1.0 - switch[k]
            w *= q[k] if s else 1.0 - q[k]
        den += w
        for k, s in enumerate(states):
            num[k] += w * s
    return [x / den for x in num]


def test_forward_backward_equals_enumeration_and_the_filter_its_forward_pass() -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(0.05, 0.95, 6).tolist()
    sw = [0.0] + rng.uniform(0.01, 0.4, 5).tolist()
    lr = [math.log(x / (1 - x)) for x in q]
    np.testing.assert_allclose(_forward_backward(lr, sw), _brute_force(q, sw), atol=1e-12)
    # forward only: the posterior of the last step given everything equals the filtered one
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.5, 5))])
    sw = switch_probability(np.diff(t, prepend=0.0), 2.0).tolist()
    flt = LinkFilter(1, 2.0)
    last = [flt.step(0, tk, x) for tk, x in zip(t.tolist(), lr)][-1]
    assert last == pytest.approx(_brute_force(q, sw)[-1], abs=1e-12)


def test_asymmetric_forward_backward_counts_equal_enumeration() -> None:
    rng = np.random.default_rng(5)
    n, p0 = 6, 0.3
    q = rng.uniform(0.05, 0.95, n).tolist()
    to_n = [0.0] + rng.uniform(0.02, 0.4, n - 1).tolist()
    to_l = [0.0] + rng.uniform(0.02, 0.4, n - 1).tolist()
    post, n_ln, n_nl, occ = _forward_backward_counts(q, to_n, to_l, p0)
    z = n_ln_ref = n_nl_ref = 0.0
    p_ref, occ_ref = np.zeros(n), np.zeros(n - 1)
    for states in itertools.product((1, 0), repeat=n):  # 1: LoS
        w = (p0 if states[0] else 1.0 - p0) * (q[0] if states[0] else 1.0 - q[0])
        for k in range(1, n):
            a, b = states[k - 1], states[k]
            w *= (1.0 - to_n[k] if b else to_n[k]) if a else (to_l[k] if b else 1.0 - to_l[k])
            w *= q[k] if b else 1.0 - q[k]
        z += w
        p_ref += w * np.array(states)
        occ_ref += w * np.array(states[:-1])
        n_ln_ref += w * sum(a and not b for a, b in zip(states[:-1], states[1:]))
        n_nl_ref += w * sum(b and not a for a, b in zip(states[:-1], states[1:]))
    np.testing.assert_allclose(post, p_ref / z, atol=1e-12)
    np.testing.assert_allclose(occ, occ_ref / z, atol=1e-12)
    assert n_ln == pytest.approx(n_ln_ref / z, abs=1e-12) and n_nl == pytest.approx(n_nl_ref / z, abs=1e-12)
    # equal switch probabilities from an even start: the symmetric chain
    sw = [0.0] + [0.2] * (n - 1)
    lr = [math.log(x / (1 - x)) for x in q]
    np.testing.assert_allclose(_forward_backward_counts(q, sw, sw, 0.5)[0], _forward_backward(lr, sw), atol=1e-12)


def _two_state_chain(rates: LinkRates, dt_s: float, n: int, seed: int) -> np.ndarray:
    """(n,) bool LoS states of the continuous-time chain sampled every dt_s."""
    rng = np.random.default_rng(seed)
    to_n, to_l = rates.switches(np.full(n, dt_s))
    los = np.empty(n, dtype=bool)
    los[0] = True
    u = rng.random(n)
    for k in range(1, n):
        los[k] = (u[k] >= to_n[k]) if los[k - 1] else (u[k] < to_l[k])
    return los


def test_baum_welch_learns_a_links_switching_rates() -> None:
    truth = LinkRates(0.3, 1.5)  # LoS spells of 3.3 s, NLoS blockages of 0.7 s (a person crossing)
    dt, n = 0.1, 6000
    los = _two_state_chain(truth, dt, n, seed=1)
    t = np.arange(n) * dt
    # the sampled chain's own rates: switches out of a class over the time spent in it
    seen = LinkRates(np.sum(los[:-1] & ~los[1:]) / (dt * np.sum(los[:-1])),
                     np.sum(~los[:-1] & los[1:]) / (dt * np.sum(~los[:-1])))
    # clear evidence per range (a Gaussian log-likelihood ratio, mean +-8, sd 4): the rates are the chain's, less
    # the prior's pull (one spell of 5 s per class)
    noise = np.random.default_rng(2).normal(0.0, 1.0, n)
    _, learned = learn_link_rates(np.where(los, 8.0, -8.0) + 4.0 * noise, t, dwell_s=5.0, iterations=8)
    assert learned.los_to_nlos == pytest.approx(seen.los_to_nlos, rel=0.1)
    assert learned.nlos_to_los == pytest.approx(seen.nlos_to_los, rel=0.1)
    assert learned.p_los == pytest.approx(los.mean(), abs=0.02)
    # weak evidence (mean +-1, variance 2): the learned chain classifies at least as well as the fixed 5-s dwell
    lr = np.where(los, 1.0, -1.0) + math.sqrt(2.0) * noise
    post, weak = learn_link_rates(lr, t, dwell_s=5.0, iterations=8)
    assert weak.nlos_to_los > 3 * weak.los_to_nlos  # blockages are short
    fixed = _forward_backward(lr.tolist(), np.asarray(switch_probability(np.diff(t, prepend=0.0), 5.0)).tolist())
    acc = lambda g: float(np.mean((np.asarray(g) >= 0.5) == los))  # noqa: E731
    assert acc(post) >= acc(fixed) and acc(post) > acc(1.0 / (1.0 + np.exp(-lr))) + 0.1
    # a few ranges say little about the rates: they stay near the prior dwell
    _, short = learn_link_rates(lr[:20], t[:20], dwell_s=5.0, iterations=8)
    assert 0.5 / 5.0 < short.los_to_nlos < 2.0 / 5.0 and 0.5 / 5.0 < short.nlos_to_los < 2.0 / 5.0


def test_link_posterior_learns_rates_per_link_unless_told_not_to(blocked) -> None:
    _, meas, _ = blocked
    cfg = NlosConfig(learn_rates=True)
    hyp = Hypotheses.of(meas, cfg)
    g, rates = link_posterior_rates(meas, hyp, None, cfg)
    assert sorted(rates) == sorted(np.unique(meas.anchor_idx).tolist())
    assert len({r.los_to_nlos for r in rates.values()}) == len(rates)
    off = NlosConfig(learn_rates=False)
    g_off, rates_off = link_posterior_rates(meas, hyp, None, off)
    assert all(r == LinkRates.symmetric(off.dwell_s) for r in rates_off.values())
    np.testing.assert_array_equal(g_off, link_posterior(meas, hyp, None, off))
    assert not np.allclose(g, g_off)


def test_weighted_ranges_are_the_class_ranges_where_the_posterior_is_decided() -> None:
    hyp = Hypotheses(np.array([0.5, 0.5]), np.array([5.0, 5.0]), np.array([0.05, 0.05]), np.array([4.6, 4.6]),
                     np.array([0.3, 0.3]))
    r, s = weighted_ranges(hyp, np.array([1.0, 0.0]), None)
    np.testing.assert_allclose(r, [5.0, 4.6])
    np.testing.assert_allclose(s, [0.05, 0.3])
    # the heavy side: an NLoS range far longer than the geometry weighs less (wider sigma)
    _, s_far = weighted_ranges(hyp, np.array([0.0, 0.0]), np.array([4.6, 3.0]))
    assert s_far[1] > 3 * s_far[0]


def test_config_errors_are_named() -> None:
    with pytest.raises(InputError, match="dwell_s"):
        NlosConfig(dwell_s=0.0)
    with pytest.raises(InputError, match="rate_iterations"):
        NlosConfig(rate_iterations=0)
    with pytest.raises(InputError, match="max_iterations"):
        NlosConfig(em=EmStop(max_iterations=0))


def _rmse_2d(track, walk) -> float:
    truth = np.column_stack([np.interp(track.t_s, walk.t_truth_s, walk.p_truth_site[:, k]) for k in range(2)])
    return float(np.sqrt(np.mean(np.sum((track.p_tag_site[:, :2] - truth) ** 2, axis=1))))


@pytest.fixture(scope="module")
def blocked():
    w = blocked_walk()
    return w, w.meas, w.nlos


def test_link_posterior_beats_the_cascade_from_time_context_alone(blocked) -> None:
    _, meas, nl = blocked
    cfg = NlosConfig()
    g = link_posterior(meas, Hypotheses.of(meas, cfg), None, cfg)
    assert np.mean((g < 0.5) == nl) > np.mean((meas.p_los < 0.5) == nl) + 0.05


@pytest.mark.parametrize(("plain", "aware"), [("gtsam", "gtsam-nlos"), ("gtsam-fixed-lag", "gtsam-fixed-lag-nlos"),
                                              ("rls", "rls-nlos")])
def test_class_aware_estimators_beat_their_plain_forms_and_report_the_posterior(blocked, plain, aware) -> None:
    walk, meas, nl = blocked
    opt = EstimatorOptions(height=Height(1.2))
    base = localize(meas, walk.anchors, method=plain, options=opt)
    track = localize(meas, walk.anchors, method=aware, options=opt)
    assert aware in METHODS and base.p_los_posterior is None
    assert _rmse_2d(track, walk) < 0.97 * _rmse_2d(base, walk)
    g = track.p_los_posterior
    assert g is not None and g.shape == (len(meas),)
    ok = np.isfinite(g)
    assert ok.mean() > 0.95
    assert np.mean((g[ok] < 0.5) == nl[ok]) > np.mean((meas.p_los[ok] < 0.5) == nl[ok]) + 0.05


def test_batch_em_settles_and_stops_at_its_cap(blocked) -> None:
    walk, meas, _ = blocked
    track = localize(meas, walk.anchors, method="gtsam-nlos", options=EstimatorOptions(height=Height(1.2)))
    info = track.info
    assert info["nlos_converged"] and info["nlos_iterations"] <= EmStop().max_iterations
    assert info["nlos_changes"][-1] <= EmStop().settled_share
    capped = localize(meas, walk.anchors, method="gtsam-nlos",
                      options=EstimatorOptions(height=Height(1.2), nlos=NlosConfig(em=EmStop(max_iterations=1))))
    assert capped.info["nlos_iterations"] == 1 and len(capped.info["nlos_changes"]) == 1
    assert not capped.info["nlos_converged"]


def test_em_sigmas_on_the_grid_share_noise_models_and_keep_the_track(blocked, monkeypatch) -> None:
    import fusion.smoother_nlos as sn

    walk, meas, _ = blocked
    cfg = SmootherConfig(height_m=1.2, covariance=False)
    seen: list[int] = []
    solve = sn.smooth_batch

    def counting(m, *a, **k):  # type: ignore[no-untyped-def]
        seen.append(len(np.unique(m.sigma_m)))
        return solve(m, *a, **k)

    monkeypatch.setattr(sn, "smooth_batch", counting)
    exact = sn.smooth_nlos(meas, walk.anchors, config=cfg, nlos=NlosConfig(sigma_grid=0.0))
    n_exact, seen[:] = seen[:], []
    gridded = sn.smooth_nlos(meas, walk.anchors, config=cfg, nlos=NlosConfig())
    assert min(n_exact) > 0.5 * len(meas) and max(seen) < 0.2 * min(n_exact)
    assert exact.iterations == gridded.iterations
    dp = np.abs(exact.result.estimate.p_site - gridded.result.estimate.p_site).max()
    assert dp < 1e-3
    np.testing.assert_allclose(gridded.p_los_posterior, exact.p_los_posterior, atol=0.02)
    s = np.array([0.05, 0.0501, 0.3, 2.25])
    assert np.all(np.abs(on_sigma_grid(s, 2e-3) / s - 1) <= 1e-3) and on_sigma_grid(s, 0.0) is s
    with pytest.raises(InputError):
        NlosConfig(sigma_grid=-1e-3)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory):
    from calib.sim.run import simulate
    from models.artifact import save_model
    from models.synthetic import random_cascade

    d = tmp_path_factory.mktemp("nlos-cli")
    simulate("lab-nlos", d / "run", seed=3, minutes=0.5)
    save_model(random_cascade(seed=2), d / "model.json")
    return d


def test_localize_writes_the_posterior_side_file(sim_run, capsys) -> None:
    import csv
    import json

    from app.cli import main

    run, out = sim_run / "run", sim_run / "out"
    argv = ["localize", str(run), "--site", str(run / "site.toml"), "--model", str(sim_run / "model.json"),
            "--method", "gtsam-nlos", "--out", str(out / "traj.csv"), "--posterior", str(out / "post.csv"), "--json"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    tag = next(iter(summary["tags"].values()))
    assert summary["posterior"] == str(out / "post.csv") and tag["nlos_iterations"] >= 1
    with open(out / "post.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["row", "t", "tag", "anchor", "p_los", "p_los_posterior"]
    assert len(rows) == tag["n_ranges"]
    post = np.array([float(r["p_los_posterior"]) for r in rows if r["p_los_posterior"]])
    assert len(post) > 0.9 * len(rows) and np.all((post >= 0) & (post <= 1))
    # a method without a posterior: one-line error, nothing written
    argv[argv.index("gtsam-nlos")] = "gtsam"
    argv[argv.index(str(out / "post.csv"))] = str(out / "none.csv")
    assert main(argv) == 2
    assert "--posterior needs" in capsys.readouterr().err and not (out / "none.csv").exists()


def test_moments_m_step_is_the_mixture_rule_at_the_posterior() -> None:
    hyp = Hypotheses(np.array([0.5]), np.array([5.0]), np.array([0.05]), np.array([4.6]), np.array([0.3]))
    r, s = weighted_ranges(hyp, np.array([0.7]), None, "moments")
    r_ref, s_ref = mixture(0.7, 5.0, 0.05, 4.6, 0.3)
    assert r[0] == pytest.approx(r_ref) and s[0] == pytest.approx(s_ref)
    with pytest.raises(InputError, match="M-step"):
        NlosConfig(m_step="max")  # type: ignore[arg-type]
