"""Baselines: constant offsets per class and anchor, the PM threshold fixed and tuned."""

from __future__ import annotations

import numpy as np
import pytest

from calib.baselines import ConstantOffset, PmThreshold


def test_constant_offset_by_class_and_anchor_with_fallbacks() -> None:
    bias = np.array([0.1, 0.3, -0.1, -0.3, 1.0, 2.0])
    nlos = np.array([0, 0, 0, 0, 1, 1])
    anchor = np.array(["A", "A", "B", "B", "A", "B"])
    off = ConstantOffset.fit(bias, nlos, anchor)
    assert off.class_m == {"los": pytest.approx(0.0), "nlos": pytest.approx(1.5)}
    assert off.anchor_m["A"] == pytest.approx(1.4 / 3)
    test_anchor = np.array(["A", "B", "C", "C"])
    test_cls = np.array([0, 1, 0, 1])
    np.testing.assert_allclose(off.offset_m(test_anchor, test_cls, per_anchor=True), [0.2, 2.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(off.offset_m(test_anchor, test_cls, per_anchor=False), [0.0, 1.5, 0.0, 1.5], atol=1e-12)
    # class-pooled per anchor, global mean for an unseen anchor
    np.testing.assert_allclose(off.offset_m(test_anchor, None, per_anchor=True),
                               [1.4 / 3, 1.6 / 3, bias.mean(), bias.mean()])
    assert ConstantOffset.from_dict(off.as_dict()) == off


def test_constant_offset_with_one_class_absent() -> None:
    off = ConstantOffset.fit(np.array([0.2, 0.4]), np.array([0, 0]), np.array(["A", "A"]))
    assert off.class_m["nlos"] is None
    np.testing.assert_allclose(off.offset_m(np.array(["A"]), np.array([1]), per_anchor=True), [0.3])


def test_pm_threshold_tuned_separates_and_fixed_is_6_db() -> None:
    rng = np.random.default_rng(0)
    pm = np.concatenate([rng.uniform(0, 3, 200), rng.uniform(4, 20, 300)])
    nlos = np.concatenate([np.zeros(200, int), np.ones(300, int)])
    tuned = PmThreshold.tune(pm, nlos)
    assert pm[:200].max() < tuned.threshold_db < pm[200:].min()
    assert np.array_equal(tuned.predict_nlos(pm), nlos.astype(bool))
    assert PmThreshold.fixed().threshold_db == 6.0
    assert PmThreshold.fixed().predict_nlos(np.array([5.9, 6.0, 6.1])).tolist() == [False, False, True]


def test_pm_threshold_tuning_maximises_training_accuracy() -> None:
    rng = np.random.default_rng(1)
    pm = rng.normal(0, 1, 300) + np.repeat([0.0, 1.5], 150)
    nlos = np.repeat([0, 1], 150)
    thr = PmThreshold.tune(pm, nlos).threshold_db
    acc = np.mean((pm > thr) == nlos)
    grid = np.linspace(pm.min() - 1, pm.max() + 1, 2001)
    assert acc >= max(np.mean((pm > g) == nlos) for g in grid)
