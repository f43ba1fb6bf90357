"""The estimator interface: what every position estimator takes and gives, batch and streaming.

An estimator is a value with a ``name`` and two entry points:

- :meth:`Estimator.batch`: a recorded walk's :class:`~fusion.types.RangeMeasurements` in, one :class:`Track` out;
- :meth:`Estimator.stream`: a :class:`StreamingEstimator` for one tag, fed one range at a time (the live path).

Both take one :class:`EstimatorOptions`, which holds the tag's one :class:`~fusion.types.Height` (2-D at a constant
or a profile, or 3-D) besides the per-algorithm configs. The registry (:mod:`fusion.estimators`) names them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, Mapping, Protocol

import numpy as np
from numpy.typing import NDArray

from calib.errors import ConfigError, InputError
from fusion.multilateration import Fix
from fusion.nlos import NlosConfig
from fusion.rls import RlsConfig
from fusion.selfcal import SelfCalPrior
from fusion.smoother import SmootherConfig
from fusion.types import Anchors, Height, HeightProfile, RangeMeasurements, TrackEstimate

Dim = Literal["auto", "2", "3"]


def choose_height(
    dim: Dim = "auto", *, site_height_m: float | None = None, height_m: float | None = None,
    profile: HeightProfile | None = None, tag: str = "", site_path: str | None = None,
) -> Height:
    """The 2-D decision, made here only. ``dim`` "3": 3-D whatever is known; "2": 2-D, and a height must be known
    (``profile``, else ``height_m``, else the site's ``site_height_m``); "auto": 2-D where one is known."""
    if dim not in ("auto", "2", "3"):
        raise ConfigError(f"unknown dimension '{dim}' (auto, 2 or 3)", key="dim")
    if dim == "3":
        return Height()
    constant = height_m if height_m is not None else site_height_m
    if dim == "2" and constant is None and profile is None:
        raise ConfigError(f"2-D needs the tag's height: give it, or [tags.{tag or 'T'}] height_m in the site file",
                          path=site_path, key="height_m")
    return Height(constant, profile)


@dataclass(frozen=True, eq=False)
class EstimatorOptions:
    """Everything an estimator is configured by. height: the one tag height (it replaces whatever height the
    configs carry). rls / smoother: the algorithms' own options. near_site: (3,) a rough start, m, site frame, only to
    choose between mirror fixes. self_calibration: estimate the anchors' range offsets with the track (batch
    smoother only). nlos: the class-aware estimators' link model and EM loop (:mod:`fusion.nlos`)."""

    height: Height = field(default_factory=Height)
    rls: RlsConfig = field(default_factory=RlsConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    near_site: NDArray[np.float64] | None = None
    self_calibration: SelfCalPrior | None = None
    nlos: NlosConfig = field(default_factory=NlosConfig)

    def rls_config(self) -> RlsConfig:
        h = self.height
        return dataclasses.replace(self.rls, height_m=h.constant_m, height_profile=h.profile)

    def smoother_config(self) -> SmootherConfig:
        h = self.height
        return dataclasses.replace(self.smoother, height_m=h.constant_m, height_profile=h.profile)


@dataclass(frozen=True, eq=False)
class Track:
    """What a batch estimator gives for one tag.

    t_s: (E,) s, host clock. p_tag_site: (E, 3) m, site frame (z the known height in 2-D). cov_site: (E, 3, 3) m^2
    or None (z row and column 0 in 2-D). method: the registry name. fix: the range-only start. accepted: (N,) per
    input range where the estimator decides per range (RLS), else None. p_los_posterior: (N,) per input range,
    p(LoS) given the walk (class-aware estimators; NaN where a range was not used), else None. info: the method's
    own figures (JSON-ready: iterations, rejections, update times...).
    """

    method: str
    t_s: NDArray[np.float64]
    p_tag_site: NDArray[np.float64]
    cov_site: NDArray[np.float64] | None
    fix: Fix | None = None
    accepted: NDArray[np.bool_] | None = None
    info: Mapping[str, object] = field(default_factory=dict)
    p_los_posterior: NDArray[np.float64] | None = None

    @classmethod
    def of(cls, method: str, est: TrackEstimate, **kwargs: object) -> "Track":
        return cls(method, est.t_s, est.p_site, est.cov_site, **kwargs)  # type: ignore[arg-type]

    def __len__(self) -> int:
        return len(self.t_s)

    def estimate(self) -> TrackEstimate:
        return TrackEstimate(self.t_s, self.p_tag_site, self.cov_site)

    def cov_diag(self) -> NDArray[np.float64] | None:
        """(E, 3) variances, m^2 (the trajectory file's cov_xx, cov_yy, cov_zz), or None."""
        return self.estimate().cov_diag()


@dataclass(frozen=True, slots=True)
class StreamFix:
    """A streaming estimator's current estimate: t_s, s host clock; p_tag_site (3,) m site frame; cov_site (3, 3)
    m^2 or None."""

    t_s: float
    p_tag_site: NDArray[np.float64]
    cov_site: NDArray[np.float64] | None = None


class StreamingEstimator(Protocol):
    """Stateful, one tag: one range in (anchor by index, host time non-decreasing), the current estimate out (None
    while it cannot tell yet). ``prior``: another estimator's estimate after this range, for estimators that start
    from one rather than from their own multilateration (others ignore it)."""

    def update(self, t_s: float, anchor_idx: int, range_m: float, sigma_m: float,
               prior: StreamFix | None = None) -> StreamFix | None: ...


class Estimator(Protocol):
    """A position estimator as the registry holds it."""

    @property
    def name(self) -> str: ...

    @property
    def self_calibrates(self) -> bool:
        """Whether ``batch`` honours ``options.self_calibration``."""
        ...

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        """The walk's track, started from ``fix`` (the range-only multilateration :func:`start_fix` gives)."""
        ...

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        """A fresh streaming estimator for one tag; ConfigError where the method has no streaming form."""
        ...


def no_stream(name: str) -> ConfigError:
    return ConfigError(f"estimator '{name}' has no streaming form", key="method")


def update_times(update_s: NDArray[np.float64]) -> dict[str, float]:
    """A per-epoch estimator's ``info``: the median and 99th percentile of its (E,) update times, ms."""
    return {"update_p50_ms": float(np.median(update_s) * 1e3),
            "update_p99_ms": float(np.percentile(update_s, 99) * 1e3)}


def require_ranges(meas: RangeMeasurements) -> None:
    if len(meas) == 0:
        raise InputError("no usable ranges to localize from")
