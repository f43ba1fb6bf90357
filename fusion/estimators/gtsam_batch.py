"""The batch GTSAM smoother (:func:`fusion.smoother.smooth_batch`), with a self-calibration prior on the ranges
less the anchor offsets and over the range scale (and at the anchor positions) that the joint estimate (:mod:`fusion.selfcal`) finds, as
a registry estimator. Batch only.

Why the track comes from the plain smoother and not from the joint graph: the two solve the same walk with
different solvers and factors, so the joint track differs from the uncalibrated one even where the walk resolves
no offset (0.06 mm on a Hanyang walk); this way self-calibration changes the track only through what it
estimated, and a walk that resolves nothing gets exactly the uncalibrated track, as ``calib site`` followed by
``localize`` on its site would give.

Why the offsets are solved from the ranges that inform them alone (those the cascade calls LoS with confidence, and
every unclassified one), the others left out of that solve: a range the cascade calls NLoS enters the joint graph
with b held at 0 but still places the tag, and what its correction leaves of the excess path pulls the track and,
through it, every offset. On the Hanyang walks (bench/accuracy_selfcal.py) the cascade's NLoS corrections read
0.06-0.21 m short, drew the track toward the anchors, and the LoS ranges then looked 0.01-0.085 m long with
posterior sigmas of 4-8 mm (widened for the residuals' correlation, 3 to 8 sigmas on two anchors of every walk, so
no significance or BIC test holds them); three of six walks lost 0.2-0.8 mm. From the LoS ranges alone each offset's
sigma is 0.09-0.24 m and every estimate lies within 0.9 widened sigmas of 0: the walks do not hold an offset once
the NLoS ranges cannot pull it, and the track stays the uncalibrated one (every walk's RMSE as without). Where every range informs (raw ranges)
nothing changes. ``oluc calib site`` keeps every range in its graph: its anchor refinement needs the NLoS ranges'
geometry (bench/accuracy_selfcal_hall.py)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, no_stream
from fusion.multilateration import Fix
from fusion.selfcal import SelfCalConfig, Walk, self_calibrate
from fusion.smoother import SmootherConfig, smooth_batch
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class GtsamBatchEstimator:
    name: str = "gtsam"
    self_calibrates: bool = True

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        config = options.smoother_config()
        if options.self_calibration is not None:
            selfcal = SelfCalConfig()
            los = ~np.isfinite(meas.p_los) | (meas.p_los >= selfcal.los_p_min)
            walk = _offset_walk(meas, los, anchors, config, fix, min_ranges=selfcal.min_informing)
            sc = self_calibrate([walk], anchors, options.self_calibration, config=selfcal)
            # The ranges that informed the offsets carry them; the others are taken as they come. Every range
            # carries the scale.
            meas = dataclasses.replace(meas, range_m=sc.corrected_range_m(meas.anchor_idx, meas.range_m, los),
                                       classes=None)
            anchors = Anchors(anchors.ids, sc.p_anchors_site)
            sm = smooth_batch(meas, anchors, config=config, fix=fix)
            return Track.of(self.name, sm.estimate, fix=sm.fix,
                            info={"iterations": sc.iterations + sm.iterations, "self_calibration": sc.summary()})
        sm = smooth_batch(meas, anchors, config=config, fix=fix)
        return Track.of(self.name, sm.estimate, fix=sm.fix,
                        info={"iterations": sm.iterations, "error_initial": sm.error_initial,
                              "error_final": sm.error_final, "solve_s": sm.solve_s})

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        raise no_stream(self.name)


def _offset_walk(meas: RangeMeasurements, informs: NDArray[np.bool_], anchors: Anchors, config: SmootherConfig,
                 fix: Fix, *, min_ranges: int) -> Walk:
    """The walk the offsets are solved from: the informing ranges alone (see the module doc), started from the
    plain smoother's track on every range (the informing ones alone are too few for an RLS start). Every range
    where all inform, or where fewer than ``min_ranges`` do (then no offset is informed enough to be resolved)."""
    if np.all(informs) or int(np.sum(informs)) < min_ranges:
        return Walk(meas, config, fix)
    start = smooth_batch(meas, anchors, config=dataclasses.replace(config, covariance=False), fix=fix).estimate
    return Walk(meas.select(np.flatnonzero(informs)), config, fix, start)
