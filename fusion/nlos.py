"""Class-aware ranges: each range's LoS and NLoS hypotheses, a per-link class state over time, its posterior.

A range has two hypotheses (:class:`Hypotheses`): LoS, the cascade's LoS-class range and sigma (Gaussian); NLoS,
its NLoS-class range and sigma, the excess over the geometric range one-sided and heavy-tailed (Gaussian below the
NLoS range, Cauchy above it: a blocked path only ever adds length, and by how much varies widely). The cascade's
p(LoS) weighs them. A link's class persists over a walk, so each link (one anchor of one tag) carries a two-state
hidden Markov chain (mean dwell ``dwell_s`` in either class); its evidence per range is the cascade's p(LoS) and
the likelihood of the range under each hypothesis at the estimator's own geometric range.

- batch (:func:`link_posterior`): forward-backward over each link's ranges;
- causal (:class:`LinkFilter`): forward only, one range at a time (fixed-lag smoother, RLS).

What an estimator takes from the posterior gamma = p(LoS | everything) is one Gaussian range per range
(:func:`weighted_ranges`): by default (``moments``) the two-class mixture's mean and standard deviation at gamma,
whose sigma the classes' disagreement widens where gamma is unsure; or (``em``) the M-step of EM on the
two-component likelihood, precision gamma / s_L^2 + (1 - gamma) w / s_N^2 about the precision-weighted mean of the
two class ranges, w the Cauchy side's IRLS weight at the current residual, which trusts an unsure range as much as
its sharper class. :func:`fusion.smoother_nlos.smooth_nlos` alternates posterior and solve until the posterior
settles.

Without the corrector's class outputs (raw ranges) both hypotheses are the range itself, the NLoS one
``raw_nlos_sigma_factor`` times wider, and p(LoS) is 1/2 before the residuals speak.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.records.correction import ClassRanges, mixture
from fusion.types import RangeMeasurements

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_PI = math.log(math.pi)
# A likelihood ratio beyond this (in log) says nothing more: it keeps one wild range from pinning a link's state.
_MAX_LOG_RATIO = 30.0

MStep = Literal["em", "moments"]


@dataclass(frozen=True)
class EmStop:
    """When :func:`fusion.smoother_nlos.smooth_nlos`'s EM loop stops: after max_iterations solves, or once no more
    than settled_share of the ranges' posteriors moved by more than tol (a few ranges near 1/2 can swing between
    iterations without moving the track)."""

    max_iterations: int = 6
    tol: float = 0.05
    settled_share: float = 0.01

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise InputError(f"max_iterations must be at least 1, got {self.max_iterations}")
        if not self.tol > 0:
            raise InputError(f"tol must be positive, got {self.tol}")
        if not 0 <= self.settled_share < 1:
            raise InputError(f"settled_share must lie in [0, 1), got {self.settled_share}")


@dataclass(frozen=True)
class NlosConfig:
    """The link model and how the estimators weigh it. dwell_s: mean time a link stays in one class, s.
    cascade_weight, residual_weight: the exponents of the cascade's odds and of the residuals' likelihood ratio in
    a range's evidence (:func:`evidence_log_ratio`). m_step: how a range's two hypotheses become one Gaussian
    (:func:`weighted_ranges`). p_clip: the cascade's p(LoS) is trusted within [p_clip, 1 - p_clip].
    raw_nlos_sigma_factor: without class outputs, the NLoS hypothesis' sigma over the range's. em: when the batch
    EM loop stops. learn_rates: each link's two switching rates (LoS to NLoS, NLoS to LoS) are learned from its own
    ranges by Baum-Welch (:func:`learn_link_rates`, rate_iterations rounds, dwell_s the prior of one spell of each
    class), in the batch posterior; off, and in the causal filters: both rates 1 / dwell_s. A person crossing a link
    blocks it for a second or so, a wall for as long as the walk stays behind it: no one dwell fits both. sigma_grid: the batch EM's M-step sigmas are rounded to a log grid of this relative
    step (0: not rounded), so that ranges of nearly equal sigma share one noise model: every range has its own
    otherwise, and building their models was a sixth of a solve; 2e-3 moves the track by microns.
    """

    dwell_s: float = 5.0
    cascade_weight: float = 1.0
    residual_weight: float = 1.0
    m_step: MStep = "moments"
    p_clip: float = 0.02
    raw_nlos_sigma_factor: float = 3.0
    em: EmStop = field(default_factory=EmStop)
    learn_rates: bool = False
    rate_iterations: int = 4
    sigma_grid: float = 2e-3

    def __post_init__(self) -> None:
        if not self.dwell_s > 0:
            raise InputError(f"dwell_s must be positive, got {self.dwell_s}")
        if not 0 <= self.p_clip < 0.5:
            raise InputError(f"p_clip must lie in [0, 0.5), got {self.p_clip}")
        if self.m_step not in ("em", "moments"):
            raise InputError(f"unknown M-step '{self.m_step}' (em or moments)")
        if not (self.cascade_weight >= 0 and self.residual_weight >= 0):
            raise InputError("cascade_weight and residual_weight must be >= 0")
        if not self.raw_nlos_sigma_factor >= 1:
            raise InputError(f"raw_nlos_sigma_factor must be >= 1, got {self.raw_nlos_sigma_factor}")
        if self.rate_iterations < 1:
            raise InputError(f"rate_iterations must be at least 1, got {self.rate_iterations}")
        if not 0 <= self.sigma_grid <= 0.05:
            raise InputError(f"sigma_grid must lie in [0, 0.05], got {self.sigma_grid}")


class Hypotheses(ClassRanges):
    """Per range, (N,) float64: each class's range and sigma, m, and p_los the cascade's p(LoS), clipped to
    [p_clip, 1 - p_clip] (1/2 where none)."""

    @classmethod
    def of(cls, meas: RangeMeasurements, config: NlosConfig) -> "Hypotheses":
        """From the measurements' class outputs where usable, else from the range itself (see the module)."""
        r, s = meas.range_m, meas.sigma_m
        rl, sl, rn, sn = r.copy(), s.copy(), r.copy(), s * config.raw_nlos_sigma_factor
        p = np.where(np.isfinite(meas.p_los), meas.p_los, 0.5)
        c = meas.classes
        if c is not None:
            ok = c.usable()
            rl[ok], sl[ok], rn[ok], sn[ok], p[ok] = (
                c.range_los_m[ok], c.sigma_los_m[ok], c.range_nlos_m[ok], c.sigma_nlos_m[ok], c.p_los[ok])
        p = np.clip(p, config.p_clip, 1.0 - config.p_clip)
        return cls(p, rl, sl, rn, sn)


def log_likelihoods(hyp: Hypotheses, geometric_m: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """(N,) log-likelihood of each range under LoS (Gaussian) and NLoS (Gaussian below the NLoS range, Cauchy
    above: each half carries half the mass) at the geometric ranges ``geometric_m``."""
    el = (hyp.range_los_m - geometric_m) / hyp.sigma_los_m
    en = (hyp.range_nlos_m - geometric_m) / hyp.sigma_nlos_m
    ll = -0.5 * el * el - np.log(hyp.sigma_los_m) - _LOG_SQRT_2PI
    gauss = -0.5 * en * en - _LOG_SQRT_2PI
    cauchy = -np.log1p(en * en) - _LOG_PI
    ln = np.where(en > 0, cauchy, gauss) - np.log(hyp.sigma_nlos_m)
    return ll, ln


def evidence_log_ratio(
    hyp: Hypotheses, geometric_m: NDArray[np.float64] | None, *, cascade_weight: float = 1.0,
    residual_weight: float = 1.0,
) -> NDArray[np.float64]:
    """(N,) log of the evidence ratio LoS : NLoS per range: the cascade's odds, times the likelihood ratio of the
    range at ``geometric_m`` (None: the cascade alone), each raised to its weight (below 1: successive ranges of a
    link are not independent evidence)."""
    p = hyp.p_los
    lr = cascade_weight * (np.log(p) - np.log1p(-p))
    if geometric_m is not None:
        ll, ln = log_likelihoods(hyp, geometric_m)
        lr = lr + residual_weight * (ll - ln)
    return np.clip(lr, -_MAX_LOG_RATIO, _MAX_LOG_RATIO)


def switch_probability(dt_s: NDArray[np.float64] | float, dwell_s: float) -> NDArray[np.float64] | float:
    """Probability that a link's class differs after dt_s: the symmetric two-state chain of rate 1 / dwell_s."""
    return 0.5 * (1.0 - np.exp(-2.0 * np.maximum(dt_s, 0.0) / dwell_s))


def _forward_backward(log_ratio: list[float], switch: list[float]) -> list[float]:
    """Posterior p(LoS) of one link's ranges: forward-backward on the two-state chain; switch[k] is the switch
    probability from range k - 1 to k (switch[0] unused: the chain starts at 1/2)."""
    n = len(log_ratio)
    # Evidence as p(LoS | this range alone) under a flat prior: e_L = q, e_N = 1 - q, on a common scale.
    q = [1.0 / (1.0 + math.exp(-x)) for x in log_ratio]
    fwd = [0.0] * n
    f = 0.5
    for k in range(n):
        if k:
            sw = switch[k]
            f = f * (1.0 - sw) + (1.0 - f) * sw
        a, b = f * q[k], (1.0 - f) * (1.0 - q[k])
        f = a / (a + b)
        fwd[k] = f
    out = [0.0] * n
    bl = bn = 1.0  # backward messages for LoS / NLoS, renormalised each step
    for k in range(n - 1, -1, -1):
        a, b = fwd[k] * bl, (1.0 - fwd[k]) * bn
        out[k] = a / (a + b)
        ml, mn = q[k] * bl, (1.0 - q[k]) * bn
        sw = switch[k]
        bl, bn = (1.0 - sw) * ml + sw * mn, sw * ml + (1.0 - sw) * mn
        s = bl + bn
        bl, bn = bl / s, bn / s
    return out


@dataclass(frozen=True)
class LinkRates:
    """A link's class switching rates, 1/s: LoS to NLoS and NLoS to LoS (mean spells 1 / rate)."""

    los_to_nlos: float
    nlos_to_los: float

    @classmethod
    def symmetric(cls, dwell_s: float) -> "LinkRates":
        return cls(1.0 / dwell_s, 1.0 / dwell_s)

    def switches(self, dt_s: NDArray[np.float64]) -> tuple[list[float], list[float]]:
        """Per step of dt_s, P(NLoS at its end | LoS at its start) and P(LoS | NLoS): the two-state chain's."""
        total = self.los_to_nlos + self.nlos_to_los
        settle = -np.expm1(-total * np.maximum(dt_s, 0.0))
        return ((self.los_to_nlos / total) * settle).tolist(), ((self.nlos_to_los / total) * settle).tolist()

    @property
    def p_los(self) -> float:
        """The chain's stationary p(LoS): where a link's first range starts."""
        return self.nlos_to_los / (self.los_to_nlos + self.nlos_to_los)


def _forward_backward_counts(
    q: list[float], to_nlos: list[float], to_los: list[float], p_los0: float,
) -> tuple[list[float], float, float, list[float]]:
    """Forward-backward on a two-state chain with per-step switch probabilities (to_nlos[k], to_los[k]: from
    range k - 1 to k; index 0 unused) and evidence q (p(LoS) of each range alone under a flat prior). Returns the
    posterior p(LoS) per range and the expected counts Baum-Welch needs: switches LoS to NLoS, NLoS to LoS, and
    per step k >= 1 the expected LoS share of its time (P(LoS at range k - 1)), to weigh the caller's dt."""
    n = len(q)
    fwd = [0.0] * n
    a, b = p_los0 * q[0], (1.0 - p_los0) * (1.0 - q[0])
    f = a / (a + b)
    fwd[0] = f
    for k in range(1, n):
        pred = f * (1.0 - to_nlos[k]) + (1.0 - f) * to_los[k]
        a, b = pred * q[k], (1.0 - pred) * (1.0 - q[k])
        f = a / (a + b)
        fwd[k] = f
    out = [0.0] * n
    occ = [0.0] * n  # occ[k]: P(LoS at range k - 1 | everything), the LoS share of step k's time
    n_ln = n_nl = 0.0
    bl = bn = 1.0
    for k in range(n - 1, 0, -1):
        a, b = fwd[k] * bl, (1.0 - fwd[k]) * bn
        out[k] = a / (a + b)
        el, en = q[k] * bl, (1.0 - q[k]) * bn
        fl, fn = fwd[k - 1], 1.0 - fwd[k - 1]
        sl, sn = to_nlos[k], to_los[k]
        x_ll, x_ln, x_nl, x_nn = fl * (1.0 - sl) * el, fl * sl * en, fn * sn * el, fn * (1.0 - sn) * en
        z = x_ll + x_ln + x_nl + x_nn
        n_ln += x_ln / z
        n_nl += x_nl / z
        occ[k] = (x_ll + x_ln) / z
        bl, bn = (1.0 - sl) * el + sl * en, sn * el + (1.0 - sn) * en
        z = bl + bn
        bl, bn = bl / z, bn / z
    a, b = fwd[0] * bl, (1.0 - fwd[0]) * bn
    out[0] = a / (a + b)
    return out, n_ln, n_nl, occ[1:]


def learn_link_rates(
    log_ratio: NDArray[np.float64], t_s: NDArray[np.float64], dwell_s: float, iterations: int,
) -> tuple[NDArray[np.float64], LinkRates]:
    """One link's posterior p(LoS) per range and its switching rates, by Baum-Welch from the symmetric chain of
    ``dwell_s``: each rate is (expected switches out of the class + 1) / (expected time in it + dwell_s), the
    continuous-time estimate with one prior spell of dwell_s per class, so that a short walk keeps the prior."""
    q = (1.0 / (1.0 + np.exp(-log_ratio))).tolist()
    dt = np.diff(t_s)
    rates = LinkRates.symmetric(dwell_s)
    for _ in range(iterations):
        to_nlos, to_los = rates.switches(np.concatenate([[0.0], dt]))
        post, n_ln, n_nl, occ = _forward_backward_counts(q, to_nlos, to_los, rates.p_los)
        t_los = float(np.dot(dt, occ)) if len(dt) else 0.0
        t_nlos = float(dt.sum()) - t_los if len(dt) else 0.0
        rates = LinkRates((n_ln + 1.0) / (t_los + dwell_s), (n_nl + 1.0) / (t_nlos + dwell_s))
    to_nlos, to_los = rates.switches(np.concatenate([[0.0], dt]))
    post = _forward_backward_counts(q, to_nlos, to_los, rates.p_los)[0]
    return np.asarray(post), rates


def link_posterior(
    meas: RangeMeasurements, hyp: Hypotheses, geometric_m: NDArray[np.float64] | None, config: NlosConfig,
) -> NDArray[np.float64]:
    """(N,) p(LoS | all of the link's evidence) per range: forward-backward over each anchor's ranges in time
    (each link's rates learned by Baum-Welch with ``config.learn_rates``)."""
    return link_posterior_rates(meas, hyp, geometric_m, config)[0]


def link_posterior_rates(
    meas: RangeMeasurements, hyp: Hypotheses, geometric_m: NDArray[np.float64] | None, config: NlosConfig,
) -> tuple[NDArray[np.float64], dict[int, LinkRates]]:
    """:func:`link_posterior` and each link's rates (anchor index: rates)."""
    lr = evidence_log_ratio(hyp, geometric_m, cascade_weight=config.cascade_weight,
                            residual_weight=config.residual_weight)
    out = np.empty(len(meas))
    rates: dict[int, LinkRates] = {}
    for j in np.unique(meas.anchor_idx).tolist():
        rows = np.flatnonzero(meas.anchor_idx == j)
        t = meas.t_s[rows]
        if config.learn_rates:
            out[rows], rates[j] = learn_link_rates(lr[rows], t, config.dwell_s, config.rate_iterations)
            continue
        sw = switch_probability(np.diff(t, prepend=t[0]), config.dwell_s)
        out[rows] = _forward_backward(lr[rows].tolist(), np.asarray(sw).tolist())
        rates[j] = LinkRates.symmetric(config.dwell_s)
    return out, rates


def weighted_ranges(
    hyp: Hypotheses, gamma: NDArray[np.float64], geometric_m: NDArray[np.float64] | None, m_step: MStep = "em",
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(range_m, sigma_m), (N,) each: one Gaussian per range for posterior ``gamma``: the EM M-step's (see the
    module; ``geometric_m`` sets the Cauchy side's weight, None: weight 1), or (``moments``) the two-class
    mixture's mean and standard deviation (:func:`calib.records.correction.mixture` at gamma: the classes' disagreement
    widens sigma, so an unsure range weighs little)."""
    if m_step == "moments":
        return mixture(gamma, hyp.range_los_m, hyp.sigma_los_m, hyp.range_nlos_m, hyp.sigma_nlos_m)
    wl = gamma / (hyp.sigma_los_m * hyp.sigma_los_m)
    wn = (1.0 - gamma) / (hyp.sigma_nlos_m * hyp.sigma_nlos_m)
    if geometric_m is not None:
        en = (hyp.range_nlos_m - geometric_m) / hyp.sigma_nlos_m
        wn = wn * np.where(en > 0, 1.0 / (1.0 + en * en), 1.0)
    w = wl + wn
    return (wl * hyp.range_los_m + wn * hyp.range_nlos_m) / w, 1.0 / np.sqrt(w)


def on_sigma_grid(sigma_m: NDArray[np.float64], step: float) -> NDArray[np.float64]:
    """``sigma_m`` rounded to the log grid exp(step * k) (relative error at most step / 2); step 0: unchanged."""
    if step == 0:
        return sigma_m
    return np.exp(np.round(np.log(sigma_m) / step) * step)


def weighted_range(
    gamma: float, range_los_m: float, sigma_los_m: float, range_nlos_m: float, sigma_nlos_m: float,
    geometric_m: float, m_step: MStep = "em",
) -> tuple[float, float]:
    """:func:`weighted_ranges` for one range, in floats (the causal paths' per-range step)."""
    if m_step == "moments":
        return mixture(gamma, range_los_m, sigma_los_m, range_nlos_m, sigma_nlos_m)
    wl = gamma / (sigma_los_m * sigma_los_m)
    wn = (1.0 - gamma) / (sigma_nlos_m * sigma_nlos_m)
    en = (range_nlos_m - geometric_m) / sigma_nlos_m
    if en > 0:
        wn /= 1.0 + en * en
    w = wl + wn
    return (wl * range_los_m + wn * range_nlos_m) / w, 1.0 / math.sqrt(w)


def log_ratio_one(
    p_cascade: float, range_los_m: float, sigma_los_m: float, range_nlos_m: float, sigma_nlos_m: float,
    geometric_m: float, spread_m: float = 0.0, weights: tuple[float, float] = (1.0, 1.0),
) -> float:
    """:func:`evidence_log_ratio` for one range in floats; ``spread_m`` widens both hypotheses by the geometric
    range's own uncertainty (a prediction's, in the causal paths); weights: the cascade's and the residual's."""
    s_l = math.sqrt(sigma_los_m * sigma_los_m + spread_m * spread_m)
    s_n = math.sqrt(sigma_nlos_m * sigma_nlos_m + spread_m * spread_m)
    el = (range_los_m - geometric_m) / s_l
    en = (range_nlos_m - geometric_m) / s_n
    ll = -0.5 * el * el - math.log(s_l) - _LOG_SQRT_2PI
    ln = (-math.log1p(en * en) - _LOG_PI if en > 0 else -0.5 * en * en - _LOG_SQRT_2PI) - math.log(s_n)
    x = weights[0] * (math.log(p_cascade) - math.log1p(-p_cascade)) + weights[1] * (ll - ln)
    return max(-_MAX_LOG_RATIO, min(_MAX_LOG_RATIO, x))


class LinkFilter:
    """The forward half of :func:`link_posterior`, one range at a time: per anchor the filtered p(LoS) and the
    time of its last range. :meth:`step` takes a range's evidence log-ratio and returns p(LoS | the link so far)."""

    __slots__ = ("dwell_s", "_p", "_t")

    def __init__(self, n_anchors: int, dwell_s: float) -> None:
        self.dwell_s = dwell_s
        self._p = [0.5] * n_anchors
        self._t = [math.nan] * n_anchors

    def predicted(self, anchor_idx: int, t_s: float) -> float:
        """p(LoS) of the link at t_s before its range there."""
        f, t0 = self._p[anchor_idx], self._t[anchor_idx]
        if t0 != t0:  # NaN: the link's first range
            return f
        sw = 0.5 * (1.0 - math.exp(-2.0 * max(t_s - t0, 0.0) / self.dwell_s))
        return f * (1.0 - sw) + (1.0 - f) * sw

    def step(self, anchor_idx: int, t_s: float, log_ratio: float) -> float:
        f = self.predicted(anchor_idx, t_s)
        q = 1.0 / (1.0 + math.exp(-log_ratio))
        a, b = f * q, (1.0 - f) * (1.0 - q)
        f = a / (a + b)
        self._p[anchor_idx], self._t[anchor_idx] = f, t_s
        return f


class ClassPicker:
    """The class-aware RLS's per-range step (:data:`fusion.rls.RangePicker`): the link's forward filter updated
    with the range's evidence at the filter's predicted distance (widened by its spread), and the M-step range and
    variance handed back. ``posterior``: (N,) the filtered p(LoS) of each range taken (NaN: not reached)."""

    def __init__(self, meas: RangeMeasurements, n_anchors: int, config: NlosConfig) -> None:
        hyp = Hypotheses.of(meas, config)
        self._cols = tuple(a.tolist() for a in (hyp.p_los, hyp.range_los_m, hyp.sigma_los_m, hyp.range_nlos_m,
                                                   hyp.sigma_nlos_m))
        self._links = LinkFilter(n_anchors, config.dwell_s)
        self._weights = (config.cascade_weight, config.residual_weight)
        self._m_step = config.m_step
        self.posterior = np.full(len(meas), np.nan)

    def __call__(self, k: int, anchor_idx: int, t_s: float, dist_m: float, var_m2: float) -> tuple[float, float]:
        p, rl, sl, rn, sn = (c[k] for c in self._cols)
        g = self._links.step(anchor_idx, t_s, log_ratio_one(p, rl, sl, rn, sn, dist_m, math.sqrt(var_m2),
                                                            self._weights))
        self.posterior[k] = g
        r, s = weighted_range(g, rl, sl, rn, sn, dist_m, self._m_step)
        return r, s * s
