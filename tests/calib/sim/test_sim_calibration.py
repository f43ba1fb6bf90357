"""The frozen default radio profile against Fontaine IIoT19, and the pin that keeps it frozen.

Tolerances (pooled over seeds 0-4, each IIoT19 link replayed with its distance, heights, class and sample count):
bias mean within 0.02 m and bias RMSE within 15 % of IIoT19's per class; every PM quantile from 5 % to 95 % within
1.25 dB per class. Across other seed pools the worst deviations seen were 0.015 m, 13 % and 1.2 dB.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib.sim.calibration import (
    DEFAULT_HALL,
    PM_QUANTILES,
    class_stats,
    format_table,
    iiot19_links,
    main,
    simulate_links,
    simulate_pooled,
)
from calib.sim.radio import DEFAULT_PROFILE
from calib.sim.run import DEFAULT_RIG

BIAS_MEAN_TOL_M = 0.02
RMSE_REL_TOL = 0.15
PM_TOL_DB = 1.25


@pytest.fixture(scope="module")
def iiot19(fontaine_dir):
    return iiot19_links(fontaine_dir)


def test_iiot19_reads_as_the_data_readme_says(iiot19):
    s = class_stats(iiot19)
    assert (s["los"]["n"], s["nlos"]["n"]) == (5022, 12138)
    assert s["los"]["bias_rmse_m"] == pytest.approx(0.130, abs=0.0005)
    assert s["nlos"]["bias_rmse_m"] == pytest.approx(0.440, abs=0.0005)
    assert len(np.unique(iiot19.table.group)) == 248
    assert np.all(np.isfinite(iiot19.z_tag_m)) and np.all(np.isfinite(iiot19.z_anchor_m))


def test_default_profile_reproduces_iiot19_statistics(iiot19):
    real = class_stats(iiot19)
    sim = class_stats(simulate_pooled(iiot19))
    print("\n" + format_table(real, sim))
    for cls in ("los", "nlos"):
        r, s = real[cls], sim[cls]
        assert abs(s["bias_mean_m"] - r["bias_mean_m"]) <= BIAS_MEAN_TOL_M, cls
        assert abs(s["bias_rmse_m"] / r["bias_rmse_m"] - 1.0) <= RMSE_REL_TOL, cls
        for q in PM_QUANTILES:
            key = f"pm_q{round(q * 100):02d}"
            assert abs(s[key] - r[key]) <= PM_TOL_DB, (cls, key)
    # The structure, not only the moments: LoS ranges read short as PM grows (IIoT19: -0.47), NLoS ones do not
    # follow PM (IIoT19: -0.03); NLoS is weaker in both powers.
    assert sim["los"]["corr_bias_pm"] < -0.3 and abs(sim["nlos"]["corr_bias_pm"]) < 0.25
    assert sim["nlos"]["rss_q50"] < sim["los"]["rss_q50"] - 4.0
    assert sim["nlos"]["fppl_q50"] < sim["los"]["fppl_q50"] - 8.0


def test_a_profile_far_from_the_fit_fails_the_same_tolerances(iiot19):
    # The tolerances can fail: with no NLoS excess the NLoS bias is far from IIoT19's.
    real = class_stats(iiot19)
    off = dataclasses.replace(DEFAULT_PROFILE, late_at_10db_m=0.0)
    sim = class_stats(simulate_links(iiot19, profile=off, seed=0))
    assert abs(sim["nlos"]["bias_mean_m"] - real["nlos"]["bias_mean_m"]) > BIAS_MEAN_TOL_M


def test_calibration_command_prints_the_table(fontaine_dir, capsys):
    assert main(["--data", str(fontaine_dir), "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "bias_rmse_m" in out and "pm_q50" in out and "IIoT19" in out


# The frozen profile. Later issues measure against it: changing a value here needs a new fit, a new PROFILE.md
# and a reason, not a failing benchmark.
FROZEN_RADIO = {
    "channel": 1, "prf_mhz": 64, "p1m_dbm": -63.7, "path_loss_exponent": 2.0, "shadowing_std_db": 2.0,
    "shadowing_corr_m": 2.0, "multipath_gain_median_db": 1.5, "multipath_gain_log_sd": 1.27, "multipath_corr_m": 0.6,
    "pattern_axis_loss_db": 10.0, "pattern_back_loss_db": 5.8, "pattern_total_fraction": 0.63, "rss_noise_db": 0.65,
    "fppl_noise_db": 0.75, "compress_levels": True, "antenna_delay_offset_m": -0.011, "level_bias": True,
    "fp_ratio_bias_m_per_db": -0.025, "ground_bias_m": 0.1, "pulse_width_m": 0.6, "multipath_bias_std_m": 0.017,
    "multipath_bias_corr_m": 0.3, "nlos_total_fraction": 0.67, "late_at_10db_m": 0.255, "late_fp_loss_exponent": 0.5,
    "late_log_sd": 0.76, "late_jitter_log_sd": 0.25, "late_corr_m": 0.5, "max_fp_loss_db": 40.0,
    "geometric_delay": True, "body_fp_loss_db_per_m": 45.0, "torso_radius_m": 0.19, "torso_top_m": 1.45,
    "head_radius_m": 0.1, "head_top_m": 1.75,
    "materials": {
        "plywood": {"fp_loss_db_per_m": 70.0, "eps_r": 2.0},
        "drywall": {"fp_loss_db_per_m": 35.0, "eps_r": 1.5},
        "concrete": {"fp_loss_db_per_m": 90.0, "eps_r": 6.0},
        "partition": {"fp_loss_db_per_m": 60.0, "eps_r": 1.6},
        "plastic_barrier": {"fp_loss_db_per_m": 35.0, "eps_r": 3.0},
        "metal": {"fp_loss_db_per_m": 2000.0, "eps_r": 1.0},
        "shelving": {"fp_loss_db_per_m": 8.0, "eps_r": 1.3},  # hall-8 only: no earlier scenario uses it
    },
    "range_noise_m": 0.021, "noise_knee_fppl_dbm": -106.0, "outlier_prob": 0.0005, "outlier_min_m": 0.5,
    "outlier_max_m": 8.0, "dropout_prob": 0.01, "sensitivity_fppl_dbm": -115.0, "sensitivity_width_db": 1.5,
    "range_resolution_m": 299_792_458.0 / (128 * 499.2e6), "rxpacc_ref": 295.0, "rxpacc_ref_fppl_dbm": -82.0,
    "rxpacc_db_per_decade": 25.0, "rxpacc_max": 1520, "rxpacc_log_sd": 0.1,
}
FROZEN_RIG = {
    "mocap_rate_hz": 120.0, "mocap_jitter_m": 0.0002, "mocap_lost_per_s": 0.05, "mocap_lost_mean_s": 0.15,
    "ranging_rate_hz": 10.0, "tdma_jitter_s": 0.0004, "tag_clock_ppm_max": 20.0, "host_offset_s": (0.15, 0.6),
    "host_drift_ppm_max": 40.0, "serial_latency_s": 0.0025, "serial_latency_jitter_s": 0.0007,
    "corrupt_line_prob": 0.0001, "tape_error_m": 0.015, "tape_height_error_m": 0.01,
}
FROZEN_HALL = {"fp_loss_shape": 4.5, "fp_loss_scale_db": 3.2}


def test_the_default_profile_is_frozen():
    assert dataclasses.asdict(DEFAULT_PROFILE) == FROZEN_RADIO
    assert dataclasses.asdict(DEFAULT_RIG) == FROZEN_RIG
    assert dataclasses.asdict(DEFAULT_HALL) == FROZEN_HALL


def test_noiseless_switches_off_noise_and_bias_only():
    quiet = dataclasses.asdict(DEFAULT_PROFILE.noiseless())
    changed = {k for k in FROZEN_RADIO if quiet[k] != FROZEN_RADIO[k]}
    assert changed <= {
        "shadowing_std_db", "multipath_gain_log_sd", "rss_noise_db", "fppl_noise_db", "antenna_delay_offset_m",
        "level_bias", "fp_ratio_bias_m_per_db", "ground_bias_m", "multipath_bias_std_m", "late_at_10db_m",
        "late_jitter_log_sd", "geometric_delay", "range_noise_m", "outlier_prob", "dropout_prob",
        "sensitivity_fppl_dbm", "range_resolution_m", "rxpacc_log_sd",
    }
    assert quiet["materials"] == FROZEN_RADIO["materials"] and quiet["p1m_dbm"] == FROZEN_RADIO["p1m_dbm"]
