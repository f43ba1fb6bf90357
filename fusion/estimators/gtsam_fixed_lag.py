"""The fixed-lag GTSAM smoother (:mod:`fusion.smoother`, ISAM2) as a registry estimator: a recorded walk replayed
epoch by epoch, or live (:class:`fusion.streaming.FixedLagStream`, started from another estimator's estimate)."""

from __future__ import annotations

from dataclasses import dataclass

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, update_times
from fusion.multilateration import Fix
from fusion.smoother import smooth_fixed_lag
from fusion.streaming import FixedLagStream
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class GtsamFixedLagEstimator:
    name: str = "gtsam-fixed-lag"
    self_calibrates: bool = False

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        fl = smooth_fixed_lag(meas, anchors, config=options.smoother_config(), fix=fix)
        return Track.of(self.name, fl.estimate, fix=fl.fix, info=update_times(fl.update_s))

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        return FixedLagStream(anchors, config=options.smoother_config())
