"""The RLS tracker (:mod:`fusion.rls`) as a registry estimator: one estimate per ``output_epoch_s``, live one per
range."""

from __future__ import annotations

from dataclasses import dataclass

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track
from fusion.multilateration import Fix
from fusion.rls import Rls
from fusion.streaming import RlsStream
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class RlsEstimator:
    name: str = "rls"
    self_calibrates: bool = False

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        res = Rls(anchors, config=options.rls_config()).run(meas, fix=fix)
        return Track.of(self.name, res.estimate, fix=res.fix, accepted=res.accepted,
                        info={"rejected": res.rejected, "fix_rms_residual_m": res.fix.rms_residual_m})

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        return RlsStream(Rls(anchors, config=options.rls_config()))
