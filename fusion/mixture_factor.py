"""A range as a max-mixture of its LoS and NLoS hypotheses: one gtsam.CustomFactor (Olson and Agarwal's
max-mixture: at each linearisation the component of highest weighted likelihood at the current estimate stands for
the mixture).

Components, in the whitened residual u = (h - r) / s of a range r with sigma s (h the tag-anchor distance, as
gtsam.RangeFactor3's error):
- LoS: Gaussian, weight p(LoS): cost 0.5 u^2 + log(sqrt(2 pi) s_L) - log p;
- NLoS, weight 1 - p: the excess one-sided and heavy-tailed: measured shorter than the NLoS range (u > 0)
  Gaussian, cost 0.5 u^2 + log(sqrt(2 pi) s_N); measured longer (u < 0) Cauchy, cost log(1 + u^2) + log(pi s_N);
  each side carries half the mass, less log(1 - p).
The error is 2-D: [rho, sqrt(2 (k - k_min))], rho the chosen component's whitened residual (u; on the Cauchy side
-sqrt(2 log(1 + u^2)), whose square is the same cost) and k its constant, k_min the smallest constant, so that
0.5 |error|^2 is the chosen component's negative log-likelihood up to one constant per factor. The second entry does
not depend on the state (zero Jacobian rows): which component wins is a discrete choice.

Keys: the tag position (Point3) and the anchor (Point3), as RangeFactor3 (the smoother pins anchors as variables).
Cost: a python callback per factor per linearisation (see :mod:`fusion.smoother` on CustomFactor); the batch smoother
reaches the same minimiser by EM on built-in factors (:mod:`fusion.smoother_nlos`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_PI = math.log(math.pi)
_UNIT2 = gtsam.noiseModel.Unit.Create(2)

def _neg_log(w: float) -> float:
    """-log w; a class of weight 0 costs infinitely: it is never chosen (the mixture is the other class)."""
    return -math.log(w) if w > 0 else math.inf


@dataclass(frozen=True)
class RangeHypotheses:
    """One range's two hypotheses: p_los in [0, 1]; each class's range and sigma, m."""

    p_los: float
    range_los_m: float
    sigma_los_m: float
    range_nlos_m: float
    sigma_nlos_m: float


def component_costs(hyp: RangeHypotheses, distance_m: float) -> tuple[list[float], list[float], list[float]]:
    """Per component (LoS, NLoS): whitened residual rho, d rho / d h, and constant k (see the module)."""
    nl, nn = _neg_log(hyp.p_los), _neg_log(1.0 - hyp.p_los)
    ul = (distance_m - hyp.range_los_m) / hyp.sigma_los_m
    un = (distance_m - hyp.range_nlos_m) / hyp.sigma_nlos_m
    rho = [ul, un]
    drho = [1.0 / hyp.sigma_los_m, 1.0 / hyp.sigma_nlos_m]
    k = [_LOG_SQRT_2PI + math.log(hyp.sigma_los_m) + nl, _LOG_SQRT_2PI + math.log(hyp.sigma_nlos_m) + nn]
    if un < 0:  # the range is longer than the NLoS hypothesis: the heavy-tailed side
        c = math.log1p(un * un)
        r = -math.sqrt(2.0 * c)
        rho[1] = r
        # d rho / d u = (2 u / (1 + u^2)) / rho; near u = 0 it tends to 1
        drho[1] = (2.0 * un / (1.0 + un * un) / r if r != 0.0 else 1.0) / hyp.sigma_nlos_m
        k[1] = _LOG_PI + math.log(hyp.sigma_nlos_m) + nn
    return rho, drho, k


def chosen(hyp: RangeHypotheses, distance_m: float) -> int:
    """0 (LoS) or 1 (NLoS): the component of least cost at this distance."""
    rho, _, k = component_costs(hyp, distance_m)
    costs = [0.5 * r * r + kk for r, kk in zip(rho, k)]
    return 0 if costs[0] <= costs[1] else 1


def mixture_error(
    hyp: RangeHypotheses, p_tag_site: NDArray[np.float64], p_anchor_site: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The factor's error (2,) and its Jacobians (2, 3) with respect to the tag and the anchor position."""
    d = np.asarray(p_tag_site, dtype=np.float64) - np.asarray(p_anchor_site, dtype=np.float64)
    h = float(np.linalg.norm(d))
    unit = d / h if h > 1e-9 else np.array([1.0, 0.0, 0.0])
    rho, drho, k = component_costs(hyp, h)
    i = chosen(hyp, h)
    # the smallest constant any component has on either side (log sqrt(2 pi) < log pi): one per factor
    k_min = min(_LOG_SQRT_2PI + math.log(hyp.sigma_los_m) + _neg_log(hyp.p_los),
                _LOG_SQRT_2PI + math.log(hyp.sigma_nlos_m) + _neg_log(1.0 - hyp.p_los))
    err = np.array([rho[i], math.sqrt(2.0 * max(k[i] - k_min, 0.0))])
    j_tag = np.zeros((2, 3))
    j_tag[0] = drho[i] * unit
    return err, j_tag, -j_tag


def max_mixture_factor(tag_key: int, anchor_key: int, hyp: RangeHypotheses) -> gtsam.CustomFactor:
    """The max-mixture range factor between a tag position and an anchor (both Point3 variables)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        err, j_tag, j_anchor = mixture_error(hyp, values.atPoint3(keys[0]), values.atPoint3(keys[1]))
        if jacobians is not None:
            jacobians[0] = j_tag
            jacobians[1] = j_anchor
        return err

    return gtsam.CustomFactor(_UNIT2, gtsam.KeyVector([tag_key, anchor_key]), error)
