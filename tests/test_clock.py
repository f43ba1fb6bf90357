"""Clock alignment mocap <-> UWB host clock (calib.clock) on synthetic walks with known offset and drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.clock import AlignConfig, ClockModel, LinkRanges, align_clocks
from calib.errors import AlignmentError
from calib.pose import PoseTrack

ANCHORS = np.array([[3.0, 3.0, 2.0], [-3.0, 3.0, 2.1], [0.0, -3.5, 1.9]])


def walk(seed: int, duration_s: float, *, rate_hz: float = 120.0, still: bool = False) -> PoseTrack:
    """A person wandering in a 6 m room with the tag at hand height, waving it (mocap clock from 0)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    if still:
        p = np.tile([0.5, -0.2, 1.1], (len(t), 1))
    else:
        x = np.zeros_like(t)
        y = np.zeros_like(t)
        for k in range(1, 12):
            f = k / 60.0
            x += rng.normal(0, 1.5 / k) * np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
            y += rng.normal(0, 1.5 / k) * np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
        wave = 0.15 * np.sin(2 * math.pi * 1.1 * t)
        p = np.column_stack([x + wave, y, 1.1 + 0.2 * np.sin(2 * math.pi * 0.9 * t)])
    ang = 0.6 * np.sin(2 * math.pi * 0.5 * t)
    q = np.column_stack([np.zeros_like(t), np.sin(ang / 2), np.zeros_like(t), np.cos(ang / 2)])
    return PoseTrack(t, p, q)


def distance_fn_for(track: PoseTrack):
    def fn(t_mocap_s: np.ndarray, link: np.ndarray) -> np.ndarray:
        out = np.full(len(t_mocap_s), np.nan)
        ok = (t_mocap_s >= track.t_s[0]) & (t_mocap_s <= track.t_s[-1])
        if np.any(ok):
            p = track.interpolate(t_mocap_s[ok]).p_site
            out[ok] = np.linalg.norm(p - ANCHORS[link[ok]], axis=1)
        return out

    return fn


def to_body(q_xyzw: np.ndarray, v_site: np.ndarray) -> np.ndarray:
    """Site-frame vectors (M, 3) in the body frames of the poses (M, 4): the inverse rotation."""
    u, w = -q_xyzw[:, :3], q_xyzw[:, 3:4]
    t = 2.0 * np.cross(u, v_site)
    return v_site + w * t + np.cross(u, t)


def pose_fn_for(track: PoseTrack):
    """The tag's position and the direction to each link's anchor in the tag frame (calib.clock.TagPoseFn)."""
    def fn(t_mocap_s: np.ndarray, link: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.full((len(t_mocap_s), 3), np.nan)
        u = np.full((len(t_mocap_s), 3), np.nan)
        ok = (t_mocap_s >= track.t_s[0]) & (t_mocap_s <= track.t_s[-1])
        at = track.interpolate(t_mocap_s[ok])
        v = ANCHORS[link[ok]] - at.p_site
        p[ok] = at.p_site
        u[ok] = to_body(at.q_xyzw, v / np.linalg.norm(v, axis=1, keepdims=True))
        return p, u

    return fn


def ranges(
    track: PoseTrack, clock: ClockModel, *, seed: int, noise_m: float = 0.02, t_start: float = 1.0,
    t_end: float | None = None, outliers: float = 0.0, nlos_stretch: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10 Hz TDMA ranges to each anchor: host times, link index, raw range = distance + per-anchor bias + noise."""
    rng = np.random.default_rng(seed)
    t_end = track.t_s[-1] - 1.0 if t_end is None else t_end
    ts, links, rs = [], [], []
    for a in range(len(ANCHORS)):
        tm = np.arange(t_start + a / 30.0, t_end, 0.1)
        d = np.linalg.norm(track.interpolate(tm).p_site - ANCHORS[a], axis=1)
        r = d + 0.05 * (a + 1) + rng.normal(0.0, noise_m, len(d))
        if nlos_stretch and a == 0:
            # An NLoS stretch: a third of the session behind a board, +0.4..0.8 m.
            m = (tm > 0.3 * t_end) & (tm < 0.63 * t_end)
            r[m] += rng.uniform(0.4, 0.8, int(m.sum()))
        if outliers:
            m = rng.random(len(r)) < outliers
            r[m] += rng.uniform(1.0, 6.0, int(m.sum()))
        ts.append(clock.host_from_mocap(tm))
        links.append(np.full(len(tm), a))
        rs.append(r)
    return np.concatenate(ts), np.concatenate(links), np.concatenate(rs)


def test_clock_model_inverse_and_rebase() -> None:
    c = ClockModel(0.35, 40.0, 100.0, 0.001, 2.0, 0.3)
    t = np.array([0.0, 100.0, 3600.0])
    np.testing.assert_allclose(c.mocap_from_host(c.host_from_mocap(t)), t, atol=1e-9)
    r = c.rebased(0.0)
    np.testing.assert_allclose(r.host_from_mocap(t), c.host_from_mocap(t), atol=1e-12)
    assert r.offset_s == pytest.approx(0.35 - 40e-6 * 100.0)
    # var(o0) = so^2 + (sd*dt)^2 + 2 rho so sd dt with dt = -100 s, sd = 2e-6 /s.
    expect = math.sqrt(0.001**2 + (2e-6 * 100) ** 2 - 2 * 0.3 * 0.001 * 2e-6 * 100)
    assert r.offset_sigma_s == pytest.approx(expect)
    back = r.rebased(100.0)
    assert back.offset_sigma_s == pytest.approx(0.001)
    assert back.offset_drift_corr == pytest.approx(0.3)


@pytest.mark.parametrize("offset_s, drift_ppm", [(0.32, 25.0), (-0.8, -40.0), (1.7e9, 10.0)])
def test_known_offset_and_drift_are_recovered(offset_s: float, drift_ppm: float) -> None:
    track = walk(1, 200.0)
    truth = ClockModel(offset_s, drift_ppm, 100.0)
    t_host, link, rng_m = ranges(track, truth, seed=2, noise_m=0.01)
    res = align_clocks(
        LinkRanges(t_host, link, rng_m), distance_fn_for(track), link_names=["A0", "A1", "A2"],
        mocap_span_s=(track.t_s[0], track.t_s[-1]),
    )
    est = res.clock.rebased(100.0)
    assert abs(est.offset_s - offset_s) < 0.002
    assert abs(est.drift_ppm - drift_ppm) < 10.0
    # The reported uncertainty covers the error.
    assert abs(est.offset_s - offset_s) < 4 * est.offset_sigma_s
    assert abs(est.drift_ppm - drift_ppm) < 4 * est.drift_sigma_ppm
    assert res.inlier_fraction > 0.95
    assert res.link_bias_m["A2"] == pytest.approx(0.15, abs=0.005)


def test_robust_to_nlos_stretch_and_outliers() -> None:
    track = walk(4, 240.0)
    truth = ClockModel(0.45, -15.0, 120.0)
    t_host, link, rng_m = ranges(track, truth, seed=5, noise_m=0.02, outliers=0.05, nlos_stretch=True)
    res = align_clocks(
        LinkRanges(t_host, link, rng_m), distance_fn_for(track), link_names=["A0", "A1", "A2"],
        mocap_span_s=(track.t_s[0], track.t_s[-1]),
    )
    est = res.clock.rebased(120.0)
    assert abs(est.offset_s - 0.45) < 0.003
    assert abs(est.drift_ppm + 15.0) < 15.0
    assert res.inlier_fraction < 0.95  # the outliers and the NLoS stretch were seen, and set aside


def test_uwb_longer_than_mocap_and_drift_off() -> None:
    track = walk(6, 120.0)
    truth = ClockModel(-2.0)
    t_host, link, rng_m = ranges(track, truth, seed=7, noise_m=0.01)
    # The recording ran 30 s before mocap started: those ranges have no mocap and must not hurt.
    early = truth.host_from_mocap(np.arange(-30.0, 0.0, 0.1))
    t_host = np.concatenate([early, t_host])
    link = np.concatenate([np.zeros(len(early), dtype=int), link])
    rng_m = np.concatenate([np.full(len(early), 4.2), rng_m])
    res = align_clocks(
        LinkRanges(t_host, link, rng_m), distance_fn_for(track), link_names=["A0", "A1", "A2"],
        mocap_span_s=(track.t_s[0], track.t_s[-1]), config=AlignConfig(estimate_drift=False),
    )
    assert abs(res.clock.offset_s + 2.0) < 0.002
    assert res.clock.drift_ppm == 0.0 and res.clock.drift_sigma_ppm is None


def test_error_when_nothing_matches() -> None:
    track = walk(8, 150.0)
    other = walk(9, 150.0)  # ranges from another walk: no offset makes them agree
    t_host, link, rng_m = ranges(other, ClockModel(0.3), seed=10)
    with pytest.raises(AlignmentError, match="do not agree"):
        align_clocks(
            LinkRanges(t_host, link, rng_m), distance_fn_for(track), link_names=["A0", "A1", "A2"],
            mocap_span_s=(track.t_s[0], track.t_s[-1]),
        )


def test_error_when_streams_do_not_overlap() -> None:
    track = walk(11, 100.0)
    t_host, link, rng_m = ranges(track, ClockModel(0.0), seed=12)
    with pytest.raises(AlignmentError, match="do not overlap"):
        align_clocks(
            LinkRanges(t_host, link, rng_m), distance_fn_for(track), link_names=["A0", "A1", "A2"],
            mocap_span_s=(track.t_s[0], track.t_s[-1]), config=AlignConfig(offset_bounds_s=(500.0, 600.0)),
        )
    with pytest.raises(AlignmentError, match="too few"):
        align_clocks(
            LinkRanges(t_host[:5], link[:5], rng_m[:5]), distance_fn_for(track), link_names=["A0", "A1", "A2"],
            mocap_span_s=(track.t_s[0], track.t_s[-1]),
        )


def test_error_when_tag_stands_still() -> None:
    track = walk(13, 100.0, still=True)
    t_host, link, rng_m = ranges(track, ClockModel(0.2), seed=14)
    with pytest.raises(AlignmentError, match="not observable"):
        align_clocks(
            LinkRanges(t_host, link, rng_m), distance_fn_for(track), link_names=["A0", "A1", "A2"],
            mocap_span_s=(track.t_s[0], track.t_s[-1]),
        )


def pose_biased_ranges(track: PoseTrack, clock: ClockModel, *, seed: int) -> tuple[np.ndarray, ...]:
    """10 Hz ranges whose bias follows the tag's pose, as multipath and the antenna pattern make it: a 6 cm field
    over the room (a different one per anchor) and 4 cm towards the board's back, plus 1 cm of white noise."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.0, 2.0 * math.pi, (len(ANCHORS), 2))
    ts, links, rs = [], [], []
    for a in range(len(ANCHORS)):
        tm = np.arange(1.0 + a / 30.0, track.t_s[-1] - 1.0, 0.1)
        at = track.interpolate(tm)
        v = ANCHORS[a] - at.p_site
        d = np.linalg.norm(v, axis=1)
        u = to_body(at.q_xyzw, v / d[:, None])
        x, y = at.p_site[:, 0], at.p_site[:, 1]
        field = 0.06 * np.sin(2 * math.pi * x / 1.5 + phase[a, 0]) * np.cos(2 * math.pi * y / 1.8 + phase[a, 1])
        ts.append(clock.host_from_mocap(tm))
        links.append(np.full(len(tm), a))
        rs.append(d + 0.05 * (a + 1) + field + 0.04 * u[:, 0] + rng.normal(0.0, 0.01, len(d)))
    return np.concatenate(ts), np.concatenate(links), np.concatenate(rs)


def test_a_pose_dependent_bias_is_modelled_not_taken_for_the_clock() -> None:
    track = walk(1, 240.0)
    truth = ClockModel(0.3, 20.0, 120.0)
    t_host, link, rng_m = pose_biased_ranges(track, truth, seed=11)
    kw = dict(link_names=["A0", "A1", "A2"], mocap_span_s=(track.t_s[0], track.t_s[-1]))
    plain = align_clocks(LinkRanges(t_host, link, rng_m), distance_fn_for(track), **kw).clock.rebased(120.0)
    posed = align_clocks(LinkRanges(t_host, link, rng_m), distance_fn_for(track), tag_pose_fn=pose_fn_for(track), **kw)
    est = posed.clock.rebased(120.0)
    # Left in the residuals the bias is noise three times the white noise; modelled, the drift is three times
    # better determined, and still within its own uncertainty.
    assert est.drift_sigma_ppm < 0.5 * plain.drift_sigma_ppm
    assert abs(est.drift_ppm - 20.0) < 3 * est.drift_sigma_ppm and est.drift_sigma_ppm < 5.0
    assert abs(est.offset_s - 0.3) < 0.001
    assert posed.residual_rms_m < 0.015  # the bias model took the field and the pattern out


def test_the_pose_model_costs_nothing_where_the_bias_does_not_follow_the_pose() -> None:
    track = walk(1, 200.0)
    truth = ClockModel(0.32, 25.0, 100.0)
    t_host, link, rng_m = ranges(track, truth, seed=2, noise_m=0.01)
    kw = dict(link_names=["A0", "A1", "A2"], mocap_span_s=(track.t_s[0], track.t_s[-1]))
    plain = align_clocks(LinkRanges(t_host, link, rng_m), distance_fn_for(track), **kw).clock
    posed = align_clocks(LinkRanges(t_host, link, rng_m), distance_fn_for(track), tag_pose_fn=pose_fn_for(track),
                         **kw).clock
    # Its prior, estimated from the data, shrinks to nothing: the clock comes out as without it.
    assert posed.drift_sigma_ppm < 1.05 * plain.drift_sigma_ppm
    assert abs(posed.rebased(100.0).drift_ppm - plain.rebased(100.0).drift_ppm) < 0.2 * plain.drift_sigma_ppm


def test_ranges_with_a_blocked_first_path_are_left_out() -> None:
    """The carrier's body shadows an anchor whenever the tag moves away from it: the first-path level drops 10 dB
    and the range reads 5-15 cm long. That excess follows the direction of motion, as a clock offset does (here it
    passes for one of 50 ms); the level, far below what the link receives at that pose, gives it away."""
    track = walk(4, 240.0)
    truth = ClockModel(0.45, -15.0, 120.0)
    rng = np.random.default_rng(5)
    ts, links, rs, levels = [], [], [], []
    for a in range(len(ANCHORS)):
        tm = np.arange(1.0 + a / 30.0, track.t_s[-1] - 1.0, 0.1)
        d = np.linalg.norm(track.interpolate(tm).p_site - ANCHORS[a], axis=1)
        away = (np.linalg.norm(track.interpolate(tm + 0.05).p_site - ANCHORS[a], axis=1) - d) / 0.05 > 0.3
        ts.append(truth.host_from_mocap(tm))
        links.append(np.full(len(tm), a))
        excess = np.where(away, rng.uniform(0.05, 0.15, len(d)), 0.0)
        rs.append(d + 0.05 * (a + 1) + rng.normal(0.0, 0.01, len(d)) + excess)
        levels.append(-75.0 - 20.0 * np.log10(d) + rng.normal(0.0, 0.7, len(d)) - np.where(away, 10.0, 0.0))
    t_host, link, rng_m, fppl = (np.concatenate(v) for v in (ts, links, rs, levels))
    kw = dict(link_names=["A0", "A1", "A2"], mocap_span_s=(track.t_s[0], track.t_s[-1]), tag_pose_fn=pose_fn_for(track))
    fooled = align_clocks(LinkRanges(t_host, link, rng_m), distance_fn_for(track), **kw).clock.rebased(120.0)
    assert abs(fooled.offset_s - 0.45) > 0.02
    fp_ranges = LinkRanges(t_host, link, rng_m, first_path_dbm=fppl)
    est = align_clocks(fp_ranges, distance_fn_for(track), **kw).clock.rebased(120.0)
    assert abs(est.offset_s - 0.45) < 0.002 and abs(est.offset_s - 0.45) < 4 * est.offset_sigma_s
    assert abs(est.drift_ppm + 15.0) < 3 * est.drift_sigma_ppm


def test_config_refuses_a_non_positive_spline_spacing_or_prior() -> None:
    with pytest.raises(ValueError, match="positive"):
        AlignConfig(knot_spacing_m=0.0)
    with pytest.raises(ValueError, match="positive"):
        AlignConfig(bias_prior_m=-0.1)
