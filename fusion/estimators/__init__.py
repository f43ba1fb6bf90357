"""The estimator registry: ``oluc localize --method``, ``oluc batch``, the demo and the live path pick estimators
here by name. A new estimator is one module in this package (a class with ``name``, ``batch`` and ``stream``, see
:class:`fusion.estimator.Estimator`) and one line in :data:`ESTIMATORS`."""

from __future__ import annotations

from typing import Mapping

from calib.errors import ConfigError, InputError
from fusion.estimator import Estimator, EstimatorOptions, Track, require_ranges
from fusion.estimators.gtsam_batch import GtsamBatchEstimator
from fusion.estimators.gtsam_fixed_lag import GtsamFixedLagEstimator
from fusion.estimators.gtsam_nlos import GtsamNlosEstimator
from fusion.estimators.rls import RlsEstimator
from fusion.estimators.rls_nlos import RlsNlosEstimator
from fusion.multilateration import Fix, initial_fix
from fusion.types import Anchors, RangeMeasurements

ESTIMATORS: Mapping[str, Estimator] = {e.name: e for e in (
    RlsEstimator(),
    GtsamBatchEstimator(),
    GtsamFixedLagEstimator(),
    GtsamNlosEstimator(),
    GtsamNlosEstimator(fixed_lag=True),
    RlsNlosEstimator(),
)}
METHODS: tuple[str, ...] = tuple(ESTIMATORS)
LIVE_ESTIMATOR = "rls"  # per range, from its own start: the live estimate
LIVE_SMOOTHER = "gtsam-fixed-lag"  # started from the live estimate, one epoch behind


def get_estimator(name: str) -> Estimator:
    est = ESTIMATORS.get(name)
    if est is None:
        raise ConfigError(f"unknown method '{name}' (one of {', '.join(METHODS)})", key="method")
    return est


def start_fix(meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions) -> Fix:
    """The range-only multilateration every batch estimator starts from: over the first ``init_window_s`` of the
    ranges themselves; ``options.near_site`` only chooses between mirror fixes."""
    return initial_fix(meas, anchors, height_m=options.height.at(float(meas.t_s[0])),
                       window_s=options.rls.init_window_s, near_site=options.near_site)


def localize(meas: RangeMeasurements, anchors: Anchors, *, method: str = "rls",
             options: EstimatorOptions = EstimatorOptions()) -> Track:
    """One tag's track by the named estimator, from its start fix."""
    require_ranges(meas)
    est = get_estimator(method)
    if options.self_calibration is not None and not est.self_calibrates:
        raise InputError(f"self-calibration needs the batch smoother (--method gtsam), not '{method}'")
    return est.batch(meas, anchors, options, start_fix(meas, anchors, options))
