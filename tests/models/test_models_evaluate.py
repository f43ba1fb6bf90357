"""Figures: keys, classes absent, sigma calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.evaluate import metrics, predictions, sigma_calibration
from models.synthetic import random_cascade, synthetic_links

EVALUATE_KEYS = ("n", "accuracy", "rmse_los_m", "rmse_nlos_m", "rmse_all_m",
                 "raw_rmse_los_m", "raw_rmse_nlos_m", "raw_rmse_all_m")


def test_sigma_calibration_of_gaussian_errors() -> None:
    rng = np.random.default_rng(0)
    s = rng.uniform(0.05, 0.5, 100_000)
    e = rng.normal(0.0, s)
    c = sigma_calibration(e, s)
    assert c["within_1sigma"] == pytest.approx(0.6827, abs=0.005)
    assert c["within_2sigma"] == pytest.approx(0.9545, abs=0.003)
    expected_nll = np.mean(0.5 * np.log(2 * np.pi * s**2)) + 0.5
    assert c["nll"] == pytest.approx(expected_nll, abs=0.01)
    # overconfident sigmas show up as too few errors within 1 sigma and a larger NLL
    over = sigma_calibration(e, s / 2)
    assert over["within_1sigma"] < 0.45 and over["nll"] > c["nll"]


def test_metrics_keys_and_raw_figures() -> None:
    t = synthetic_links(n_links=20, rows_per_link=10, seed=1)
    m = metrics(predictions(random_cascade(seed=2), t, warn=False))
    for k in EVALUATE_KEYS:
        assert k in m
    assert m["n"] == len(t)
    raw = t.range_m - t.true_range_m
    assert m["raw_rmse_los_m"] == pytest.approx(math.sqrt(np.mean(raw[t.nlos == 0] ** 2)))
    assert m["raw_rmse_all_m"] == pytest.approx(math.sqrt(np.mean(raw**2)))
    c = m["confusion"]
    assert sum(c.values()) == len(t)
    assert m["accuracy"] == pytest.approx((c["los_as_los"] + c["nlos_as_nlos"]) / len(t))
    for name in ("offset_class", "offset_class_anchor", "offset_anchor", "offset_class_lanann", "pm_fixed",
                 "pm_tuned"):
        assert name in m["baselines"]


def test_an_absent_class_gives_none() -> None:
    t = synthetic_links(n_links=10, rows_per_link=5, nlos_share=0.0, seed=1)
    m = metrics(predictions(random_cascade(seed=2), t, warn=False))
    assert m["rmse_nlos_m"] is None and m["raw_rmse_nlos_m"] is None and m["nbcann_rmse_nlos_m"] is None
    assert m["rmse_los_m"] is not None
    assert m["sigma"]["nbcann_nlos"]["n"] == 0 and m["sigma"]["nbcann_nlos"]["nll"] is None
