"""The batch GTSAM smoother (:func:`fusion.smoother.smooth_batch`), with a self-calibration prior on the ranges
less the anchor offsets and over the range scale (and at the anchor positions) that the joint estimate (:mod:`fusion.selfcal`) finds, as
a registry estimator. Batch only.

Why the track comes from the plain smoother and not from the joint graph: the two solve the same walk with
different solvers and factors, so the joint track differs from the uncalibrated one even where the walk resolves
no offset (0.06 mm on a Hanyang walk); this way self-calibration changes the track only through what it
estimated, and a walk that resolves nothing gets exactly the uncalibrated track, as ``calib site`` followed by
``localize`` on its site would give."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, no_stream
from fusion.multilateration import Fix
from fusion.selfcal import SelfCalConfig, Walk, self_calibrate
from fusion.smoother import smooth_batch
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class GtsamBatchEstimator:
    name: str = "gtsam"
    self_calibrates: bool = True

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        config = options.smoother_config()
        if options.self_calibration is not None:
            selfcal = SelfCalConfig()
            sc = self_calibrate([Walk(meas, config, fix)], anchors, options.self_calibration, config=selfcal)
            # The ranges that informed the offsets carry them; the others entered the joint graph without. Every
            # range carries the scale.
            los = ~np.isfinite(meas.p_los) | (meas.p_los >= selfcal.los_p_min)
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
