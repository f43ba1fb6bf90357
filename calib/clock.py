"""Clock alignment between the mocap clock and the UWB host clock.

Clock model (BRIEF sec. 2, ``clock.toml``): ``t_host = t_mocap + offset_s + drift_ppm * 1e-6 * (t_mocap - t0_s)``,
``offset_s`` being the host-minus-mocap offset at the mocap instant ``t0_s``. No alignment can tell a constant
serial/USB latency from a clock offset, so :func:`align_clocks` takes measurement instants (host stamp minus any
known latency); the offset it returns then labels each range at the instant it was measured.

Automatic alignment maximises the agreement between raw ranges and the mocap distances of the same links: a coarse
cross-correlation (the offset may be anything, e.g. Unix time against a take that starts at 0), a fine search, then
robust Gauss-Newton on offset and drift jointly with a model of each link's range bias. The bias model is what
keeps the drift honest: a clock error leaves ``range rate x time error``, which flips sign with the direction of
motion and grows away from ``t0_s``, while the bias follows where the tag is and how it is turned (multipath,
antenna pattern, received level) and does neither. Ranges whose first path was blocked (the carrier's own body
above all) are left out, because their late-detection excess follows the direction of motion as a clock error does.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from calib.errors import AlignmentError

log = logging.getLogger(__name__)

# distance_fn(t_mocap_s (M,), link (M,) int) -> (M,) true antenna distance in metres, NaN where not computable
# (outside the mocap span, inside a long gap). Links index the ``link_names`` given to :func:`align_clocks`.
DistanceFn = Callable[[NDArray[np.float64], NDArray[np.intp]], NDArray[np.float64]]
# tag_pose_fn(t_mocap_s (M,), link (M,) int) -> (p_tag_site (M, 3), u_anchor_tag (M, 3)): the tag antenna's position
# in the site frame (m) and the unit vector from it towards the link's anchor in the tag's body frame; NaN rows where
# the pose is not known.
TagPoseFn = Callable[[NDArray[np.float64], NDArray[np.intp]], tuple[NDArray[np.float64], NDArray[np.float64]]]

_TUKEY_C = 4.685  # 95 % efficiency at the Gaussian
_MAX_ITER = 40  # iteratively reweighted steps at most (a 5-minute session converges in about 8)
_CONVERGED_SIGMA = 0.05  # stop when the clock moved less than this fraction of its sigma
_SAMPLES_PER_COLUMN = 15  # at least this many samples per position column of a link's bias model
_MIN_POSE_SAMPLES = 100  # fewer samples on a link cannot carry its pose basis: the link keeps a constant bias
_BLOCKED_K_SIGMA = 3.0  # a first-path level this many noise sigmas below its link's model: blocked
_LEVEL_PRIOR_DB = 5.0  # prior sd of the level model's pose coefficients
_TAU_MIN_M, _TAU_MAX_M = 1e-4, 0.3  # bounds of the estimated prior sd of the bias model's pose coefficients
# Fewer samples than this, in all or left after a gate, cannot carry an offset, a drift and the links' biases.
_MIN_SAMPLES = 20
_MIN_LINK_SAMPLES = 10  # fewer on one link (or at one candidate offset) give no usable median or correlation
# DW1000 ranges are quantised at ~5 mm: a robust scale under 1 cm would make weights flip between iterations.
_MIN_SCALE_M = 0.01
_FINE_STEPS_S = (0.02, 0.002)  # the two fine passes' steps; the first spans +-3 coarse grid cells
_FINE_HALF_WIDTH_S = 0.03  # the second pass's half width: +-1.5 steps of the first
_NEGLIGIBLE_STEP_S = 1e-7  # an offset step this small ends the iterations whatever its sigma


@dataclass(frozen=True)
class ClockModel:
    """Maps mocap time to host time and back. Sigmas are 1-sigma; ``offset_drift_corr`` is their correlation."""

    offset_s: float
    drift_ppm: float = 0.0
    t0_s: float = 0.0
    offset_sigma_s: float | None = None
    drift_sigma_ppm: float | None = None
    offset_drift_corr: float = 0.0

    def host_from_mocap(self, t_mocap_s: NDArray[np.float64] | float) -> NDArray[np.float64]:
        t = np.asarray(t_mocap_s, dtype=np.float64)
        return t + self.offset_s + self.drift_ppm * 1e-6 * (t - self.t0_s)

    def mocap_from_host(self, t_host_s: NDArray[np.float64] | float) -> NDArray[np.float64]:
        t = np.asarray(t_host_s, dtype=np.float64)
        # Solved exactly rather than to first order: at 50 ppm over an hour the difference is already 0.1 ms.
        return self.t0_s + (t - self.offset_s - self.t0_s) / (1.0 + self.drift_ppm * 1e-6)

    def offset_at(self, t_mocap_s: float) -> float:
        """Host-minus-mocap offset at another mocap instant."""
        return float(self.offset_s + self.drift_ppm * 1e-6 * (t_mocap_s - self.t0_s))

    def rebased(self, t0_s: float) -> "ClockModel":
        """The same clock referred to another ``t0_s``, its offset sigma propagated through the drift."""
        dt = t0_s - self.t0_s
        sigma = corr = None
        if self.offset_sigma_s is not None and self.drift_sigma_ppm is not None:
            so, sd = self.offset_sigma_s, self.drift_sigma_ppm * 1e-6 * dt
            cov = self.offset_drift_corr * self.offset_sigma_s * self.drift_sigma_ppm * 1e-6 * dt
            var = so * so + sd * sd + 2.0 * cov
            sigma = math.sqrt(max(var, 0.0))
            # New correlation between the rebased offset and the (unchanged) drift.
            cov_od = self.offset_drift_corr * so * self.drift_sigma_ppm + self.drift_sigma_ppm**2 * 1e-6 * dt
            corr = cov_od / (sigma * self.drift_sigma_ppm) if sigma > 0 and self.drift_sigma_ppm > 0 else 0.0
        return ClockModel(
            self.offset_at(t0_s), self.drift_ppm, float(t0_s), sigma, self.drift_sigma_ppm,
            0.0 if corr is None else float(np.clip(corr, -1.0, 1.0)),
        )


@dataclass(frozen=True)
class AlignmentResult:
    """What automatic alignment found.

    clock: the estimated model, with sigmas. n_used: samples with a mocap distance at the final offset.
    inlier_fraction: share of those within ``tolerance_m`` of the mocap distance plus their link's bias model.
    residual_rms_m: RMS of the inliers' residuals. link_bias_m: the constant of each link's bias model, its mean
    range - distance (the other regressors are centred over the link's samples).
    coarse_offset_s / coarse_score: the cross-correlation peak (score: normalised correlation, -1..1).
    """

    clock: ClockModel
    n_used: int
    n_inliers: int
    inlier_fraction: float
    residual_rms_m: float
    link_bias_m: Mapping[str, float]
    coarse_offset_s: float
    coarse_score: float


def _robust_z(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """(x - median) / (1.4826 MAD), clipped to +-3: an outlier or NLoS stretch must not dominate a correlation."""
    ok = np.isfinite(x)
    if ok.sum() < 3:
        return np.zeros_like(x)
    med = np.median(x[ok])
    mad = 1.4826 * np.median(np.abs(x[ok] - med))
    if mad <= 1e-9:
        return np.zeros_like(x)
    z = np.clip((x - med) / mad, -3.0, 3.0)
    return np.where(ok, z, 0.0)


def _xcorr(a: NDArray[np.float64], b: NDArray[np.float64], n_fft: int) -> NDArray[np.float64]:
    """c[l] = sum_j a[j + l] b[j] for every lag l, as an array indexed l mod n_fft."""
    return np.fft.irfft(np.fft.rfft(a, n_fft) * np.conj(np.fft.rfft(b, n_fft)), n_fft)


def _bin_mean(t: NDArray[np.float64], v: NDArray[np.float64], t_start: float, dt: float, n: int) -> NDArray:
    k = np.floor((t - t_start) / dt + 0.5).astype(np.int64)
    ok = (k >= 0) & (k < n) & np.isfinite(v)
    s = np.bincount(k[ok], weights=v[ok], minlength=n)
    c = np.bincount(k[ok], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan)


def _coarse_offset(
    s: "_Samples", n_links: int, distance_fn: DistanceFn, mocap_span_s: tuple[float, float], config: "AlignConfig",
) -> tuple[float, float]:
    """The offset at the peak of the masked, robustly normalised cross-correlation of range and mocap distance per
    link on a ``config.grid_s`` grid, over every offset at which the streams overlap long enough, and its score."""
    t_host_s, link, range_m, grid_s = s.t_host_s, s.link, s.range_m, config.grid_s
    min_overlap_s, min_overlap_samples = config.min_overlap_s, config.min_overlap_samples
    offset_bounds_s = config.offset_bounds_s
    h0, h1 = float(np.min(t_host_s)), float(np.max(t_host_s))
    m0, m1 = mocap_span_s
    na = int(math.floor((h1 - h0) / grid_s)) + 1
    nb = int(math.floor((m1 - m0) / grid_s)) + 1
    n_fft = 1 << int(math.ceil(math.log2(na + nb)))
    tb = m0 + grid_s * np.arange(nb)
    num = np.zeros(n_fft)
    den_a = np.zeros(n_fft)
    den_b = np.zeros(n_fft)
    overlap = np.zeros(n_fft)
    varied = 0.0
    for li in range(n_links):
        sel = link == li
        if not np.any(sel):
            continue
        a = _bin_mean(t_host_s[sel], range_m[sel], h0, grid_s, na)
        b = distance_fn(tb, np.full(nb, li, dtype=np.intp))
        if np.sum(np.isfinite(b)) >= 3:
            fb = b[np.isfinite(b)]
            varied = max(varied, float(np.percentile(fb, 95) - np.percentile(fb, 5)))
        ma, mb = np.isfinite(a).astype(float), np.isfinite(b).astype(float)
        za, zb = _robust_z(a), _robust_z(b)
        num += _xcorr(za, zb, n_fft)
        den_a += _xcorr(za * za, mb, n_fft)
        den_b += _xcorr(ma, zb * zb, n_fft)
        overlap += _xcorr(ma, mb, n_fft)
    if varied < 0.05:
        raise AlignmentError(
            f"the mocap distance to the anchors hardly varies ({varied * 100:.1f} cm between the 5th and 95th "
            "percentile): the clock offset is not observable; give it with --time-offset"
        )
    lags = np.arange(n_fft)
    lags = np.where(lags < na, lags, lags - n_fft)  # indices >= na hold negative lags
    offsets = h0 - m0 + lags * grid_s
    # Two conditions at each lag: the spans overlap for min_overlap_s, and enough grid cells hold both a range and
    # a mocap distance (sparse ranges, e.g. MILUV's three-robot runs at under 1 Hz per robot, pass the first alone).
    span_overlap = np.minimum(h1 - offsets, m1) - np.maximum(h0 - offsets, m0)
    good = span_overlap >= min_overlap_s
    if offset_bounds_s is not None:
        good &= (offsets >= offset_bounds_s[0]) & (offsets <= offset_bounds_s[1])
    if not np.any(good):
        raise AlignmentError(
            f"the UWB stream (host {h0:.3f}..{h1:.3f} s) and the mocap stream (mocap {m0:.3f}..{m1:.3f} s) "
            f"do not overlap by {min_overlap_s:g} s at any allowed clock offset"
        )
    good &= np.round(overlap) >= min_overlap_samples
    if not np.any(good):
        raise AlignmentError(
            f"fewer than {min_overlap_samples} UWB ranges meet a mocap distance at any allowed clock offset: "
            "too few to align the clocks"
        )
    with np.errstate(invalid="ignore", divide="ignore"):
        ncc = num / np.sqrt(np.maximum(den_a * den_b, 1e-12))
    # Rank by significance, not by correlation alone: a short overlap correlates well by chance, so the
    # correlation is weighted by the square root of the cells it rests on (its z-score under independence).
    signif = np.where(good, ncc * np.sqrt(np.maximum(overlap, 0.0)), -np.inf)
    best = int(np.argmax(signif))
    return float(offsets[best]), float(ncc[best])


def _residuals(
    clock: ClockModel, t_host_s: NDArray, link: NDArray, range_m: NDArray, distance_fn: DistanceFn,
) -> tuple[NDArray, NDArray]:
    t_m = clock.mocap_from_host(t_host_s)
    d = distance_fn(t_m, link)
    return range_m - d, t_m


def _link_median(r: NDArray, link: NDArray, n_links: int) -> NDArray:
    out = np.zeros(n_links)
    for li in range(n_links):
        x = r[(link == li) & np.isfinite(r)]
        out[li] = np.median(x) if len(x) else 0.0
    return out


def _fine_offset(
    offset0: float, s: "_Samples", n_links: int, distance_fn: DistanceFn, *, half_width_s: float, step_s: float,
    tolerance_m: float,
) -> float:
    """The offset within ``half_width_s`` of ``offset0``, in steps of ``step_s``, that minimises a truncated
    quadratic of the residuals about each link's median."""
    t_host_s, link, range_m = s.t_host_s, s.link, s.range_m
    cands = offset0 + np.arange(-half_width_s, half_width_s + step_s / 2, step_s)
    best, best_cost = offset0, math.inf
    for o in cands:
        r, _ = _residuals(ClockModel(float(o)), t_host_s, link, range_m, distance_fn)
        ok = np.isfinite(r)
        if ok.sum() < _MIN_LINK_SAMPLES:
            continue
        r = r - _link_median(r, link, n_links)[link]
        # Truncated quadratic: every sample costs at most tolerance^2, so NLoS and outliers cannot pull the optimum;
        # samples without a distance at this offset cost the maximum too, so a shift off the data is not rewarded.
        cost = np.sum(np.minimum(r[ok] ** 2, tolerance_m**2)) + tolerance_m**2 * np.sum(~ok)
        if cost < best_cost:
            best, best_cost = float(o), float(cost)
    return best


def _tukey(r: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Tukey biweights of residuals, scale 1.4826 MAD of the ``ok`` ones (never under 1 cm: DW1000 ranges are
    quantised at ~5 mm, and a tinier scale would make weights flip between iterations); 0 where not ok."""
    if not np.any(ok):
        return np.zeros(len(r))
    scale = max(1.4826 * float(np.median(np.abs(r[ok]))), _MIN_SCALE_M)
    u = np.where(ok, r, 0.0) / (_TUKEY_C * scale)
    return np.where(ok & (np.abs(u) < 1.0), (1.0 - u * u) ** 2, 0.0)


def _predecessors(t_host_s: NDArray, link: NDArray, n_links: int) -> NDArray[np.intp]:
    """Index of the previous sample on the same link when it came at most 3 typical intervals earlier, else -1.

    A longer break (dropouts, the tag out of view) ends the serial correlation the whitening relies on."""
    prev = np.full(len(t_host_s), -1, dtype=np.intp)
    for li in range(n_links):
        idx = np.flatnonzero(link == li)  # time order: the samples are sorted by host time
        if len(idx) < 2:
            continue
        dt = np.diff(t_host_s[idx])
        close = dt <= 3.0 * float(np.median(dt))
        prev[idx[1:][close]] = idx[:-1][close]
    return prev


def _uniform_bspline(x: NDArray[np.float64], lo: float, hi: float, spacing: float) -> NDArray[np.float64]:
    """(M, K) cubic B-splines on uniform knots ``spacing`` apart covering [lo, hi]; rows sum to 1 (x clipped)."""
    n_int = max(int(math.ceil((hi - lo) / spacing)), 1)
    h = (hi - lo) / n_int if hi > lo else 1.0
    u = np.clip((x - lo) / h, 0.0, n_int - 1e-9)
    i = np.floor(u).astype(np.intp)
    f = u - i
    out = np.zeros((len(x), n_int + 3))
    rows = np.arange(len(x))
    out[rows, i] = (1.0 - f) ** 3 / 6.0
    out[rows, i + 1] = (3.0 * f**3 - 6.0 * f**2 + 4.0) / 6.0
    out[rows, i + 2] = (-3.0 * f**3 + 3.0 * f**2 + 3.0 * f + 1.0) / 6.0
    out[rows, i + 3] = f**3 / 6.0
    return out


def _pose_columns(p_site: NDArray[np.float64], u_body: NDArray[np.float64], *, knot_spacing_m: float) -> NDArray:
    """Smooth functions of one link's tag pose, (M, K), for rows with a finite pose.

    Position: tensor cubic B-splines in x and y (knots at least ``knot_spacing_m`` apart, wider where the link has
    too few samples; columns that almost no sample touches are dropped), and the height and its square
    (standardised). Orientation: the direction to the anchor in the
    tag's body frame and its products, every spherical harmonic up to degree 2 (the antenna pattern's smooth part).
    """
    lo, hi = p_site[:, :2].min(axis=0), p_site[:, :2].max(axis=0)
    # Never more columns than the link's samples support: a short session or a wide walk gets coarser knots.
    spacing, extent = knot_spacing_m, float(np.max(hi - lo))
    while (spacing < extent and (math.ceil((hi[0] - lo[0]) / spacing) + 3) * (math.ceil((hi[1] - lo[1]) / spacing) + 3)
           > len(p_site) / _SAMPLES_PER_COLUMN):
        spacing *= 1.1
    bx = _uniform_bspline(p_site[:, 0], float(lo[0]), float(hi[0]), spacing)
    by = _uniform_bspline(p_site[:, 1], float(lo[1]), float(hi[1]), spacing)
    bxy = (bx[:, :, None] * by[:, None, :]).reshape(len(p_site), -1)
    bxy = bxy[:, bxy.sum(axis=0) >= 3.0]
    cols = [bxy]
    z = p_site[:, 2]
    if np.std(z) > 0.01:
        zs = (z - z.mean()) / np.std(z)
        cols.append(np.column_stack([zs, zs * zs]))
    ux, uy, uz = u_body[:, 0], u_body[:, 1], u_body[:, 2]
    cols.append(np.column_stack([ux, uy, uz, ux * ux, uy * uy, ux * uy, ux * uz, uy * uz]))
    return np.column_stack(cols)


@dataclass(frozen=True, eq=False)
class _LinkDesign:
    """The nuisance range bias of one link: ``x @ c`` at its samples ``rows`` (global indices, time order).

    Column 0 is the link's constant bias; the others are centred over the link's samples, so the constant is the
    link's mean bias. ``prior``: 1 / (prior sd)^2 of each coefficient (0: free); ``pose``: the pose columns, whose
    prior sd is estimated from the data instead.
    """

    rows: NDArray[np.intp]
    x: NDArray[np.float64]
    prior: NDArray[np.float64]
    pose: NDArray[np.bool_]


def _link_designs(
    link: NDArray[np.intp], n_links: int, cov_x: NDArray[np.float64], pose: tuple[NDArray, NDArray] | None,
    *, knot_spacing_m: float,
) -> list[_LinkDesign]:
    """Each link's bias model: constant, the regressors ``cov_x`` (N, C) and, with a pose, its pose columns."""
    out = []
    for li in range(n_links):
        rows = np.flatnonzero(link == li)
        cols = [np.ones((len(rows), 1))]
        prior = [np.zeros(1)]
        if cov_x.shape[1]:
            c = cov_x[rows]
            cols.append(c - c.mean(axis=0) if len(rows) else c)
            prior.append(np.full(c.shape[1], 1e-6))  # all but free: only keeps collinear levels solvable
        if pose is not None and len(rows):
            p, u = pose[0][rows], pose[1][rows]
            fin = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(u), axis=1)
            if fin.sum() >= _MIN_POSE_SAMPLES:
                k = _pose_columns(p[fin], u[fin], knot_spacing_m=knot_spacing_m)
                full = np.zeros((len(rows), k.shape[1]))
                full[fin] = k - k.mean(axis=0)
                cols.append(full)
                prior.append(np.full(k.shape[1], np.nan))
        prior_all = np.concatenate(prior)
        out.append(_LinkDesign(rows, np.column_stack(cols), np.nan_to_num(prior_all), np.isnan(prior_all)))
    return out


def _blocked_first_path(
    level_dbm: NDArray[np.float64], distance_m: NDArray[np.float64], link: NDArray[np.intp], n_links: int,
    pose: tuple[NDArray, NDArray], *, knot_spacing_m: float,
) -> NDArray[np.bool_]:
    """(N,) True where a sample's first-path level lies far below what its link receives at that pose.

    Per link the level is modelled like the range bias (constant, log distance, the pose columns) and refitted on
    the samples kept. A blocked first path (the carrier's body, an obstacle) only ever lowers the level, so the
    noise scale comes from the samples above the model (half-normal: mean x sqrt(pi / 2)), and a sample more than
    ``_BLOCKED_K_SIGMA`` of it below is called blocked. Its range carries a late-detection excess that depends on
    where the blocker stands, not on the tag's pose, so no bias model can take it: it is left out of the clock's
    rows. (The carrier's body blocks the anchors behind the walker, which are those the tag moves away from: such
    an excess follows the direction of motion, as a clock offset does.)"""
    blocked = np.zeros(len(level_dbm), dtype=bool)
    for li in range(n_links):
        rows = np.flatnonzero(link == li)
        p, u = pose[0][rows], pose[1][rows]
        fin = (np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(u), axis=1) & np.isfinite(level_dbm[rows])
               & np.isfinite(distance_m[rows]) & (distance_m[rows] > 0))
        if fin.sum() < _MIN_POSE_SAMPLES:
            continue
        idx = rows[fin]
        a = np.column_stack([np.ones(len(idx)), np.log10(distance_m[idx]),
                             _pose_columns(p[fin], u[fin], knot_spacing_m=knot_spacing_m)])
        y = level_dbm[idx]
        ridge = np.full(a.shape[1], 1.0 / _LEVEL_PRIOR_DB**2)
        ridge[:2] = 0.0
        keep = np.ones(len(idx), dtype=bool)
        gram, rhs = a.T @ a + np.diag(ridge), a.T @ y
        # The cut starts tight and widens to _BLOCKED_K_SIGMA: a first fit over many blocked samples sits low, and
        # would hide them under its own inflated scale.
        for k_sigma in np.minimum(_BLOCKED_K_SIGMA, [1.0, 1.5, 2.0, 2.5, 3.0, 3.0]):
            drop = a[~keep]  # few rows: cheaper to take them out than to rebuild the Gram matrix
            try:
                c = np.linalg.solve(gram - drop.T @ drop, rhs - drop.T @ y[~keep])
            except np.linalg.LinAlgError:
                break
            r = y - a @ c
            above = r[keep & (r > 0)]
            if len(above) < 10:
                break
            scale = max(float(np.mean(above)) * math.sqrt(math.pi / 2.0), 0.1)
            keep = r > -k_sigma * scale
        blocked[idx] = ~keep
    return blocked


def _clock_rows(
    clock: ClockModel, t_host_s: NDArray, link: NDArray, range_m: NDArray, distance_fn: DistanceFn,
    *, t0: float, estimate_drift: bool,
) -> tuple[NDArray, NDArray, NDArray]:
    """Residuals range - distance (N,), their Jacobian in (offset, [drift]) (N, 1 or 2), and the mask of samples
    with a distance."""
    res, t_m = _residuals(clock, t_host_s, link, range_m, distance_fn)
    ok = np.isfinite(res)
    h = 1.0 / 240.0  # half a 120 Hz frame: the derivative of a linear interpolant needs no finer step
    ddt = np.zeros(len(res))
    dd = distance_fn(t_m[ok] + h, link[ok]) - distance_fn(t_m[ok] - h, link[ok])
    ddt[ok] = np.nan_to_num(dd / (2 * h))  # d distance / d t_mocap; 0 where one side is off the data
    # t_mocap = t0 + (t_host - offset - t0) / k, k = 1 + 1e-6 ppm: d t_m/d offset = -1/k, d t_m/d ppm = -1e-6 (t_m - t0)/k
    k = 1.0 + clock.drift_ppm * 1e-6
    cols = [ddt / k]
    if estimate_drift:
        cols.append(ddt * (t_m - t0) * 1e-6 / k)
    jac = np.column_stack(cols)
    return np.where(ok, res, 0.0), np.where(ok[:, None], jac, 0.0), ok


def _standardise(covariates: NDArray | None, n: int) -> NDArray[np.float64]:
    """(N, C) nuisance regressors centred and scaled; a column mostly missing is dropped, a missing value is 0."""
    if covariates is None:
        return np.zeros((n, 0))
    x = np.asarray(covariates, dtype=np.float64).reshape(n, -1)
    keep = []
    for c in range(x.shape[1]):
        col = x[:, c]
        fin = np.isfinite(col)
        if fin.mean() < 0.9 or np.std(col[fin]) == 0:
            continue
        keep.append(np.where(fin, (col - col[fin].mean()) / col[fin].std(), 0.0))
    return np.column_stack(keep) if keep else np.zeros((n, 0))


def _link_rho(res: NDArray, gate: NDArray, prev: NDArray, link: NDArray, n_links: int) -> NDArray:
    """Lag-1 autocorrelation of the gated residuals per link, in [0, 0.98]."""
    pair = gate & (prev >= 0)
    pair[pair] &= gate[prev[pair]]
    rho = np.zeros(n_links)
    for li in range(n_links):
        k = np.flatnonzero(pair & (link == li))
        if len(k) < _MIN_LINK_SAMPLES:
            continue
        a, b = res[k], res[prev[k]]
        den = float(np.sum(b * b))
        rho[li] = float(np.clip(np.sum(a * b) / den, 0.0, 0.98)) if den > 0 else 0.0
    return rho


def _whiten(
    res: NDArray, jac: NDArray, gate: NDArray, prev: NDArray, link: NDArray, rho: NDArray,
) -> tuple[NDArray, NDArray]:
    """Prais-Winsten rows: r_k - rho r_{k-1} (and the same for the Jacobian) where the previous sample on the link
    passed the gate too, sqrt(1 - rho^2) r_k where a chain starts; zero rows where the gate failed."""
    r_l = rho[link]
    has_prev = gate & (prev >= 0)
    has_prev[has_prev] &= gate[prev[has_prev]]
    p = np.where(has_prev, prev, 0)
    start = np.sqrt(1.0 - r_l * r_l)
    rw = np.where(has_prev, res - r_l * res[p], start * res)
    jw = np.where(has_prev[:, None], jac - r_l[:, None] * jac[p], start[:, None] * jac)
    return np.where(gate, rw, 0.0), np.where(gate[:, None], jw, 0.0)


def _whiten_block(
    x: NDArray, rows: NDArray[np.intp], has_prev: NDArray, prev: NDArray, pos: NDArray[np.intp], rho: float,
    gate: NDArray,
) -> NDArray:
    """The Prais-Winsten rows of :func:`_whiten` for one link's nuisance columns ``x`` (its samples ``rows``)."""
    hp = has_prev[rows]
    p = pos[np.where(hp, prev[rows], rows)]  # the previous sample's place within the link, where there is one
    xw = np.where(hp[:, None], x - rho * x[p], math.sqrt(1.0 - rho * rho) * x)
    return np.where(gate[rows][:, None], xw, 0.0)


@dataclass(frozen=True)
class AlignConfig:
    """How automatic alignment searches and what it accepts.

    estimate_drift: fit the drift too (else offset only). offset_bounds_s: limits on the host-minus-mocap offset to
    search, when known (default: any overlap). tolerance_m: a sample agrees when within this of the mocap distance
    plus its link's bias model; min_inlier_fraction: the share that must agree. min_overlap_s, min_overlap_samples:
    how long and on how many grid cells the streams must overlap at a candidate offset. grid_s: the coarse search's
    grid. knot_spacing_m: the closest knots of the bias model's position splines. bias_prior_m: the starting prior sd
    of the bias model's pose coefficients (then estimated from the data).
    """

    estimate_drift: bool = True
    offset_bounds_s: tuple[float, float] | None = None
    tolerance_m: float = 0.3
    min_inlier_fraction: float = 0.5
    min_overlap_s: float = 10.0
    min_overlap_samples: int = 40
    grid_s: float = 0.1
    knot_spacing_m: float = 0.5
    bias_prior_m: float = 0.1

    def __post_init__(self) -> None:
        if not (self.knot_spacing_m > 0 and self.bias_prior_m > 0):
            raise ValueError("knot_spacing_m and bias_prior_m must be positive")


@dataclass(frozen=True, eq=False)
class LinkRanges:
    """The N UWB samples to align, one per range.

    t_host_s: host time (s); link: index into the ``link_names`` given to :func:`align_clocks`; range_m: raw range.
    covariates: (N, C) per-sample nuisance regressors of the range bias, fitted per link (the DW1000's bias follows
    the received power: RSS and FPPL, and their squares); NaN where not measured. first_path_dbm: (N,) the
    first-path level (FPPL), NaN where not measured. exclude: (N,) samples to leave out, e.g. those known to be NLoS
    (their excess delay is no clock signal).
    """

    t_host_s: NDArray[np.float64]
    link: NDArray[np.intp]
    range_m: NDArray[np.float64]
    covariates: NDArray[np.float64] | None = None
    first_path_dbm: NDArray[np.float64] | None = None
    exclude: NDArray[np.bool_] | None = None


@dataclass(frozen=True, eq=False)
class _Samples:
    """The samples alignment uses: finite, not excluded, in time order (so that the serial correlation of residuals
    is measured along each link's own sequence); covariates standardised."""

    t_host_s: NDArray[np.float64]
    link: NDArray[np.intp]
    range_m: NDArray[np.float64]
    cov_x: NDArray[np.float64]
    first_path_dbm: NDArray[np.float64] | None

    @classmethod
    def of(cls, ranges: LinkRanges) -> "_Samples":
        t_host_s = np.asarray(ranges.t_host_s, dtype=np.float64)
        link = np.asarray(ranges.link, dtype=np.intp)
        range_m = np.asarray(ranges.range_m, dtype=np.float64)
        ok = np.isfinite(t_host_s) & np.isfinite(range_m)
        if ranges.exclude is not None:
            ok &= ~np.asarray(ranges.exclude, dtype=bool)
        order = np.argsort(t_host_s[ok], kind="stable")
        n = len(order)
        cov = None if ranges.covariates is None else np.asarray(ranges.covariates)[ok][order]
        fp = None if ranges.first_path_dbm is None else np.asarray(ranges.first_path_dbm, dtype=np.float64)[ok][order]
        return cls(t_host_s[ok][order], link[ok][order], range_m[ok][order], _standardise(cov, n), fp)


@dataclass(eq=False)
class _BiasModel:
    """Each link's nuisance range bias as it is being estimated: designs, coefficients and the prior variance of
    the pose coefficients, re-estimated as the iterations go (MacKay's evidence update): a link whose bias does not
    follow the pose ends with a tiny prior, and its pose columns cost no precision."""

    designs: list[_LinkDesign]
    coef: list[NDArray[np.float64]]
    tau2: NDArray[np.float64]
    pos: NDArray[np.intp]  # each sample's place within its link

    def at(self, n: int) -> NDArray[np.float64]:
        model = np.zeros(n)
        for d, c in zip(self.designs, self.coef):
            model[d.rows] = d.x @ c
        return model


@dataclass(frozen=True, eq=False)
class _Step:
    """One reweighted Gauss-Newton step on (offset, [drift]) with every link's nuisance eliminated."""

    step: NDArray[np.float64]
    schur: NDArray[np.float64]
    solved: list[tuple[NDArray, NDArray, NDArray, NDArray] | None]
    scale2: float
    n_params: float
    rw: NDArray[np.float64]  # whitened residuals
    w: NDArray[np.float64]  # their Tukey weights


def _initial_offset(
    s: _Samples, n_links: int, distance_fn: DistanceFn, mocap_span_s: tuple[float, float], config: AlignConfig,
) -> tuple[float, float, float]:
    """(coarse offset, its score, fine offset): the cross-correlation peak, refined by the agreement score."""
    coarse, cscore = _coarse_offset(s, n_links, distance_fn, mocap_span_s, config)
    # Two passes (20 ms, then 2 ms steps) find the same optimum as one 2 ms pass at a tenth of the evaluations.
    mid = _fine_offset(coarse, s, n_links, distance_fn, half_width_s=3 * config.grid_s, step_s=_FINE_STEPS_S[0],
                       tolerance_m=config.tolerance_m)
    fine = _fine_offset(mid, s, n_links, distance_fn, half_width_s=_FINE_HALF_WIDTH_S, step_s=_FINE_STEPS_S[1],
                        tolerance_m=config.tolerance_m)
    log.debug("coarse offset %.4f s (score %.3f), fine %.4f s", coarse, cscore, fine)
    return coarse, cscore, fine


def _bias_model(
    s: _Samples, n_links: int, clock: ClockModel, distance_fn: DistanceFn, pose: tuple[NDArray, NDArray] | None,
    config: AlignConfig,
) -> _BiasModel:
    designs = _link_designs(s.link, n_links, s.cov_x, pose, knot_spacing_m=config.knot_spacing_m)
    pos = np.zeros(len(s.t_host_s), dtype=np.intp)
    for d in designs:
        pos[d.rows] = np.arange(len(d.rows))
    res0, _ = _residuals(clock, s.t_host_s, s.link, s.range_m, distance_fn)
    coef = [np.zeros(d.x.shape[1]) for d in designs]
    for c, b in zip(coef, _link_median(res0, s.link, n_links)):
        c[0] = b
    return _BiasModel(designs, coef, np.full(n_links, config.bias_prior_m**2), pos)


def _eliminate_links(
    bias: _BiasModel, jw: NDArray, rw: NDArray, w: NDArray, gate: NDArray, prev: NDArray, rho: NDArray, scale2: float,
) -> tuple[NDArray, NDArray, list[tuple[NDArray, NDArray, NDArray, NDArray] | None], float]:
    """Normal equations of (clock, every link's nuisance): the links' blocks are independent of each other, so they
    are eliminated link by link (Schur complement) instead of solving one large system. Priors enter times the
    residual variance ``scale2``, as a Gaussian prior does. Returns the clock's Schur complement and gradient, each
    link's solution (None for a link without a row: it keeps its bias) and the effective number of parameters."""
    n_p = jw.shape[1]
    use = w > 0
    has_prev = gate & (prev >= 0)
    has_prev[has_prev] &= gate[prev[has_prev]]
    schur = (jw * w[:, None]).T @ jw
    grad = (jw * w[:, None]).T @ rw
    solved: list[tuple[NDArray, NDArray, NDArray, NDArray] | None] = []
    n_params = float(n_p)
    for li, d in enumerate(bias.designs):
        if not np.any(use[d.rows]):
            solved.append(None)
            continue
        xw = _whiten_block(d.x, d.rows, has_prev, prev, bias.pos, float(rho[li]), gate)
        wl = w[d.rows]
        xtw = (xw * wl[:, None]).T
        prior = np.where(d.pose, 1.0 / bias.tau2[li], d.prior)
        hess_l = xtw @ xw + scale2 * np.diag(prior)
        cross = -(jw[d.rows] * wl[:, None]).T @ xw  # clock rows x nuisance columns (d res / d c = -x)
        grad_l = -xtw @ rw[d.rows] + scale2 * prior * bias.coef[li]
        inv_l = np.linalg.inv(hess_l)
        sol = inv_l @ np.column_stack([cross.T, grad_l])
        schur -= cross @ sol[:, :n_p]
        grad -= cross @ sol[:, n_p]
        solved.append((sol[:, :n_p], sol[:, n_p], inv_l, prior))
        # Effective number of parameters: a coefficient the prior holds counts for less than one.
        n_params += d.x.shape[1] - scale2 * float(np.sum(prior * np.diag(inv_l)))
    return schur, grad, solved, n_params


def _gauss_newton_step(
    clock: ClockModel, s: _Samples, distance_fn: DistanceFn, bias: _BiasModel, screened: NDArray, prev: NDArray,
    config: AlignConfig,
) -> tuple[_Step, NDArray]:
    """The next step from ``clock``, and the per-link lag-1 correlation of the residuals it whitened with."""
    n_links = len(bias.designs)
    res, jac, ok = _clock_rows(clock, s.t_host_s, s.link, s.range_m, distance_fn, t0=clock.t0_s,
                               estimate_drift=config.estimate_drift)
    if ok.sum() < _MIN_SAMPLES:
        raise AlignmentError("too few UWB samples fall inside the mocap span at the estimated clock offset")
    res = np.where(ok, res - bias.at(len(res)), 0.0)
    # Level gate: NLoS stretches and gross outliers sit far from the mocap distance; they get no row at all.
    gate = ok & ~screened
    gate &= _tukey(res, gate) > 0
    rho = _link_rho(res, gate, prev, s.link, n_links)
    rw, jw = _whiten(res, jac, gate, prev, s.link, rho)
    w = _tukey(rw, gate)
    if (w > 0).sum() < _MIN_SAMPLES:
        raise AlignmentError("the ranges do not agree with the mocap distances at any clock offset tried")
    scale2 = max(1.4826 * float(np.median(np.abs(rw[gate]))), _MIN_SCALE_M) ** 2
    try:
        schur, grad, solved, n_params = _eliminate_links(bias, jw, rw, w, gate, prev, rho, scale2)
        step = -np.linalg.solve(schur, grad)
    except np.linalg.LinAlgError:
        raise AlignmentError("clock offset is not observable from these data (singular normal equations)") from None
    return _Step(step, schur, solved, scale2, n_params, rw, w), rho


def _update_bias(bias: _BiasModel, st: _Step) -> None:
    """The links' coefficients after the clock's step, and each link's pose prior from the evidence."""
    for li, sol in enumerate(st.solved):
        if sol is None:
            continue
        bias.coef[li] = bias.coef[li] - sol[1] - sol[0] @ st.step
        pose_l = bias.designs[li].pose
        if np.any(pose_l):
            # gamma: how many pose coefficients the data determine; tau^2 = |c|^2 / gamma.
            gamma = float(np.sum(1.0 - st.scale2 * sol[3][pose_l] * np.diag(sol[2])[pose_l]))
            bias.tau2[li] = float(np.clip(np.sum(bias.coef[li][pose_l] ** 2) / max(gamma, 1e-3),
                                          _TAU_MIN_M**2, _TAU_MAX_M**2))


def _iterate(
    clock: ClockModel, s: _Samples, distance_fn: DistanceFn, bias: _BiasModel, screened: NDArray, config: AlignConfig,
) -> tuple[ClockModel, _Step]:
    """Robust Gauss-Newton on the clock (and the links' bias models) until the step is lost in the noise."""
    prev = _predecessors(s.t_host_s, s.link, len(bias.designs))
    for it in range(_MAX_ITER):
        st, rho = _gauss_newton_step(clock, s, distance_fn, bias, screened, prev, config)
        _update_bias(bias, st)
        drift_step = float(st.step[1]) if config.estimate_drift else 0.0
        clock = ClockModel(clock.offset_s + float(st.step[0]), clock.drift_ppm + drift_step, clock.t0_s)
        log.debug("it %d: offset %.6f s, drift %.3f ppm, rho %s, pose prior sd %s m, %d rows", it, clock.offset_s,
                  clock.drift_ppm, np.round(rho, 2), np.round(np.sqrt(bias.tau2), 4), int((st.w > 0).sum()))
        # Converged when the step is a small fraction of the estimate's own uncertainty: the redescending weights
        # make the last digits wander by a few hundredths of a sigma, however long one iterates.
        sigma = np.sqrt(np.maximum(np.diag(np.linalg.inv(st.schur)) * st.scale2, 0.0))
        if np.all(np.abs(st.step) <= _CONVERGED_SIGMA * sigma) or abs(st.step[0]) < _NEGLIGIBLE_STEP_S:
            break
    return clock, st


def _result(
    clock: ClockModel, st: _Step, s: _Samples, distance_fn: DistanceFn, bias: _BiasModel, link_names: list[str],
    coarse: tuple[float, float], config: AlignConfig,
) -> AlignmentResult:
    """Agreement and covariance at the converged estimate; AlignmentError when too few samples agree."""
    res, _ = _residuals(clock, s.t_host_s, s.link, s.range_m, distance_fn)
    for d, c in zip(bias.designs, bias.coef):
        res[d.rows] -= d.x @ c
    fin = np.isfinite(res)
    n_used = int(fin.sum())
    inl = fin & (np.abs(np.where(fin, res, 0.0)) <= config.tolerance_m)
    n_inl = int(inl.sum())
    frac = n_inl / n_used if n_used else 0.0
    if frac < config.min_inlier_fraction:
        raise AlignmentError(
            f"the ranges do not agree with the mocap distances: at the best clock offset ({clock.offset_s:.3f} s) "
            f"only {100 * frac:.0f} % of {n_used} samples lie within {config.tolerance_m:g} m "
            f"(need {100 * config.min_inlier_fraction:.0f} %)"
        )
    # The whitened rows are (nearly) independent, so the weighted normal equations give the covariance directly;
    # the Schur complement is the clock's block of their inverse.
    rw, w = st.rw[st.w > 0], st.w[st.w > 0]
    sigma2 = float(np.sum(w * rw * rw) / max(np.sum(w) - st.n_params, 1.0))
    n_p = len(st.step)
    try:
        cov = np.linalg.inv(st.schur) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((n_p, n_p), np.nan)
    drift = config.estimate_drift
    so = math.sqrt(max(cov[0, 0], 0.0))
    sd = math.sqrt(max(cov[1, 1], 0.0)) if drift else 0.0
    corr = float(cov[0, 1] / (so * sd)) if drift and so > 0 and sd > 0 else 0.0
    clock = ClockModel(clock.offset_s, clock.drift_ppm, clock.t0_s, so, sd if drift else None, corr)
    rms = float(math.sqrt(np.mean(res[inl] ** 2))) if n_inl else math.nan
    log.info(
        "clock: offset %.4f +- %.4f s at mocap t0 %.3f s, drift %.2f +- %.2f ppm; %d/%d samples agree (RMS %.3f m)",
        clock.offset_s, so, clock.t0_s, clock.drift_ppm, sd, n_inl, n_used, rms,
    )
    link_bias = {name: float(c[0]) for name, c in zip(link_names, bias.coef)}
    return AlignmentResult(clock, n_used, n_inl, frac, rms, link_bias, coarse[0], coarse[1])


def align_clocks(
    ranges: LinkRanges,
    distance_fn: DistanceFn,
    *,
    link_names: list[str],
    mocap_span_s: tuple[float, float],
    tag_pose_fn: TagPoseFn | None = None,
    config: AlignConfig = AlignConfig(),
) -> AlignmentResult:
    """Estimate the clock model from raw ranges and mocap distances.

    ranges: the UWB samples (see :class:`LinkRanges`). distance_fn: the true distance of a link at mocap times
    (see :data:`DistanceFn`). mocap_span_s: first and last mocap time at which ``distance_fn`` can answer.
    tag_pose_fn: the tag's pose at mocap times (see :data:`TagPoseFn`); with it, each link's bias is also modelled
    as a smooth function of the tag's position (cubic B-splines) and of the anchor's direction in the tag's frame,
    and, given ``ranges.first_path_dbm``, ranges whose first path was blocked (level far below its link's model at
    that pose) are left out of the estimate.
    Raises AlignmentError when the streams do not overlap, the distance does not vary, or they do not agree
    (inlier fraction under ``config.min_inlier_fraction``).
    """
    s = _Samples.of(ranges)
    n_links = len(link_names)
    if len(s.t_host_s) < _MIN_SAMPLES:
        raise AlignmentError(f"only {len(s.t_host_s)} UWB sample(s) with a host time: too few to align clocks")
    if not mocap_span_s[1] > mocap_span_s[0]:
        raise AlignmentError("the mocap stream has no time span to align to")
    coarse, cscore, fine = _initial_offset(s, n_links, distance_fn, mocap_span_s, config)

    # Reference instant: the middle of the overlap on the mocap clock, where offset and drift are uncorrelated.
    t_m = ClockModel(fine).mocap_from_host(s.t_host_s)
    inside = (t_m >= mocap_span_s[0]) & (t_m <= mocap_span_s[1])
    if inside.sum() < _MIN_SAMPLES:
        raise AlignmentError("the UWB and mocap streams do not overlap at the best clock offset")
    t0 = float(0.5 * (t_m[inside].min() + t_m[inside].max()))
    clock = ClockModel(fine, 0.0, t0)  # without drift the offset is the same at every t0

    pose = None
    if tag_pose_fn is not None:
        # The pose at the fine offset: a millisecond later it differs by a millimetre, nothing to a smooth bias.
        p_tag, u_tag = tag_pose_fn(t_m, s.link)
        pose = (np.asarray(p_tag, dtype=np.float64).reshape(-1, 3), np.asarray(u_tag, dtype=np.float64).reshape(-1, 3))
    bias = _bias_model(s, n_links, clock, distance_fn, pose, config)
    screened = np.zeros(len(s.t_host_s), dtype=bool)
    if pose is not None and s.first_path_dbm is not None:
        screened = _blocked_first_path(s.first_path_dbm, distance_fn(t_m, s.link), s.link, n_links, pose,
                                       knot_spacing_m=config.knot_spacing_m)
        log.debug("first-path screen: %d of %d samples blocked", int(screened.sum()), len(screened))
    clock, st = _iterate(clock, s, distance_fn, bias, screened, config)
    return _result(clock, st, s, distance_fn, bias, link_names, (coarse, cscore), config)
