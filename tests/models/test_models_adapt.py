"""Few-shot adaptation (models.adapt): never worse than the unadapted cascade on a seeded synthetic shift, no
change where the labels hold nothing to learn, and the output-layer algebra it rests on."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calib.records.measurement import UwbTable
from models.adapt import (
    NO_CHANGE,
    AdaptConfig,
    Candidate,
    Family,
    Labels,
    _choose,
    _Problem,
    _range_guard,
    adapt_cascade,
    choose_and_fit,
    design,
    fit_logistic,
    folds_for,
    lanann_problem,
    moved_lanann,
    with_delta,
)
from models.cascade import CascadeModel
from models.evaluate import metrics, predictions
from models.guard import KNOTS_P, MixtureGuard
from models.synthetic import random_cascade, synthetic_links
from models.train import train_cascade


@pytest.fixture(scope="module")
def model() -> CascadeModel:
    return train_cascade(synthetic_links(n_links=40, rows_per_link=12, seed=5), seed=0, test_frac=0.0).model


def _shifted_site(delay_m: float, seed: int) -> UwbTable:
    """Another site: the same radio physics, another antenna delay (every range longer by ``delay_m``)."""
    t = synthetic_links(n_links=30, rows_per_link=20, seed=seed)
    return t.with_columns(range_m=t.range_m + delay_m)


def _split(table: UwbTable, n: int, seed: int) -> tuple[UwbTable, UwbTable]:
    few = np.zeros(len(table), dtype=bool)
    few[np.random.default_rng(seed).choice(len(table), n, replace=False)] = True
    return table.select(few), table.select(~few)


def test_design_and_delta_reproduce_and_move_the_ensemble_output() -> None:
    m = random_cascade(nlos_members=3, seed=0)
    nets = m.regressors["nlos"].nets
    z = np.random.default_rng(1).normal(size=(20, 4))
    x, theta = design(nets, z)
    mean_out = np.mean([n.forward(z)[:, 0] for n in nets], axis=0)
    np.testing.assert_allclose(x @ theta, mean_out, atol=1e-12)
    delta = np.random.default_rng(2).normal(size=len(theta))
    moved = np.mean([n.forward(z)[:, 0] for n in with_delta(nets, delta)], axis=0)
    np.testing.assert_allclose(moved, x @ (theta + delta), atol=1e-10)
    scaled = np.mean([n.forward(z)[:, 0] for n in with_delta(nets, delta, scale=0.25)], axis=0)
    np.testing.assert_allclose(scaled, x @ (0.25 * theta + delta), atol=1e-10)


def test_lanann_problem_output_is_the_moved_ensemble_with_its_scale() -> None:
    """The temperature family's layout: the last column is the trained logit, its coefficient c scales it."""
    m = random_cascade(lanann_members=2, seed=3)
    z = np.random.default_rng(4).normal(size=(30, 4))
    prob = lanann_problem(m, z, np.zeros(30))
    delta = np.asarray(np.random.default_rng(5).normal(0.0, 0.1, prob.x.shape[1]), dtype=np.float64)
    moved = np.mean([n.forward(z)[:, 0] for n in moved_lanann(m, delta)], axis=0)
    np.testing.assert_allclose(moved, prob.output(np.ones(30, dtype=bool), delta), rtol=1e-9, atol=1e-9)


def test_logistic_fit_on_saturated_logits_converges_to_the_platt_scale() -> None:
    """Logits of +-150 (a lab temperature far too sharp for the site) with one label in ten wrong: a full Newton
    step overshoots by orders of magnitude; the backtracking fit lowers the objective and the free scale lands
    where sigmoid(scale * 150) is the labels' 0.9."""
    rng = np.random.default_rng(0)
    logit0 = np.where(rng.random(200) < 0.5, -150.0, 150.0)
    y = ((logit0 > 0) ^ (rng.random(200) < 0.1)).astype(float)
    x = np.column_stack([np.ones(200), logit0])
    d = fit_logistic(x, logit0, y, "temperature", 1e-6, scale_col=True)
    # two groups and two free parameters: each group's p matches its share of NLoS labels exactly
    logit_of = {s: float(np.log(np.mean(y[logit0 == s]) / (1.0 - np.mean(y[logit0 == s])))) for s in (-150.0, 150.0)}
    assert 1.0 + d[-1] == pytest.approx((logit_of[150.0] - logit_of[-150.0]) / 300.0, rel=0.01)
    assert d[0] == pytest.approx((logit_of[150.0] + logit_of[-150.0]) / 2.0, abs=0.05)
    only_bias = fit_logistic(x[:, :1], logit0, y, "offset", 1e-4)
    assert np.all(np.isfinite(only_bias)) and abs(only_bias[0]) < 300.0


def test_temperature_recovers_a_decision_an_overconfident_lanann_misplaces() -> None:
    """The lab LaNANN made 20 times too sharp, at a site whose labels follow its logit shifted by 1.5: chosen by
    cross-validation on 200 labels, the scale and bias together bring the held-out decisions to within a point of
    the site's Bayes rule; the bias alone, at that sharpness, stops well short of it."""
    lab = random_cascade(seed=11)
    n_theta = len(design(lab.lanann, np.zeros((1, 4)))[1])
    sharp = replace(lab, lanann=with_delta(lab.lanann, np.zeros(n_theta), scale=20.0))
    rng = np.random.default_rng(12)
    z = rng.normal(size=(2000, 4))
    x, theta = design(lab.lanann, z)
    true_logit = x @ theta + 1.5
    y = (rng.random(2000) < 1.0 / (1.0 + np.exp(-true_logit))).astype(float)
    few = np.arange(2000) < 200
    held = lanann_problem(sharp, z[~few], y[~few])
    every = np.ones(int((~few).sum()), dtype=bool)
    acc = {}
    families: tuple[tuple[Family, ...], ...] = (("offset",), ("offset", "temperature", "output"))
    for fams in families:
        delta, choice = choose_and_fit(lanann_problem(sharp, z[few], y[few]), np.arange(200).astype(str),
                                       AdaptConfig(seed=0, families=fams))
        acc[fams[-1]] = float(np.mean((held.output(every, delta) > 0) == (held.y == 1)))
    assert choice.chosen.family in ("temperature", "output")
    bayes = float(np.mean((true_logit[~few] > 0) == (y[~few] == 1)))
    assert acc["output"] >= bayes - 0.01 and acc["output"] > acc["offset"] + 0.03


def test_guard_vetoes_a_change_only_where_it_costs_more_than_its_noise() -> None:
    """The second loss (the combined range's error) vetoes a candidate the first loss prefers where it is worse
    than no change's by more than one standard error of the paired difference, not where it differs by noise."""
    rng = np.random.default_rng(0)
    change = Candidate("output", 0.01)
    first = {NO_CHANGE: np.ones(50), change: np.full(50, 0.5)}
    noise = rng.normal(0.0, 1.0, 50)
    base = np.ones(50)
    small = {NO_CHANGE: base, change: base + noise - float(np.mean(noise)) + 0.05}
    large = {NO_CHANGE: base, change: base + 0.1 * noise + 0.5}
    assert _choose(first, [NO_CHANGE, change], True, small) == change
    assert _choose(first, [NO_CHANGE, change], True, large) == NO_CHANGE
    assert _choose(first, [NO_CHANGE, change], False, small) == NO_CHANGE  # without the one-SE rule: strict


def test_ridge_logistic_shrinks_toward_no_change() -> None:
    rng = np.random.default_rng(0)
    x = np.hstack([rng.normal(size=(50, 3)), np.ones((50, 1))])
    y = (rng.random(50) < 0.8).astype(float)
    weak, strong = (fit_logistic(x, np.zeros(50), y, "output", p) for p in (1e-3, 10.0))
    assert np.linalg.norm(strong) < 0.1 * np.linalg.norm(weak)
    only_bias = fit_logistic(x, np.zeros(50), y, "offset", 1e-3)
    assert np.all(only_bias[:-1] == 0.0) and only_bias[-1] > 0  # mostly NLoS labels: the logit moves up


def test_link_folds_hold_out_whole_links_and_fall_back_to_rows() -> None:
    groups = np.repeat([f"L{i}" for i in range(7)], 5)
    fold, kind = folds_for(groups, 5, 0, by="links")
    assert kind == "links"
    for g in np.unique(groups):
        assert len(set(fold[groups == g])) == 1
    assert folds_for(groups[:10], 5, 0, by="links")[1] == "rows"  # two links cannot make five folds


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_adaptation_to_a_shifted_site_helps_and_never_hurts(model: CascadeModel, seed: int) -> None:
    site = _shifted_site(0.25, seed=20 + seed)
    few, held = _split(site, 40, seed)
    res = adapt_cascade(model, Labels.of(model, few), config=AdaptConfig(seed=seed))
    before = metrics(predictions(model, held, warn=False))["rmse_all_m"]
    after = metrics(predictions(res.model, held, warn=False))["rmse_all_m"]
    assert res.changed and after < 0.6 * before
    assert res.model.info["adaptations"][-1]["n_labels"] == 40


def test_noise_labels_leave_the_model_unchanged(model: CascadeModel) -> None:
    # labels drawn from the model itself (true range: its range plus zero-mean noise; class: a draw from its own
    # p(LoS)): nothing to learn, cross-validation must say so
    site = synthetic_links(n_links=30, rows_per_link=20, seed=31)
    few, _ = _split(site, 40, 0)
    out = model.predict_table(few, warn=False)
    rng = np.random.default_rng(3)
    labels = few.with_columns(true_range_m=out.range_m + rng.normal(0.0, 0.05, len(few)),
                              nlos=(rng.random(len(few)) > out.p_los).astype(np.int8))
    res = adapt_cascade(model, Labels.of(model, labels))
    assert not res.changed, [c.chosen.label for c in res.choices]
    x = model.table_features(site)
    np.testing.assert_array_equal(res.model.predict(x, exact=True).range_m, model.predict(x, exact=True).range_m)


def test_labels_without_truth_are_an_error(model: CascadeModel) -> None:
    t = synthetic_links(n_links=3, rows_per_link=4, seed=1)
    with pytest.raises(Exception, match="no labelled rows"):
        Labels.of(model, t.with_columns(true_range_m=np.full(len(t), np.nan)))


def test_lanann_range_guard_scores_the_guarded_mixture_the_model_predicts() -> None:
    """The out-of-fold check on LaNANN's candidates scores the combined range as predict forms it (the guard's
    mixture), not the plain p-weighted one."""
    model = replace(random_cascade(combine="mixture", seed=6), guard=MixtureGuard(KNOTS_P, (0.0, 0.3, 0.6, 0.9, 1.0)))
    t = synthetic_links(n_links=10, rows_per_link=10, seed=8)
    labels = Labels.of(model, t)
    out = model.predict(labels.x, exact=True)
    z = model.standardizer.transform(labels.x)
    lx, ltheta = design(model.lanann, z)
    lan = _Problem("lanann", lx, labels.nlos.astype(np.float64), lx @ ltheta, classifier=True)
    every = np.ones(len(labels), dtype=bool)
    loss = _range_guard(model, labels, lan)(every, np.zeros(len(ltheta)))
    np.testing.assert_allclose(loss, (out.range_m - (labels.x[:, 0] - labels.bias_m)) ** 2, rtol=1e-9, atol=1e-12)
