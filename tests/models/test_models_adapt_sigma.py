"""Sigma calibration of an adapted cascade (models.adapt_sigma, models.adapt.calibrate_sigma): block-mean
likelihood widens the sigma of errors that persist and leaves white noise of the stated sigma alone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from models.adapt import AdaptConfig, calibrate_sigma
from models.adapt_sigma import SigmaRows, combined, fit_shift, nll, rows_for, time_blocks
from models.cascade import CascadeModel
from models.guard import KNOTS_P, MixtureGuard
from models.synthetic import random_cascade, synthetic_links
from models.train import train_cascade


def _rows(n_blocks: int, per_block: int, *, p_los: float, bias_sd_m: float, seed: int) -> SigmaRows:
    """Rows of one class (p_los 1 or 0) whose combined sigma is 0.1 m; errors: white noise of 0.1 m plus a
    constant per block of sd ``bias_sd_m``."""
    rng = np.random.default_rng(seed)
    n = n_blocks * per_block
    block = np.repeat(np.arange(n_blocks), per_block)
    err = rng.normal(0.0, 0.1, n) + rng.normal(0.0, bias_sd_m, n_blocks)[block] if bias_sd_m else \
        rng.normal(0.0, 0.1, n)
    true = rng.uniform(2.0, 10.0, n)
    rng_m = true + err
    sig = np.full(n, 0.1)
    return SigmaRows(np.full(n, p_los), rng_m, sig, rng_m, sig, true, block)


def _concat(a: SigmaRows, b: SigmaRows) -> SigmaRows:
    cols = {f: np.concatenate([getattr(a, f), getattr(b, f)]) for f in SigmaRows.__dataclass_fields__
            if getattr(a, f) is not None}
    cols["block"] = np.concatenate([a.block, b.block + a.block.max() + 1])
    return SigmaRows(**cols)


def test_persistent_errors_widen_their_class_and_white_noise_keeps_its_sigma() -> None:
    white_los = _rows(400, 10, p_los=1.0, bias_sd_m=0.0, seed=1)
    held_nlos = _rows(400, 10, p_los=0.0, bias_sd_m=0.2, seed=2)
    d = fit_shift(_concat(white_los, held_nlos), 0.0, combine="mixture", p_threshold=0.5)
    assert abs(d[0]) < 0.1  # white noise of the stated sigma: its block means are as the sigma says
    # a block bias of 0.2 m under 10 ranges of 0.1 m: the block mean errs by about sqrt(0.2^2 + 0.1^2/10), which
    # needs sigma sqrt(10) times that (about 0.65 m)
    assert 1.5 < d[1] < 2.2


def test_block_likelihood_sums_to_the_blocks_and_single_rows_reduce_to_the_gaussian() -> None:
    rows = _rows(50, 1, p_los=1.0, bias_sd_m=0.0, seed=3)
    e = rows.range_los_m - rows.true_range_m
    np.testing.assert_allclose(nll(rows, np.zeros(2), combine="mixture", p_threshold=0.5),
                               np.log(0.1) + 0.5 * (e / 0.1) ** 2)
    assert fit_shift(rows.select(np.zeros(50, bool)), 0.0, combine="routed", p_threshold=0.5).tolist() == [0, 0]


def test_time_blocks_split_by_group_anchor_and_second() -> None:
    b = time_blocks(np.array(["w1", "w1", "w1", "w2", "w1"]), np.array(["A1", "A1", "A2", "A1", "A1"]),
                    np.array([0.2, 0.9, 0.5, 0.5, 1.1]))
    assert b[0] == b[1] and len({b[0], b[2], b[3], b[4]}) == 4


@pytest.fixture(scope="module")
def model() -> CascadeModel:
    return train_cascade(synthetic_links(n_links=40, rows_per_link=12, seed=5), seed=0, test_frac=0.0).model


def _labels(model: CascadeModel, bias_sd_m: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                         np.ndarray]:
    """Rows of the model's own domain whose true range is its combined range minus an error: the model's own
    sigma as white noise, plus a constant per link of sd ``bias_sd_m``."""
    t = synthetic_links(n_links=60, rows_per_link=20, seed=seed)
    x = model.table_features(t)
    out = model.predict(x, exact=True)
    rng = np.random.default_rng(seed)
    links = t.link_ids()
    _, inv = np.unique(links, return_inverse=True)
    err = rng.normal(0.0, 1.0, len(t)) * out.sigma_m + rng.normal(0.0, bias_sd_m, inv.max() + 1)[inv]
    walk = np.where(inv % 5 == 0, "w0", np.where(inv % 5 == 1, "w1", np.where(inv % 5 == 2, "w2",
                    np.where(inv % 5 == 3, "w3", "w4"))))
    return x, out.range_m - err, walk, inv


def test_calibrate_sigma_leaves_a_calibrated_model_and_widens_for_persistent_errors(model: CascadeModel) -> None:
    cfg = AdaptConfig(folds=5, folds_by="links")
    x, true, walk, block = _labels(model, 0.0, seed=41)
    same, ch = calibrate_sigma(model, x, true, walk, block, cfg)
    assert same is model and ch.chosen.family == "none", ch.cv_loss
    x, true, walk, block = _labels(model, 0.3, seed=42)
    wider, ch = calibrate_sigma(model, x, true, walk, block, cfg)
    assert ch.chosen.family == "offset"
    assert np.all(wider.predict(x, exact=True).sigma_m > model.predict(x, exact=True).sigma_m)
    np.testing.assert_array_equal(wider.predict(x, exact=True).range_m, model.predict(x, exact=True).range_m)


def _guarded() -> CascadeModel:
    """A mixture cascade whose guard keeps most of the LoS regressor where p(LoS) is low."""
    return replace(random_cascade(combine="mixture", seed=6), guard=MixtureGuard(KNOTS_P, (0.0, 0.3, 0.6, 0.9, 1.0)))


def test_sigma_rows_combine_as_the_guarded_model_predicts() -> None:
    model = _guarded()
    t = synthetic_links(n_links=10, rows_per_link=10, seed=7)
    x = model.table_features(t)
    out = model.predict(x, exact=True)
    rows = rows_for(model, x, t.true_range_m, np.arange(len(t)))
    r, s = combined(rows, np.zeros(2), combine="mixture", p_threshold=0.5)
    np.testing.assert_allclose(r, out.range_m, rtol=1e-12)
    np.testing.assert_allclose(s, out.sigma_m, rtol=1e-12)
    plain = replace(model, guard=None).predict(x, exact=True)
    assert np.max(np.abs(plain.sigma_m - out.sigma_m)) > 0.05  # the guard changes what the estimators get
    np.testing.assert_array_equal(rows.select(np.arange(5)).p_mixture, rows.p_mixture[:5])


def test_calibrate_sigma_keeps_a_guarded_model_whose_sigma_is_right() -> None:
    """Errors drawn with the sigma the guarded model hands the estimators: nothing to calibrate (fitted to the
    unguarded mixture's sigma instead, a shift wins)."""
    model = _guarded()
    t = synthetic_links(n_links=60, rows_per_link=20, seed=43)
    x = model.table_features(t)
    out = model.predict(x, exact=True)
    _, link = np.unique(t.link_ids(), return_inverse=True)
    true = out.range_m - np.random.default_rng(43).normal(0.0, 1.0, len(t)) * out.sigma_m
    ok = np.isfinite(true)
    same, ch = calibrate_sigma(model, x[ok], true[ok], (link % 5)[ok], link[ok], AdaptConfig(folds=5))
    assert same is model and ch.chosen.family == "none", ch.cv_loss
