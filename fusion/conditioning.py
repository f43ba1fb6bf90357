"""Range conditioning before the RLS (paper sec. IV): extreme-value rejection and moving-average smoothing.

Both are per anchor and causal, so the live tracker and a batch run give the same ranges. Each is configurable and
can be switched off, so their effect can be measured on and off:

- rejection: a range at or below ``min_range_m`` or above ``max_range_m`` is a radio fault; a range that moved
  more than ``max_rate_mps`` x dt + ``rate_margin_m`` from the last accepted range of that anchor implies a speed no
  walker has. After ``max_consecutive_rejects`` rate rejections in a row the previous accepted range is taken to
  have been the outlier and the new one is accepted, so one bad range cannot lock an anchor out.
- smoothing: the mean of the last ``smoothing_window`` accepted ranges of that anchor that lie within
  ``smoothing_max_gap_s`` of the newest (the paper weights the previous prediction in; a moving average is the form
  it names). Window 1 is off.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from fusion.types import RangeMeasurements

log = logging.getLogger(__name__)

REJECT_LOW = "below_min_range"
REJECT_HIGH = "above_max_range"
REJECT_RATE = "rate"


@dataclass(frozen=True)
class ConditioningConfig:
    smoothing_window: int = 1
    smoothing_max_gap_s: float = 1.0
    min_range_m: float = 0.0
    max_range_m: float | None = None
    max_rate_mps: float | None = None
    rate_margin_m: float = 0.3
    max_consecutive_rejects: int = 10

    def __post_init__(self) -> None:
        if self.smoothing_window < 1:
            raise InputError(f"smoothing_window must be >= 1 (1 = off), got {self.smoothing_window}")
        if self.max_rate_mps is not None and not self.max_rate_mps > 0:
            raise InputError(f"max_rate_mps must be positive, got {self.max_rate_mps}")
        if self.max_range_m is not None and not self.max_range_m > self.min_range_m:
            raise InputError("max_range_m must exceed min_range_m")
        if self.max_consecutive_rejects < 1:
            raise InputError("max_consecutive_rejects must be >= 1")


@dataclass(frozen=True)
class AnchorHistory:
    """What conditioning remembers of one anchor: recent accepted ranges and the rejection run."""

    t_s: tuple[float, ...] = ()
    range_m: tuple[float, ...] = ()
    n_rejected_run: int = 0


@dataclass(frozen=True)
class ConditioningState:
    anchors: tuple[AnchorHistory, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class ConditionedRange:
    """The outcome for one range: ``range_m`` is the smoothed range, or None with ``rejected`` naming the rule."""

    range_m: float | None
    rejected: str | None = None


class RangeConditioner:
    """Holds the rules; the per-anchor memory travels in :class:`ConditioningState`."""

    def __init__(self, n_anchors: int, *, config: ConditioningConfig = ConditioningConfig()) -> None:
        self.n_anchors = n_anchors
        self.config = config

    def initial_state(self) -> ConditioningState:
        return ConditioningState(tuple(AnchorHistory() for _ in range(self.n_anchors)))

    def step(
        self, state: ConditioningState, t_s: float, anchor_idx: int, range_m: float
    ) -> tuple[ConditioningState, ConditionedRange]:
        c = self.config
        hist = state.anchors[anchor_idx]
        reason = None
        if range_m <= c.min_range_m:
            reason = REJECT_LOW
        elif c.max_range_m is not None and range_m > c.max_range_m:
            reason = REJECT_HIGH
        elif c.max_rate_mps is not None and hist.t_s:
            dt = max(t_s - hist.t_s[-1], 0.0)
            if abs(range_m - hist.range_m[-1]) > c.max_rate_mps * dt + c.rate_margin_m:
                if hist.n_rejected_run + 1 < c.max_consecutive_rejects:
                    reason = REJECT_RATE
                else:
                    # The last accepted range was the outlier: restart this anchor's history from here.
                    hist = AnchorHistory()
        if reason is not None:
            run = hist.n_rejected_run + (1 if reason == REJECT_RATE else 0)
            new = AnchorHistory(hist.t_s, hist.range_m, run)
            return self._replace(state, anchor_idx, new), ConditionedRange(None, reason)
        if c.smoothing_window == 1 and c.smoothing_max_gap_s >= 0.0:  # smoothing off (the default): the range
            return self._replace(state, anchor_idx, AnchorHistory((t_s,), (range_m,), 0)), ConditionedRange(
                float(range_m))
        ts = hist.t_s + (t_s,)
        rs = hist.range_m + (range_m,)
        keep = [k for k in range(len(ts)) if t_s - ts[k] <= c.smoothing_max_gap_s][-c.smoothing_window:]
        ts = tuple(ts[k] for k in keep)
        rs = tuple(rs[k] for k in keep)
        new = AnchorHistory(ts, rs, 0)
        return self._replace(state, anchor_idx, new), ConditionedRange(math.fsum(rs) / len(rs))

    @staticmethod
    def _replace(state: ConditioningState, i: int, hist: AnchorHistory) -> ConditioningState:
        return ConditioningState(state.anchors[:i] + (hist,) + state.anchors[i + 1:])


@dataclass(frozen=True, eq=False)
class ConditioningReport:
    """kept: (N,) bool, the measurements that passed. rejected: count per rule."""

    kept: NDArray[np.bool_]
    rejected: dict[str, int]


# Codes of condition_arrays: index into REASONS (0: accepted).
REASONS: tuple[str | None, ...] = (None, REJECT_LOW, REJECT_HIGH, REJECT_RATE)


def condition_arrays(
    t_s: NDArray[np.float64], anchor_idx: NDArray[np.int64], range_m: NDArray[np.float64], *, n_anchors: int,
    config: ConditioningConfig = ConditioningConfig(),
) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    """:meth:`RangeConditioner.step` over a whole walk from the initial state, without a state object per range
    (``t_s`` non-decreasing, as :class:`RangeMeasurements` holds it).

    Returns the conditioned range per measurement (the input range where rejected) and its code, an index into
    :data:`REASONS`. Without a rate rule or smoothing no range depends on an earlier one, and it is vectorised."""
    c = config
    r = np.asarray(range_m, dtype=np.float64)
    code = np.zeros(len(r), dtype=np.int8)
    if c.max_rate_mps is None and c.smoothing_window == 1 and c.smoothing_max_gap_s >= 0:
        high = np.zeros(len(r), dtype=bool) if c.max_range_m is None else r > c.max_range_m
        code[high] = 2
        code[r <= c.min_range_m] = 1
        return r.copy(), code
    return _condition_loop(np.asarray(t_s, dtype=np.float64).tolist(), np.asarray(anchor_idx).tolist(),
                           r.tolist(), n_anchors, c)


def _condition_loop(
    t_s: list[float], anchor_idx: list[int], range_m: list[float], n_anchors: int, c: ConditioningConfig
) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    """The sequential rules of :meth:`RangeConditioner.step`, per anchor in mutable lists."""
    hist_t: list[list[float]] = [[] for _ in range(n_anchors)]
    hist_r: list[list[float]] = [[] for _ in range(n_anchors)]
    run = [0] * n_anchors
    out = list(range_m)
    code = [0] * len(range_m)
    lo, hi, rate, margin, max_run = c.min_range_m, c.max_range_m, c.max_rate_mps, c.rate_margin_m, \
        c.max_consecutive_rejects
    window, gap = c.smoothing_window, c.smoothing_max_gap_s
    for k, (t, a, r) in enumerate(zip(t_s, anchor_idx, range_m)):
        ts, rs = hist_t[a], hist_r[a]
        if r <= lo:
            code[k] = 1
            continue
        if hi is not None and r > hi:
            code[k] = 2
            continue
        if rate is not None and ts and abs(r - rs[-1]) > rate * max(t - ts[-1], 0.0) + margin:
            if run[a] + 1 < max_run:
                code[k] = 3
                run[a] += 1
                continue
            # The last accepted range was the outlier: restart this anchor's history from here.
            ts.clear()
            rs.clear()
        ts.append(t)
        rs.append(r)
        if len(ts) > window or t - ts[0] > gap:
            keep = [j for j in range(len(ts)) if t - ts[j] <= gap][-window:]
            hist_t[a] = ts = [ts[j] for j in keep]
            hist_r[a] = rs = [rs[j] for j in keep]
        run[a] = 0
        out[k] = math.fsum(rs) / len(rs)
    return np.asarray(out, dtype=np.float64), np.asarray(code, dtype=np.int8)


def condition(
    meas: RangeMeasurements, *, n_anchors: int, config: ConditioningConfig = ConditioningConfig()
) -> tuple[RangeMeasurements, ConditioningReport]:
    """Batch form for recorded walks: the kept measurements with smoothed ranges, and what was rejected."""
    if len(meas) and int(meas.anchor_idx.max()) >= n_anchors:
        raise InputError(f"anchor_idx {int(meas.anchor_idx.max())} but only {n_anchors} anchors are known")
    out, code = condition_arrays(meas.t_s, meas.anchor_idx, meas.range_m, n_anchors=n_anchors, config=config)
    kept = code == 0
    counts = count_codes(code, REASONS)
    if counts:
        log.info("conditioning rejected %s of %d ranges", counts, len(meas))
    smoothed = RangeMeasurements(meas.t_s, meas.anchor_idx, out, meas.sigma_m, meas.p_los)
    return smoothed.select(kept), ConditioningReport(kept, counts)


def count_codes(code: NDArray[np.int8], names: tuple[str | None, ...]) -> dict[str, int]:
    """Count per named code (code 0, accepted, is not counted), keys in the order each code first occurs, as a
    per-range loop filling a dict would have them."""
    present = np.flatnonzero(np.bincount(code, minlength=len(names)))
    first = {int(c): int(np.argmax(code == c)) for c in present if c != 0}
    return {str(names[c]): int(np.count_nonzero(code == c)) for c in sorted(first, key=first.__getitem__)}
