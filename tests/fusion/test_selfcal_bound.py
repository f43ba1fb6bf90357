"""The self-calibration graph's marginals at the truth (fusion/selfcal_bound.py): what walks hold at best."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InputError
from fusion.selfcal import SelfCalPrior, Walk
from fusion.selfcal_bound import information_bound
from fusion.smoother import SmootherConfig
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors, RangeMeasurements, TrackEstimate

SIX = Anchors(tuple(f"A{i}" for i in range(6)), np.array(
    [[0, 0, 2.5], [12, 0, 0.8], [12, 9, 2.8], [0, 9, 1.0], [6, -2, 3.0], [6, 11, 0.5]], dtype=float))
OFFSETS_M = np.array([0.25, 0.30, 0.22, 0.28, 0.26, 0.24])
PRIOR = SelfCalPrior(offset_sigma_m=np.full(6, 0.5), anchor_sigma_m=np.full(6, 0.5), refine_anchors=True)


def _walks(heights_m: tuple[float, ...], *, with_truth: bool = True) -> list[Walk]:
    out = []
    for k, h in enumerate(heights_m):
        w = synthetic_walk(shape=("lemniscate", "rectangle", "circle")[k % 3], duration_s=30.0, anchors=SIX,
                           noise_sigma_m=0.03, seed=20 + k, height_m=h)
        m = w.meas
        meas = RangeMeasurements(m.t_s, m.anchor_idx, m.range_m + OFFSETS_M[m.anchor_idx], np.full(len(m), 0.03),
                                 m.p_los)
        start = TrackEstimate(w.t_truth_s, w.p_truth_site) if with_truth else None
        out.append(Walk(meas, SmootherConfig(height_m=h, covariance=False), start=start))
    return out


def test_walks_at_one_height_hold_the_anchor_heights_worse_than_walks_at_three() -> None:
    one = information_bound(_walks((1.2, 1.2, 1.2)), SIX, PRIOR, OFFSETS_M)
    three = information_bound(_walks((1.2, 0.6, 1.8)), SIX, PRIOR, OFFSETS_M)
    assert np.all(one.offset_sigma_m < 0.5) and np.all(three.offset_sigma_m < 0.5)
    assert np.median(one.height_sigma_m) > 1.5 * np.median(three.height_sigma_m)
    assert one.rms_3d_m > three.rms_3d_m > three.rms_horizontal_m > 0.0
    assert one.layout_cov.shape == (18, 18)
    np.testing.assert_allclose(one.layout_cov, one.layout_cov.T)


def test_the_bound_needs_the_true_tracks() -> None:
    with pytest.raises(InputError, match="true track"):
        information_bound(_walks((1.2,), with_truth=False), SIX, PRIOR, OFFSETS_M)
