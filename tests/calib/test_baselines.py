"""calib.labelling.baselines: the PM threshold rule (fixed, tuned, applied) and the mean bias with gross-fault trimming."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.errors import InputError
from calib.labelling.baselines import PM_RULE_DB, MeanBias, PmThreshold, gross_faults, mean_bias


def _accuracy(pm: np.ndarray, nlos: np.ndarray, thr: float) -> float:
    ok = np.isfinite(pm) & (nlos >= 0)
    return float(np.mean((pm[ok] > thr) == (nlos[ok] == 1)))


def test_fixed_rule_is_6_db_and_strictly_above() -> None:
    assert PM_RULE_DB == 6.0 and PmThreshold.fixed() == PmThreshold(6.0)
    np.testing.assert_array_equal(PmThreshold.fixed().predict_nlos(np.array([5.9, 6.0, 6.1])), [False, False, True])


def test_nan_pm_is_never_nlos_and_is_left_out_of_tuning() -> None:
    assert not PmThreshold(-1e9).predict_nlos(np.array([np.nan]))[0]
    pm = np.array([1.0, 2.0, np.nan, 8.0, 9.0, np.nan])
    nlos = np.array([0, 0, 1, 1, 1, 0])
    assert PmThreshold.tune(pm, nlos).threshold_db == 5.0
    # and so are the unlabelled rows (nlos -1)
    assert PmThreshold.tune(np.array([1.0, 2.0, 3.0, 8.0]), np.array([0, 1, -1, 1])).threshold_db == 1.5


def test_tuned_threshold_lies_midway_between_the_classes() -> None:
    pm = np.array([10.0, 1.0, 9.0, 3.0, 2.0])
    nlos = np.array([1, 0, 1, 0, 0])
    thr = PmThreshold.tune(pm, nlos)
    assert thr.threshold_db == 6.0
    np.testing.assert_array_equal(thr.predict_nlos(pm), nlos == 1)


def test_all_one_class() -> None:
    pm = np.array([3.0, 1.0, 2.0])
    los = PmThreshold.tune(pm, np.zeros(3, int))
    assert los.threshold_db == 3.0 and not los.predict_nlos(pm).any()
    nlos = PmThreshold.tune(pm, np.ones(3, int))
    assert nlos.threshold_db < 1.0 and nlos.predict_nlos(pm).all()
    assert PmThreshold.tune(np.array([4.0]), np.array([0])).threshold_db == 4.0


def test_equal_pm_values_are_never_split() -> None:
    # the two rows at 5 dB carry both labels: no threshold separates them, both sides of them are candidates
    pm = np.array([1.0, 5.0, 5.0, 9.0])
    nlos = np.array([0, 0, 1, 1])
    thr = PmThreshold.tune(pm, nlos).threshold_db
    assert thr == 3.0  # 3 and 7 dB both get 3 of 4: the lower wins
    assert _accuracy(pm, nlos, thr) == 0.75
    # one PM value for every row: the best is all LoS (2 of 3) rather than all NLoS
    assert PmThreshold.tune(np.full(3, 4.0), np.array([0, 0, 1])).threshold_db == 4.0


def test_ties_in_accuracy_go_to_the_lowest_threshold() -> None:
    pm = np.array([1.0, 2.0, 3.0, 4.0])
    nlos = np.array([0, 1, 0, 1])  # splits at 1.5 and 3.5 both get 3 of 4
    assert PmThreshold.tune(pm, nlos).threshold_db == 1.5
    # among candidates, the first of the equally good ones as given
    assert PmThreshold.tune(pm, nlos, candidates_db=np.array([3.0, 1.0, 2.0])).threshold_db == 3.0


def test_candidates_pick_the_best_of_them() -> None:
    pm = np.array([1.0, 2.0, 3.0, 9.0, 10.0])
    nlos = np.array([0, 0, 0, 1, 1])
    assert PmThreshold.tune(pm, nlos, candidates_db=np.array([0.0, 2.0, 3.0, 9.5])).threshold_db == 3.0
    with pytest.raises(InputError):
        PmThreshold.tune(pm, nlos, candidates_db=np.array([]))


def test_neighbouring_floats_still_split() -> None:
    # 0.5 * (lo + hi) rounds (to even) up onto hi here, which would call hi LoS
    lo = float(np.nextafter(5.0, np.inf))
    hi = float(np.nextafter(lo, np.inf))
    assert 0.5 * (lo + hi) == hi
    pm = np.array([lo, hi])
    nlos = np.array([0, 1])
    thr = PmThreshold.tune(pm, nlos)
    np.testing.assert_array_equal(thr.predict_nlos(pm), [False, True])


def test_nothing_to_tune_on_is_an_input_error() -> None:
    with pytest.raises(InputError, match="no labelled ranges with PM"):
        PmThreshold.tune(np.array([np.nan, 2.0]), np.array([0, -1]))
    with pytest.raises(ValueError):  # InputError is a ValueError, what models' callers caught before
        PmThreshold.tune(np.array([]), np.array([], dtype=int))


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.integers(-20, 20), st.integers(-1, 1)), min_size=1, max_size=40))
def test_tuned_threshold_is_at_least_as_accurate_as_any_other(rows: list[tuple[int, int]]) -> None:
    pm = np.array([p / 2 for p, _ in rows], dtype=np.float64)  # half-dB steps: many ties
    nlos = np.array([c for _, c in rows])
    if not np.any(nlos >= 0):
        return
    thr = PmThreshold.tune(pm, nlos).threshold_db
    grid = np.arange(-11.0, 11.0, 0.25)
    assert _accuracy(pm, nlos, thr) >= max(_accuracy(pm, nlos, g) for g in grid)
    best_candidate = PmThreshold.tune(pm, nlos, candidates_db=grid).threshold_db
    assert _accuracy(pm, nlos, best_candidate) == max(_accuracy(pm, nlos, g) for g in grid)


def test_mean_bias_pooled_and_by_key() -> None:
    keys = np.array(["b", "a", "b", "a", "c"], dtype=object)
    bias = np.array([0.3, 0.1, 0.5, 0.3, 1.0])
    fit = mean_bias(keys, bias)
    assert fit.pooled_m == pytest.approx(0.44)
    assert list(fit.by_key_m) == ["a", "b", "c"]  # sorted keys: the fitted files do not depend on row order
    assert fit.by_key_m == pytest.approx({"a": 0.2, "b": 0.4, "c": 1.0})
    assert (fit.n_rows, fit.n_gross) == (5, 0)
    assert mean_bias(keys, bias, min_rows=2).by_key_m.keys() == {"a", "b"}
    assert mean_bias(None, bias) == MeanBias(fit.pooled_m, {}, 5, 0)
    # integer keys are named by str()
    assert mean_bias(np.array([7, 7, 8]), np.array([1.0, 3.0, 5.0])).by_key_m == {"7": 2.0, "8": 5.0}


def test_mean_bias_leaves_out_non_finite_rows() -> None:
    fit = mean_bias(np.array(["a", "a", "b"]), np.array([0.2, np.nan, 0.4]))
    assert fit.pooled_m == pytest.approx(0.3) and fit.by_key_m == {"a": 0.2, "b": 0.4} and fit.n_rows == 2
    with pytest.raises(InputError, match="no finite bias"):
        mean_bias(None, np.array([np.nan, np.inf]))
    with pytest.raises(InputError, match="keys for"):
        mean_bias(np.array(["a"]), np.array([0.1, 0.2]))


def test_trimming_leaves_out_gross_faults_around_the_median() -> None:
    bias = np.array([0.1, 0.12, 0.08, 0.11, -100.0, 90.0, np.nan])
    keys = np.array(["a", "a", "b", "b", "a", "b", "b"], dtype=object)
    np.testing.assert_array_equal(gross_faults(bias, trim_m=1.0), [False] * 4 + [True, True, False])
    fit = mean_bias(keys, bias, trim_m=1.0)
    assert (fit.n_rows, fit.n_gross) == (4, 2)
    assert fit.pooled_m == pytest.approx(0.1025)
    assert fit.by_key_m == pytest.approx({"a": 0.11, "b": 0.095})
    # without trimming the faults move the mean by metres
    assert abs(mean_bias(keys, bias).pooled_m) > 1.0
    # at exactly trim_m from the median a row is kept
    np.testing.assert_array_equal(gross_faults(np.array([0.0, 1.0, 2.0]), trim_m=1.0), [False, False, False])
    assert not gross_faults(np.array([np.nan, np.nan]), trim_m=0.1).any()


def test_trimming_every_row_is_an_input_error() -> None:
    # two rows 10 m apart: both are 5 m from their median
    with pytest.raises(InputError, match="every one of 2 biases"):
        mean_bias(None, np.array([0.0, 10.0]), trim_m=1.0)
