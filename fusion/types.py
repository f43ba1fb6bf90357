"""Values the estimators consume and produce: range measurements, anchors, epochs, estimates.

``fusion`` never sees the cascade itself: the app hands it corrected ranges, p(LoS) and sigmas as arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InputError
from calib.records.correction import ClassRanges


def _vector(name: str, values: ArrayLike, dtype: type, n: int | None) -> NDArray[Any]:
    arr: NDArray[Any] = np.asarray(values, dtype=dtype).reshape(-1)
    if n is not None and arr.shape[0] != n:
        raise InputError(f"{name} has {arr.shape[0]} values, expected {n}")
    return arr


@dataclass(frozen=True, eq=False)
class Anchors:
    """Known anchor antennas. ids: (A,) str. p_site: (A, 3) float64, metres, site frame."""

    ids: tuple[str, ...]
    p_site: NDArray[np.float64]

    def __post_init__(self) -> None:
        p = np.asarray(self.p_site, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != len(self.ids):
            raise InputError(f"anchors need ({len(self.ids)}, 3) positions, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise InputError("anchor positions must be finite")
        if len(set(self.ids)) != len(self.ids):
            raise InputError("anchor ids must be unique")
        object.__setattr__(self, "p_site", p)

    def __len__(self) -> int:
        return len(self.ids)

    def index_of(self, anchor_ids: NDArray) -> NDArray[np.int64]:
        """(N,) int64 index into ``ids`` for each anchor id; InputError naming the first unknown id."""
        lookup = {a: i for i, a in enumerate(self.ids)}
        out = np.empty(len(anchor_ids), dtype=np.int64)
        for k, a in enumerate(anchor_ids):
            idx = lookup.get(str(a))
            if idx is None:
                raise InputError(f"anchor '{a}' is not in the site file (known: {', '.join(self.ids)})")
            out[k] = idx
        return out


@dataclass(frozen=True, eq=False)
class RangeMeasurements:
    """N range measurements, time-ordered, as the estimators take them.

    t_s: (N,) float64, s, host clock, non-decreasing.
    anchor_idx: (N,) int64, index into the :class:`Anchors` they were measured to.
    range_m: (N,) float64, metres: the range the estimators use (raw, offset-corrected or cascade-corrected).
    sigma_m: (N,) float64, metres, > 0: its standard deviation.
    p_los: (N,) float64 in [0, 1], or NaN where no classifier ran.
    classes: each range's LoS and NLoS hypotheses (range and sigma of each class, p(LoS)), where the corrector
    gave them; the class-aware estimators (:mod:`fusion.nlos`) weigh them, the others ignore them.
    """

    t_s: NDArray[np.float64]
    anchor_idx: NDArray[np.int64]
    range_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    p_los: NDArray[np.float64]
    classes: ClassRanges | None = None

    def __post_init__(self) -> None:
        t = _vector("t_s", self.t_s, np.float64, None)
        n = len(t)
        idx = _vector("anchor_idx", self.anchor_idx, np.int64, n)
        r = _vector("range_m", self.range_m, np.float64, n)
        s = _vector("sigma_m", self.sigma_m, np.float64, n)
        p = _vector("p_los", self.p_los, np.float64, n)
        if not np.all(np.isfinite(t)):
            raise InputError("t_s must be finite (walks need a clock)")
        if n > 1 and np.any(np.diff(t) < 0):
            k = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
            raise InputError(f"t_s goes backwards at measurement {k}")
        if not np.all(np.isfinite(r)):
            raise InputError("range_m must be finite")
        if not np.all(np.isfinite(s) & (s > 0)):
            raise InputError("sigma_m must be finite and positive")
        if np.any(idx < 0):
            raise InputError("anchor_idx must be non-negative")
        known = np.isfinite(p)
        if np.any((p[known] < 0) | (p[known] > 1)):
            raise InputError("p_los must lie in [0, 1]")
        for name, arr in (("t_s", t), ("anchor_idx", idx), ("range_m", r), ("sigma_m", s), ("p_los", p)):
            object.__setattr__(self, name, arr)
        if self.classes is not None and len(self.classes.p_los) != n:
            raise InputError(f"classes has {len(self.classes.p_los)} ranges, expected {n}")

    @classmethod
    def create(
        cls,
        *,
        t_s: ArrayLike,
        anchor_idx: ArrayLike,
        range_m: ArrayLike,
        sigma_m: ArrayLike,
        p_los: ArrayLike | None = None,
    ) -> "RangeMeasurements":
        """Build from arrays; a scalar ``sigma_m`` applies to every measurement, ``p_los`` defaults to NaN."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        n = len(t)
        sig = np.asarray(sigma_m, dtype=np.float64)
        if sig.ndim == 0:
            sig = np.broadcast_to(sig, (n,)).copy()
        p = np.full(n, np.nan) if p_los is None else np.asarray(p_los, dtype=np.float64)
        return cls(t, np.asarray(anchor_idx, dtype=np.int64), np.asarray(range_m, dtype=np.float64), sig, p)

    def __len__(self) -> int:
        return len(self.t_s)

    def select(self, index: NDArray | slice) -> "RangeMeasurements":
        cls = None if self.classes is None else self.classes.select(index)
        return RangeMeasurements(
            self.t_s[index], self.anchor_idx[index], self.range_m[index], self.sigma_m[index], self.p_los[index], cls
        )

    def with_classes(self, classes: ClassRanges, rows: NDArray[np.int64]) -> "RangeMeasurements":
        """These measurements with the class hypotheses of table rows ``rows`` (one per measurement)."""
        return RangeMeasurements(self.t_s, self.anchor_idx, self.range_m, self.sigma_m, self.p_los,
                                 classes.select(rows))

    def with_ranges(self, range_m: NDArray[np.float64], sigma_m: NDArray[np.float64]) -> "RangeMeasurements":
        """The same measurements with other ranges and sigmas (the classes kept)."""
        return RangeMeasurements(self.t_s, self.anchor_idx, range_m, sigma_m, self.p_los, self.classes)

    def check_anchors(self, anchors: Anchors) -> None:
        if len(self) and int(self.anchor_idx.max()) >= len(anchors):
            raise InputError(f"anchor_idx {int(self.anchor_idx.max())} but only {len(anchors)} anchors are known")


@dataclass(frozen=True, eq=False)
class Epochs:
    """Measurements grouped into estimation epochs.

    of_meas: (N,) int64, the epoch of each measurement. t_s: (E,) float64, s, each epoch's time (mean time of its
    measurements). start: (E + 1,) int64, measurements of epoch e are ``start[e]:start[e + 1]`` (time-ordered input).
    """

    of_meas: NDArray[np.int64]
    t_s: NDArray[np.float64]
    start: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.t_s)


# Ranges that arrive in one read share a receive time, so two epochs can have the same time, and a zero time step makes
# a motion model singular: epochs closer than this are moved apart by it. A millisecond is simultaneous for a walker.
MIN_EPOCH_STEP_S = 1e-3


def epoch_span_s(epoch_s: float) -> float:
    """The time span within which ranges share an epoch: just under ``epoch_s``, so that rounds at exactly
    ``epoch_s`` spacing do not merge through float rounding (0.3 - 0.2 < 0.1)."""
    return epoch_s * (1.0 - 1e-9)


def group_epochs(
    t_s: NDArray[np.float64], anchor_idx: NDArray[np.int64] | None = None, *, epoch_s: float,
) -> Epochs:
    """Group time-ordered measurements into epochs (one tag position each).

    A new epoch starts when a measurement comes ``epoch_s`` or more after the first one of the current epoch, or
    (when ``anchor_idx`` is given) when its anchor already answered in the current epoch: one epoch is one round of
    ranges. ``epoch_s = 0`` gives one epoch per distinct time stamp.

    Anchors answer one after the other within milliseconds, so a fixed time grid would split a round into two
    epochs at random; starting each epoch at its first measurement keeps rounds together, and the repeat rule keeps
    two rounds apart when the radio's period jitters below ``epoch_s``.
    """
    if not epoch_s >= 0:
        raise InputError(f"epoch_s must be >= 0, got {epoch_s}")
    t = np.asarray(t_s, dtype=np.float64)
    n = len(t)
    idx = None if anchor_idx is None else np.asarray(anchor_idx, dtype=np.int64)
    span = epoch_span_s(epoch_s)
    if epoch_s == 0:
        new = np.ones(n, dtype=bool)
        # The epoch's first time is the largest before k (an epoch starts only at a new maximum).
        new[1:] = t[1:] > np.maximum.accumulate(t)[:-1]
        starts = np.flatnonzero(new).tolist()
        of = np.cumsum(new) - 1
    else:
        starts, of = _group_rounds(t.tolist(), list(range(n)) if idx is None else idx.tolist(), span)
    return _epochs(t, np.asarray(of, dtype=np.int64), starts)


def _epochs(t: NDArray[np.float64], of: NDArray[np.int64], starts: list[int]) -> Epochs:
    start = np.asarray(starts + [len(t)], dtype=np.int64)
    t_epoch = np.add.reduceat(t, start[:-1]) / np.diff(start) if len(t) else np.zeros(0)
    return Epochs(of, t_epoch, start)


def _group_rounds(t: list[float], idx: list[int], span: float) -> tuple[list[int], list[int]]:
    """Epochs by time span and anchor repeat: sequential (each start depends on the last)."""
    of = [0] * len(t)
    starts: list[int] = []
    epoch_of_anchor: dict[int, int] = {}  # the last epoch each anchor answered in
    e = -1
    t_first = -math.inf
    for k, (tk, a) in enumerate(zip(t, idx)):
        if k == 0 or tk - t_first >= span or epoch_of_anchor.get(a) == e:
            e += 1
            starts.append(k)
            t_first = tk
        epoch_of_anchor[a] = e
        of[k] = e
    return starts, of


@dataclass(frozen=True, eq=False)
class HeightProfile:
    """A known tag height that changes with time (a drone, a stair): t_s (K,) s non-decreasing, z_m (K,) metres,
    site frame; linear between samples, held at the ends."""

    t_s: NDArray[np.float64]
    z_m: NDArray[np.float64]

    def __post_init__(self) -> None:
        t = _vector("t_s", self.t_s, np.float64, None)
        z = _vector("z_m", self.z_m, np.float64, len(t))
        if len(t) == 0 or not np.all(np.isfinite(t) & np.isfinite(z)):
            raise InputError("a height profile needs at least one finite sample")
        if np.any(np.diff(t) < 0):
            raise InputError("a height profile's times must be non-decreasing")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "z_m", z)

    def at(self, t_s: float) -> float:
        return float(np.interp(t_s, self.t_s, self.z_m))

    def at_many(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.interp(t_s, self.t_s, self.z_m)


@dataclass(frozen=True, eq=False)
class Height:
    """The tag's known height, which makes an estimator 2-D (x, y at that z): a constant ``constant_m`` or a
    ``profile`` over time (which wins where both are given); neither is 3-D. Metres, site frame."""

    constant_m: float | None = None
    profile: HeightProfile | None = None

    def __post_init__(self) -> None:
        if self.constant_m is not None and not math.isfinite(self.constant_m):
            raise InputError(f"a tag height must be finite, got {self.constant_m}")

    @property
    def planar(self) -> bool:
        return self.constant_m is not None or self.profile is not None

    @property
    def dim(self) -> int:
        return 2 if self.planar else 3

    def at(self, t_s: float) -> float | None:
        """The height at ``t_s``, None in 3-D."""
        return self.profile.at(t_s) if self.profile is not None else self.constant_m

    def at_many(self, t_s: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """(N,) heights at ``t_s``, None in 3-D."""
        if self.profile is not None:
            return self.profile.at_many(t_s)
        return None if self.constant_m is None else np.full(len(t_s), float(self.constant_m))


@dataclass(frozen=True, eq=False)
class TrackEstimate:
    """Estimated tag positions. t_s: (E,) s host clock; p_site: (E, 3) m site frame; cov_site: (E, 3, 3) m^2 or
    None. In 2-D mode z is the known height and its variance is 0."""

    t_s: NDArray[np.float64]
    p_site: NDArray[np.float64]
    cov_site: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return len(self.t_s)

    def cov_diag(self) -> NDArray[np.float64] | None:
        """(E, 3) variances, the trajectory file's cov_xx, cov_yy, cov_zz."""
        if self.cov_site is None:
            return None
        return np.diagonal(self.cov_site, axis1=1, axis2=2).copy()
