"""``localize --method gtsam --self-calibrate`` (fusion/estimators/gtsam_batch.py): the offsets are solved from the
ranges that inform them alone, so ranges the cascade calls NLoS, under-corrected, cannot pull them through the
track, as they do in the joint graph of every range."""

from __future__ import annotations

import numpy as np
from selfcal_support import FOUR, OFFSETS_M

from fusion.estimator import EstimatorOptions
from fusion.estimators import localize
from fusion.selfcal import SelfCalPrior, Walk, self_calibrate
from fusion.smoother import SmootherConfig
from fusion.synthetic import synthetic_walk
from fusion.types import Height, RangeMeasurements

SHORT_M = 0.2  # what the corrector leaves of an NLoS range: short, as the Hanyang cascade's are


def _walk(seed: int) -> RangeMeasurements:
    """LoS-called ranges carry the offset; half of those to two anchors, called NLoS, the offset less SHORT_M (an
    over-correction on one side of the walk: the pull on the track has a direction)."""
    w = synthetic_walk(shape="lemniscate", duration_s=60.0, anchors=FOUR, noise_sigma_m=0.03, seed=seed,
                       stagger_s=0.0)
    m = w.meas
    nlos = (np.random.default_rng(seed).random(len(m)) < 0.5) & (m.anchor_idx < 2)  # two anchors behind shelves
    r = m.range_m + OFFSETS_M[m.anchor_idx] - SHORT_M * nlos
    return RangeMeasurements(m.t_s, m.anchor_idx, r, np.full(len(m), 0.05), np.where(nlos, 0.05, 0.97))


def test_under_corrected_nlos_ranges_do_not_pull_the_offsets() -> None:
    prior = SelfCalPrior(offset_sigma_m=np.full(4, 0.5), anchor_sigma_m=np.full(4, 0.02))
    options = EstimatorOptions(height=Height(1.2), smoother=SmootherConfig(covariance=False),
                               self_calibration=prior)
    for seed in (0, 1):
        meas = _walk(seed)
        track = localize(meas, FOUR, method="gtsam", options=options)
        got = np.array(list(track.info["self_calibration"]["offsets_m"].values()))
        joint = self_calibrate([Walk(meas, options.smoother_config())], FOUR, prior).total_offset_m
        assert np.max(np.abs(got - OFFSETS_M)) < 0.02, (seed, got)
        assert np.max(np.abs(joint - OFFSETS_M)) > 0.05, (seed, joint)  # every range in one graph: pulled
