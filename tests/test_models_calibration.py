"""Calibrated p(LoS) and the LoS guard: temperature scaling, the expected calibration error, the mixture guard in
the model and its file, and the warnings of a training run whose figures cannot be trusted."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calib.errors import ModelError
from models.artifact import load_model, model_from_dict, model_to_dict, save_model
from models.calibration import LOS_MARGIN, expected_calibration_error, fit_guard, fit_temperature
from models.guard import KNOTS_P, MixtureGuard
from models.synthetic import random_cascade
from models.training.health import part_warnings


def test_temperature_scaling_recovers_the_temperature_of_overconfident_logits() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 3.0, 20000)
    nlos = (rng.random(len(z)) < 1.0 / (1.0 + np.exp(-z / 2.5))).astype(int)
    assert fit_temperature(z, nlos) == pytest.approx(2.5, rel=0.05)
    # one class: nothing to fit
    assert fit_temperature(z, np.zeros(len(z), int)) == 1.0


def test_expected_calibration_error() -> None:
    rng = np.random.default_rng(1)
    p = rng.random(50000)
    assert expected_calibration_error(p, rng.random(len(p)) < p) < 0.01
    # always sure of LoS on a half-LoS set
    assert expected_calibration_error(np.ones(1000), np.arange(1000) % 2 == 0) == pytest.approx(0.5)
    assert expected_calibration_error(np.array([]), np.array([], bool)) is None


def _guard_case(misrouted_los: bool, seed: int = 0):
    """Validation rows of a cascade whose LoS regressor is right; the NLoS regressor is right on NLoS rows. With
    ``misrouted_los`` a quarter of the LoS rows get p(LoS) 0.1 (whole links called NLoS)."""
    rng = np.random.default_rng(seed)
    n_l, n_n = 1000, 3000
    nlos = np.r_[np.zeros(n_l, int), np.ones(n_n, int)]
    true_bias = np.r_[rng.normal(0.05, 0.1, n_l), rng.normal(0.3, 0.3, n_n)]
    b_l = np.full(len(nlos), 0.05)
    b_n = np.full(len(nlos), 0.3)
    p = np.where(nlos == 0, 0.95, 0.1)
    if misrouted_los:
        p[: n_l // 4] = 0.1
    return p, b_l, b_n, true_bias, nlos


def test_guard_keeps_the_mixture_where_it_helps() -> None:
    g = fit_guard(*_guard_case(misrouted_los=False))
    assert g.knots_p == KNOTS_P and min(g.weights[:2]) > 0.9


def test_guard_holds_los_rows_below_raw_when_los_links_are_misrouted() -> None:
    p, b_l, b_n, y, nlos = _guard_case(misrouted_los=True)
    los = nlos == 0
    mix_p = 1.0 - (1.0 - p)  # the plain mixture
    plain = y - (mix_p * b_l + (1 - mix_p) * b_n)
    raw_mse = np.mean(y[los] ** 2)
    assert np.mean(plain[los] ** 2) > raw_mse  # the mixture makes LoS worse than raw here
    g = fit_guard(p, b_l, b_n, y, nlos)
    q = g.mixture_p(p)
    guarded = y - (q * b_l + (1 - q) * b_n)
    assert np.mean(guarded[los] ** 2) <= raw_mse * (1 - LOS_MARGIN) ** 2 + 1e-12
    assert min(g.weights) < 1.0


def test_guard_refuses_bad_weights() -> None:
    with pytest.raises(ValueError):
        MixtureGuard((0.0, 1.0), (0.5, 1.5))
    with pytest.raises(ValueError):
        MixtureGuard((0.0, 0.7), (0.5, 0.5))


def test_guarded_model_outputs_agree_on_every_path_and_round_trip(tmp_path) -> None:
    model = replace(random_cascade(seed=3), combine="mixture")
    guard = MixtureGuard(KNOTS_P, (0.0, 0.2, 0.5, 0.8, 1.0))
    guarded = replace(model, guard=guard)
    rng = np.random.default_rng(0)
    r, rss, fppl = rng.uniform(1, 10, 50), rng.uniform(-95, -75, 50), rng.uniform(-100, -78, 50)
    x = np.column_stack([r, rss, fppl, rss - fppl])
    plain, out = model.predict(x, exact=True), guarded.predict(x, exact=True)
    np.testing.assert_allclose(out.p_los, plain.p_los)
    np.testing.assert_allclose(out.range_routed_m, plain.range_routed_m)
    q = guard.mixture_p(plain.p_los)
    np.testing.assert_allclose(out.range_mix_m, q * plain.range_los_m + (1 - q) * plain.range_nlos_m, atol=1e-12)
    assert not np.allclose(out.range_mix_m, plain.range_mix_m)
    np.testing.assert_allclose(guarded.predict(x).range_mix_m, out.range_mix_m, atol=1e-4)
    for k in range(5):
        one = guarded.predict_one(r[k], rss[k], fppl[k])
        assert one.range_m == pytest.approx(out.range_mix_m[k], abs=1e-4)
        assert one.sigma_m == pytest.approx(out.sigma_mix_m[k], abs=1e-4)
    path = tmp_path / "m.json"
    save_model(guarded, path)
    assert load_model(path).guard == guard
    d = model_to_dict(guarded)
    assert "guard" in d and model_from_dict({k: v for k, v in d.items() if k != "guard"}).guard is None


def test_a_bad_guard_in_a_model_file_is_a_model_error(tmp_path) -> None:
    import json

    from models.artifact import _canonical  # the checksum is over the canonical body

    model = replace(random_cascade(seed=3), combine="mixture", guard=MixtureGuard(KNOTS_P, (1.0,) * 5))
    path = tmp_path / "m.json"
    save_model(model, path)
    doc = json.loads(path.read_text())
    doc["model"]["guard"]["weights"][0] = 2.0
    import hashlib

    doc["sha256"] = hashlib.sha256(_canonical(doc["model"]).encode()).hexdigest()
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="guard"):
        load_model(path)


def _fig(n_los: int, n_nlos: int, los_as_nlos: int, nlos_as_los: int) -> dict:
    conf = {"los_as_los": n_los - los_as_nlos, "los_as_nlos": los_as_nlos, "nlos_as_los": nlos_as_los,
            "nlos_as_nlos": n_nlos - nlos_as_los}
    n = n_los + n_nlos
    acc = (conf["los_as_los"] + conf["nlos_as_nlos"]) / n if n else None
    return {"n": n, "n_los": n_los, "n_nlos": n_nlos, "confusion": conf, "accuracy": acc}


def test_part_warnings() -> None:
    both = (0, 1)
    assert part_warnings(_fig(100, 100, 5, 5), "test", classes=both) == []
    assert "empty" in part_warnings(None, "test", classes=both)[0]
    assert "empty" in part_warnings(_fig(0, 0, 0, 0), "test", classes=both)[0]
    (w,) = part_warnings(_fig(100, 0, 0, 0), "test", classes=both)[:1]
    assert "no NLoS rows" in w
    # a class the data lacks is not missing from the part
    assert part_warnings(_fig(100, 0, 0, 0), "test", classes=(0,)) == []
    # called LoS throughout: p(LoS) never crosses 0.5
    assert any("every range LoS" in w for w in part_warnings(_fig(64, 36, 0, 36), "test", classes=both))
    # 65 % right on a 64 %-LoS part: within 2 points of the majority share
    assert any("within 2 points" in w for w in part_warnings(_fig(64, 36, 5, 30), "test", classes=both))


def test_guard_one_row_matches_the_array_form() -> None:
    g = MixtureGuard(KNOTS_P, (0.0, 0.3, 0.6, 0.9, 1.0))
    p = np.r_[0.0, 1.0, np.linspace(0.0, 1.0, 101)]
    np.testing.assert_allclose([g.mixture_p_one(float(v)) for v in p], g.mixture_p(p), atol=1e-15)
