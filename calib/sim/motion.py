"""Pedestrian motion: a person walking a path at 0.5-1.5 m/s, slowing into turns, with the tag in hand.

Paths are horizontal polylines in the site frame (metres, ENU, floor z = 0), densely sampled. The walker's speed
varies smoothly along the path and is capped where the path bends (lateral acceleration), then the whole walk is
rescaled so that it ends exactly when the scenario does (and, on a loop, at its start). The tag is held in the
right hand in front of the body, bobbing with the gait and waved about its mean pose as the style says.

Body frames: x forward (the tag's board front), y left, z up (the tag antenna's axis).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

MIN_SPEED_MPS = 0.5
MAX_SPEED_MPS = 1.5
STEP_LENGTH_M = 0.7
_DS_M = 0.02  # arc-length grid of a path


@dataclass(frozen=True)
class WalkStyle:
    """How a person walks and holds the tag. Amplitudes are of the slow random waving about the mean hand pose."""

    speed_mps: float = 1.0
    speed_log_sd: float = 0.15
    speed_corr_m: float = 4.0
    lateral_accel_mps2: float = 0.7
    wander_m: float = 0.08
    hand_forward_m: float = 0.35
    hand_right_m: float = 0.15
    hand_height_m: float = 1.15
    wave_m: tuple[float, float, float] = (0.03, 0.03, 0.03)  # forward, left, up
    wave_hz: tuple[float, float] = (0.2, 0.7)
    tilt_deg: float = 8.0  # roll and pitch
    yaw_deg: float = 10.0
    bob_m: float = 0.015
    stand_s: float = 2.0  # standing still at the start and at the end


@dataclass(frozen=True, eq=False)
class Walk:
    """Samples of a walk at a fixed rate. t_s: (N,) s from the start. p_body_site: (N, 3) the walker's ground
    point; heading_rad: (N,) direction of the body's x; p_tag_site: (N, 3) tag antenna; r_tag_site: (N, 3, 3)
    rotation from the tag's body frame to the site frame (None for a walk without a tag)."""

    t_s: NDArray[np.float64]
    p_body_site: NDArray[np.float64]
    heading_rad: NDArray[np.float64]
    p_tag_site: NDArray[np.float64] | None = None
    r_tag_site: NDArray[np.float64] | None = None

    @property
    def speed_mps(self) -> NDArray[np.float64]:
        v = np.linalg.norm(np.diff(self.p_body_site[:, :2], axis=0), axis=1) / np.diff(self.t_s)
        return np.concatenate([v, v[-1:]])


@dataclass(frozen=True, eq=False)
class TagWalk(Walk):
    """A walk with the tag in hand: its antenna's track, p_tag_site and r_tag_site, is always there."""

    p_tag_site: NDArray[np.float64]
    r_tag_site: NDArray[np.float64]


def path_length_m(path_xy: NDArray[np.float64]) -> float:
    """Length of a sampled path (M, 2), m."""
    return float(np.linalg.norm(np.diff(np.asarray(path_xy, dtype=np.float64), axis=0), axis=1).sum())


def rounded_polygon(
    vertices: ArrayLike, *, radius_m: float, closed: bool = True
) -> NDArray[np.float64]:
    """A polyline through ``vertices`` (M, 2) with every corner rounded by a circular arc (radius at most
    ``radius_m``, less where the legs are short), densely sampled. A closed one starts on the leg from the first
    vertex to the second, halfway, and ends there too."""
    v = np.asarray(vertices, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(v, axis=0), axis=1) > 1e-9])
    v = v[keep]
    if closed and len(v) > 1 and np.linalg.norm(v[-1] - v[0]) <= 1e-9:
        v = v[:-1]
    m = len(v)
    if m < (3 if closed else 2):
        raise ValueError("too few distinct vertices")
    # Corners, vectorised: at every vertex of a closed polygon, at the inner ones of an open one. In visiting
    # order, so that a closed path starting on the first leg meets vertex 1 first and vertex 0 last.
    idx = np.r_[np.arange(1, m), 0] if closed else np.arange(1, m - 1)
    a, b, c = v[idx - 1], v[idx], v[(idx + 1) % m]
    la, lc = np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1)
    u1, u2 = (b - a) / la[:, None], (c - b) / lc[:, None]
    turn = np.arccos(np.clip(np.einsum("ij,ij->i", u1, u2), -1.0, 1.0))
    bent = turn > 1e-6
    half = np.tan(np.where(bent, turn, 1.0) / 2.0)
    # A sharp turn gets a tighter arc, not a longer cut: at most radius_m of each leg is cut away.
    cut = np.where(bent, np.minimum.reduce([radius_m * half, np.full_like(la, radius_m), 0.45 * la, 0.45 * lc]), 0.0)
    r = np.where(bent, cut / half, 0.0)
    p_in = b - u1 * cut[:, None]
    side = np.sign(u1[:, 0] * u2[:, 1] - u1[:, 1] * u2[:, 0])
    centre = p_in + (side * r)[:, None] * np.column_stack([-u1[:, 1], u1[:, 0]])
    a0 = np.arctan2(p_in[:, 1] - centre[:, 1], p_in[:, 0] - centre[:, 0])
    n_arc = np.where(bent, np.maximum(np.ceil(r * turn / _DS_M).astype(int), 2), 1)
    k = np.repeat(np.arange(len(idx)), n_arc)
    first = np.repeat(np.cumsum(n_arc) - n_arc, n_arc)
    frac = (np.arange(len(k)) - first) / np.maximum(n_arc[k] - 1, 1)
    ang = a0[k] + side[k] * turn[k] * frac
    arcs = np.where(bent[k, None], centre[k] + r[k, None] * np.column_stack([np.cos(ang), np.sin(ang)]), b[k])
    p_out = arcs[np.cumsum(n_arc) - 1]
    if closed:
        start = (v[0] + v[1]) / 2.0
        seg_from = np.vstack([start[None, :], p_out])
        seg_to = np.vstack([p_in, start[None, :]])
    else:
        seg_from = np.vstack([v[:1], p_out])
        seg_to = np.vstack([p_in, v[-1:]])
    n_seg = np.maximum(np.ceil(np.linalg.norm(seg_to - seg_from, axis=1) / _DS_M).astype(int), 1) + 1
    ks = np.repeat(np.arange(len(seg_from)), n_seg)
    fs = (np.arange(len(ks)) - np.repeat(np.cumsum(n_seg) - n_seg, n_seg)) / (n_seg[ks] - 1)
    segs = seg_from[ks] + fs[:, None] * (seg_to - seg_from)[ks]
    # Interleave: segment 0, arc 0, segment 1, arc 1, ..., last segment.
    order = np.argsort(np.concatenate([2 * ks, 2 * k + 1]), kind="stable")
    out = np.vstack([segs, arcs])[order]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-9])
    out = out[keep]
    if closed:
        out[-1] = out[0]
    return out


def lemniscate(center_xy: Sequence[float], *, half_length_m: float, half_width_m: float) -> NDArray[np.float64]:
    """A figure-eight (lemniscate of Gerono) centred at ``center_xy``, x within +-half_length, y within
    +-half_width, closed and densely sampled."""
    approx_len = 4.0 * (half_length_m + half_width_m) * 1.3
    t = np.linspace(0.0, 2.0 * np.pi, max(int(approx_len / _DS_M), 64))
    x = center_xy[0] + half_length_m * np.sin(t)
    y = center_xy[1] + 2.0 * half_width_m * np.sin(t) * np.cos(t)
    out = np.column_stack([x, y])
    out[-1] = out[0]
    return out


def stadium(a_xy: Sequence[float], b_xy: Sequence[float], *, turn_radius_m: float = 0.35) -> NDArray[np.float64]:
    """Walking a straight line back and forth: out along a -> b, a small U-turn, back, a U-turn at a."""
    a, b = np.asarray(a_xy, dtype=float), np.asarray(b_xy, dtype=float)
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]]) * turn_radius_m
    return rounded_polygon([a - n, b - n, b + n, a + n], radius_m=turn_radius_m, closed=True)


def random_waypoints(
    rng: np.random.Generator,
    *,
    area_xy: tuple[float, float, float, float],
    length_m: float,
    leg_m: tuple[float, float] = (2.5, 5.0),
    max_turn_deg: float = 120.0,
) -> NDArray[np.float64]:
    """An open path wandering about the area (xmin, xmax, ymin, ymax), at least ``length_m`` long: legs of random
    length, each turning at most ``max_turn_deg`` from the last (a person rarely doubles straight back)."""
    x0, x1, y0, y1 = area_xy
    if min(x1 - x0, y1 - y0) < max(1.0, leg_m[0]):
        raise ValueError(f"area {area_xy} is too small for legs of {leg_m[0]:g} m or more")
    pts = [np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])]
    heading = rng.uniform(-np.pi, np.pi)
    legs = 0.0
    while legs < length_m * 1.25 + 10.0:
        q = None
        for shrink, max_turn in ((1.0, max_turn_deg), (1.0, 150.0), (0.5, 150.0), (0.25, 180.0)):
            h_try = heading + np.radians(rng.uniform(-max_turn, max_turn, 64))
            step = shrink * rng.uniform(leg_m[0], leg_m[1], 64)
            q_try = pts[-1][None, :] + step[:, None] * np.column_stack([np.cos(h_try), np.sin(h_try)])
            ok = np.flatnonzero((q_try[:, 0] >= x0) & (q_try[:, 0] <= x1) & (q_try[:, 1] >= y0) & (q_try[:, 1] <= y1))
            if len(ok):
                q, h = q_try[ok[0]], float(h_try[ok[0]])
                break
        if q is None:
            # Cornered: head for the middle of the area.
            q = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
            if np.linalg.norm(q - pts[-1]) < 0.5:
                continue
            h = float(np.arctan2(q[1] - pts[-1][1], q[0] - pts[-1][0]))
        legs += float(np.linalg.norm(q - pts[-1]))
        heading = h
        pts.append(q)
    path = rounded_polygon(pts, radius_m=1.0, closed=False)
    walked = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    if walked[-1] < length_m:
        raise ValueError("random path came out too short")  # cannot happen with legs >= 1.25 length_m
    return path[: int(np.searchsorted(walked, length_m)) + 1]


def aisle_waypoints(
    rng: np.random.Generator,
    xs: Sequence[float],
    ys: Sequence[float],
    *,
    length_m: float,
    jitter_m: float = 0.4,
) -> NDArray[np.float64]:
    """An open path along a grid of aisles (centre lines x = xs[i] and y = ys[j]), at least ``length_m`` long: from
    a random crossing to a random neighbouring one, never straight back unless cornered, each crossing passed
    ``jitter_m`` off the centre lines at most (people do not walk on the line)."""
    gx, gy = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
    if len(gx) < 2 or len(gy) < 2:
        raise ValueError("an aisle grid needs two aisles each way")
    def neighbours(node: tuple[int, int]) -> list[tuple[int, int]]:
        return [(node[0] + dx, node[1] + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= node[0] + dx < len(gx) and 0 <= node[1] + dy < len(gy)]

    def at(node: tuple[int, int]) -> NDArray[np.float64]:
        return np.array([gx[node[0]], gy[node[1]]])

    # Anywhere along an aisle, heading for one of its crossings.
    prev = (int(rng.integers(len(gx))), int(rng.integers(len(gy))))
    nbrs = neighbours(prev)
    node = nbrs[int(rng.integers(len(nbrs)))]
    pts = [at(prev) + rng.uniform(0.0, 1.0) * (at(node) - at(prev)) + rng.uniform(-jitter_m, jitter_m, 2)]
    pts.append(at(node) + rng.uniform(-jitter_m, jitter_m, 2))
    legs = float(np.linalg.norm(pts[1] - pts[0]))
    while legs < length_m * 1.25 + 10.0:
        nbrs = neighbours(node)
        ahead = [b for b in nbrs if b != prev] or nbrs
        prev, node = node, ahead[int(rng.integers(len(ahead)))]
        q = at(node) + rng.uniform(-jitter_m, jitter_m, 2)
        legs += float(np.linalg.norm(q - pts[-1]))
        pts.append(q)
    path = rounded_polygon(pts, radius_m=0.8, closed=False)
    walked = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    return path[: int(np.searchsorted(walked, length_m)) + 1]


def _smooth_noise(rng: np.random.Generator, n: int, corr_samples: float) -> NDArray[np.float64]:
    """Unit-variance noise correlated over ~corr_samples samples: white noise through a Gaussian filter (FFT)."""
    sigma = max(corr_samples, 1.0)
    half = int(np.ceil(3.0 * sigma))
    e = rng.standard_normal(n + 2 * half)
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    m = 1 << int(np.ceil(np.log2(len(e) + len(k) - 1)))  # a power of two keeps the FFT fast
    x = np.fft.irfft(np.fft.rfft(e, m) * np.fft.rfft(k, m), m)[2 * half : 2 * half + n]
    sd = x.std()
    return x / sd if sd > 0 else x


def _curvature(path: NDArray[np.float64], s: NDArray[np.float64]) -> NDArray[np.float64]:
    d1 = np.gradient(path, s, axis=0)
    d2 = np.gradient(d1, s, axis=0)
    num = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    den = np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-12)
    return num / den


def walk_path(
    path_xy: NDArray[np.float64],
    *,
    duration_s: float,
    rate_hz: float,
    style: WalkStyle,
    rng: np.random.Generator,
    closed: bool,
    with_tag: bool = True,
) -> Walk:
    """Walk ``path_xy`` for ``duration_s``: a whole number of laps of a closed path (ending where it started), or
    along an open path as far as the time allows. Standing still for ``style.stand_s`` at both ends. Without
    ``with_tag`` only the body is walked (a bystander)."""
    if duration_s <= 2.0 * style.stand_s + 5.0:
        raise ValueError(f"duration_s {duration_s} is too short for this walk")
    seg = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
    lap_s = np.concatenate([[0.0], np.cumsum(seg)])
    lap_len = float(lap_s[-1])
    moving_s = duration_s - 2.0 * style.stand_s
    if closed:
        # As many laps as the walker's own pace fits (slowing into the turns), so the final pace factor is near 1.
        k_lap = np.convolve(_curvature(path_xy, lap_s), np.ones(25) / 25, mode="same")
        v_lap = np.clip(np.minimum(style.speed_mps, np.sqrt(style.lateral_accel_mps2 / np.maximum(k_lap, 1e-9))),
                        MIN_SPEED_MPS + 0.05, MAX_SPEED_MPS - 0.05)
        t_lap = float(np.sum(seg / (0.5 * (v_lap[1:] + v_lap[:-1]))))
        laps = max(1, int(round(moving_s / t_lap)))
        total = laps * lap_len
    else:
        total = lap_len
    s0 = np.arange(0.0, total + _DS_M, _DS_M)
    s0[-1] = min(s0[-1], total)
    s_mod = np.mod(s0, lap_len) if closed else s0
    if closed:
        s_mod[-1] = lap_len
    xy = np.column_stack([np.interp(s_mod, lap_s, path_xy[:, 0]), np.interp(s_mod, lap_s, path_xy[:, 1])])
    # Lateral wander, faded out at both ends so that a loop closes exactly.
    tangent0 = np.gradient(xy, s0, axis=0)
    tangent0 /= np.maximum(np.linalg.norm(tangent0, axis=1, keepdims=True), 1e-12)
    ends0 = np.minimum(s0, total - s0) if closed else s0
    wander = style.wander_m * _smooth_noise(rng, len(s0), 3.0 / _DS_M) * np.clip(ends0 / 2.0, 0.0, 1.0)
    # Less wander in tight turns, where it would fold the path.
    # (The curvature is spread by a Gaussian of 1 m so that the wander fades in and out smoothly, not as a kink.)
    g = np.exp(-0.5 * (np.arange(-150, 151) / 50.0) ** 2)
    kappa0 = np.convolve(_curvature(xy, s0), g / g.sum(), mode="same")
    wander = wander / (1.0 + 4.0 * kappa0)
    xy_w = xy + wander[:, None] * np.column_stack([-tangent0[:, 1], tangent0[:, 0]])
    # Pace along the path actually walked (the wander shortens the inside of a turn).
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy_w, axis=0), axis=1))])
    s = np.maximum.accumulate(s + 1e-12 * np.arange(len(s)))
    walked = float(s[-1])
    kappa = np.convolve(_curvature(xy_w, s), np.ones(25) / 25, mode="same")
    v_cap = np.sqrt(style.lateral_accel_mps2 / np.maximum(kappa, 1e-9))
    v_free = style.speed_mps * np.exp(style.speed_log_sd * _smooth_noise(rng, len(s), style.speed_corr_m / _DS_M))
    # Starting from and coming to a standstill at about 1 m/s^2.
    ends = np.minimum(s, walked - s) if closed else s
    v_ramp = np.maximum(np.sqrt(2.0 * 1.0 * ends), 0.05)
    ds = np.diff(s)

    def times(pace: float) -> NDArray[np.float64]:
        v = np.clip(np.minimum(pace * v_free, v_cap), MIN_SPEED_MPS + 0.05, MAX_SPEED_MPS - 0.05)
        v = np.minimum(v, v_ramp)
        return np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v[1:] + v[:-1])))])

    if closed:
        # A whole number of laps in exactly the time given: find the pace factor by bisection (the speed limits
        # hold whatever it is), and end within the exact time by a last uniform stretch of well under 1 %.
        lo, hi = 0.2, 5.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if times(mid)[-1] > moving_s else (lo, mid)
        t_of_s = times(0.5 * (lo + hi))
        t_of_s *= moving_s / t_of_s[-1]
    else:
        t_of_s = times(1.0)
        if t_of_s[-1] < moving_s:
            raise ValueError("open path is too short for the duration")
    tangent = np.gradient(xy_w, s, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)

    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    t_move = np.clip(t - style.stand_s, 0.0, t_of_s[-1])
    s_t = np.interp(t_move, t_of_s, s)
    body = np.column_stack([np.interp(s_t, s, xy_w[:, 0]), np.interp(s_t, s, xy_w[:, 1]), np.zeros(n)])
    heading = np.unwrap(np.arctan2(np.interp(s_t, s, tangent[:, 1]), np.interp(s_t, s, tangent[:, 0])))
    walk = Walk(t, body, heading)
    return _with_tag(walk, s_t, style, rng) if with_tag else walk


def _waves(
    rng: np.random.Generator, t: NDArray[np.float64], hz: tuple[float, float], k: int = 3
) -> NDArray[np.float64]:
    """A smooth random signal of unit RMS: k sinusoids with random frequencies in ``hz`` and random phases."""
    f = rng.uniform(hz[0], hz[1], k)
    ph = rng.uniform(0.0, 2.0 * np.pi, k)
    return np.sqrt(2.0 / k) * np.sin(2.0 * np.pi * f[None, :] * t[:, None] + ph[None, :]).sum(axis=1)


def rotation_zyx(
    yaw: NDArray[np.float64], pitch: NDArray[np.float64], roll: NDArray[np.float64]
) -> NDArray[np.float64]:
    """R = Rz(yaw) Ry(pitch) Rx(roll), (N, 3, 3): intrinsic z-y-x Euler angles in radians."""
    angles = np.column_stack([np.ravel(yaw), np.ravel(pitch), np.ravel(roll)])
    return Rotation.from_euler("ZYX", angles).as_matrix().reshape(-1, 3, 3)


def _with_tag(walk: Walk, s_t: NDArray[np.float64], style: WalkStyle, rng: np.random.Generator) -> TagWalk:
    t = walk.t_s
    fwd = style.hand_forward_m + style.wave_m[0] * _waves(rng, t, style.wave_hz)
    left = -style.hand_right_m + style.wave_m[1] * _waves(rng, t, style.wave_hz)
    # The hand stays clear of the torso.
    r = np.hypot(fwd, left)
    grow = np.maximum(1.0, 0.28 / np.maximum(r, 1e-9))
    fwd, left = fwd * grow, left * grow
    up = style.hand_height_m + style.wave_m[2] * _waves(rng, t, style.wave_hz)
    up = up + style.bob_m * np.sin(2.0 * np.pi * s_t / STEP_LENGTH_M)
    c, s = np.cos(walk.heading_rad), np.sin(walk.heading_rad)
    p_tag = walk.p_body_site + np.column_stack([c * fwd - s * left, s * fwd + c * left, up])
    yaw = walk.heading_rad + np.radians(style.yaw_deg) * _waves(rng, t, style.wave_hz)
    pitch = np.radians(style.tilt_deg) * _waves(rng, t, style.wave_hz)
    roll = np.radians(style.tilt_deg) * _waves(rng, t, style.wave_hz)
    return TagWalk(t, walk.p_body_site, walk.heading_rad, p_tag, rotation_zyx(yaw, pitch, roll))


def stand_still(
    p_xy: Sequence[float], *, duration_s: float, rate_hz: float, rng: np.random.Generator, sway_m: float = 0.03
) -> Walk:
    """A person standing (swaying a little) at one spot: a body that blocks, without a tag."""
    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    x = p_xy[0] + sway_m * _waves(rng, t, (0.05, 0.3))
    y = p_xy[1] + sway_m * _waves(rng, t, (0.05, 0.3))
    return Walk(t, np.column_stack([x, y, np.zeros(n)]), np.zeros(n))
