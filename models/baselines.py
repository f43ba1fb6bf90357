"""Baselines reported beside the cascade (BRIEF sec. 4), fitted on the same training rows.

- Constant offset: the mean bias per class, per anchor, and per class and anchor (antenna-delay calibration). An
  anchor unseen in training falls back to the class (or global) offset. Applying a per-class offset needs a class:
  the true label (an oracle, the figure the issue quotes) or a classifier's decision.
- PM threshold: NLoS where PM = RSS - FPPL exceeds a threshold, either the fixed 6 dB rule (DecaWave APS006) or the
  threshold that classifies the training rows best. As a ranging method it drops the ranges it calls NLoS.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

# the PM rule is shared with fusion's PM exclusion; re-exported here under the names models' callers use
from calib.baselines import PM_RULE_DB as FIXED_PM_THRESHOLD_DB
from calib.baselines import PmThreshold, mean_bias

__all__ = ["FIXED_PM_THRESHOLD_DB", "ConstantOffset", "PmThreshold"]


@dataclass(frozen=True)
class ConstantOffset:
    """Mean bias (raw - true range, m) fitted on training rows, by class, anchor, and class and anchor."""

    global_m: float
    class_m: Mapping[str, float | None]               # "los"/"nlos" -> offset (None: class absent in training)
    anchor_m: Mapping[str, float]                     # anchor -> offset, classes pooled
    class_anchor_m: Mapping[str, Mapping[str, float]]  # class -> anchor -> offset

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
        for name, c in (("los", 0), ("nlos", 1)):
            m = nlos == c
            cls_bias = mean_bias(anchor[m], bias_m[m]) if m.any() else None
            class_m[name] = None if cls_bias is None else cls_bias.pooled_m
            class_anchor[name] = {} if cls_bias is None else dict(cls_bias.by_key_m)
        return cls(
            global_m=pooled.pooled_m,
            class_m=class_m,
            anchor_m=dict(pooled.by_key_m),
            class_anchor_m=class_anchor,
        )

    def offset_m(self, anchor: NDArray, nlos: NDArray | None, *, per_anchor: bool) -> NDArray[np.float64]:
        """The offset for each row.

        nlos: (N,) class to apply (0/1; from the truth or a classifier), or None for the class-pooled offset.
        per_anchor: use the anchor's own offset where training saw that anchor (in that class).
        """
        anchor = [str(a) for a in anchor]
        n = len(anchor)
        if nlos is None:
            if not per_anchor:
                return np.full(n, self.global_m)
            return np.array([self.anchor_m.get(a, self.global_m) for a in anchor], dtype=np.float64)
        out = np.empty(n)
        for name, c in (("los", 0), ("nlos", 1)):
            base = self.class_m[name]
            base = self.global_m if base is None else base
            table = self.class_anchor_m.get(name, {})
            for i in np.flatnonzero(np.asarray(nlos) == c):
                out[i] = table.get(anchor[i], base) if per_anchor else base
        return out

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
