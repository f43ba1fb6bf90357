"""The GTSAM smoother with class-aware ranges (:mod:`fusion.nlos`): batch by EM, fixed-lag by the forward filter.

Batch (:func:`smooth_nlos`): the posterior p(LoS) per range starts from the cascade and the link's time context
alone; then, alternately, the smoother solves the walk on the M-step ranges (:func:`fusion.nlos.weighted_ranges`)
and the posterior is recomputed by forward-backward from the cascade and the smoother's own range residuals, until
no posterior moves more than ``em.tol`` or ``em.max_iterations`` solves were made. Each solve starts from the previous
one's positions, so after the first it takes a couple of iterations.

Why built-in range factors with EM weights rather than a max-mixture factor in the graph: a python CustomFactor
is called back through the interpreter for every factor at every linearisation (78 s against 0.3 s for a 5-minute
walk, :mod:`fusion.smoother`). :func:`fusion.mixture_factor.max_mixture_factor` is the max-mixture factor itself,
tested against finite differences and against RangeFactor3; the EM M-step gives the same minimiser where the
posterior is decided (gamma 0 or 1) and a smoother one where it is not.

Fixed-lag (:class:`NlosFixedLag`): per epoch, each range's evidence at the position the smoother predicts (its
uncertainty widening both hypotheses) updates the link's forward filter, and the M-step range enters the graph.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.multilateration import Fix
from fusion.nlos import (
    Hypotheses,
    LinkFilter,
    NlosConfig,
    link_posterior,
    log_ratio_one,
    on_sigma_grid,
    weighted_range,
    weighted_ranges,
)
from fusion.smoother import (
    EpochEstimate,
    FixedLagSmoother,
    SmootherConfig,
    SmootherResult,
    smooth_batch,
    walk_start,
)
from fusion.types import Anchors, RangeMeasurements, TrackEstimate, group_epochs

EM_STEP_TOL = 1e-3  # relative error decrease at which an intermediate solve stops


@dataclass(frozen=True, eq=False)
class NlosResult:
    """result: the last solve. p_los_posterior: (N,) per input range (NaN before the fix's window). iterations: EM
    solves made; converged: the posterior settled before the cap; changes: after each solve, the share of ranges
    whose posterior moved by more than ``em.tol``. solve_s: the whole EM (RLS start, E-steps, solves), s; smoother_s:
    graph building and solving summed over the solves, s (what the plain smoother's bench figure counts)."""

    result: SmootherResult
    p_los_posterior: NDArray[np.float64]
    iterations: int
    converged: bool
    changes: tuple[float, ...]
    solve_s: float
    smoother_s: float = 0.0


def geometric_ranges(
    p_site: NDArray[np.float64], of_meas: NDArray[np.int64], anchor_idx: NDArray[np.int64], anchors: Anchors,
) -> NDArray[np.float64]:
    """(N,) distance from each range's epoch position to its anchor, m."""
    return np.linalg.norm(p_site[of_meas] - anchors.p_site[anchor_idx], axis=1)


def _prepare(meas: RangeMeasurements, anchors: Anchors, config: SmootherConfig, nlos: NlosConfig, fix: Fix | None
             ) -> tuple[Fix, NDArray[np.bool_], RangeMeasurements, Hypotheses]:
    """(the start fix, which ranges are at or after it, those ranges, their class hypotheses)."""
    fix, used = walk_start(meas, anchors, config, fix)
    return fix, meas.t_s >= fix.t_start_s, used, Hypotheses.of(used, nlos)


def smooth_nlos(
    meas: RangeMeasurements, anchors: Anchors, *, config: SmootherConfig = SmootherConfig(),
    nlos: NlosConfig = NlosConfig(), fix: Fix | None = None,
) -> NlosResult:
    """The walk smoothed with its ranges' class posterior, by EM (see the module)."""
    fix, keep, used, hyp = _prepare(meas, anchors, config, nlos, fix)
    gamma = link_posterior(used, hyp, None, nlos)
    # The solves before the last need not converge tightly: the next E-step moves the ranges anyway (a
    # generalised EM step); the last one is held to the caller's tolerance.
    quiet = dataclasses.replace(config, covariance=False, batch_solver="gauss-newton",
                                relative_error_tol=max(config.relative_error_tol, EM_STEP_TOL))
    final = dataclasses.replace(config, batch_solver="gauss-newton")
    geo: NDArray[np.float64] | None = None
    p_init = None
    changes: list[float] = []
    smoother_s = 0.0
    t0 = time.perf_counter()
    for _ in range(nlos.em.max_iterations):
        r, s = weighted_ranges(hyp, gamma, geo, nlos.m_step)
        res = smooth_batch(used.with_ranges(r, on_sigma_grid(s, nlos.sigma_grid)), anchors, config=quiet,
                           initial_p_site=p_init, fix=fix)
        smoother_s += res.build_s + res.solve_s
        p_init = res.estimate.p_site
        geo = geometric_ranges(p_init, res.epochs.of_meas, used.anchor_idx, anchors)
        new = link_posterior(used, hyp, geo, nlos)
        changes.append(float(np.mean(np.abs(new - gamma) > nlos.em.tol)))
        gamma = new
        if changes[-1] <= nlos.em.settled_share:
            break
    converged = changes[-1] <= nlos.em.settled_share
    if config.covariance or not converged:
        # The track at the last posterior, to the caller's tolerance and with its marginals (from the answer: a
        # couple of iterations). Settled and without marginals, the last solve stands: its posterior moved by less.
        r, s = weighted_ranges(hyp, gamma, geo, nlos.m_step)
        res = smooth_batch(used.with_ranges(r, on_sigma_grid(s, nlos.sigma_grid)), anchors, config=final,
                           initial_p_site=p_init, fix=fix)
        smoother_s += res.build_s + res.solve_s
    post = np.full(len(meas), np.nan)
    post[keep] = gamma
    return NlosResult(res, post, len(changes), converged, tuple(changes), time.perf_counter() - t0, smoother_s)


class NlosFixedLag:
    """:class:`fusion.smoother.FixedLagSmoother` on class-aware ranges, the link states filtered forward. One
    tag. :meth:`update` takes an epoch's ranges with their hypotheses and returns the estimate and each range's
    filtered p(LoS)."""

    def __init__(self, anchors: Anchors, *, config: SmootherConfig, nlos: NlosConfig, fix: Fix) -> None:
        self.anchors = anchors
        self._fls = FixedLagSmoother(anchors, config=config, fix=fix)
        self._links = LinkFilter(len(anchors), nlos.dwell_s)
        self._nlos = nlos
        self._xyz = anchors.p_site.tolist()

    def update(
        self, t_s: float, anchor_idx: NDArray[np.int64], hyp: Hypotheses, rows: slice,
    ) -> tuple[EpochEstimate, list[float]]:
        """The epoch at t_s: ranges ``rows`` of ``hyp`` to anchors ``anchor_idx``."""
        p, spread = self._fls.predicted(t_s)
        px, py, pz = p.tolist()
        r_out, s_out, gam = [], [], []
        cols = zip(anchor_idx.tolist(), hyp.p_los[rows].tolist(), hyp.range_los_m[rows].tolist(),
                   hyp.sigma_los_m[rows].tolist(), hyp.range_nlos_m[rows].tolist(), hyp.sigma_nlos_m[rows].tolist())
        for j, pc, rl, sl, rn, sn in cols:
            ax, ay, az = self._xyz[j]
            h = math.sqrt((px - ax) ** 2 + (py - ay) ** 2 + (pz - az) ** 2)
            cfg = self._nlos
            lr = log_ratio_one(pc, rl, sl, rn, sn, h, spread, (cfg.cascade_weight, cfg.residual_weight))
            g = self._links.step(j, t_s, lr)
            r, s = weighted_range(g, rl, sl, rn, sn, h, cfg.m_step)
            r_out.append(r)
            s_out.append(s)
            gam.append(g)
        est = self._fls.update(t_s, anchor_idx, np.array(r_out), np.array(s_out))
        return est, gam


@dataclass(frozen=True, eq=False)
class NlosFixedLagResult:
    """estimate: the newest position after each epoch; update_s: (E,) seconds per update (the link filter
    included); p_los_posterior: (N,) filtered p(LoS) per input range (NaN before the fix's window); update_cpu_s:
    (E,) CPU seconds of this thread per update."""

    estimate: TrackEstimate
    update_s: NDArray[np.float64]
    p_los_posterior: NDArray[np.float64]
    fix: Fix
    update_cpu_s: NDArray[np.float64] | None = None


def smooth_nlos_fixed_lag(
    meas: RangeMeasurements, anchors: Anchors, *, config: SmootherConfig = SmootherConfig(),
    nlos: NlosConfig = NlosConfig(), fix: Fix | None = None,
) -> NlosFixedLagResult:
    """Replay a recorded walk through :class:`NlosFixedLag`, epoch by epoch, as live."""
    fix, keep, used, hyp = _prepare(meas, anchors, config, nlos, fix)
    epochs = group_epochs(used.t_s, used.anchor_idx, epoch_s=config.epoch_s)
    smoother = NlosFixedLag(anchors, config=config, nlos=nlos, fix=fix)
    n = len(epochs)
    p = np.empty((n, 3))
    cov = np.empty((n, 3, 3)) if config.covariance else None
    dt = np.empty(n)
    cpu = np.empty(n)
    gamma = np.empty(len(used))
    starts, t_e = epochs.start.tolist(), epochs.t_s.tolist()
    for k in range(n):
        lo, hi = starts[k], starts[k + 1]
        t0, c0 = time.perf_counter(), time.thread_time()
        est, g = smoother.update(t_e[k], used.anchor_idx[lo:hi], hyp, slice(lo, hi))
        dt[k] = time.perf_counter() - t0
        cpu[k] = time.thread_time() - c0
        p[k] = est.p_site
        gamma[lo:hi] = g
        if cov is not None and est.cov_site is not None:
            cov[k] = est.cov_site
    post = np.full(len(meas), np.nan)
    post[keep] = gamma
    return NlosFixedLagResult(TrackEstimate(epochs.t_s.copy(), p, cov), dt, post, fix, cpu)
