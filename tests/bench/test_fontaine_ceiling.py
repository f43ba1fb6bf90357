"""bench/accuracy_fontaine_ceiling.py: the constrained guard fit it compares with the default, the threshold it
picks, and its row-for-row reading of the published CIR-level columns (the figures are measured by running it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bench_support import load_bench

from models.calibration import LOS_MARGIN, fit_guard


def _rows(seed: int = 0, n: int = 4000) -> dict:
    """Rows like a cascade's: p(LoS), class biases, truth; a fifth of the LoS rows called NLoS (whole links)."""
    rng = np.random.default_rng(seed)
    c = (rng.random(n) < 0.7).astype(np.int64)
    wrong = (c == 0) & (rng.random(n) < 0.2)
    p = np.clip(np.where(c == 1, rng.beta(1, 6, n), rng.beta(6, 1, n)), 0, 1)
    p[wrong] = rng.beta(1, 4, wrong.sum())
    y = np.where(c == 1, 0.3 + 0.3 * rng.standard_normal(n), -0.05 + 0.1 * rng.standard_normal(n))
    bl = np.where(c == 1, 0.0, y + 0.08 * rng.standard_normal(n))
    bn = np.where(c == 1, y + 0.2 * rng.standard_normal(n), 0.25 + 0.05 * rng.standard_normal(n))
    return {"p": p, "bl": bl, "bn": bn, "y": y, "c": c}


def _mse(d: dict, g, cls: int) -> float:  # type: ignore[no-untyped-def]
    q = g.mixture_p(d["p"])
    e = d["y"] - (q * d["bl"] + (1 - q) * d["bn"])
    return float(np.mean(e[d["c"] == cls] ** 2))


def test_lagrangian_guard_meets_the_los_bound_with_less_nlos_error_than_the_default() -> None:
    bench = load_bench("accuracy_fontaine_ceiling")
    d = _rows()
    bound = float(np.mean(d["y"][d["c"] == 0] ** 2)) * (1 - LOS_MARGIN) ** 2
    lag = bench.fit_guard_lagrangian(d)
    default = fit_guard(d["p"], d["bl"], d["bn"], d["y"], d["c"])
    assert _mse(d, lag, 0) <= bound * (1 + 1e-6) and _mse(d, default, 0) <= bound * (1 + 1e-6)
    # the default's one scale for all knots is one feasible guard; the constrained optimum is no worse on NLoS
    assert _mse(d, lag, 1) <= _mse(d, default, 1) + 1e-9
    unguarded = bench.MixtureGuard(bench.KNOTS_P, (1.0,) * len(bench.KNOTS_P))
    assert _mse(d, unguarded, 0) > bound  # the case is one where the guard has work to do


def test_best_threshold_is_the_accuracy_maximiser_on_the_grid() -> None:
    bench = load_bench("accuracy_fontaine_ceiling")
    p = np.array([0.05, 0.1, 0.3, 0.35, 0.8, 0.9])
    c = np.array([1, 1, 1, 0, 0, 0])
    t = bench._best_threshold({"p": p, "c": c})
    assert 0.3 < t <= 0.35


@pytest.mark.data
def test_cir_columns_line_up_with_the_imported_rows(fontaine_dir: Path) -> None:
    bench = load_bench("accuracy_fontaine_ceiling")
    lab, folds = bench._data(fontaine_dir.parent)
    x = bench._cir_features(fontaine_dir.parent, len(lab.nlos))
    col = bench.CIR_COLUMNS.index("estimated_range")
    np.testing.assert_allclose(x[:, col] / 1000.0, lab.range_m, atol=1e-9)
    assert sorted(np.unique(folds).tolist()) == list(range(bench.K))
