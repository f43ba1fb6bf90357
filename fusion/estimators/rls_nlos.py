"""The class-aware RLS (:class:`fusion.nlos.ClassPicker` inside :mod:`fusion.rls`'s loop) as a registry
estimator: per range, the link's forward class filter at the RLS's own prediction weighs the two class ranges.
Reports each range's filtered p(LoS). Batch only here (the live path takes one range without its classes)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, no_stream
from fusion.multilateration import Fix
from fusion.nlos import ClassPicker
from fusion.rls import Rls
from fusion.types import Anchors, RangeMeasurements


@dataclass(frozen=True)
class RlsNlosEstimator:
    name: str = "rls-nlos"
    self_calibrates: bool = False

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        pickers: list[ClassPicker] = []

        def make(used: RangeMeasurements) -> ClassPicker:
            pickers.append(ClassPicker(used, len(anchors), options.nlos))
            return pickers[-1]

        res = Rls(anchors, config=options.rls_config()).run(meas, fix=fix, picker=make)
        post = np.full(len(meas), np.nan)
        post[len(meas) - len(pickers[0].posterior):] = pickers[0].posterior
        return Track.of(self.name, res.estimate, fix=res.fix, accepted=res.accepted, p_los_posterior=post,
                        info={"rejected": res.rejected, "fix_rms_residual_m": res.fix.rms_residual_m})

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        raise no_stream(self.name)
