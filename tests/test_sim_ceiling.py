"""The per-range ceiling (calib.sim.ceiling): what a perfect per-range corrector would output on a simulated run."""

from __future__ import annotations

import numpy as np

from calib.sim.ceiling import per_range_ceiling
from calib.sim.radio import DEFAULT_PROFILE
from calib.sim.run import simulate
from calib.uwbcsv import read_uwb_csv


def test_with_every_noise_off_the_ceiling_is_the_true_range(tmp_path) -> None:
    c = per_range_ceiling("lab-nlos", seed=3, minutes=0.5, profile=DEFAULT_PROFILE.noiseless())
    assert len(c.labels) > 500
    np.testing.assert_allclose(c.range_mean_m, c.labels.true_range_m, atol=1e-9)
    np.testing.assert_allclose(c.range_median_m, c.labels.true_range_m, atol=1e-9)


def test_the_ceiling_keeps_only_what_no_reading_reveals(tmp_path) -> None:
    c = per_range_ceiling("lab-nlos", seed=3, minutes=0.5)
    lab = c.labels
    # The rows are those of the session the same seed simulates.
    simulate("lab-nlos", tmp_path / "run", seed=3, minutes=0.5)
    np.testing.assert_array_equal(read_uwb_csv(tmp_path / "run" / "labels.uwb.csv").range_m, lab.range_m)
    truth, nlos = lab.true_range_m, lab.nlos == 1
    assert 0.1 < nlos.mean() < 0.9
    clean = np.abs(lab.range_m - truth) < 1.0  # gross outliers stay in the ceiling too (their levels look good)
    err_raw, err_mean = lab.range_m - truth, c.range_mean_m - truth
    rms = lambda e, rows: float(np.sqrt(np.mean(e[rows & clean] ** 2)))  # noqa: E731
    # LoS: white noise (0.021 m, more on weak first paths) and the multipath field (0.017 m) remain.
    assert rms(err_mean, ~nlos) < 0.05 < rms(err_raw, ~nlos)
    # NLoS: the conditional mean removes the expected excess, so the residual is centred, and smaller than raw.
    assert abs(np.mean(err_mean[nlos & clean])) < 0.03 < np.mean(err_raw[nlos & clean])
    assert rms(err_mean, nlos) < rms(err_raw, nlos)
    # The median version leaves the late excess's lognormal tail: it reads long on average.
    assert np.mean((c.range_median_m - truth)[nlos & clean]) > np.mean(err_mean[nlos & clean])
    # Its sigma is exact: about 95 % of the residuals within 2 sigma (NLoS residuals are skewed, hence the band).
    z = np.abs(err_mean[clean]) / c.sigma_m[clean]
    assert 0.9 < np.mean(z < 2.0) < 0.99
