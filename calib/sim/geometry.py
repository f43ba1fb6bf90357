"""What lies between the tag and an anchor: boxes of a material (walls, boards, roadblocks, partitions) and people
(vertical cylinders), each ray's first-path loss, geometric excess delay and LoS/NLoS label.

Positions are site-frame metres (ENU, z up, floor at z = 0). Everything is vectorised over N rays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from calib.sim.radio import Blockage, RadioProfile


@dataclass(frozen=True)
class Box:
    """An oriented box: centre (3,) m, size (3,) m along its own x, y, z, yaw about z in degrees, a material name."""

    name: str
    material: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if len(self.center_m) != 3 or len(self.size_m) != 3:
            raise ValueError(f"box {self.name!r}: center_m and size_m need 3 values")
        if min(self.size_m) <= 0:
            raise ValueError(f"box {self.name!r}: every size must be positive")

    def to_toml(self) -> dict[str, Any]:
        return {
            "name": self.name, "material": self.material, "center_m": [float(v) for v in self.center_m],
            "size_m": [float(v) for v in self.size_m], "yaw_deg": float(self.yaw_deg),
        }


def box_from_corners(name: str, material: str, a_xy: Sequence[float], b_xy: Sequence[float], *,
                     thickness_m: float, height_m: float, z0_m: float = 0.0) -> Box:
    """A wall-like box standing on the floor (or at z0) from point a to point b, centred on the segment."""
    a, b = np.asarray(a_xy, dtype=float), np.asarray(b_xy, dtype=float)
    mid = (a + b) / 2.0
    length = float(np.hypot(*(b - a)))
    yaw = float(np.degrees(np.arctan2(b[1] - a[1], b[0] - a[0])))
    centre = (float(mid[0]), float(mid[1]), z0_m + height_m / 2.0)
    return Box(name, material, centre, (length, thickness_m, height_m), yaw)


def box_chords_m(p0: NDArray[np.float64], p1: NDArray[np.float64], boxes: Sequence[Box]) -> NDArray[np.float64]:
    """Length of each segment p0[i] -> p1[i] inside each box, (N, B) m. p0, p1: (N, 3)."""
    n = len(p0)
    out = np.zeros((n, len(boxes)))
    seg = p1 - p0
    length = np.linalg.norm(seg, axis=1)
    for j, box in enumerate(boxes):
        c, s = np.cos(np.radians(box.yaw_deg)), np.sin(np.radians(box.yaw_deg))
        rel = p0 - np.asarray(box.center_m)
        # Into the box frame (rotate by -yaw about z).
        o = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]])
        dvec = np.column_stack([c * seg[:, 0] + s * seg[:, 1], -s * seg[:, 0] + c * seg[:, 1], seg[:, 2]])
        half = np.asarray(box.size_m) / 2.0
        t_in = np.zeros(n)
        t_out = np.ones(n)
        for k in range(3):
            dk = dvec[:, k]
            ok = np.abs(dk) > 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = np.where(ok, (-half[k] - o[:, k]) / dk, -np.inf)
                t2 = np.where(ok, (half[k] - o[:, k]) / dk, np.inf)
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            # A ray parallel to this slab is inside it for all t, or never.
            inside = np.abs(o[:, k]) <= half[k]
            lo = np.where(ok, lo, np.where(inside, -np.inf, np.inf))
            hi = np.where(ok, hi, np.where(inside, np.inf, -np.inf))
            t_in = np.maximum(t_in, lo)
            t_out = np.minimum(t_out, hi)
        out[:, j] = np.clip(t_out - t_in, 0.0, None) * length
    return out


def cylinder_crossing(
    p0: NDArray[np.float64],
    p1: NDArray[np.float64],
    c_xy: NDArray[np.float64],
    *,
    radius_m: float,
    z_top_m: float,
    z_bottom_m: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Segments p0 -> p1 (N, 3) against vertical cylinders at c_xy (N, 2), from z_bottom_m to z_top_m.

    Returns (chord_m, excess_m), (N,): the length of the segment inside the cylinder, and the extra length of the
    shortest way round it, either horizontally (tangents and arc) or over its top edge."""
    seg = p1 - p0
    length = np.linalg.norm(seg, axis=1)
    o = p0[:, :2] - c_xy
    d = seg[:, :2]
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * np.einsum("ij,ij->i", o, d)
    cc = np.einsum("ij,ij->i", o, o) - radius_m * radius_m
    disc = b * b - 4.0 * a * cc
    hit = (disc > 0) & (a > 1e-12)
    sq = np.sqrt(np.where(hit, disc, 0.0))
    a_safe = np.where(a > 1e-12, a, 1.0)
    t1 = np.clip((-b - sq) / (2 * a_safe), 0.0, 1.0)
    t2 = np.clip((-b + sq) / (2 * a_safe), 0.0, 1.0)
    # Keep the part of [t1, t2] between the bottom and the top (z is linear in t).
    z0, dz = p0[:, 2], seg[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tz_a = np.where(np.abs(dz) > 1e-12, (z_bottom_m - z0) / dz, -np.inf)
        tz_b = np.where(np.abs(dz) > 1e-12, (z_top_m - z0) / dz, np.inf)
    flat_inside = (z0 >= z_bottom_m) & (z0 <= z_top_m)
    tz_lo = np.where(np.abs(dz) > 1e-12, np.minimum(tz_a, tz_b), np.where(flat_inside, -np.inf, np.inf))
    tz_hi = np.where(np.abs(dz) > 1e-12, np.maximum(tz_a, tz_b), np.where(flat_inside, np.inf, -np.inf))
    lo, hi = np.maximum(t1, tz_lo), np.minimum(t2, tz_hi)
    chord = np.where(hit, np.clip(hi - lo, 0.0, None), 0.0) * length
    blocked = chord > 0

    excess = np.zeros(len(p0))
    if np.any(blocked):
        i = np.flatnonzero(blocked)
        # Horizontal way round: tangent, arc, tangent; the vertical offset stretches it as it does the chord.
        ra = np.maximum(np.linalg.norm(o[i], axis=1), radius_m * 1.0001)
        rb = np.maximum(np.linalg.norm(p1[i, :2] - c_xy[i], axis=1), radius_m * 1.0001)
        cos_g = np.einsum("ij,ij->i", o[i], p1[i, :2] - c_xy[i]) / (ra * rb)
        gamma = np.arccos(np.clip(cos_g, -1.0, 1.0))
        arc = np.clip(gamma - np.arccos(radius_m / ra) - np.arccos(radius_m / rb), 0.0, None)
        path_h = np.sqrt(ra * ra - radius_m**2) + np.sqrt(rb * rb - radius_m**2) + radius_m * arc
        straight_h = np.linalg.norm(d[i], axis=1)
        around = np.hypot(path_h, dz[i]) - np.hypot(straight_h, dz[i])
        # Over the top: via the point of the top rim nearest the crossing.
        t_mid = np.clip((t1[i] + t2[i]) / 2.0, 0.0, 1.0)
        top = np.column_stack([p0[i, :2] + t_mid[:, None] * d[i], np.full(len(i), z_top_m)])
        over = np.linalg.norm(top - p0[i], axis=1) + np.linalg.norm(p1[i] - top, axis=1) - length[i]
        excess[i] = np.clip(np.minimum(around, over), 0.0, None)
    return chord, excess


def blockage(
    profile: RadioProfile,
    p_tag_site: NDArray[np.float64],
    p_anchor_site: NDArray[np.float64],
    boxes: Sequence[Box],
    people_xy: Sequence[NDArray[np.float64]],
) -> Blockage:
    """First-path loss, geometric excess delay and NLoS label of each ray tag -> anchor.

    p_tag_site, p_anchor_site: (N, 3). people_xy: per person an (N, 2) array of their position at each ray's time
    (the walker who carries the tag is one of them). A ray is NLoS when it crosses any obstacle or person."""
    n = len(p_tag_site)
    loss = np.zeros(n)
    excess = np.zeros(n)
    if boxes:
        chords = box_chords_m(p_tag_site, p_anchor_site, boxes)
        for j, box in enumerate(boxes):
            mat = profile.material(box.material)
            loss += mat.fp_loss_db_per_m * chords[:, j]
            excess += chords[:, j] * (np.sqrt(mat.eps_r) - 1.0)
    reach_m = max(profile.torso_radius_m, profile.head_radius_m) * 1.001 + 1e-9
    for c_xy in people_xy:
        c = np.asarray(c_xy, dtype=float).reshape(n, 2)
        # Only rays passing within a body's radius can cross it (the others add exactly nothing): with many people
        # about, testing those alone keeps the cost near linear in the rays.
        i = np.flatnonzero(segment_distance_xy(p_tag_site[:, :2], p_anchor_site[:, :2], c) <= reach_m)
        if not len(i):
            continue
        p0, p1, ci = p_tag_site[i], p_anchor_site[i], c[i]
        torso, around_torso = cylinder_crossing(
            p0, p1, ci, radius_m=profile.torso_radius_m, z_top_m=profile.torso_top_m
        )
        head, around_head = cylinder_crossing(
            p0, p1, ci, radius_m=profile.head_radius_m, z_top_m=profile.head_top_m, z_bottom_m=profile.torso_top_m,
        )
        loss[i] += profile.body_fp_loss_db_per_m * (torso + head)
        # One way round the person serves both parts: the longer detour is the one the first path must take.
        excess[i] += np.maximum(around_torso, around_head)
    return Blockage(loss, excess, loss > 0.0)


def segment_distance_xy(a_xy: NDArray[np.float64], b_xy: NDArray[np.float64], c_xy: NDArray[np.float64]
                        ) -> NDArray[np.float64]:
    """Horizontal distance from each point c_xy[i] to the segment a_xy[i] -> b_xy[i], (N,) m; inputs (N, 2)."""
    d = b_xy - a_xy
    dd = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", c_xy - a_xy, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return np.linalg.norm(a_xy + t[:, None] * d - c_xy, axis=1)
