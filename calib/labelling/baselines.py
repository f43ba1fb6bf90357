"""The parts of the range baselines (BRIEF sec. 4) that both ``models`` and ``fusion`` use.

- The PM threshold rule: NLoS where PM = RSS - FPPL exceeds a threshold, either the fixed 6 dB rule (DecaWave
  APS006) or the threshold that classifies labelled training rows best. A range without PM is never called NLoS.
- The mean bias (range - truth) pooled and by key (anchor), with the gross faults around the median left out on
  request.
- The constant offset built on it: per class and anchor for the model evaluation, per anchor for ``oluc localize``
  (``fusion.baselines.fit_constant_offset``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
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


@dataclass(frozen=True)
class ConstantOffset:
    """Mean bias (raw - true range, m) fitted on training rows: pooled, by anchor, and, where labels were given, by
    class and by class and anchor. An anchor (or class) training did not see falls back to the pooled offset.

    Applied as ``range - offset`` (antenna-delay calibration); applying a per-class offset needs a class, from the
    true label (an oracle) or a classifier's decision.
    """

    global_m: float
    anchor_m: Mapping[str, float] = field(default_factory=dict)       # anchor -> offset, classes pooled
    class_m: Mapping[str, float | None] = field(default_factory=dict)  # "los"/"nlos" -> offset (None: absent)
    class_anchor_m: Mapping[str, Mapping[str, float]] = field(default_factory=dict)  # class -> anchor -> offset
    n_rows: int = field(default=0, compare=False)  # rows the pooled mean is over (not in the model file)

    @classmethod
    def fit(cls, bias_m: NDArray, nlos: NDArray, anchor: NDArray) -> "ConstantOffset":
        """bias_m, nlos (0/1), anchor: (N,) training rows (all labelled, with truth; a non-finite bias is left out).

        No gross-fault trimming here: around the pooled median it would cut the NLoS rows' real bias of metres.
        """
        if len(bias_m) == 0:
            raise ValueError("cannot fit a constant offset on no rows")
        anchor = np.asarray([str(a) for a in anchor], dtype=object)
        bias_m = np.asarray(bias_m, dtype=np.float64)
        nlos = np.asarray(nlos)
        pooled = mean_bias(anchor, bias_m)
        class_m: dict[str, float | None] = {}
        class_anchor: dict[str, dict[str, float]] = {}
        for name, c in _CLASS_CODES:
            m = nlos == c
            cls_bias = mean_bias(anchor[m], bias_m[m]) if m.any() else None
            class_m[name] = None if cls_bias is None else cls_bias.pooled_m
            class_anchor[name] = {} if cls_bias is None else dict(cls_bias.by_key_m)
        return cls(global_m=pooled.pooled_m, anchor_m=dict(pooled.by_key_m), class_m=class_m,
                   class_anchor_m=class_anchor, n_rows=pooled.n_rows)

    @classmethod
    def of_mean_bias(cls, fit: MeanBias) -> "ConstantOffset":
        """The class-pooled offset of a :func:`mean_bias` fit keyed by anchor."""
        return cls(global_m=fit.pooled_m, anchor_m=dict(fit.by_key_m), n_rows=fit.n_rows)

    def offset_m(self, anchor: NDArray, nlos: NDArray | None = None, *, per_anchor: bool = True) -> NDArray[np.float64]:
        """The offset for each row.

        nlos: (N,) class to apply (0/1; from the truth or a classifier), or None for the class-pooled offset.
        per_anchor: use the anchor's own offset where training saw that anchor (in that class).
        """
        names = [str(a) for a in anchor]
        n = len(names)
        if nlos is None:
            if not per_anchor:
                return np.full(n, self.global_m)
            return np.array([self.anchor_m.get(a, self.global_m) for a in names], dtype=np.float64)
        out = np.empty(n)
        for name, c in _CLASS_CODES:
            base = self.class_m.get(name)
            base = self.global_m if base is None else base
            table = self.class_anchor_m.get(name, {})
            for i in np.flatnonzero(np.asarray(nlos) == c):
                out[i] = table.get(names[i], base) if per_anchor else base
        return out

    def apply(self, anchor: NDArray, range_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """``range - offset`` with each anchor's class-pooled offset."""
        return np.asarray(range_m, dtype=np.float64) - self.offset_m(anchor)

    def as_dict(self) -> dict:
        return {
            "global_m": self.global_m,
            "class_m": dict(self.class_m),
            "anchor_m": dict(self.anchor_m),
            "class_anchor_m": {k: dict(v) for k, v in self.class_anchor_m.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "ConstantOffset":
        return cls(
            global_m=float(d["global_m"]),
            class_m={k: (None if v is None else float(v)) for k, v in d["class_m"].items()},
            anchor_m={str(k): float(v) for k, v in d["anchor_m"].items()},
            class_anchor_m={k: {str(a): float(v) for a, v in t.items()} for k, t in d["class_anchor_m"].items()},
        )


# the label value of each class key (calib sits below models.classes, which spells the same pair)
_CLASS_CODES = (("los", 0), ("nlos", 1))
