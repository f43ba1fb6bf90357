"""Fitting what calibrates the cascade's outputs on the validation part: the temperature of p(LoS) and the mixture
guard (:mod:`models.guard`); and the expected calibration error that reports how well p(LoS) is calibrated."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear, minimize_scalar

from models.guard import KNOTS_P, MixtureGuard

# ln T is searched in [-LOG_T_LIMIT, LOG_T_LIMIT]: a temperature past e^3 would flatten any classifier to p = 0.5
LOG_T_LIMIT = 3.0
ECE_BINS = 10
# the guard keeps the combined LoS error on validation this far below raw's (relative), so that the margin, not
# luck, carries it to unseen links
LOS_MARGIN = 0.02
GUARD_BISECTIONS = 30


def _nll(logit_nlos: NDArray[np.float64], nlos: NDArray, temperature: float) -> float:
    z = logit_nlos / temperature
    # binary cross-entropy with logits, in the form that cannot overflow
    return float(np.mean(np.logaddexp(0.0, z) - nlos * z))


def fit_temperature(logit_nlos: NDArray[np.float64], nlos: NDArray) -> float:
    """The T minimising the validation NLL of sigmoid(logit / T) (temperature scaling); 1.0 without both classes."""
    z = np.asarray(logit_nlos, dtype=np.float64)
    y = np.asarray(nlos, dtype=np.float64)
    ok = np.isfinite(z) & (y >= 0)
    z, y = z[ok], y[ok]
    if len(np.unique(y)) < 2:
        return 1.0
    res = minimize_scalar(lambda s: _nll(z, y, math.exp(s)), bounds=(-LOG_T_LIMIT, LOG_T_LIMIT), method="bounded")
    return float(math.exp(res.x))


def expected_calibration_error(p_los: NDArray[np.float64], is_los: NDArray[np.bool_], *,
                               bins: int = ECE_BINS) -> float | None:
    """Row-weighted mean |share of LoS - mean p(LoS)| over ``bins`` equal-width bins of p(LoS); None on no rows."""
    p = np.asarray(p_los, dtype=np.float64)
    y = np.asarray(is_los, dtype=np.float64)
    ok = np.isfinite(p)
    p, y = p[ok], y[ok]
    if not len(p):
        return None
    idx = np.minimum((p * bins).astype(np.int64), bins - 1)
    n = np.bincount(idx, minlength=bins).astype(np.float64)
    gap = np.abs(np.bincount(idx, weights=y, minlength=bins) - np.bincount(idx, weights=p, minlength=bins))
    return float(gap.sum() / n.sum())


def _hats(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, K) piecewise-linear basis on the knots: w(p) = hats @ weights."""
    eye = np.eye(len(KNOTS_P))
    return np.column_stack([np.interp(p, KNOTS_P, eye[k]) for k in range(len(KNOTS_P))])


def fit_guard(p_los: NDArray[np.float64], bias_los_m: NDArray[np.float64], bias_nlos_m: NDArray[np.float64],
              true_bias_m: NDArray[np.float64], nlos: NDArray) -> MixtureGuard:
    """The guard that fits the validation rows best, each class weighted by its raw mean squared error (each class's
    relative gain counts alike, so that a few hundred LoS rows are not outweighed by thousands of NLoS ones), then
    scaled down as a whole until the combined LoS error is below raw's by :data:`LOS_MARGIN`.

    One scale for every knot, not the LoS bound imposed knot by knot: on Fontaine IIoT19's held-out links the
    knot-by-knot fit met the bound on validation and missed it out of sample (combined LoS 0.140 m against raw
    0.130 m); the scaled fit kept it (0.126 m).

    bias_*_m: each regressor's predicted bias (raw - its range); true_bias_m: raw - truth; all (N,).
    """
    p = np.asarray(p_los, dtype=np.float64)
    b_l, b_n, y = (np.asarray(a, dtype=np.float64) for a in (bias_los_m, bias_nlos_m, true_bias_m))
    c = np.asarray(nlos)
    ok = np.isfinite(p) & np.isfinite(b_l) & np.isfinite(b_n) & np.isfinite(y) & (c >= 0)
    p, b_l, b_n, y, c = p[ok], b_l[ok], b_n[ok], y[ok], c[ok]
    if not np.any(c == 0) or not np.any(c == 1):
        return MixtureGuard(KNOTS_P, (1.0,) * len(KNOTS_P))
    row_w = np.empty(len(y))
    for k in (0, 1):
        m = c == k
        row_w[m] = 1.0 / (m.sum() * max(float(np.mean(y[m] ** 2)), 1e-12))
    sw = np.sqrt(row_w)
    d = (1.0 - p) * (b_n - b_l)       # what the NLoS share moves the bias estimate by, at w = 1
    weights = lsq_linear(_hats(p) * (d * sw)[:, None], (y - b_l) * sw, bounds=(0.0, 1.0)).x
    los = c == 0
    shift_los = (_hats(p[los]) @ weights) * d[los]
    bound = float(np.mean(y[los] ** 2)) * (1.0 - LOS_MARGIN) ** 2

    def los_mse(scale: float) -> float:
        e = y[los] - b_l[los] - scale * shift_los
        return float(np.mean(e * e))

    scale = 1.0
    if los_mse(1.0) > bound:
        lo, hi = 0.0, 1.0
        for _ in range(GUARD_BISECTIONS):  # the largest scale in [0, 1] that meets the bound (0: LBCANN alone)
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if los_mse(mid) <= bound else (lo, mid)
        scale = lo
    return MixtureGuard(KNOTS_P, tuple(float(np.clip(w * scale, 0.0, 1.0)) for w in weights))
