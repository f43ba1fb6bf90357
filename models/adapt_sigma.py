"""Calibrating the sigma a cascade hands the estimators to a new site (part of ``oluc adapt``).

The smoother weighs each range by the sigma the cascade gives it: the combined one, which mixes LBCANN's and
NBCANN's sigma heads by p(LoS) (or routes to one of them). What moves here: the shift of each sigma head's log
output (two parameters, d_los and d_nlos), ridge toward no shift.

What they are fitted to: not single residuals but their means over blocks of :data:`BLOCK_S` of one link (one
walk, one anchor), each against the sigma the block's mean would have if its errors were independent
(sqrt(mean sigma^2 / n)). The smoother averages a link's ranges over about that time, so what matters is how well
the sigma predicts the error of such an average: the excess path of a blocked range persists for seconds and does
not average out, white noise does. Fitted to single residuals, the likelihood hardly moves the sigmas (on the
simulated venue walks the shifts were 0.76 and 0.91 from pseudo-labels, and the localization did not improve);
fitted to block means, it widens the NLoS head against the LoS one. Every labelled row counts whatever its class:
the estimators see ranges as they come. Residuals over :data:`FAULT_M` are faults, which the estimators' robust
kernels handle; left in, a handful of them would set the sigma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from calib.records.correction import ClassRanges
from models.cascade import CascadeModel, CascadeOutput, mixture, route

FAULT_M = 1.0
BLOCK_S = 1.0
MAX_SHIFT = 3.0


@dataclass(frozen=True, eq=False)
class SigmaRows(ClassRanges):
    """What the combined sigma depends on, per labelled row: p(LoS), each class's range and sigma (m), the true
    range (m), the block the row's residual is averaged in (:func:`time_blocks`), and the p the model's mixture is
    taken at (:meth:`models.cascade.CascadeModel.mixture_weight`; None: p(LoS) itself)."""

    true_range_m: NDArray[np.float64]
    block: NDArray[np.int64]
    p_mixture: NDArray[np.float64] | None = None

    @classmethod
    def of(cls, out: CascadeOutput, true_range_m: NDArray[np.float64], block: NDArray[np.int64], *,
           p_mixture: NDArray[np.float64] | None = None) -> "SigmaRows":
        return cls(out.p_los, out.range_los_m, out.sigma_los_m, out.range_nlos_m, out.sigma_nlos_m,
                   np.asarray(true_range_m, dtype=np.float64), np.asarray(block, dtype=np.int64), p_mixture)

    def __len__(self) -> int:
        return len(self.p_los)


def combined(rows: SigmaRows, d: NDArray[np.float64], *, combine: str, p_threshold: float
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The combined range and sigma (m) with each sigma head's log output shifted by d = (d_los, d_nlos): the
    model's own rule, its guarded mixture included, so that the shifts are fitted to the sigma the estimators get."""
    s_l = rows.sigma_los_m * math.exp(float(d[0]))
    s_n = rows.sigma_nlos_m * math.exp(float(d[1]))
    if combine == "mixture":
        p = rows.p_los if rows.p_mixture is None else rows.p_mixture
        return mixture(p, rows.range_los_m, s_l, rows.range_nlos_m, s_n)
    return route(rows.p_los, rows.range_los_m, s_l, rows.range_nlos_m, s_n, p_threshold=p_threshold)


def time_blocks(groups: NDArray, anchors: NDArray, t_s: NDArray[np.float64], *, block_s: float = BLOCK_S
                ) -> NDArray[np.int64]:
    """(N,) block id of each row: one per group (walk), anchor and span of ``block_s`` seconds."""
    key = np.array([f"{g}|{a}|{int(np.floor(t / block_s))}" for g, a, t in zip(groups, anchors, t_s)], dtype=object)
    return np.unique(key, return_inverse=True)[1].astype(np.int64)


def nll(rows: SigmaRows, d: NDArray[np.float64], *, combine: str, p_threshold: float) -> NDArray[np.float64]:
    """Per row, its share of its block's Gaussian negative log-likelihood (up to a constant): the block's mean
    residual of the combined range against the sigma of a mean of independent errors."""
    r, s = combined(rows, d, combine=combine, p_threshold=p_threshold)
    _, inv = np.unique(rows.block, return_inverse=True)
    n = np.bincount(inv).astype(np.float64)
    mean_e = np.bincount(inv, r - rows.true_range_m) / n
    var = np.bincount(inv, s * s) / (n * n)
    per_block = 0.5 * np.log(var) + 0.5 * mean_e * mean_e / var
    return (per_block / n)[inv]


def fit_shift(rows: SigmaRows, penalty: float, *, combine: str, p_threshold: float) -> NDArray[np.float64]:
    """(d_los, d_nlos) minimising the summed :func:`nll` plus penalty * n / 2 * |d|^2 (L-BFGS-B from no shift,
    each within +-:data:`MAX_SHIFT`)."""
    if not len(rows):
        return np.zeros(2)
    lam = penalty * len(rows)

    def f(d: NDArray[np.float64]) -> float:
        return float(np.sum(nll(rows, d, combine=combine, p_threshold=p_threshold)) + 0.5 * lam * float(d @ d))

    # A shift beyond a factor e^3 (20) is no calibration but a head that has stopped meaning anything.
    res = minimize(f, np.zeros(2), method="L-BFGS-B", bounds=[(-MAX_SHIFT, MAX_SHIFT)] * 2)
    return np.asarray(res.x, dtype=np.float64)


def usable(rows: SigmaRows, *, combine: str, p_threshold: float) -> NDArray[np.bool_]:
    """Rows with every output finite and the residual of the unshifted combined range within :data:`FAULT_M`."""
    r, s = combined(rows, np.zeros(2), combine=combine, p_threshold=p_threshold)
    ok = np.isfinite(r) & np.isfinite(s) & (s > 0) & np.isfinite(rows.true_range_m)
    ok &= np.isfinite(rows.sigma_los_m) & np.isfinite(rows.sigma_nlos_m)
    return ok & (np.abs(np.where(ok, r - rows.true_range_m, np.inf)) <= FAULT_M)


def rows_for(model: CascadeModel, x: NDArray[np.float64], true_range_m: NDArray[np.float64],
             block: NDArray[np.int64]) -> SigmaRows:
    """The sigma problem's rows for features ``x`` (float64 inference, so the fit is reproducible)."""
    out = model.predict(x, exact=True)
    return SigmaRows.of(out, true_range_m, block, p_mixture=model.mixture_weight(out.p_los))
