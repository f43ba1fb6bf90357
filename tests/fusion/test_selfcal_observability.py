"""Anchor observability up to the gauge (fusion/selfcal_observability.py) and, in the self-calibrating smoother,
an anchor height the walk does not resolve held at its prior while its x, y are refined."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.selfcal import SelfCalPrior, Walk, self_calibrate
from fusion.selfcal_observability import best_rigid_alignment, gauge_basis, layout_ambiguities, project_out_gauge
from fusion.smoother import SmootherConfig
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors, RangeMeasurements, TrackEstimate

SIX = np.array([[0, 0, 2.5], [12, 0, 0.8], [12, 9, 2.8], [0, 9, 1.0], [6, -2, 3.0], [6, 11, 0.5]], dtype=float)


def _rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(("planar", "dim"), [(True, 3), (False, 6)])
def test_gauge_basis_is_orthonormal_and_leaves_distances_unchanged(planar: bool, dim: int) -> None:
    g = gauge_basis(SIX, planar=planar)
    assert g.shape == (18, dim)
    np.testing.assert_allclose(g.T @ g, np.eye(dim), atol=1e-12)
    for col in g.T:  # a first-order rigid motion keeps every pairwise distance to first order
        d = col.reshape(-1, 3)
        for i in range(6):
            for j in range(i):
                assert (SIX[i] - SIX[j]) @ (d[i] - d[j]) == pytest.approx(0.0, abs=1e-12)


def test_collinear_anchors_lose_the_rotation_about_their_line() -> None:
    line = np.array([[0.0, 0.0, 2.0], [5.0, 0.0, 2.0], [10.0, 0.0, 2.0]])
    assert gauge_basis(line, planar=False).shape[1] == 5


def test_pure_gauge_spread_is_projected_out_and_shape_spread_kept() -> None:
    g = gauge_basis(SIX, planar=True)
    shape = np.zeros(18)
    shape[2] = 1.0  # the first anchor's height: not a planar gauge direction
    cov = 0.3**2 * g @ g.T + 0.01**2 * np.eye(18) + 0.2**2 * np.outer(shape, shape)
    rel = project_out_gauge(cov, SIX, planar=True)
    sd = np.sqrt(np.diag(rel)).reshape(-1, 3)
    assert np.all(np.sqrt(np.diag(cov)).reshape(-1, 3)[:, :2] > 0.05)  # raw marginals carry the gauge
    assert np.all(sd[:, :2] < 0.011)
    assert sd[0, 2] == pytest.approx(0.2, rel=0.02)


@pytest.mark.parametrize("planar", [True, False])
def test_best_rigid_alignment_undoes_a_rigid_motion(planar: bool) -> None:
    moved = SIX @ _rot_z(7.0).T + np.array([0.4, -0.3, 0.0 if planar else 0.2])
    np.testing.assert_allclose(best_rigid_alignment(moved, SIX, planar=planar), SIX, atol=1e-9)


def test_a_height_the_walk_cannot_see_keeps_its_prior_and_is_named() -> None:
    """A walk at one height a long way from A5 and A6 (raised on poles far outside): their heights barely change a
    range, so they keep their priors and are named, while every x, y is refined."""
    ids = tuple(f"A{i}" for i in range(6))
    p_true = SIX.copy()
    p_true[4] = [6.0, -40.0, 3.0]
    p_true[5] = [6.0, 50.0, 0.5]
    perturbed = p_true + np.random.default_rng(1).normal(0.0, 0.1, p_true.shape)
    w = synthetic_walk(shape="lemniscate", duration_s=40.0, anchors=Anchors(ids, p_true), noise_sigma_m=0.03,
                       seed=4, height_m=1.2)
    m = w.meas
    meas = RangeMeasurements(m.t_s, m.anchor_idx, m.range_m, np.full(len(m), 0.03), m.p_los)
    prior = SelfCalPrior(offset_sigma_m=np.full(6, 0.5), anchor_sigma_m=np.full(6, 0.5), refine_anchors=True)
    res = self_calibrate([Walk(meas, SmootherConfig(height_m=1.2, covariance=False))], Anchors(ids, perturbed),
                         prior)
    assert set(res.unresolved_anchor_heights) >= {"A4", "A5"}
    assert "A0" not in res.unresolved_anchor_heights and res.unresolved_anchors == ()
    held = [ids.index(a) for a in res.unresolved_anchor_heights]
    np.testing.assert_array_equal(res.p_anchors_site[held, 2], perturbed[held, 2])
    assert np.all(res.p_anchors_site[:, :2] != perturbed[:, :2])
    assert res.summary()["unresolved_anchor_heights"] == list(res.unresolved_anchor_heights)


def test_layout_ambiguities_name_what_the_anchor_shape_leaves_open() -> None:
    line = np.array([[1.0, 2.3, 1.09], [1.0, 1.0, 1.06], [1.07, -0.8, 1.1], [1.09, -2.5, 1.1]])  # RCV sequence 2
    plane = SIX.copy()
    plane[:, 2] = 2.5
    assert "rotation about their line" in layout_ambiguities(line, planar=False)[0]
    assert "mirror" in layout_ambiguities(line, planar=True)[0]
    assert "plane" in layout_ambiguities(plane, planar=False)[0]
    assert layout_ambiguities(plane, planar=True) == ()
    assert layout_ambiguities(SIX, planar=False) == ()


def test_the_result_of_collinear_anchors_names_the_rotation() -> None:
    ids = ("A1", "A2", "A3")
    line = Anchors(ids, np.array([[0.0, 0.0, 2.0], [6.0, 0.0, 2.0], [12.0, 0.0, 2.0]]))
    w = synthetic_walk(shape="lemniscate", duration_s=20.0, anchors=line, noise_sigma_m=0.03, seed=2, height_m=1.2)
    prior = SelfCalPrior(offset_sigma_m=np.full(3, 0.5), anchor_sigma_m=np.full(3, 0.02))
    res = self_calibrate([Walk(w.meas, SmootherConfig(height_m=1.2, covariance=False))], line, prior)
    assert res.summary()["ambiguities"] == list(layout_ambiguities(line.p_site, planar=True))
    assert "mirror" in res.ambiguities[0]


def test_a_start_on_the_mirror_side_of_coplanar_anchors_fits_as_well() -> None:
    """3-D, four anchors at one height: the track mirrored about their plane fits the ranges as well (equal graph
    error), which is why the result names the mirror rather than trusting a marginal. (Offsets known to 2 cm: with
    a 0.5 m prior the height and the common offset trade off as on RCV sequence 3, both starts ending at the plane
    +- 2.5 m with offsets near -0.31 m.)"""
    ids = ("A1", "A2", "A3", "A4")
    flat = Anchors(ids, np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.5], [12.0, 9.0, 2.5], [0.0, 9.0, 2.5]]))
    w = synthetic_walk(shape="lemniscate", duration_s=20.0, anchors=flat, noise_sigma_m=0.03, seed=3, height_m=1.2)
    prior = SelfCalPrior(offset_sigma_m=np.full(4, 0.02), anchor_sigma_m=np.full(4, 0.02))
    cfg = SmootherConfig(covariance=False)
    below, above = w.p_truth_site.copy(), w.p_truth_site.copy()
    above[:, 2] = 2 * 2.5 - above[:, 2]
    res = [self_calibrate([Walk(w.meas, cfg, start=TrackEstimate(w.t_truth_s, p))], flat, prior) for p in (below, above)]
    z = [float(np.mean(r.tracks[0].p_site[:, 2])) for r in res]
    assert z[0] == pytest.approx(1.2, abs=0.1) and z[1] == pytest.approx(3.8, abs=0.1)
    assert np.isfinite(res[0].graph_error)
    assert res[1].graph_error == pytest.approx(res[0].graph_error, rel=1e-3)
    np.testing.assert_allclose(res[0].total_offset_m, res[1].total_offset_m, atol=1e-3)
    assert "mirror" in res[0].ambiguities[0]
