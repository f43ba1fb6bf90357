"""bench/accuracy_venue.py --gap: the hybrids that locate OLUC's gap to the ceiling take each row's input from the
side its true class names, and LBCANN's LoS miss is split at the lab's reach."""

from __future__ import annotations

import numpy as np
from bench_support import load_bench

from calib.records.measurement import UwbTable
from calib.sim.ceiling import CeilingRanges
from models.cascade import CascadeOutput

# Four rows: LoS, NLoS, LoS beyond the lab's reach, NLoS; every value distinct so that a swapped source shows.
NLOS = np.array([0, 1, 0, 1])
TRUE_M = np.array([3.0, 4.0, 12.0, 5.0])


def _cascade() -> CascadeOutput:
    def col(base: float) -> np.ndarray:
        return base + np.arange(4.0)

    return CascadeOutput(p_los=np.array([0.9, 0.4, 0.8, 0.6]), range_los_m=TRUE_M + np.array([0.01, 0.2, 0.05, 0.3]),
                         sigma_los_m=col(0.04), range_nlos_m=TRUE_M + np.array([-0.2, 0.02, -0.1, 0.03]),
                         sigma_nlos_m=col(0.4), range_routed_m=col(10.0), sigma_routed_m=col(0.1),
                         range_mix_m=col(20.0), sigma_mix_m=col(0.2), combine="mixture")


def _ceiling() -> CeilingRanges:
    lab = UwbTable.from_arrays(t=np.arange(4.0), anchor=["A1", "A2", "A1", "A2"], range_m=TRUE_M + 0.1,
                               true_range_m=TRUE_M, nlos=NLOS)
    return CeilingRanges(lab, TRUE_M + 0.001, TRUE_M, np.array([0.03, 0.3, 0.031, 0.31]))


def test_each_hybrid_takes_each_row_from_the_side_its_class_names() -> None:
    cor, ceil = _cascade(), _ceiling()
    h = load_bench("accuracy_venue").gap_inputs(cor, ceil)
    assert tuple(h) == load_bench("accuracy_venue").GAP_INPUTS
    los, nlos = NLOS == 0, NLOS == 1
    # the combined output is the mixture (the model's combine), the ceiling its conditional mean
    assert np.array_equal(h["los_perfect"].range_m[los], ceil.range_mean_m[los])
    assert np.array_equal(h["los_perfect"].range_m[nlos], cor.range_mix_m[nlos])
    assert np.array_equal(h["los_perfect"].sigma_m, np.where(nlos, cor.sigma_mix_m, ceil.sigma_m))
    assert np.array_equal(h["nlos_perfect"].range_m, np.where(nlos, ceil.range_mean_m, cor.range_mix_m))
    assert np.array_equal(h["nlos_perfect"].sigma_m, np.where(nlos, ceil.sigma_m, cor.sigma_mix_m))
    # the NLoS rows left out: no range there (the estimators drop rows without one), OLUC's elsewhere
    assert np.isnan(h["nlos_dropped"].range_m[nlos]).all()
    assert np.array_equal(h["nlos_dropped"].range_m[los], cor.range_mix_m[los])
    assert np.array_equal(h["true_class"].range_m, np.where(nlos, cor.range_nlos_m, cor.range_los_m))
    assert np.array_equal(h["true_class"].sigma_m, np.where(nlos, cor.sigma_nlos_m, cor.sigma_los_m))
    assert np.array_equal(h["ceiling_sigma"].range_m, cor.range_mix_m)
    assert np.array_equal(h["ceiling_sigma"].sigma_m, ceil.sigma_m)
    assert np.array_equal(h["ceiling_ranges"].range_m, ceil.range_mean_m)
    assert np.array_equal(h["ceiling_ranges"].sigma_m, cor.sigma_mix_m)
    # plain inputs: no classifier reaches the estimators
    assert all(np.isnan(c.p_los).all() and c.classes is None for c in h.values())


def test_los_miss_is_lbcann_less_the_ceiling_on_los_rows_split_at_the_labs_reach() -> None:
    out = load_bench("accuracy_venue").los_miss_by_reach(_cascade(), _ceiling(), 7.0)
    assert out["inside"]["n"] == 1 and out["beyond"]["n"] == 1
    np.testing.assert_allclose(out["inside"]["mean_m"], 0.01 - 0.001)
    np.testing.assert_allclose(out["beyond"]["mean_m"], 0.05 - 0.001)
    np.testing.assert_allclose(out["beyond"]["rmse_m"], 0.049)
    none_beyond = load_bench("accuracy_venue").los_miss_by_reach(_cascade(), _ceiling(), 20.0)
    assert none_beyond["beyond"]["n"] == 0 and np.isnan(none_beyond["beyond"]["mean_m"])
    assert none_beyond["inside"]["n"] == 2
