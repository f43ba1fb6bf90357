"""DW1000 register values to received powers (DW1000 user manual sec. 4.7; arduino-dw1000 DW1000.cpp).

FPPL = 10 log10((F1^2 + F2^2 + F3^2) / N^2) - A and RSS = 10 log10(C * 2^17 / N^2) - A, with A set by the PRF.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

# The constant A of the power formulas, by pulse repetition frequency (MHz).
A_DB: dict[int, float] = {16: 113.77, 64: 121.74}
# arduino-dw1000 linearises the estimate above -88 dBm, where the DW1000's power estimate saturates.
HIGH_POWER_K: dict[int, float] = {16: 2.3334, 64: 1.1667}
HIGH_POWER_KNEE_DBM = -88.0

# What a DW1000 can report, so that a corrupted number (1e300, a cut field) is an error and not a measurement.
# Powers: the radio transmits at most about -14 dBm (-41.3 dBm/MHz over 500 MHz) and the register formulas cannot
# exceed about -13 dBm (16-bit registers, RXPACC >= 1), so a received power above 0 dBm is no measurement; below
# -150 dBm lies far under the receiver's sensitivity (about -105 dBm) and under the formulas' floor (-143 dBm for a
# CIR_PWR of 1). The public data sets lie within -115 .. -58 dBm.
POWER_DBM_LIMITS = (-150.0, 0.0)
# Ranges on the serial line: the DW1000's link budget ends at a few hundred metres, and a range below -1 m is no
# antenna-delay error but a failed exchange; the tracker counts such a line as bad (the recording keeps its bytes).
LINE_RANGE_M_LIMITS = (-1.0, 1000.0)
# Ranges in a UWB CSV (a data set): failed exchanges are data there. RCV-inha, a public DW1000 set the project
# imports, holds 56 ranges from -143.07 to -1.16 m that its importer keeps on purpose; so the lower limit is the
# upper one mirrored, and only what no exchange within the link budget gives (|range| > 1 km, 1e300) is an error.
CSV_RANGE_M_LIMITS = (-1000.0, 1000.0)
# RXPACC counts the preamble symbols accumulated: 0 means nothing was received and both power formulas divide by it.
RXPACC_MIN = 1.0


def _a_db(prf_mhz: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.full(prf_mhz.shape, np.nan)
    for prf, a in A_DB.items():
        out[prf_mhz == prf] = a
    return out


def _k(prf_mhz: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.full(prf_mhz.shape, np.nan)
    for prf, k in HIGH_POWER_K.items():
        out[prf_mhz == prf] = k
    return out


def _correct(p_dbm: NDArray[np.float64], prf_mhz: NDArray[np.float64]) -> NDArray[np.float64]:
    above = p_dbm > HIGH_POWER_KNEE_DBM
    return np.where(above, p_dbm + (p_dbm - HIGH_POWER_KNEE_DBM) * _k(prf_mhz), p_dbm)


def _log_power(num: NDArray[np.float64], rxpacc: NDArray[np.float64]) -> NDArray[np.float64]:
    # A zero register (seen in IIoT20: CIRpower = 0) means "not measured", not -inf dBm.
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = num / (rxpacc * rxpacc)
        out = np.atleast_1d(10.0 * np.log10(ratio)).astype(np.float64)
    out[~np.isfinite(out)] = np.nan
    return out.reshape(np.shape(ratio))


def fppl_dbm(
    fp_ampl1: ArrayLike,
    fp_ampl2: ArrayLike,
    fp_ampl3: ArrayLike,
    rxpacc: ArrayLike,
    prf_mhz: ArrayLike,
    *,
    high_power_correction: bool = False,
) -> NDArray[np.float64]:
    """First-path power, dBm. Inputs broadcast; an unknown PRF or zero register gives NaN."""
    f1, f2, f3, n, prf = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (fp_ampl1, fp_ampl2, fp_ampl3, rxpacc, prf_mhz)))
    p = _log_power(f1 * f1 + f2 * f2 + f3 * f3, n) - _a_db(prf)
    return _correct(p, prf) if high_power_correction else p


def rss_dbm(
    cir_pwr: ArrayLike,
    rxpacc: ArrayLike,
    prf_mhz: ArrayLike,
    *,
    high_power_correction: bool = False,
) -> NDArray[np.float64]:
    """Receive (total) power, dBm. Inputs broadcast; an unknown PRF or zero register gives NaN."""
    c, n, prf = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (cir_pwr, rxpacc, prf_mhz)))
    p = _log_power(c * 2.0**17, n) - _a_db(prf)
    return _correct(p, prf) if high_power_correction else p


def cir_pwr_for(rss_dbm_: ArrayLike, rxpacc: ArrayLike, prf_mhz: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`rss_dbm` (uncorrected): the CIR_PWR register that gives this RSS."""
    r, n, prf = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (rss_dbm_, rxpacc, prf_mhz)))
    return 10.0 ** ((r + _a_db(prf)) / 10.0) * n * n / 2.0**17


def fp_ampl_sum_sq_for(fppl_dbm_: ArrayLike, rxpacc: ArrayLike, prf_mhz: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`fppl_dbm` (uncorrected): F1^2 + F2^2 + F3^2 that gives this FPPL."""
    f, n, prf = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (fppl_dbm_, rxpacc, prf_mhz)))
    return 10.0 ** ((f + _a_db(prf)) / 10.0) * n * n
