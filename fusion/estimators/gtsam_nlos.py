"""The class-aware GTSAM smoothers (:mod:`fusion.smoother_nlos`) as registry estimators: batch by EM over the
walk's link states, fixed-lag with the link states filtered forward. Both report each range's posterior p(LoS)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, no_stream
from fusion.multilateration import Fix
from fusion.smoother_nlos import smooth_nlos, smooth_nlos_fixed_lag
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class GtsamNlosEstimator:
    name: str = "gtsam-nlos"
    self_calibrates: bool = False

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        res = smooth_nlos(meas, anchors, config=options.smoother_config(), nlos=options.nlos, fix=fix)
        sm = res.result
        return Track.of(self.name, sm.estimate, fix=sm.fix, p_los_posterior=res.p_los_posterior,
                        info={"nlos_iterations": res.iterations, "nlos_converged": res.converged,
                              "nlos_changes": list(res.changes), "solve_s": res.solve_s,
                              "error_final": sm.error_final})

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        raise no_stream(self.name)


@dataclass(frozen=True)
class GtsamFixedLagNlosEstimator:
    name: str = "gtsam-fixed-lag-nlos"
    self_calibrates: bool = False

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        res = smooth_nlos_fixed_lag(meas, anchors, config=options.smoother_config(), nlos=options.nlos, fix=fix)
        return Track.of(self.name, res.estimate, fix=res.fix, p_los_posterior=res.p_los_posterior,
                        info={"update_p50_ms": float(np.median(res.update_s) * 1e3),
                              "update_p99_ms": float(np.percentile(res.update_s, 99) * 1e3)})

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        raise no_stream(self.name)
