"""Cascade outputs: eq. (8) routing, the mixture, missing features, the training domain."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from calib.errors import InputError
from calib.records.measurement import UwbTable
from models.cascade import mixture, route
from models.features import Domain, Standardizer, choose_features, parse_feature_list
from models.synthetic import random_cascade, synthetic_links


def test_route_is_eq8_with_los_at_exactly_half() -> None:
    p = np.array([0.0, 0.4999, 0.5, 1.0])
    r, s = route(p, np.full(4, 1.0), np.full(4, 0.1), np.full(4, 2.0), np.full(4, 0.3))
    np.testing.assert_array_equal(r, [2.0, 2.0, 1.0, 1.0])
    np.testing.assert_array_equal(s, [0.3, 0.3, 0.1, 0.1])


def test_mixture_mean_and_variance() -> None:
    p = np.array([1.0, 0.0, 0.5, 0.25])
    rl, sl, rn, sn = np.full(4, 10.0), np.full(4, 0.1), np.full(4, 11.0), np.full(4, 0.4)
    mean, sd = mixture(p, rl, sl, rn, sn)
    np.testing.assert_allclose(mean, [10.0, 11.0, 10.5, 10.75])
    # p s_L^2 + (1-p) s_N^2 + p (1-p) (r_L - r_N)^2
    var = p * 0.01 + (1 - p) * 0.16 + p * (1 - p) * 1.0
    np.testing.assert_allclose(sd, np.sqrt(var))
    # a sample from the mixture has this mean and variance
    rng = np.random.default_rng(0)
    n = 400_000
    los = rng.random(n) < 0.25
    draws = np.where(los, rng.normal(10.0, 0.1, n), rng.normal(11.0, 0.4, n))
    assert draws.mean() == pytest.approx(mean[3], abs=0.005)
    assert draws.std() == pytest.approx(sd[3], rel=0.01)


def test_corrected_range_follows_the_combine_setting() -> None:
    x = np.array([[5.0, -85.0, -90.0, 5.0], [12.0, -95.0, -108.0, 13.0]])
    routed = random_cascade(combine="routed", seed=3).predict(x)
    mixed = random_cascade(combine="mixture", seed=3).predict(x)
    np.testing.assert_array_equal(routed.range_m, routed.range_routed_m)
    np.testing.assert_array_equal(mixed.range_m, mixed.range_mix_m)
    np.testing.assert_array_equal(routed.range_mix_m, mixed.range_mix_m)
    assert set(routed.columns()) >= {"p_los", "range_corrected_m", "sigma_corrected_m", "range_los_m"}


def test_rows_with_a_missing_feature_give_nan() -> None:
    model = random_cascade()
    x = np.array([[5.0, -85.0, -90.0, 5.0], [5.0, np.nan, -90.0, np.nan], [7.0, -80.0, -82.0, 2.0]])
    out = model.predict(x)
    assert np.isnan(out.p_los[1]) and np.isnan(out.range_m[1]) and np.isnan(out.sigma_m[1])
    assert np.all(np.isfinite(out.range_m[[0, 2]]))
    np.testing.assert_allclose(out.range_m[[0, 2]], model.predict(x[[0, 2]]).range_m, atol=1e-6)


def test_a_table_without_a_model_feature_is_a_clear_error() -> None:
    model = random_cascade()
    table = UwbTable.from_arrays(anchor=["A"], range_m=[3.0], rss_dbm=[-80.0])
    with pytest.raises(InputError, match=r"fppl_dbm"):
        model.predict_table(table)


def test_domain_warns_outside_training_range_and_on_another_channel(caplog: pytest.LogCaptureFixture) -> None:
    train = synthetic_links(n_links=10, rows_per_link=5, seed=0)
    feats = ("range_m", "rss_dbm", "fppl_dbm", "pm_db")
    dom = Domain.of(train, train.feature_matrix(feats), feats)
    assert dom.channels == ("5",) and dom.prf_mhz == (64.0,)
    inside = train.select(np.arange(5))
    assert dom.check(inside, inside.feature_matrix(feats), feats) == []
    far = UwbTable.from_arrays(anchor=["A"], range_m=[90.0], rss_dbm=[-80.0], fppl_dbm=[-81.0], prf_mhz=[16.0],
                               extra={"channel": ["3"]})
    notes = dom.check(far, far.feature_matrix(feats), feats)
    assert any("range_m outside" in n for n in notes)
    assert any("channel" in n for n in notes) and any("PRF" in n for n in notes)
    model = replace(random_cascade(), domain=dom)
    with caplog.at_level(logging.WARNING):
        model.predict_table(far)
    assert "outside the model's training domain" in caplog.text
    assert Domain.from_dict(dom.as_dict()) == dom


def test_feature_lists() -> None:
    assert parse_feature_list("pm_db, range_m") == ("range_m", "pm_db")
    with pytest.raises(InputError, match="unknown feature"):
        parse_feature_list("range_m,snr")
    with pytest.raises(InputError, match="range_m"):
        parse_feature_list("rss_dbm")
    no_fppl = UwbTable.from_arrays(anchor=["A", "B"], range_m=[1.0, 2.0], rss_dbm=[-80.0, -82.0])
    assert choose_features(no_fppl) == ("range_m", "rss_dbm")
    with pytest.raises(InputError, match="fppl_dbm"):
        choose_features(no_fppl, ("range_m", "fppl_dbm"))


def test_standardizer_keeps_a_constant_feature_finite() -> None:
    x = np.column_stack([np.arange(5.0), np.full(5, 3.0)])
    s = Standardizer.fit(x)
    z = s.transform(x)
    assert np.all(np.isfinite(z))
    np.testing.assert_allclose(z[:, 0].std(), 1.0)
