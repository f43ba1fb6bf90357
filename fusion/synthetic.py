"""Seeded synthetic walks for the estimators' tests and benchmarks: a known path, ranges to known anchors.

Not the venue simulator (``calib`` owns that, with obstacles and LoS/NLoS physics): this is the smallest problem
whose answer is known, so an estimator's own error can be told apart from the data's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.records.correction import ClassRanges, mixture
from fusion.range_model import predicted_ranges_m
from fusion.types import Anchors, RangeMeasurements

Shape = Literal["line", "rectangle", "lemniscate", "circle"]

DEFAULT_ANCHORS = Anchors(("A1", "A2", "A3"), np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [6.0, 10.0, 2.8]]))


@dataclass(frozen=True, eq=False)
class SyntheticWalk:
    """t_truth_s: (T,) s. p_truth_site: (T, 3) m. meas: the ranges. nlos: (N,) bool, which ranges got a bias."""

    anchors: Anchors
    t_truth_s: NDArray[np.float64]
    p_truth_site: NDArray[np.float64]
    meas: RangeMeasurements
    nlos: NDArray[np.bool_]


def path_site(
    shape: Shape, t_s: NDArray[np.float64], *, center_xy: tuple[float, float] = (6.0, 4.0), size_m: float = 6.0,
    speed_mps: float = 1.0, height_m: float = 1.2,
) -> NDArray[np.float64]:
    """(T, 3) positions of a walker going round ``shape`` at ``speed_mps`` (arc length), site frame."""
    cx, cy = center_xy
    a = size_m / 2.0
    if shape == "line":
        # Back and forth along x.
        period = 4 * a / speed_mps
        u = (t_s % period) / period
        x = cx - a + 2 * a * (1 - np.abs(2 * u - 1))
        y = np.full_like(t_s, cy)
    elif shape == "rectangle":
        b = 0.6 * a
        perim = 4 * (a + b)
        s = (speed_mps * t_s) % perim
        corners = np.array([[-a, -b], [a, -b], [a, b], [-a, b], [-a, -b]])
        seg = np.array([2 * a, 2 * b, 2 * a, 2 * b])
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, 3)
        f = (s - cum[i]) / seg[i]
        xy = corners[i] + (corners[i + 1] - corners[i]) * f[:, None]
        x, y = cx + xy[:, 0], cy + xy[:, 1]
    elif shape in ("lemniscate", "circle"):
        # Parameter rate chosen so the mean speed is speed_mps (a Bernoulli lemniscate of half-width a is
        # 5.2441151 a long).
        length = 2 * math.pi * a if shape == "circle" else 5.2441151 * a
        w = 2 * math.pi * speed_mps / length
        th = w * t_s
        if shape == "circle":
            x, y = cx + a * np.cos(th), cy + a * np.sin(th)
        else:
            den = 1 + np.sin(th) ** 2
            x, y = cx + a * np.cos(th) / den, cy + a * np.sin(th) * np.cos(th) / den
    else:
        raise InputError(f"unknown shape '{shape}'")
    return np.column_stack([x, y, np.full_like(t_s, height_m)])


def synthetic_walk(
    *,
    shape: Shape = "rectangle",
    duration_s: float = 60.0,
    rate_hz: float = 10.0,
    anchors: Anchors = DEFAULT_ANCHORS,
    noise_sigma_m: float = 0.0,
    nlos_fraction: float = 0.0,
    nlos_bias_m: float = 0.5,
    stagger_s: float = 0.002,
    height_m: float = 1.2,
    speed_mps: float = 1.0,
    seed: int = 0,
) -> SyntheticWalk:
    """Every anchor ranged at ``rate_hz`` (one round per 1/rate_hz, anchors ``stagger_s`` apart), Gaussian noise,
    and a positive bias on a random ``nlos_fraction`` of ranges (LoS/NLoS in its crudest form)."""
    if not duration_s > 0 or not rate_hz > 0:
        raise InputError("duration_s and rate_hz must be positive")
    rng = np.random.default_rng(seed)
    n_round = int(round(duration_s * rate_hz))
    n_a = len(anchors)
    t_round = np.arange(n_round) / rate_hz
    t = (t_round[:, None] + stagger_s * np.arange(n_a)[None, :]).reshape(-1)
    idx = np.tile(np.arange(n_a), n_round)
    p = path_site(shape, t, speed_mps=speed_mps, height_m=height_m)
    r_true = predicted_ranges_m(p, anchors.p_site)[np.arange(len(t)), idx]
    nlos = rng.random(len(t)) < nlos_fraction
    r = r_true + rng.normal(0.0, 1.0, len(t)) * noise_sigma_m + nlos * nlos_bias_m
    sigma = max(noise_sigma_m, 1e-3)
    meas = RangeMeasurements.create(t_s=t, anchor_idx=idx, range_m=r, sigma_m=sigma)
    t_truth = np.arange(0.0, t[-1] + 1e-9, 0.01)
    p_truth = path_site(shape, t_truth, speed_mps=speed_mps, height_m=height_m)
    return SyntheticWalk(anchors, t_truth, p_truth, meas, nlos)


def blocked_walk(
    *, shape: Shape = "rectangle", duration_s: float = 60.0, noise_sigma_m: float = 0.05, spell_s: float = 10.0,
    blocked_share: float = 0.3, height_m: float = 1.2, seed: int = 0,
) -> SyntheticWalk:
    """A walk whose links are blocked in spells (each anchor, each ``spell_s``, blocked with probability
    ``blocked_share``): a blocked range is longer by 0.4 m plus an exponential excess of mean 0.3 m. A noisy
    classifier (p(LoS) about 0.75 on the right side, spread 0.2) and class hypotheses as a cascade gives them (LoS:
    the range, sigma 0.05 m; NLoS: the range less the mean excess 0.7 m, sigma 0.3 m), the range and sigma by the
    mixture rule. The class-aware estimators' test and bench walk."""
    w = synthetic_walk(shape=shape, duration_s=duration_s, noise_sigma_m=noise_sigma_m, height_m=height_m, seed=seed)
    m = w.meas
    rng = np.random.default_rng(seed)
    nl = np.zeros(len(m), dtype=bool)
    for j in range(len(w.anchors)):
        sel = m.anchor_idx == j
        spells = rng.random(int(m.t_s[sel][-1] // spell_s) + 1) < blocked_share
        nl[sel] = spells[(m.t_s[sel] // spell_s).astype(int)]
    r = m.range_m + np.where(nl, 0.4 + rng.exponential(0.3, len(m)), 0.0)
    p = np.clip(np.where(nl, 0.25, 0.75) + rng.normal(0, 0.2, len(m)), 0.01, 0.99)
    sl, sn = np.full(len(m), 0.05), np.full(len(m), 0.3)
    rm, sm = mixture(p, r, sl, r - 0.7, sn)
    meas = RangeMeasurements(m.t_s, m.anchor_idx, rm, sm, p, ClassRanges(p, r, sl, r - 0.7, sn))
    return SyntheticWalk(w.anchors, w.t_truth_s, w.p_truth_site, meas, nl)
