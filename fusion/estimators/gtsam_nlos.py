"""The class-aware GTSAM smoothers (:mod:`fusion.smoother_nlos`) as registry estimators: batch by EM over the
walk's link states, or (``fixed_lag``) the fixed-lag smoother with the link states filtered forward. Both report
each range's posterior p(LoS)."""

from __future__ import annotations

from dataclasses import dataclass

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, no_stream, update_times
from fusion.multilateration import Fix
from fusion.smoother_nlos import smooth_nlos, smooth_nlos_fixed_lag
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class GtsamNlosEstimator:
    fixed_lag: bool = False
    self_calibrates: bool = False

    @property
    def name(self) -> str:
        return "gtsam-fixed-lag-nlos" if self.fixed_lag else "gtsam-nlos"

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        config = options.smoother_config()
        if self.fixed_lag:
            fl = smooth_nlos_fixed_lag(meas, anchors, config=config, nlos=options.nlos, fix=fix)
            return Track.of(self.name, fl.estimate, fix=fl.fix, p_los_posterior=fl.p_los_posterior,
                            info=update_times(fl.update_s))
        res = smooth_nlos(meas, anchors, config=config, nlos=options.nlos, fix=fix)
        sm = res.result
        return Track.of(self.name, sm.estimate, fix=sm.fix, p_los_posterior=res.p_los_posterior,
                        info={"nlos_iterations": res.iterations, "nlos_converged": res.converged,
                              "nlos_changes": list(res.changes), "solve_s": res.solve_s,
                              "error_final": sm.error_final})

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        raise no_stream(self.name)
