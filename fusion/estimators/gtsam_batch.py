"""The batch GTSAM smoother (:func:`fusion.smoother.smooth_batch`), or with a self-calibration prior the joint
track and anchor-offset estimate (:mod:`fusion.selfcal`), as a registry estimator. Batch only."""

from __future__ import annotations

from dataclasses import dataclass

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, no_stream
from fusion.multilateration import Fix
from fusion.selfcal import Walk, self_calibrate
from fusion.smoother import smooth_batch
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class GtsamBatchEstimator:
    name: str = "gtsam"
    self_calibrates: bool = True

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        config = options.smoother_config()
        if options.self_calibration is not None:
            sc = self_calibrate([Walk(meas, config, fix)], anchors, options.self_calibration)
            return Track.of(self.name, sc.tracks[0], fix=fix,
                            info={"iterations": sc.iterations, "self_calibration": sc.summary()})
        sm = smooth_batch(meas, anchors, config=config, fix=fix)
        return Track.of(self.name, sm.estimate, fix=sm.fix,
                        info={"iterations": sm.iterations, "error_initial": sm.error_initial,
                              "error_final": sm.error_final, "solve_s": sm.solve_s})

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        raise no_stream(self.name)
