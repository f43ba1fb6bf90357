"""Range-level baselines that need no learned model (BRIEF sec. 4): a constant offset per anchor, PM exclusion.

Both act on arrays before an estimator and rest on :mod:`calib.baselines` (the PM rule, the trimmed mean bias),
which models' baselines share; the learned baselines (the cascade, stationary-ANN) live in ``models``
and ANN fusion (a position-level correction) in :mod:`models.ann_fusion`.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

# the PM rule is shared with models' PM baseline; PM_RULE_DB is re-exported for fusion's callers
from calib.baselines import PM_RULE_DB, ConstantOffset, PmThreshold, mean_bias
from calib.errors import InputError

__all__ = ["PM_RULE_DB", "ConstantOffset", "fit_constant_offset", "pm_exclusion_mask", "tune_pm_threshold"]

log = logging.getLogger(__name__)


def fit_constant_offset(
    anchor: NDArray, range_m: NDArray[np.float64], true_range_m: NDArray[np.float64], *, per_anchor: bool = True,
    min_rows: int = 20, trim_m: float | None = 1.0,
) -> ConstantOffset:
    """Mean bias (range - truth), pooled and per anchor with at least ``min_rows`` labelled ranges.

    Ranges more than ``trim_m`` from the median bias are left out of the fit: a radio's gross faults (negative or
    100 m ranges, as in RCV) are not its antenna delay, and a few of them would move a mean by decimetres.
    """
    r = np.asarray(range_m, dtype=np.float64)
    tr = np.asarray(true_range_m, dtype=np.float64)
    a = np.asarray([str(x) for x in anchor], dtype=object)
    ok = np.isfinite(r) & np.isfinite(tr)
    if not np.any(ok):
        raise InputError("no labelled ranges (range_m and true_range_m) to fit an offset on")
    fit = mean_bias(a[ok] if per_anchor else None, r[ok] - tr[ok], min_rows=min_rows, trim_m=trim_m)
    if fit.n_gross:
        log.info("constant offset: %d of %d labelled ranges are gross faults, left out", fit.n_gross, int(ok.sum()))
    off = ConstantOffset.of_mean_bias(fit)
    log.info("constant offset: pooled %.4f m over %d ranges, %d anchors of their own", off.global_m, off.n_rows,
             len(off.anchor_m))
    return off


def pm_exclusion_mask(pm_db: NDArray[np.float64], *, threshold_db: float = PM_RULE_DB) -> NDArray[np.bool_]:
    """(N,) True where a range is kept: PM at or below the threshold. A range without PM (no FPPL) is kept."""
    return ~PmThreshold(threshold_db).predict_nlos(pm_db)


def tune_pm_threshold(
    pm_db: NDArray[np.float64], nlos: NDArray, *, candidates_db: NDArray[np.float64] | None = None
) -> float:
    """The PM threshold that best separates labelled LoS (0) from NLoS (1) on training data (max accuracy): see
    :meth:`calib.baselines.PmThreshold.tune`."""
    return PmThreshold.tune(pm_db, nlos, candidates_db=candidates_db).threshold_db
