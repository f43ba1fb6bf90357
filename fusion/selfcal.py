"""Self-calibrating smoother: per-anchor constant range offsets, a site-wide range scale (and, optionally, anchor
positions) estimated jointly with the track of one or several walks in one GTSAM graph (issue 15, BRIEF sec. 6).

Measurement model of a range that informs the offsets: ``range_m = (1 + k) |p_tag - p_anchor| + b_anchor + noise``,
where ``range_m`` is what the estimators take after the site's ``[range_offsets_m]`` were subtracted and its
``[range_scale]`` divided out (:func:`fusion.site_offsets.apply_range_offsets`); ``b`` is the remaining per-anchor
offset, a variable B(j) with a Gaussian prior (mean 0, sigma the site's ``[range_offsets_sigma_m]`` or
:data:`DEFAULT_OFFSET_SIGMA_M` over the anchor's scale), and ``k`` the remaining scale error, one variable K for the site (prior mean 0,
sigma the site's ``[range_scale_sigma]`` or :data:`DEFAULT_SCALE_SIGMA`). The final offset written to a site file is
the site's plus its scale times b, the final scale the site's times 1 + k.

Why one scale for the site and not one per anchor: a scale error is the ranging clock's or the propagation speed's,
which every link shares, and per anchor it trades against that anchor's offset (both only separate where the
anchor's ranges span distances). Fitted with the truth on RCV (a diagnostic), one scale and four offsets leave a
range RMSE of 0.1086 m on sequence 3 (scale 1.063) and four scales 0.1084 m (1.055-1.075: one scale); on sequence 1
0.1466 (0.994) against 0.1388 m with scales of 0.92-1.08 of both signs, on the hovering sequence 4 0.64-1.44:
per anchor, the scale follows the noise.

Which ranges inform b: those the cascade calls LoS with confidence (p_los >= ``los_p_min``, 0.9), and every range
whose class is unknown (raw ranges). Any other range enters with b held at its prior mean (a plain RangeFactor3): its
excess path is a per-link, position-dependent bias, not the antenna's constant delay, and letting it pull on b
would fold the NLoS bias into every LoS range of that anchor. The robust kernel still applies to every range.

Observability is measured, not assumed: from the joint marginal covariance, an offset whose posterior sigma is not
below ``resolved_ratio`` x its prior sigma (or an anchor whose largest posterior axis, with the rigid motions no range
sees projected out (:mod:`fusion.selfcal_observability`), is not below that share of its prior sigma) is named
unresolved and the graph is solved again with it held at its prior (collinear or
coplanar anchors, too little motion, an anchor that hardly answered).

The range-with-offset factor is a python :class:`gtsam.CustomFactor` (its Jacobians are tested against finite
differences); it costs about 40 us per range per linearisation here, against about 1 us for RangeFactor3, so it is
only used on this path.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import A, B
from numpy.typing import NDArray

from calib.errors import InputError
from calib.io.site import Site
from fusion.multilateration import Fix
from fusion.selfcal_nlos import LinkBiasWalk, add_link_bias_walk
from fusion.selfcal_observability import layout_ambiguities, project_out_gauge
from fusion.smoother import (
    FactorBuilder,
    SmootherConfig,
    _heights,
    _initial_positions,
    _keys,
    chain_order_keys,
    walk_start,
)
from fusion.types import Anchors, Epochs, RangeMeasurements, TrackEstimate, group_epochs

log = logging.getLogger(__name__)

DEFAULT_OFFSET_SIGMA_M = 0.5   # no site offset: a DW1000's antenna delay is a few decimetres at most
DEFAULT_SCALE_SIGMA = 0.1      # no site scale: a crystal is off by ppm, a misconfigured clock or speed by per cent
_PINNED_SIGMA_M = 1e-4         # what "held at its prior" means in the graph
_COMMON_KEY = gtsam.symbol("c", 0)
_SCALE_KEY = gtsam.symbol("k", 0)
_VECTOR_KEYS = (ord("b"), ord("c"), ord("v"), ord("n"), ord("k"))


@dataclass(frozen=True, eq=False)
class SelfCalPrior:
    """Per anchor, in the :class:`Anchors` order: offset_sigma_m (A,) m, prior sigma of the remaining offset b
    (mean 0); anchor_sigma_m (A,) m, prior sigma of each position (used with refine_anchors); site_offset_m (A,)
    m, the offsets already subtracted from the ranges (default 0) and site_scale (A,) the scales then divided out
    (default 1): reported totals are site_offset + site_scale b and site_scale (1 + k). scale_sigma: prior sigma of
    the remaining site-wide scale error k (mean 0)."""

    offset_sigma_m: NDArray[np.float64]
    anchor_sigma_m: NDArray[np.float64]
    refine_anchors: bool = False
    site_offset_m: NDArray[np.float64] | None = None
    scale_sigma: float = DEFAULT_SCALE_SIGMA
    site_scale: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        for name in ("offset_sigma_m", "anchor_sigma_m"):
            v = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if not np.all(np.isfinite(v) & (v > 0)):
                raise InputError(f"{name} must be finite and positive")
            object.__setattr__(self, name, v)
        for name in ("site_offset_m", "site_scale"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        if not (math.isfinite(self.scale_sigma) and self.scale_sigma > 0):
            raise InputError(f"scale_sigma must be finite and positive, got {self.scale_sigma}")
        if not np.all(np.isfinite(self.divided_by) & (self.divided_by > 0)):
            raise InputError("site_scale must be finite and positive")
        if not len(self.offset_sigma_m) == len(self.anchor_sigma_m) == len(self.subtracted_m) == len(self.divided_by):
            raise ValueError("offset_sigma_m, anchor_sigma_m, site_offset_m and site_scale need one value per anchor")

    @property
    def subtracted_m(self) -> NDArray[np.float64]:
        """(A,) m, the offsets already subtracted from the ranges: ``site_offset_m``, or none (zeros)."""
        return np.zeros(len(self.offset_sigma_m)) if self.site_offset_m is None else self.site_offset_m

    @property
    def divided_by(self) -> NDArray[np.float64]:
        """(A,) the scales already divided out of the ranges: ``site_scale``, or none (ones)."""
        return np.ones(len(self.offset_sigma_m)) if self.site_scale is None else self.site_scale


def prior_from_site(site: Site, anchors: Anchors, *, refine_anchors: bool = False) -> SelfCalPrior:
    """The priors the site file gives (``[range_offsets_m]``, ``[range_offsets_sigma_m]``, ``[anchors_sigma_m]``,
    ``[range_scale]``, ``[range_scale_sigma]``); an anchor without an offset sigma gets
    :data:`DEFAULT_OFFSET_SIGMA_M` (raw metres, divided by the anchor's scale as b is); the site-wide scale's sigma is the largest an anchor has relative to its scale
    (none given: :data:`DEFAULT_SCALE_SIGMA`)."""
    ids = anchors.ids
    scale = np.array([site.range_scale_of(a) for a in ids])
    sigmas = [s / k for s, k in zip((site.range_scale_sigma_of(a) for a in ids), scale) if s is not None]
    return SelfCalPrior(
        # The site's offset sigmas are raw metres, as its offsets; b is in the ranges with the scale divided out.
        offset_sigma_m=np.array([site.range_offsets_sigma_m.get(a, DEFAULT_OFFSET_SIGMA_M) for a in ids]) / scale,
        anchor_sigma_m=np.array([site.anchor_sigma_m(a) for a in ids]),
        refine_anchors=refine_anchors,
        site_offset_m=np.array([site.range_offset_m(a) for a in ids]),
        scale_sigma=max(sigmas) if sigmas else DEFAULT_SCALE_SIGMA,
        site_scale=scale,
    )


@dataclass(frozen=True)
class SelfCalConfig:
    """los_p_min: a range with p_los at or above this (or unknown) informs the offsets. resolved_ratio: a
    posterior sigma at or above this share of the prior sigma is unresolved (why 0.9 and not 0.5: on the Hanyang
    walks, ranges the cascade called LoS at 0.5 to 0.9 pulled the offsets 2 to 5 cm and the track's 2-D RMSE up by
    up to 0.11 m; at 0.9 the offsets hardly move there, see bench/accuracy_selfcal.py). offset_spread_m: sigma of each
    anchor's offset about a common one (a variable without prior of its own; None: independent offsets).

    Why the common offset: the radios are one type, so most of each offset (the antenna delay) is shared and the
    spread between units is centimetres, while the difference of two opposite anchors' offsets trades off against
    the tag's position along the line between them. On RCV sequence 4 (a hover, little motion) independent offsets
    came out 0.93 / -0.01 / -0.50 / 0.31 m against 0.24 / 0.34 / 0.23 / 0.30 fitted with truth, each with a
    posterior sigma near 0.1 m: the ranges' errors are correlated in time, so the marginals overstate what a
    short walk resolves. min_informing: an offset informed by fewer ranges is unresolved whatever its marginal
    says (through the common offset, an anchor never heard would otherwise borrow the others' precision).
    nlos_walk: a slowly varying bias per link on the ranges the cascade calls NLoS (:mod:`fusion.selfcal_nlos`;
    None: those ranges enter as they come, with their sigma). min_significance: an offset whose estimate lies
    within this many posterior sigmas of its prior mean is held at the prior (0: never): a walk that cannot tell
    an offset from its prior cannot then move it, and a walk that resolves none keeps its uncalibrated track.
    range_scale: also estimate the site-wide range scale, under the tests an offset passes (resolved, informed by
    ``min_informing`` ranges) and a stricter one for being told from its prior mean: by sqrt(ln N) widened sigmas
    (N the informing ranges; at least ``min_significance``), the BIC's price of one more parameter (z^2 > ln N);
    False (the default): held at the site's. Why stricter than an offset: the scale trades against the offsets'
    common part (a range's length times k against b), so whatever small error it soaks up moves every offset: on
    the synthetic 40 s walk of tests/fusion/test_fusion_selfcal.py, without any scale error, the 2-6 mm by which
    one position per round misplaces the later anchors' answers came out as a scale of 1.8 % (1.8 sigmas) and
    moved the four offsets 0.13 m (tests/fusion/test_fusion_selfcal_scale.py). Why off by default: with the tag's height free (3-D) the scale trades against
    it, and no test of the solve's own tells (RCV, bench/accuracy_selfcal.py: 3-D solves give k = 0.25 on
    sequence 1 and 0.26 on sequence 3, against 0.00 and 0.06 the truth gives, marginal sigmas 0.01-0.04, each
    quarter of either flight alike; with the heights known, -0.013 and 0.084)."""

    los_p_min: float = 0.9
    resolved_ratio: float = 0.7
    offset_spread_m: float | None = 0.03
    min_informing: int = 20
    nlos_walk: LinkBiasWalk | None = None
    min_significance: float = 1.0
    range_scale: bool = False

    def __post_init__(self) -> None:
        if self.offset_spread_m is not None and not self.offset_spread_m > 0:
            raise InputError(f"offset_spread_m must be positive, got {self.offset_spread_m}")
        if not self.min_significance >= 0:
            raise InputError(f"min_significance must be 0 or more, got {self.min_significance}")


@dataclass(frozen=True, eq=False)
class Walk:
    """One tag's ranges of one walk, and its smoother settings (height for 2-D mode, epochs, motion). start: a
    track to start the solver from, interpolated at the epochs (default: RLS on the same ranges); a second start
    shows whether the solve found the lowest minimum (see ``SelfCalResult.graph_error``)."""

    meas: RangeMeasurements
    config: SmootherConfig = SmootherConfig()
    fix: Fix | None = None
    start: TrackEstimate | None = None


@dataclass(frozen=True, eq=False)
class SelfCalResult:
    """tracks: one estimate per walk. offset_m / offset_sigma_m (A,): the estimated remaining offset b and its
    posterior sigma (an unresolved one: 0 and its prior sigma). p_anchors_site (A, 3): refined (or the surveyed)
    positions; anchor_sigma_m (A,): largest posterior axis relative to the layout, gauge projected out (or the
    prior sigma). n_informing (A,): ranges that
    informed each offset. unresolved_*: anchor ids (unresolved_anchor_heights: anchors whose x, y were
    refined while the height kept its prior). graph_error: the final solve's error (robust-weighted, half the
    squared whitened residuals), to compare solves of the same walks from different starts. ambiguities: what
    the anchors' shape leaves the tracks ambiguous in (:func:`fusion.selfcal_observability.layout_ambiguities`).
    scale_error: the estimated remaining scale error k (0 where held), scale_sigma its posterior sigma (held: the
    prior's), unresolved_scale whether the walks left it at its prior; site_scale (A,) the scales already divided
    out."""

    tracks: list[TrackEstimate]
    anchor_ids: tuple[str, ...]
    offset_m: NDArray[np.float64]
    offset_sigma_m: NDArray[np.float64]
    p_anchors_site: NDArray[np.float64]
    anchor_sigma_m: NDArray[np.float64]
    n_informing: NDArray[np.int64]
    n_ranges: int
    unresolved_offsets: tuple[str, ...]
    unresolved_anchors: tuple[str, ...]
    iterations: int
    site_offset_m: NDArray[np.float64]
    p_anchors_prior_site: NDArray[np.float64]
    unresolved_anchor_heights: tuple[str, ...] = ()
    graph_error: float = math.nan
    ambiguities: tuple[str, ...] = ()
    scale_error: float = 0.0
    scale_sigma: float = DEFAULT_SCALE_SIGMA
    unresolved_scale: bool = False
    site_scale: NDArray[np.float64] | None = None

    @property
    def total_offset_m(self) -> NDArray[np.float64]:
        """(A,) the offset to subtract from the range source: the site's plus the estimated remainder (in raw
        units: times the site's scale, which is divided out after the site's offset)."""
        return self.site_offset_m + self.divided_by * self.offset_m

    @property
    def divided_by(self) -> NDArray[np.float64]:
        """(A,) the site's scales (ones where none)."""
        return np.ones(len(self.anchor_ids)) if self.site_scale is None else self.site_scale

    @property
    def total_scale(self) -> NDArray[np.float64]:
        """(A,) the scale to divide out of the range source less the offsets: the site's times 1 + k."""
        return self.divided_by * (1.0 + self.scale_error)

    @property
    def total_offset_sigma_m(self) -> NDArray[np.float64]:
        """(A,) the 1-sigma of :attr:`total_offset_m`, raw metres as it is (``offset_sigma_m`` is b's, in the
        ranges with the site's scale divided out)."""
        return self.divided_by * self.offset_sigma_m

    @property
    def total_scale_sigma(self) -> float:
        """The 1-sigma of :attr:`total_scale`: ``scale_sigma`` is the remaining factor's (1 + k), the site's scale
        left out; the largest anchor's, as the site file holds one for the site."""
        return float(self.scale_sigma * np.max(self.divided_by))

    def corrected_range_m(self, anchor_idx: NDArray[np.int64], range_m: NDArray[np.float64],
                          informs: NDArray[np.bool_]) -> NDArray[np.float64]:
        """(N,) the distances the graph's ranges (site offsets and scales already out) imply: less the remaining
        offset where the range informed it, over 1 + k."""
        return (range_m - np.where(informs, self.offset_m[anchor_idx], 0.0)) / (1.0 + self.scale_error)

    def summary(self) -> dict:
        """The ``calib site --json`` keys (BRIEF sec. 6) and what could not be resolved."""
        ids = self.anchor_ids
        moved = np.linalg.norm(self.p_anchors_site - self.p_anchors_prior_site, axis=1)
        return {
            "offsets_m": {a: float(v) for a, v in zip(ids, self.total_offset_m)},
            "offsets_sigma_m": {a: float(v) for a, v in zip(ids, self.total_offset_sigma_m)},
            "anchors_moved_m": {a: float(v) for a, v in zip(ids, moved)},
            "n_ranges": self.n_ranges,
            "n_ranges_informing": {a: int(v) for a, v in zip(ids, self.n_informing)},
            "unresolved_offsets": list(self.unresolved_offsets),
            "unresolved_anchors": list(self.unresolved_anchors),
            "unresolved_anchor_heights": list(self.unresolved_anchor_heights),
            "ambiguities": list(self.ambiguities),
            "range_scale": {a: float(v) for a, v in zip(ids, self.total_scale)},
            "range_scale_sigma": self.total_scale_sigma,
            "unresolved_range_scale": bool(self.unresolved_scale),
        }


def range_offset_residual(
    p_tag_site: NDArray[np.float64], p_anchor_site: NDArray[np.float64], offset_m: float, range_m: float,
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Whitening-free residual ``|p_tag - p_anchor| + offset - range`` (m) and its Jacobians (3,) with respect to
    the tag and the anchor position; with respect to the offset it is 1."""
    d = np.asarray(p_tag_site, dtype=np.float64) - np.asarray(p_anchor_site, dtype=np.float64)
    dist = math.sqrt(float(d @ d))
    # At the anchor the direction is undefined; any unit vector is a subgradient, zero keeps the step finite.
    u = d / dist if dist > 1e-9 else np.zeros(3)
    return dist + float(offset_m) - float(range_m), u, -u


def range_offset_factor(
    noise: gtsam.noiseModel.Base, x_key: int, a_key: int, b_key: int, range_m: float,
) -> gtsam.CustomFactor:
    """A range from tag X to anchor A whose radio adds the offset B (Vector1)."""
    def error(this: gtsam.CustomFactor, v: gtsam.Values, jac: list[NDArray[np.float64]] | None) -> NDArray:
        keys = this.keys()
        e, jx, ja = range_offset_residual(v.atPoint3(keys[0]), v.atPoint3(keys[1]), v.atVector(keys[2])[0],
                                          range_m)
        if jac is not None:
            jac[0] = jx.reshape(1, 3)
            jac[1] = ja.reshape(1, 3)
            jac[2] = np.ones((1, 1))
        return np.array([e])

    return gtsam.CustomFactor(noise, [x_key, a_key, b_key], error)


def range_scale_residual(
    p_tag_site: NDArray[np.float64], p_anchor_site: NDArray[np.float64], offset_m: float, scale_error: float,
    range_m: float,
) -> tuple[float, NDArray[np.float64], NDArray[np.float64], float]:
    """Whitening-free residual ``(1 + k) |p_tag - p_anchor| + offset - range`` (m; k the scale error) and its
    Jacobians with respect to the tag (3,), the anchor (3,) and k (the distance); with respect to the offset it
    is 1."""
    d = np.asarray(p_tag_site, dtype=np.float64) - np.asarray(p_anchor_site, dtype=np.float64)
    dist = math.sqrt(float(d @ d))
    u = d / dist if dist > 1e-9 else np.zeros(3)  # as in range_offset_residual
    g = (1.0 + float(scale_error)) * u
    return (1.0 + float(scale_error)) * dist + float(offset_m) - float(range_m), g, -g, dist


def range_scale_factor(
    noise: gtsam.noiseModel.Base, x_key: int, a_key: int, b_key: int | None, k_key: int, range_m: float,
) -> gtsam.CustomFactor:
    """A range from tag X to anchor A read (1 + K) times too long (K: Vector1), plus the offset B (Vector1; None:
    no offset, the range's bias held at 0)."""
    keys = [x_key, a_key, k_key] if b_key is None else [x_key, a_key, k_key, b_key]

    def error(this: gtsam.CustomFactor, v: gtsam.Values, jac: list[NDArray[np.float64]] | None) -> NDArray:
        ks = this.keys()
        b = 0.0 if len(ks) == 3 else v.atVector(ks[3])[0]
        e, jx, ja, jk = range_scale_residual(v.atPoint3(ks[0]), v.atPoint3(ks[1]), b, v.atVector(ks[2])[0], range_m)
        if jac is not None:
            jac[0] = jx.reshape(1, 3)
            jac[1] = ja.reshape(1, 3)
            jac[2] = np.array([[jk]])
            if len(ks) == 4:
                jac[3] = np.ones((1, 1))
        return np.array([e])

    return gtsam.CustomFactor(noise, keys, error)


@dataclass(frozen=True, eq=False)
class _Prepared:
    meas: RangeMeasurements
    epochs: Epochs
    fix: Fix
    config: SmootherConfig
    init_p_site: NDArray[np.float64]
    base: int


def _prepare(walks: list[Walk], anchors: Anchors) -> list[_Prepared]:
    """Each walk from its fix on, grouped into epochs, with an RLS start: epoch indices run on across walks."""
    out, base = [], 0
    for w in walks:
        if len(w.meas) == 0:
            raise InputError("a walk has no usable ranges")
        fix, meas = walk_start(w.meas, anchors, w.config, w.fix)
        epochs = group_epochs(meas.t_s, meas.anchor_idx, epoch_s=w.config.epoch_s)
        if w.start is None:
            init = _initial_positions(meas, anchors, epochs, w.config, fix)
        else:
            init = np.column_stack([np.interp(epochs.t_s, w.start.t_s, w.start.p_site[:, i]) for i in range(3)])
        h = _heights(w.config, epochs.t_s)
        if h is not None:
            init[:, 2] = h
        out.append(_Prepared(meas, epochs, fix, w.config, init, base))
        base += len(epochs)
    return out


def _informs(meas: RangeMeasurements, free_offset: NDArray[np.bool_], cfg: SelfCalConfig) -> NDArray[np.bool_]:
    """(N,) the ranges that inform their anchor's offset: LoS-probable (or unclassified) to a free offset."""
    p = meas.p_los
    los = ~np.isfinite(p) | (p >= cfg.los_p_min)
    return los & free_offset[meas.anchor_idx]


def _add_walk(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, w: _Prepared, anchors: Anchors,
              informs: NDArray[np.bool_], cfg: SelfCalConfig, key_base: int, *, scale: bool = False) -> list[int]:
    """The walk's factors and start values; returns the keys of its per-link NLoS states (none without
    ``cfg.nlos_walk``). scale: every range carries the site-wide scale error K (the ranges that inform no offset
    too: the clock that scales them is the same)."""
    fb = FactorBuilder(anchors, w.config)
    fb.add_first(graph, w.base, w.fix.p_site)
    m = w.meas
    nlos = np.zeros(len(m), dtype=bool)
    walk = cfg.nlos_walk
    if walk is not None:
        nlos = np.isfinite(m.p_los) & (m.p_los < cfg.los_p_min) & ~informs
    plain = ~informs & ~nlos
    fb.add_walk(graph, w.epochs, m, base=w.base, range_mask=plain & (not scale))
    x_keys = _keys("x", len(w.epochs), w.base)
    bias_key = np.array([B(int(j)) for j in m.anchor_idx.tolist()], dtype=np.int64)
    made: list[int] = []
    if walk is not None and np.any(nlos):
        state, made = add_link_bias_walk(graph, values, walk, t_s=m.t_s[nlos], anchor_idx=m.anchor_idx[nlos],
                                         key_base=key_base)
        bias_key[nlos] = state
    for i in np.flatnonzero(informs | nlos | scale).tolist():
        noise, xk, ak, r = fb.range_noise(float(m.sigma_m[i])), x_keys[int(w.epochs.of_meas[i])], A(int(m.anchor_idx[i])), \
            float(m.range_m[i])
        if scale:
            graph.add(range_scale_factor(noise, xk, ak, None if plain[i] else int(bias_key[i]), _SCALE_KEY, r))
        else:
            graph.add(range_offset_factor(noise, xk, ak, int(bias_key[i]), r))
    for key, p in zip(x_keys, w.init_p_site):
        values.insert(key, p)
    if fb.constant_velocity:
        t = w.epochs.t_s
        vel = np.zeros_like(w.init_p_site)
        if len(t) > 1:
            vel[1:] = np.diff(w.init_p_site, axis=0) / np.maximum(np.diff(t), 1e-3)[:, None]
            vel[0] = vel[1]
        for key, v0 in zip(_keys("v", len(t), w.base), vel):
            values.insert(key, v0)
    return made


def gauss_newton(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, ordering: gtsam.Ordering, config: SmootherConfig,
) -> tuple[gtsam.Values, int, float, float]:
    """Gauss-Newton (robust kernels reweighted at each linearisation) with step halving: the result, iterations,
    error before and after.

    Why not gtsam's optimizers: with python CustomFactors in the graph they took 1.4 s per iteration on RCV
    sequence 4 (2,123 ranges) where this loop's linearise + solve + error take 0.12 s (measured); the time goes
    inside the optimizer, not in the python error function (cProfile: 3 of 36 s)."""
    err0 = err = graph.error(values)
    it = 0
    for it in range(1, config.max_iterations + 1):
        try:
            delta = graph.linearize(values).optimize(ordering)
        except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException
            raise InputError(f"the self-calibration graph is singular ({str(exc).strip().splitlines()[0]})") from None
        step, new_err, cand = 1.0, math.inf, values
        for _ in range(8):  # halve a step that raises the error (far from the answer, a robust kernel's bend)
            cand = values.retract(delta.scale(step))
            new_err = graph.error(cand)
            if new_err <= err:
                break
            step *= 0.5
        if not new_err <= err:
            break
        values, done = cand, err - new_err <= config.relative_error_tol * max(err, 1e-12)
        err = new_err
        if done:
            break
    return values, it, err0, err



def _add_offset_priors(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, prior: SelfCalPrior,
                       free_offset: NDArray[np.bool_], cfg: SelfCalConfig) -> None:
    """Each free offset's prior (mean 0, the site's sigma) and, with ``offset_spread_m``, its tie to the common
    offset C."""
    free = np.flatnonzero(free_offset).tolist()
    for j in free:
        graph.add(gtsam.PriorFactorVector(B(j), np.zeros(1),
                                          gtsam.noiseModel.Isotropic.Sigma(1, float(prior.offset_sigma_m[j]))))
        values.insert(B(j), np.zeros(1))
    if cfg.offset_spread_m is None or not free:
        return
    spread = gtsam.noiseModel.Isotropic.Sigma(1, cfg.offset_spread_m)
    for j in free:
        graph.add(gtsam.BetweenFactorVector(_COMMON_KEY, B(j), np.zeros(1), spread))
    values.insert(_COMMON_KEY, np.zeros(1))


@dataclass(frozen=True, eq=False)
class _Solved:
    values: gtsam.Values
    marginals: gtsam.Marginals | None
    n_informing: NDArray[np.int64]
    iterations: int
    error: float


def _build(walks: list[_Prepared], anchors: Anchors, prior: SelfCalPrior, free_offset: NDArray[np.bool_],
           free_anchor: NDArray[np.bool_], cfg: SelfCalConfig, *, free_scale: bool = False,
           ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, gtsam.Ordering, NDArray[np.int64]]:
    """The joint graph with the given offsets, anchor axes (free_anchor (A, 3)) and scale free, the others held at
    their priors (a held scale: no K at all); its start values, an elimination ordering and the ranges informing
    each offset."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    n_inf = np.zeros(len(anchors), dtype=np.int64)
    sig_a = np.where(free_anchor, prior.anchor_sigma_m[:, None], _PINNED_SIGMA_M)
    for j, p in enumerate(anchors.p_site):  # per axis: an unresolved height is held while x, y stay free
        graph.add(gtsam.PriorFactorPoint3(A(j), gtsam.Point3(*p), gtsam.noiseModel.Diagonal.Sigmas(sig_a[j])))
        values.insert(A(j), gtsam.Point3(*p))
    _add_offset_priors(graph, values, prior, free_offset, cfg)
    order: list[int] = []
    states: list[int] = []
    for w in walks:
        informs = _informs(w.meas, free_offset, cfg)
        n_inf += np.bincount(w.meas.anchor_idx[informs], minlength=len(anchors))
        states += _add_walk(graph, values, w, anchors, informs, cfg, len(states), scale=free_scale)
        order += chain_order_keys(len(w.epochs), velocity=w.config.motion == "constant_velocity", base=w.base)
    order += _keys("a", len(anchors)) + [B(j) for j in np.flatnonzero(free_offset).tolist()]
    if values.exists(_COMMON_KEY):
        order.append(_COMMON_KEY)
    if free_scale:
        graph.add(gtsam.PriorFactorVector(_SCALE_KEY, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, prior.scale_sigma)))
        values.insert(_SCALE_KEY, np.zeros(1))
        order.append(_SCALE_KEY)
    # The link states tie each link's epochs together across the walk: COLAMD places them, the chain order cannot.
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph) if states else gtsam.Ordering(order)
    return graph, values, ordering, n_inf


def _marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Marginals | None:
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError as exc:  # indeterminant: a variable the graph does not constrain
        log.warning("self-calibration: no marginals (%s)", str(exc).strip().splitlines()[0])
        return None


def _solve(walks: list[_Prepared], anchors: Anchors, prior: SelfCalPrior, free_offset: NDArray[np.bool_],
           free_anchor: NDArray[np.bool_], cfg: SelfCalConfig, start: gtsam.Values | None, *,
           free_scale: bool = False) -> _Solved:
    """One joint solve with the given offsets, anchor axes (free_anchor (A, 3)) and scale free, the others held at
    their priors."""
    graph, values, ordering, n_inf = _build(walks, anchors, prior, free_offset, free_anchor, cfg,
                                            free_scale=free_scale)
    if start is not None:  # warm start from the previous solve (the same keys, fewer offsets)
        for key in values.keys():
            if start.exists(key):
                values.update(key, start.atVector(key) if gtsam.Symbol(key).chr() in _VECTOR_KEYS
                              else start.atPoint3(key))
    result, iterations, err0, err1 = gauss_newton(graph, values, ordering, walks[0].config)
    log.info("self-calibration: %d factors, %d iterations, error %.1f -> %.1f", graph.size(), iterations, err0, err1)
    return _Solved(result, _marginals(graph, result), n_inf, iterations, err1)


def _posterior_sigmas(s: _Solved, free_offset: NDArray[np.bool_], free_anchor: NDArray[np.bool_], *, planar: bool
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(A,) posterior sigma of each free offset, and (A, 2) of each anchor with a free axis: the largest horizontal
    axis and the height's sigma, with the gauge (the rigid motions no range sees) projected out while every axis
    is free (inf where there are no marginals; NaN where not free)."""
    n = len(free_offset)
    sig_b, sig_a = np.full(n, np.nan), np.full((n, 2), np.nan)
    if s.marginals is None:
        return np.where(free_offset, math.inf, np.nan), np.where(free_anchor[:, [0, 2]], math.inf, np.nan)
    for j in np.flatnonzero(free_offset).tolist():
        sig_b[j] = math.sqrt(float(s.marginals.marginalCovariance(B(j))[0, 0]))
    free = np.flatnonzero(free_anchor.any(axis=1)).tolist()
    if not free:
        return sig_b, sig_a
    joint = s.marginals.jointMarginalCovariance(gtsam.KeyVector([A(j) for j in free])).fullMatrix()
    # A held axis the gauge moves (any but a height in 2-D) fixes the gauge: then the raw marginals are the layout's.
    if free_anchor[:, :2].all() if planar else free_anchor.all():
        p = np.array([s.values.atPoint3(A(j)) for j in free], dtype=np.float64).reshape(-1, 3)
        joint = project_out_gauge(joint, p, planar=planar)
    for i, j in enumerate(free):
        block = joint[3 * i:3 * i + 3, 3 * i:3 * i + 3]
        sig_a[j] = [math.sqrt(max(float(np.max(np.linalg.eigvalsh(block[:2, :2]))), 0.0)),
                    math.sqrt(max(float(block[2, 2]), 0.0))]
    return sig_b, np.where(free_anchor[:, [0, 2]], sig_a, np.nan)


def _tracks(s: _Solved, walks: list[_Prepared]) -> list[TrackEstimate]:
    out = []
    for w in walks:
        keys = _keys("x", len(w.epochs), w.base)
        p = np.array([s.values.atPoint3(k) for k in keys], dtype=np.float64).reshape(-1, 3)
        h = _heights(w.config, w.epochs.t_s)
        if h is not None:
            p[:, 2] = h
        cov = None
        if w.config.covariance and s.marginals is not None:
            cov = np.array([s.marginals.marginalCovariance(k) for k in keys])
            if h is not None:
                cov[:, 2, :] = 0.0
                cov[:, :, 2] = 0.0
        out.append(TrackEstimate(w.epochs.t_s.copy(), p, cov))
    return out


def _scale_error(s: _Solved) -> float:
    """The solve's remaining scale error k (0 where the scale was held)."""
    return float(s.values.atVector(_SCALE_KEY)[0]) if s.values.exists(_SCALE_KEY) else 0.0


def _correlation_inflation(s: _Solved, walks: list[_Prepared], free_b: NDArray[np.bool_], cfg: SelfCalConfig
                           ) -> tuple[NDArray[np.float64], float]:
    """(A,) how much each free offset's marginal variance understates it, and the same for all informing ranges
    pooled (the scale's): an offset is close to the mean of its informing ranges' residuals, and where those are
    correlated in time (multipath, a slowly changing NLoS share), their mean varies (1 + rho) / (1 - rho) times
    more than independent ones would (AR(1), rho the lag-1 autocorrelation of the residuals in time order within
    each walk; 1 where there are too few)."""
    n = len(free_b)
    num, den = np.zeros(n), np.zeros(n)
    p_a = np.array([s.values.atPoint3(A(j)) for j in range(n)], dtype=np.float64).reshape(-1, 3)
    b = np.array([s.values.atVector(B(j))[0] if free_b[j] else 0.0 for j in range(n)])
    k = _scale_error(s)
    for w in walks:
        x = np.array([s.values.atPoint3(key) for key in _keys("x", len(w.epochs), w.base)], dtype=np.float64)
        m, informs = w.meas, _informs(w.meas, free_b, cfg)
        res = (1.0 + k) * np.linalg.norm(x[w.epochs.of_meas] - p_a[m.anchor_idx], axis=1) + b[m.anchor_idx] \
            - m.range_m
        for j in np.flatnonzero(free_b).tolist():
            r = res[informs & (m.anchor_idx == j)]
            r = r - r.mean() if len(r) else r
            num[j] += float(np.sum(r[1:] * r[:-1]))
            den[j] += float(np.sum(r * r))
    return np.array([_ar1_inflation(a, c) for a, c in zip(num, den)]), _ar1_inflation(float(num.sum()),
                                                                                      float(den.sum()))


def _ar1_inflation(lag1_sum: float, square_sum: float) -> float:
    """(1 + rho) / (1 - rho), rho = lag1_sum / square_sum clipped to [0, 0.95] (1 where there is nothing)."""
    rho = min(max(lag1_sum / square_sum, 0.0), 0.95) if square_sum > 0 else 0.0
    return (1.0 + rho) / (1.0 - rho)


@dataclass(frozen=True)
class _Weak:
    """What one solve leaves unresolved: offsets, anchors (horizontally) and anchor heights (A,), and the scale."""

    offsets: NDArray[np.bool_]
    anchors: NDArray[np.bool_]
    heights: NDArray[np.bool_]
    scale: bool

    def any(self) -> bool:
        return bool(np.any(self.offsets) or np.any(self.anchors) or np.any(self.heights) or self.scale)


def _scale_sigma(s: _Solved) -> float:
    """Posterior sigma of the scale error (inf without marginals, NaN where held)."""
    if not s.values.exists(_SCALE_KEY):
        return math.nan
    if s.marginals is None:
        return math.inf
    return math.sqrt(float(s.marginals.marginalCovariance(_SCALE_KEY)[0, 0]))


def _weak(s: _Solved, walks: list[_Prepared], prior: SelfCalPrior, free_b: NDArray[np.bool_],
          free_a: NDArray[np.bool_], cfg: SelfCalConfig, *, planar: bool) -> _Weak:
    """Offsets and the scale (too uncertain, too few ranges, or not told from the prior mean, their sigma widened
    for the residuals' correlation), anchors (horizontally) and anchor heights the walks do not resolve."""
    sig_b, sig_a = _posterior_sigmas(s, free_b, free_a, planar=planar)
    limit_a = cfg.resolved_ratio * prior.anchor_sigma_m
    b = np.array([s.values.atVector(B(j))[0] if free_b[j] else 0.0 for j in range(len(free_b))])
    inflate_b, inflate_k = _correlation_inflation(s, walks, free_b, cfg)
    sig_eff = sig_b * np.sqrt(inflate_b)
    weak_b = free_b & (~(sig_b < cfg.resolved_ratio * prior.offset_sigma_m) | (s.n_informing < cfg.min_informing)
                       | ~(np.abs(b) > cfg.min_significance * sig_eff))
    weak_a = free_a[:, 0] & ~(sig_a[:, 0] < limit_a)
    weak_h = free_a[:, 2] & ~weak_a & ~(sig_a[:, 1] < limit_a)
    weak_k = False
    if s.values.exists(_SCALE_KEY):
        sig_k = _scale_sigma(s)
        n_inf = int(s.n_informing.sum())
        z = abs(_scale_error(s)) / (sig_k * math.sqrt(inflate_k))
        weak_k = not (sig_k < cfg.resolved_ratio * prior.scale_sigma and n_inf >= cfg.min_informing
                      and z > max(cfg.min_significance, math.sqrt(math.log(n_inf))))
    return _Weak(weak_b, weak_a, weak_h, weak_k)


def self_calibrate(
    walks: list[Walk], anchors: Anchors, prior: SelfCalPrior, *, config: SelfCalConfig = SelfCalConfig(),
) -> SelfCalResult:
    """Offsets, the site-wide range scale (and with ``prior.refine_anchors`` anchor positions) jointly with the
    tracks of ``walks``.

    Solved once with everything free; what the marginals show unresolved is held at its prior and the graph is
    solved again, warm-started: an offset, the scale, an anchor (all three axes) or only an anchor's height (a
    walk at one height hardly sees the height of an anchor it never comes near), and again while a solve leaves
    another offset within its (correlation-widened) sigma of the prior. The figures reported for the resolved
    ones come from the last solve."""
    if not walks:
        raise InputError("no walks to calibrate from")
    if len(prior.offset_sigma_m) != len(anchors):
        raise ValueError(f"the prior has {len(prior.offset_sigma_m)} anchors, the site {len(anchors)}")
    prepared = _prepare(walks, anchors)
    planar = all(w.config.height_m is not None or w.config.height_profile is not None for w in prepared)
    n = len(anchors)
    free_b, free_a, free_k = np.ones(n, dtype=bool), np.full((n, 3), prior.refine_anchors), config.range_scale
    s = _solve(prepared, anchors, prior, free_b, free_a, config, None, free_scale=free_k)
    held = _Weak(np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), False)
    for _ in range(n + 2):  # what one solve holds can leave another offset within its sigma of the prior: again
        weak = _weak(s, prepared, prior, free_b, free_a, config, planar=planar)
        if not weak.any():
            break
        ids = np.array(anchors.ids)
        log.info("self-calibration: held at their priors: offsets %s, anchors %s, heights %s%s",
                 list(ids[weak.offsets]), list(ids[weak.anchors]), list(ids[weak.heights]),
                 ", the range scale" if weak.scale else "")
        held = _Weak(held.offsets | weak.offsets, held.anchors | weak.anchors, held.heights | weak.heights,
                     held.scale or weak.scale)
        free_b, free_a, free_k = free_b & ~weak.offsets, free_a & ~weak.anchors[:, None], free_k and not weak.scale
        free_a[:, 2] &= ~weak.heights
        s2 = _solve(prepared, anchors, prior, free_b, free_a, config, s.values, free_scale=free_k)
        s = _Solved(s2.values, s2.marginals, s.n_informing, s.iterations + s2.iterations, s2.error)
    return _result(s, prepared, anchors, prior, free_b, free_a, held, planar=planar)


def _result(s: _Solved, prepared: list[_Prepared], anchors: Anchors, prior: SelfCalPrior, free_b: NDArray[np.bool_],
            free_a: NDArray[np.bool_], held: _Weak, *, planar: bool) -> SelfCalResult:
    """The last solve's figures, what was held at its prior reported at the prior."""
    n = len(anchors)
    sig_b, sig_a = _posterior_sigmas(s, free_b, free_a, planar=planar)
    offset = np.array([s.values.atVector(B(j))[0] if free_b[j] else 0.0 for j in range(n)])
    p_a = np.array([s.values.atPoint3(A(j)) for j in range(n)], dtype=np.float64).reshape(-1, 3)
    names = lambda mask: tuple(anchors.ids[j] for j in np.flatnonzero(mask))  # noqa: E731
    sig_k = _scale_sigma(s)
    return SelfCalResult(
        _tracks(s, prepared), tuple(anchors.ids), offset, np.where(free_b, sig_b, prior.offset_sigma_m),
        np.where(free_a, p_a, anchors.p_site), np.where(free_a.any(axis=1), np.fmax(sig_a[:, 0], sig_a[:, 1]),
                                                        prior.anchor_sigma_m),
        s.n_informing, int(sum(len(w.meas) for w in prepared)), names(held.offsets), names(held.anchors),
        s.iterations, prior.subtracted_m, anchors.p_site.copy(), names(held.heights), s.error,
        layout_ambiguities(np.where(free_a, p_a, anchors.p_site), planar=planar),
        scale_error=_scale_error(s), scale_sigma=prior.scale_sigma if math.isnan(sig_k) else sig_k,
        unresolved_scale=held.scale, site_scale=prior.divided_by,
    )
