"""Per-link NLoS bias as a random walk in the self-calibrating smoother (fusion/selfcal_nlos.py)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from calib.errors import InputError
from fusion.selfcal import SelfCalConfig, SelfCalPrior, Walk, self_calibrate
from fusion.selfcal_nlos import LinkBiasWalk, add_link_bias_walk
from fusion.smoother import SmootherConfig
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors, RangeMeasurements

FIVE = Anchors(("A1", "A2", "A3", "A4", "A5"),
               np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [12.0, 9.0, 2.8], [0.0, 9.0, 2.4], [6.0, -3.0, 2.6]]))


def test_states_per_link_and_knot_tied_by_the_walk() -> None:
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    t = np.array([0.0, 0.4, 1.2, 3.5, 0.1, 0.2])
    j = np.array([0, 0, 0, 0, 2, 2])
    keys, made = add_link_bias_walk(graph, values, LinkBiasWalk(0.1, knot_s=1.0), t_s=t, anchor_idx=j, key_base=7)
    assert len(made) == 4  # anchor 0: knots 0, 1, 3; anchor 2: knot 0
    assert keys[0] == keys[1] != keys[2] != keys[3] and keys[4] == keys[5] and len(set(keys[:4])) == 3
    assert graph.size() == 2 + 2  # one prior per link, one random-walk step per pair of knots
    assert gtsam.Symbol(made[0]).index() == 7
    step = [graph.at(i) for i in range(graph.size()) if isinstance(graph.at(i), gtsam.BetweenFactorVector)]
    sig = sorted(float(f.noiseModel().sigmas()[0]) for f in step)
    assert sig == pytest.approx([0.1, 0.1 * np.sqrt(2.0)])  # a missing knot widens the step


def test_bad_walk_settings_are_refused() -> None:
    with pytest.raises(InputError, match="q_m_per_sqrt_s"):
        LinkBiasWalk(0.0)


def _walk_with_drifting_nlos(seed: int) -> tuple[RangeMeasurements, np.ndarray, np.ndarray]:
    """A3's ranges are NLoS all along with a bias the corrector left, drifting 0.2 -> 0.8 m over the walk."""
    w = synthetic_walk(shape="lemniscate", duration_s=40.0, anchors=FIVE, noise_sigma_m=0.03, seed=seed)
    m = w.meas
    on = m.anchor_idx == 2
    drift = 0.2 + 0.6 * (m.t_s - m.t_s.min()) / np.ptp(m.t_s)
    r = m.range_m + np.where(on, drift, 0.0)
    p = np.where(on, 0.05, 0.97)
    return (RangeMeasurements(m.t_s, m.anchor_idx, r, np.where(on, 0.15, 0.05), p), w.t_truth_s, w.p_truth_site)


def _track_rmse_m(res, t_truth: np.ndarray, p_truth: np.ndarray) -> float:
    tr = res.tracks[0]
    p = np.column_stack([np.interp(tr.t_s, t_truth, p_truth[:, i]) for i in range(2)])
    return float(np.sqrt(np.mean(np.sum((tr.p_site[:, :2] - p) ** 2, axis=1))))


def test_a_drifting_nlos_bias_is_tracked_instead_of_dragging_the_tag() -> None:
    meas, t_truth, p_truth = _walk_with_drifting_nlos(5)
    cfg = SmootherConfig(height_m=1.2, covariance=False)
    prior = SelfCalPrior(offset_sigma_m=np.full(5, 0.5), anchor_sigma_m=np.full(5, 0.02))
    plain = self_calibrate([Walk(meas, cfg)], FIVE, prior)
    walk = self_calibrate([Walk(meas, cfg)], FIVE, prior,
                          config=SelfCalConfig(nlos_walk=LinkBiasWalk(0.05, knot_s=1.0)))
    e_plain, e_walk = _track_rmse_m(plain, t_truth, p_truth), _track_rmse_m(walk, t_truth, p_truth)
    assert e_walk < 0.6 * e_plain
    assert e_walk < 0.05
    assert walk.n_informing[2] == 0 and "A3" in walk.unresolved_offsets
