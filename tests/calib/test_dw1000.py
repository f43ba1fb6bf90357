from __future__ import annotations

import math

import numpy as np
import pytest

from calib.records import dw1000


def test_formulas_match_the_user_manual_by_hand():
    f1, f2, f3, c, n = 8000.0, 9000.0, 7000.0, 6000.0, 1000.0
    for prf, a in ((16, 113.77), (64, 121.74)):
        assert dw1000.fppl_dbm(f1, f2, f3, n, prf) == pytest.approx(10 * math.log10((f1**2 + f2**2 + f3**2) / n**2) - a)
        assert dw1000.rss_dbm(c, n, prf) == pytest.approx(10 * math.log10(c * 2**17 / n**2) - a)


def test_inverses_give_back_the_registers():
    rss = np.array([-75.0, -90.0, -100.0])
    n = np.array([1000.0, 1024.0, 900.0])
    for prf in (16, 64):
        np.testing.assert_allclose(dw1000.rss_dbm(dw1000.cir_pwr_for(rss, n, prf), n, prf), rss)
        s = dw1000.fp_ampl_sum_sq_for(rss - 3, n, prf)
        np.testing.assert_allclose(dw1000.fppl_dbm(np.sqrt(s), 0, 0, n, prf), rss - 3)


def test_high_power_correction_applies_above_minus_88_only():
    n = 1000.0
    for prf, k in ((16, 2.3334), (64, 1.1667)):
        c_hi = dw1000.cir_pwr_for(-80.0, n, prf)
        c_lo = dw1000.cir_pwr_for(-95.0, n, prf)
        assert dw1000.rss_dbm(c_hi, n, prf, high_power_correction=True) == pytest.approx(-80.0 + 8.0 * k)
        assert dw1000.rss_dbm(c_lo, n, prf, high_power_correction=True) == pytest.approx(-95.0)


def test_zero_register_or_unknown_prf_is_nan_not_minus_inf():
    assert math.isnan(float(dw1000.rss_dbm(0.0, 1000, 64)))
    assert math.isnan(float(dw1000.rss_dbm(100.0, 1000, 32)))
    assert math.isnan(float(dw1000.fppl_dbm(1, 1, 1, 0, 16)))
