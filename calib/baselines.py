"""The parts of the range baselines (BRIEF sec. 4) that both ``models`` and ``fusion`` use.

- The PM threshold rule: NLoS where PM = RSS - FPPL exceeds a threshold, either the fixed 6 dB rule (DecaWave
  APS006) or the threshold that classifies labelled training rows best. A range without PM is never called NLoS.
- The mean bias (range - truth) pooled and by key (anchor), with the gross faults around the median left out on
  request.

``models.baselines`` builds the per-class and per-anchor offsets of the model evaluation on these, and
``fusion.baselines`` the per-anchor offset and PM exclusion of ``oluc localize``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError

log = logging.getLogger(__name__)

PM_RULE_DB = 6.0  # DecaWave APS006: above about 6 dB the first path is weak, a hint of NLoS


@dataclass(frozen=True)
class PmThreshold:
    """NLoS where pm_db > threshold_db."""

    threshold_db: float

    @classmethod
    def fixed(cls) -> "PmThreshold":
        return cls(PM_RULE_DB)

    @classmethod
    def tune(
        cls, pm_db: NDArray, nlos: NDArray, *, candidates_db: NDArray[np.float64] | None = None
    ) -> "PmThreshold":
        """The threshold with the best accuracy on labelled rows (nlos 0 or 1; rows with nlos < 0 or no PM are
        left out).

        Without ``candidates_db`` the threshold lies midway between neighbouring distinct PM values (below the
        smallest where calling every row NLoS is best, at the largest where calling every row LoS is); with it, the
        best of those candidates. Ties in accuracy go to the lowest threshold (among candidates, to the first given).
        """
        pm = np.asarray(pm_db, dtype=np.float64)
        lab = np.asarray(nlos)
        ok = np.isfinite(pm) & (lab >= 0)
        if not np.any(ok):
            raise InputError("no labelled ranges with PM to tune a threshold on")
        order = np.argsort(pm[ok], kind="stable")
        pm_s, y_s = pm[ok][order], (lab[ok] == 1)[order]
        n = len(pm_s)
        # a threshold with i rows at or below it calls those LoS and the others NLoS; the sort makes every
        # threshold's accuracy two look-ups, O(n log n) in all
        n_nlos_below = np.concatenate([[0], np.cumsum(y_s)])

        def n_correct(i: NDArray[np.int64]) -> NDArray[np.int64]:
            return (i - n_nlos_below[i]) + (n_nlos_below[n] - n_nlos_below[i])

        if candidates_db is not None:
            cands = np.asarray(candidates_db, dtype=np.float64)
            if cands.size == 0:
                raise InputError("no candidate PM thresholds to tune on")
            return cls(float(cands[int(np.argmax(n_correct(np.searchsorted(pm_s, cands, side="right"))))]))
        idx = np.arange(n + 1)
        valid = np.ones(n + 1, dtype=bool)
        valid[1:n] = pm_s[1:] > pm_s[:-1]  # a split between equal values is no threshold
        i = int(np.argmax(np.where(valid, n_correct(idx), -1)))
        if i == 0:
            return cls(float(pm_s[0]) - 1.0)
        if i == n:
            return cls(float(pm_s[-1]))
        lo, hi = float(pm_s[i - 1]), float(pm_s[i])
        mid = 0.5 * (lo + hi)
        # neighbouring floats: the midpoint can round up onto hi, which would call hi LoS
        return cls(mid if mid < hi else lo)

    def predict_nlos(self, pm_db: NDArray) -> NDArray[np.bool_]:
        """(N,) True where a range is called NLoS; NaN PM (no FPPL) is False."""
        return np.asarray(pm_db, dtype=np.float64) > self.threshold_db


@dataclass(frozen=True)
class MeanBias:
    """Mean bias (m) of the rows a fit kept: pooled, and by key for the keys with enough rows."""

    pooled_m: float
    by_key_m: Mapping[str, float]
    n_rows: int  # rows the means are over
    n_gross: int  # rows left out as gross faults


def gross_faults(bias_m: NDArray[np.float64], *, trim_m: float) -> NDArray[np.bool_]:
    """(N,) True where a bias is more than ``trim_m`` from the median of the finite biases.

    A radio's gross faults (negative or 100 m ranges, as in RCV) are not its antenna delay, and a few of them would
    move a mean by decimetres; the median is what they do not move. A non-finite bias is never a gross fault.
    """
    b = np.asarray(bias_m, dtype=np.float64)
    fin = np.isfinite(b)
    if not np.any(fin):
        return np.zeros(b.shape, dtype=bool)
    return fin & (np.abs(b - float(np.median(b[fin]))) > trim_m)


def mean_bias(
    keys: NDArray | None, bias_m: NDArray[np.float64], *, min_rows: int = 1, trim_m: float | None = None
) -> MeanBias:
    """The mean of the finite biases, pooled and per distinct key (``str(key)``) with at least ``min_rows`` rows.

    keys: (N,) key of each row (an anchor id), or None for the pooled mean only. trim_m: leave out the gross
    faults (:func:`gross_faults`) first; None keeps every row.
    """
    b = np.asarray(bias_m, dtype=np.float64)
    ok = np.isfinite(b)
    if not np.any(ok):
        raise InputError("no finite bias to fit a mean bias on")
    n_gross = 0
    if trim_m is not None:
        gross = gross_faults(b, trim_m=trim_m)
        n_gross = int(gross.sum())
        ok &= ~gross
        if not np.any(ok):
            raise InputError(f"every one of {n_gross} biases is more than {trim_m} m from their median")
    sel_b = b[ok]
    by_key: dict[str, float] = {}
    if keys is not None:
        k = np.asarray(keys)
        if k.shape != b.shape:
            raise InputError(f"{k.size} keys for {b.size} biases")
        sel_k = k[ok]
        for key in np.unique(sel_k):
            rows = sel_k == key
            if int(rows.sum()) >= min_rows:
                by_key[str(key)] = float(np.mean(sel_b[rows]))
    return MeanBias(float(np.mean(sel_b)), by_key, int(ok.sum()), n_gross)
