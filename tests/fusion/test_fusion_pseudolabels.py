"""Pseudo-labels from a smoothed track (fusion.pseudolabels): true ranges from geometry where the track is sure,
classes from the corrector's posterior checked against the residual."""

from __future__ import annotations

import numpy as np

from fusion.pseudolabels import PseudoLabelConfig, pseudo_labels, track_at
from fusion.types import Anchors, TrackEstimate


def _scene() -> tuple[TrackEstimate, Anchors]:
    t = np.arange(0.0, 10.0, 0.1)
    p = np.column_stack([t, 0.5 * t, np.full_like(t, 1.2)])
    cov = np.tile(np.diag([0.01 ** 2, 0.01 ** 2, 0.0]), (len(t), 1, 1))
    cov[50:60] = np.diag([0.5 ** 2, 0.5 ** 2, 0.0])  # an uncertain stretch
    anchors = Anchors(("A1", "A2"), np.array([[0.0, 10.0, 2.0], [12.0, 0.0, 2.0]]))
    return TrackEstimate(t, p, cov), anchors


def test_track_at_interpolates_and_is_unsure_off_the_track() -> None:
    track, _ = _scene()
    p, sig = track_at(track, np.array([0.05, 5.25, 20.0]))
    np.testing.assert_allclose(p[0], [0.05, 0.025, 1.2])
    assert sig[0] < 0.02 and sig[1] > 0.4 and np.isinf(sig[2])


def test_labels_follow_geometry_and_posterior() -> None:
    track, anchors = _scene()
    rng = np.random.default_rng(0)
    n = 400
    t = np.sort(rng.uniform(0.0, 9.9, n))
    a = rng.integers(0, 2, n)
    p_true, _ = track_at(track, t)
    dist = np.linalg.norm(p_true - anchors.p_site[a], axis=1)
    nlos_true = rng.random(n) < 0.3
    delay = 0.2  # the antenna delay: every range longer by it
    raw = dist + delay + np.where(nlos_true, rng.uniform(0.5, 1.5, n), 0.0) + rng.normal(0, 0.02, n)
    p_los = np.where(nlos_true, 0.1, 0.95)
    p_los[:20] = np.where(nlos_true[:20], 0.95, 0.1)  # the corrector is wrong on the first 20 rows
    lab = pseudo_labels(track, anchors, t_s=t, anchor_idx=a, raw_range_m=raw, p_los=p_los)
    sure = lab.position_sigma_m < PseudoLabelConfig().max_position_sigma_m
    assert not lab.labelled[~sure].any()
    assert lab.labelled[sure].mean() > 0.9
    np.testing.assert_allclose(lab.true_range_m[lab.labelled], dist[lab.labelled], atol=1e-9)
    ok = lab.labelled
    wrong = np.zeros(n, dtype=bool)
    wrong[:20] = True
    assert np.all(lab.nlos[ok & ~wrong] == nlos_true[ok & ~wrong])
    # an NLoS range the corrector called LoS: the excess over the LoS level overrides it
    assert np.all(lab.nlos[ok & wrong & nlos_true] == 1) and (ok & wrong & nlos_true).any()
    # a LoS range the corrector called NLoS: no residual tells it from a small NLoS excess, the call stands
    assert np.all(lab.nlos[ok & wrong & ~nlos_true] == 1)


def test_track_range_covers_every_certain_row_whatever_its_class() -> None:
    track, anchors = _scene()
    t = np.linspace(0.0, 9.9, 200)
    a = np.arange(200) % 2
    p_true, sig = track_at(track, t)
    dist = np.linalg.norm(p_true - anchors.p_site[a], axis=1)
    # one range in four of A2 carries an excess between the class thresholds: called LoS, it gets no class label
    raw = dist + np.where(np.arange(200) % 8 == 7, 0.22, 0.0)
    lab = pseudo_labels(track, anchors, t_s=t, anchor_idx=a, raw_range_m=raw, p_los=np.full(200, 0.95))
    sure = sig < PseudoLabelConfig().max_position_sigma_m
    np.testing.assert_allclose(lab.track_range_m[sure], dist[sure], atol=1e-9)
    assert np.isnan(lab.track_range_m[~sure]).all() and (~sure).any()
    assert (sure & ~lab.labelled).any()  # certain but unlabelled rows still carry the track's range
