"""Labels for ranges of walks without truth, from the smoothed track (self-supervised adaptation, ``oluc adapt``).

The true range of a measurement is taken as the distance from its anchor to the smoothed track at its time (linear
interpolation between epochs), kept only where the track is well determined: the largest axis of the epoch's
marginal covariance below ``max_position_sigma_m``. Its class comes from the corrector's posterior, checked
against the residual: the excess of the raw range over that distance, relative to the anchor's LoS level (the
median excess of the ranges the corrector called LoS with confidence). An excess beyond ``nlos_excess_m`` is NLoS
whatever the corrector said (geometry shows the detour); a range the corrector calls LoS is labelled LoS only
where its excess is within ``los_excess_m``; one it calls NLoS is labelled NLoS unless it is shorter than the LoS
level by more than ``los_excess_m`` (no path is shorter than the direct one). Everything else gets no label. The
residual alone is a poor detector: much NLoS adds only centimetres, which the track's own error hides.

This module sees no model: the caller hands it the track, the measurements and p(LoS) as arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from fusion.selfcal import SelfCalConfig, SelfCalPrior, SelfCalResult, Walk, self_calibrate
from fusion.types import Anchors, TrackEstimate


@dataclass(frozen=True)
class PseudoLabelConfig:
    """max_position_sigma_m: keep ranges whose epoch's largest posterior axis is below this. los_excess_m /
    nlos_excess_m: the class thresholds on the excess over the anchor's LoS level (m). los_p_min: p(LoS) at which a
    range sets the anchor's LoS level."""

    max_position_sigma_m: float = 0.15
    los_excess_m: float = 0.15
    nlos_excess_m: float = 0.30
    los_p_min: float = 0.9

    def __post_init__(self) -> None:
        if not (self.max_position_sigma_m > 0 and 0 < self.los_excess_m <= self.nlos_excess_m):
            raise ValueError("pseudo-label thresholds must be positive, los_excess_m <= nlos_excess_m")


@dataclass(frozen=True, eq=False)
class PseudoLabels:
    """Per measurement (N,): true_range_m (m, NaN where not labelled), nlos (0/1, -1 where not labelled),
    position_sigma_m (m, the track's largest posterior axis at the measurement, inf off the track), track_range_m
    (m, the distance to the track wherever it is certain enough, whatever the class; NaN elsewhere: what a
    calibration of the sigma the estimators see needs, where a class label would leave the ambiguous ranges out)."""

    true_range_m: NDArray[np.float64]
    nlos: NDArray[np.int8]
    position_sigma_m: NDArray[np.float64]
    track_range_m: NDArray[np.float64]

    @property
    def labelled(self) -> NDArray[np.bool_]:
        return self.nlos >= 0

    def __len__(self) -> int:
        return len(self.nlos)


def track_at(track: TrackEstimate, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(N, 3) position (m, site frame) linearly interpolated at ``t_s``, and (N,) the largest posterior axis (m)
    of the nearer epoch (inf outside the track's span or without covariance)."""
    t = np.asarray(t_s, dtype=np.float64)
    p = np.column_stack([np.interp(t, track.t_s, track.p_site[:, k]) for k in range(3)])
    sig = np.full(len(t), np.inf)
    if track.cov_site is not None and len(track):
        axis = np.sqrt(np.maximum(np.linalg.eigvalsh(track.cov_site)[:, -1], 0.0))
        i = np.clip(np.searchsorted(track.t_s, t), 1, max(len(track) - 1, 1))
        near = np.where(np.abs(track.t_s[i - 1] - t) <= np.abs(track.t_s[np.minimum(i, len(track) - 1)] - t),
                        i - 1, np.minimum(i, len(track) - 1))
        sig = axis[near]
    inside = (t >= track.t_s[0]) & (t <= track.t_s[-1]) if len(track) else np.zeros(len(t), bool)
    sig[~inside] = np.inf
    return p, sig


def pseudo_labels(
    track: TrackEstimate, anchors: Anchors, *, t_s: NDArray[np.float64], anchor_idx: NDArray[np.int64],
    raw_range_m: NDArray[np.float64], p_los: NDArray[np.float64], config: PseudoLabelConfig = PseudoLabelConfig(),
) -> PseudoLabels:
    """Labels for N measurements of one tag (see the module docstring). raw_range_m: the radio's range (m);
    p_los: the corrector's p(LoS) (NaN: unknown), used only to find each anchor's LoS level."""
    p, sig = track_at(track, t_s)
    dist = np.linalg.norm(p - anchors.p_site[anchor_idx], axis=1)
    excess = np.asarray(raw_range_m, dtype=np.float64) - dist
    good = sig < config.max_position_sigma_m
    level = np.zeros(len(anchors))
    pl = np.asarray(p_los, dtype=np.float64)
    for j in range(len(anchors)):
        mine = good & (anchor_idx == j)
        sure = mine & (pl >= config.los_p_min)
        pick = sure if sure.sum() >= 10 else mine
        level[j] = float(np.median(excess[pick])) if pick.any() else 0.0
    e = excess - level[anchor_idx]
    said_nlos = pl < 0.5
    said_los = pl >= 0.5
    unknown = ~np.isfinite(pl)
    nlos = np.full(len(e), -1, dtype=np.int8)
    nlos[good & (said_los | unknown) & (np.abs(e) <= config.los_excess_m)] = 0
    nlos[good & said_nlos & (e >= -config.los_excess_m)] = 1
    nlos[good & (e > config.nlos_excess_m)] = 1
    true = np.where(nlos >= 0, dist, np.nan)
    return PseudoLabels(true, nlos, sig, np.where(good, dist, np.nan))


def label_walks(
    walks: list[Walk], anchors: Anchors, prior: SelfCalPrior, *, raw_range_m: list[NDArray[np.float64]],
    config: PseudoLabelConfig = PseudoLabelConfig(), selfcal: SelfCalConfig = SelfCalConfig(),
) -> tuple[list[PseudoLabels], SelfCalResult]:
    """Every walk's tracks and the site's offsets in one self-calibrated solve (:func:`fusion.selfcal.
    self_calibrate`, with marginal covariances), then each walk's measurements labelled from its own track.
    raw_range_m: per walk, (len(meas),) the radio's ranges of its measurements."""
    walks = [replace(w, config=replace(w.config, covariance=True)) for w in walks]
    result = self_calibrate(walks, anchors, prior, config=selfcal)
    out = []
    for w, track, raw in zip(walks, result.tracks, raw_range_m):
        m = w.meas
        out.append(pseudo_labels(track, anchors, t_s=m.t_s, anchor_idx=m.anchor_idx, raw_range_m=raw,
                                 p_los=m.p_los, config=config))
    return out, result
