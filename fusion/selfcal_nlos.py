"""Slowly varying per-link NLoS bias for the self-calibrating smoother (optional).

A range the cascade calls NLoS carries an excess path that depends on where the tag is, not a constant: behind one
shelf it stays for seconds, then changes as the tag walks on. Modelled per link (a walk's tag to one anchor) as a
random walk sampled at knots ``knot_s`` apart: ``range_m = |p_tag - p_anchor| + n_link(knot) + noise``, the first
knot with a prior ``N(0, sigma_m)``, each next one tied to the last with sigma ``q sqrt(dt)``. The state absorbs
what the corrector left of the NLoS excess, so those ranges still place the tag without dragging it by their
residual bias; they do not inform the anchor's constant offset (its radio delay sits in the state with the rest).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError


@dataclass(frozen=True)
class LinkBiasWalk:
    """q_m_per_sqrt_s: random-walk strength, m / sqrt(s); knot_s: spacing of the states, s; sigma_m: prior sigma of a
    link's first state (mean 0), m."""

    q_m_per_sqrt_s: float
    knot_s: float = 1.0
    sigma_m: float = 0.5

    def __post_init__(self) -> None:
        for name in ("q_m_per_sqrt_s", "knot_s", "sigma_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"link bias walk: {name} must be finite and positive, got {v}")


def add_link_bias_walk(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, walk: LinkBiasWalk, *, t_s: NDArray[np.float64],
    anchor_idx: NDArray[np.int64], key_base: int,
) -> tuple[NDArray[np.int64], list[int]]:
    """The states and their random-walk factors for the ranges given (t_s, anchor_idx: (N,)): returns each range's
    state key (N,) and every key made (keys ``n(key_base)`` on, in time order per link)."""
    state_key = np.zeros(len(t_s), dtype=np.int64)
    made: list[int] = []
    prior = gtsam.noiseModel.Isotropic.Sigma(1, walk.sigma_m)
    for j in np.unique(anchor_idx).tolist():
        rows = np.flatnonzero(anchor_idx == j)
        knot = np.floor((t_s[rows] - t_s[rows].min()) / walk.knot_s).astype(np.int64)
        knots, which = np.unique(knot, return_inverse=True)
        keys = [gtsam.symbol("n", key_base + len(made) + i) for i in range(len(knots))]
        graph.add(gtsam.PriorFactorVector(keys[0], np.zeros(1), prior))
        for k0, k1, gap in zip(keys[:-1], keys[1:], np.diff(knots).tolist()):
            sigma = walk.q_m_per_sqrt_s * math.sqrt(gap * walk.knot_s)
            graph.add(gtsam.BetweenFactorVector(k0, k1, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
        for k in keys:
            values.insert(k, np.zeros(1))
        state_key[rows] = np.array(keys, dtype=np.int64)[which]
        made += keys
    return state_key, made
