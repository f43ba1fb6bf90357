"""GTSAM factor-graph smoother: batch (Levenberg-Marquardt, or Gauss-Newton with Levenberg-Marquardt as fallback) for
recorded walks, fixed-lag (ISAM2) for live use.

Graph (the same factors in both):
- a tag position X(k) (Point3) per epoch; in 2-D mode a prior holds its z at the known height (zero information
  on x, y), so the graph and its factors stay those of the 3-D problem;
- a motion prior between consecutive epochs: a random walk (BetweenFactorPoint3, sigma = walking speed x dt per
  axis) or constant velocity (WnoaMotionFactorPoint3 on X(k), V(k): white-noise acceleration of PSD q);
- a range factor (gtsam.RangeFactor3) from X(k) to each anchor that answered in the epoch. The anchors are
  variables A(j) pinned by a tight prior at their surveyed positions;
- per range a Gaussian noise of the measurement's sigma (the cascade's class sigma or mixture sigma, see
  :mod:`calib.records.correction`), optionally wrapped in a Huber or Cauchy robust kernel;
- a weak prior on the first position from the range-only multilateration, so no truth enters.

Why built-in factors and not a python CustomFactor: a python error function is called back through the interpreter
(and the GIL) for every factor at every linearisation. A 5-minute walk (3 anchors, 10 Hz) took 78 s with CustomFactor
range factors and 0.3 s with RangeFactor3 on this machine. Pinning the anchors as variables keeps every factor in C++.

Cost (bench/bench_smoother.py): the batch is about 5 iterations from the RLS start on the bench walk (the Huber
weights settle linearly: a smoothed start did not shorten it), each dominated by gtsam's per-clique elimination
overhead. So the graph is built with as few python calls per factor as possible, eliminated in a nested-dissection
order made here. ``batch_solver="gauss-newton"`` skips Levenberg-Marquardt's damped copy of each linear system
(see :func:`_optimize`). The fixed-lag update is an ISAM2 step plus the newest marginal; it relinearises only the
positions (see :class:`FixedLagSmoother`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal, SupportsFloat, SupportsIndex, SupportsInt

import gtsam
import numpy as np
from gtsam.symbol_shorthand import A, V, X
from numpy.typing import NDArray

from calib.errors import InputError
from fusion.multilateration import Fix, initial_fix
from fusion.rls import Rls, RlsConfig
from fusion.types import (
    MIN_EPOCH_STEP_S,
    Anchors,
    Epochs,
    Height,
    HeightProfile,
    RangeMeasurements,
    TrackEstimate,
    group_epochs,
)

log = logging.getLogger(__name__)

MotionModel = Literal["random_walk", "constant_velocity"]
RobustKernel = Literal["none", "huber", "cauchy"]

_MIN_STEP_S = MIN_EPOCH_STEP_S
BatchSolver = Literal["levenberg-marquardt", "gauss-newton"]

# The usual 95 %-efficiency tuning constants, in whitened units (residual / sigma).
DEFAULT_ROBUST_K = {"huber": 1.345, "cauchy": 2.3849}


@dataclass(frozen=True)
class SmootherConfig:
    """Options of both smoothers.

    height_m: known tag z (2-D mode), None for 3-D; height_profile: a known z changing with time (2-D mode,
    overrides height_m). epoch_s: ranges within this span share one position.
    motion: random_walk (step sigma per axis = walk_speed_mps x dt, at least min_step_sigma_m) or
    constant_velocity (acceleration PSD accel_psd_m2_s3; the first velocity has sigma walk_speed_mps).
    robust / robust_k: kernel on each range and its threshold in sigmas (None: the usual constant).
    first_sigma_m: sigma of the prior on the first position around the range-only fix.
    lag_s: window of the fixed-lag smoother. covariance: compute marginal covariances.
    """

    height_m: float | None = None
    height_profile: HeightProfile | None = None
    epoch_s: float = 0.1
    motion: MotionModel = "constant_velocity"
    walk_speed_mps: float = 1.5
    min_step_sigma_m: float = 0.01
    accel_psd_m2_s3: float = 1.0
    robust: RobustKernel = "huber"
    robust_k: float | None = None
    first_sigma_m: float = 10.0
    height_sigma_m: float = 1e-3
    anchor_sigma_m: float = 1e-4
    lag_s: float = 3.0
    max_iterations: int = 100
    relative_error_tol: float = 1e-5
    covariance: bool = True
    batch_solver: BatchSolver = "levenberg-marquardt"

    @property
    def height(self) -> Height:
        """height_m and height_profile as the one height value the smoother runs on."""
        return Height(self.height_m, self.height_profile)

    def __post_init__(self) -> None:
        if self.batch_solver not in ("levenberg-marquardt", "gauss-newton"):
            raise InputError(f"unknown batch solver '{self.batch_solver}' (levenberg-marquardt or gauss-newton)")
        if self.motion not in ("random_walk", "constant_velocity"):
            raise InputError(f"unknown motion model '{self.motion}' (random_walk or constant_velocity)")
        if self.robust not in ("none", "huber", "cauchy"):
            raise InputError(f"unknown robust kernel '{self.robust}' (none, huber or cauchy)")
        for name in ("walk_speed_mps", "accel_psd_m2_s3", "first_sigma_m", "height_sigma_m", "anchor_sigma_m",
                     "lag_s", "min_step_sigma_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)}")
        if self.robust_k is not None and not self.robust_k > 0:
            raise InputError(f"robust_k must be positive, got {self.robust_k}")
        if not self.epoch_s >= 0:
            raise InputError(f"epoch_s must be >= 0, got {self.epoch_s}")


class FactorBuilder:
    """Makes the graph's factors; one home for them so batch and fixed-lag smoothing use the same ones."""

    def __init__(self, anchors: Anchors, config: SmootherConfig) -> None:
        self.anchors = anchors
        self.config = config
        c = config
        self._anchor_noise = gtsam.noiseModel.Isotropic.Sigma(3, c.anchor_sigma_m)
        self._height_noise = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, 1.0 / c.height_sigma_m**2]))
        self._zero3 = gtsam.Point3(0.0, 0.0, 0.0)
        self._q_psd = np.full(3, c.accel_psd_m2_s3)
        k = c.robust_k if c.robust_k is not None else DEFAULT_ROBUST_K.get(c.robust, 0.0)
        self._kernel: gtsam.noiseModel.mEstimator.Base | None
        if c.robust == "huber":
            self._kernel = gtsam.noiseModel.mEstimator.Huber.Create(k)
        elif c.robust == "cauchy":
            self._kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
        else:
            self._kernel = None
        self._noise_cache: dict[float, gtsam.noiseModel.Base] = {}

    @property
    def constant_velocity(self) -> bool:
        return self.config.motion == "constant_velocity"

    @property
    def planar(self) -> bool:
        """2-D mode: z held at a known height."""
        return self.config.height.planar

    def height_at(self, t_s: float) -> float | None:
        return self.config.height.at(t_s)

    def range_noise(self, sigma_m: float) -> gtsam.noiseModel.Base:
        """The (robust) noise model of a range of this sigma; shared between ranges of equal sigma (raw ranges all
        have one), which spares building thousands of identical models."""
        key = float(sigma_m)
        model = self._noise_cache.get(key)
        if model is None:
            base = gtsam.noiseModel.Isotropic.Sigma(1, key)
            model = base if self._kernel is None else gtsam.noiseModel.Robust.Create(self._kernel, base)
            if len(self._noise_cache) >= 4096:  # per-range cascade sigmas are all different: stay bounded
                self._noise_cache.clear()
            self._noise_cache[key] = model
        return model

    def add_anchors(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, sigma_m: NDArray[np.float64] | None = None,
    ) -> None:
        """Anchor variables at their surveyed positions; sigma_m: (A,) prior sigma per anchor, m (default: pinned
        by ``config.anchor_sigma_m``; the self-calibrating smoother passes the site's ``[anchors_sigma_m]``)."""
        for j, p in enumerate(self.anchors.p_site):
            pt = gtsam.Point3(*p)
            noise = (self._anchor_noise if sigma_m is None
                     else gtsam.noiseModel.Isotropic.Sigma(3, float(sigma_m[j])))
            graph.add(gtsam.PriorFactorPoint3(A(j), pt, noise))
            values.insert(A(j), pt)

    def add_first(self, graph: gtsam.NonlinearFactorGraph, k: int, p_site: NDArray[np.float64]) -> None:
        """Weak priors on the first epoch: position around the range-only fix, velocity around rest."""
        graph.add(gtsam.PriorFactorPoint3(
            X(k), gtsam.Point3(*p_site), gtsam.noiseModel.Isotropic.Sigma(3, self.config.first_sigma_m)))
        if self.constant_velocity:
            graph.add(gtsam.PriorFactorVector(
                V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, self.config.walk_speed_mps)))

    def add_epoch(
        self, graph: gtsam.NonlinearFactorGraph, k: int, anchor_idx: NDArray[np.int64], range_m: NDArray[np.float64],
        sigma_m: NDArray[np.float64], *, t_s: float,
    ) -> None:
        """The ranges of epoch k at time t_s (and, in 2-D mode, its height prior)."""
        for j, r, s in zip(anchor_idx.tolist(), range_m.tolist(), sigma_m.tolist()):
            graph.add(gtsam.RangeFactor3(X(k), A(j), r, self.range_noise(s)))
        h = self.height_at(t_s)
        if h is not None:
            graph.add(gtsam.PriorFactorPoint3(X(k), gtsam.Point3(0.0, 0.0, h), self._height_noise))

    def add_motion(self, graph: gtsam.NonlinearFactorGraph, k0: int, t0_s: float, k1: int, t1_s: float) -> None:
        # Two epochs may share a time stamp (lines read in one go); the constant-velocity prior's information grows
        # as 1/dt^3, so a zero step would make it singular. A millisecond is simultaneous for a walker.
        dt = max(t1_s - t0_s, _MIN_STEP_S)
        if self.constant_velocity:
            graph.add(gtsam.WnoaMotionFactorPoint3(
                gtsam.StateData(X(k0), V(k0), t0_s), gtsam.StateData(X(k1), V(k1), t0_s + dt), self._q_psd))
        else:
            sigma = max(self.config.walk_speed_mps * dt, self.config.min_step_sigma_m)
            graph.add(gtsam.BetweenFactorPoint3(X(k0), X(k1), self._zero3, gtsam.noiseModel.Isotropic.Sigma(3, sigma)))

    def add_walk(
        self, graph: gtsam.NonlinearFactorGraph, epochs: Epochs, meas: RangeMeasurements, *, base: int = 0,
        range_mask: NDArray[np.bool_] | None = None,
    ) -> None:
        """The factors :meth:`add_epoch` and :meth:`add_motion` make for every epoch of a recorded walk, built in
        bulk: per factor one constructor and one ``add``, keys and noise models computed up front (graph building
        was a quarter of the batch's time).

        base: index of the walk's first epoch (several walks in one graph, :mod:`fusion.selfcal`); range_mask: (N,)
        the ranges that get a plain range factor (default all; the self-calibrating smoother adds the others)."""
        n = len(epochs)
        if n == 0:
            return
        add = graph.add
        x_keys = _keys("x", n, base)
        a_keys = _keys("a", len(self.anchors))
        x_of_range = [x_keys[e] for e in epochs.of_meas.tolist()]
        sigmas, which = np.unique(meas.sigma_m, return_inverse=True)
        noises = [self.range_noise(float(sg)) for sg in sigmas]
        range_factor = gtsam.RangeFactor3
        rows: Iterable[tuple[int, int, float, int]] = zip(
            x_of_range, meas.anchor_idx.tolist(), meas.range_m.tolist(), which.tolist())
        if range_mask is not None:
            rows = (row for row, use in zip(rows, range_mask.tolist()) if use)
        for xk, j, r, m in rows:
            add(range_factor(xk, a_keys[j], r, noises[m]))
        t_e = epochs.t_s
        # 2-D mode: each epoch held to the known height (a profile wins over a constant)
        prior, noise = gtsam.PriorFactorPoint3, self._height_noise
        profile, height_m = self.config.height_profile, self.config.height_m
        if profile is not None:
            for xk, h in zip(x_keys, profile.at_many(t_e).tolist()):
                add(prior(xk, np.array([0.0, 0.0, h]), noise))
        elif height_m is not None:
            z = np.array([0.0, 0.0, float(height_m)])
            for xk in x_keys:
                add(prior(xk, z, noise))
        if n < 2:
            return
        dt = np.maximum(np.diff(t_e), _MIN_STEP_S)
        if self.constant_velocity:
            # The factor keeps only the step between its two states: times from the first epoch on, so that the
            # step is not rounded at host-clock magnitudes.
            t_rel = np.concatenate([[0.0], np.cumsum(dt)]).tolist()
            state = gtsam.StateData
            states = [state(xk, vk, t) for xk, vk, t in zip(x_keys, _keys("v", n, base), t_rel)]
            motion, q = gtsam.WnoaMotionFactorPoint3, self._q_psd
            for s0, s1 in zip(states[:-1], states[1:]):
                add(motion(s0, s1, q))
        else:
            c = self.config
            between, zero, iso = gtsam.BetweenFactorPoint3, self._zero3, gtsam.noiseModel.Isotropic.Sigma
            sig = np.maximum(c.walk_speed_mps * dt, c.min_step_sigma_m).tolist()
            for x0, x1, sg in zip(x_keys[:-1], x_keys[1:], sig):
                add(between(x0, x1, zero, iso(3, sg)))


def _keys(char: str, n: int, base: int = 0) -> list[int]:
    """The gtsam Symbol keys char(base) .. char(base + n - 1) (the character in the top byte, the index below)."""
    return (gtsam.symbol(char, base) + np.arange(n, dtype=np.int64)).tolist()


def _chain_ordering(n_epochs: int, *, velocity: bool, n_anchors: int) -> gtsam.Ordering:
    return gtsam.Ordering(chain_order_keys(n_epochs, velocity=velocity) + _keys("a", n_anchors))


def chain_order_keys(n_epochs: int, *, velocity: bool, base: int = 0) -> list[int]:
    """Nested dissection of the epoch chain (each half before the epoch that separates them), anchors last.

    Every range factor touches an anchor, so the anchors share a factor with every epoch. Eliminated in time order
    with the anchors last, the cost per epoch grew with the walk (measured: 35 us per epoch at 5 minutes, 340 us at
    60); METIS nested dissection kept it near-linear but its ordering cost grows faster than the walk (0.03 s at 5
    minutes, 0.16 s at 20). This one is the same dissection made from the chain structure we know: linear to make,
    and its elimination was as fast as METIS's (45 against 52 ms per iteration at 5 minutes).
    """
    order: list[int] = []
    stack: list[tuple[int, int, bool]] = [(0, n_epochs, False)]
    while stack:  # post-order without recursion: (lo, hi, halves done)
        lo, hi, done = stack.pop()
        if hi - lo <= 2:
            order.extend(range(lo, hi))
        elif done:
            order.append((lo + hi) // 2)
        else:
            mid = (lo + hi) // 2
            stack.append((lo, hi, True))
            stack.append((mid + 1, hi, False))
            stack.append((lo, mid, False))
    idx = np.asarray(order, dtype=np.int64) + base
    x = gtsam.symbol("x", 0) + idx
    keys = np.column_stack([x, gtsam.symbol("v", 0) + idx]).reshape(-1) if velocity else x
    return keys.tolist()


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """estimate: one position per epoch. velocity_site: (E, 3) m/s (constant velocity) or None. error_*: graph
    error (0.5 x sum of squared whitened residuals, robust-weighted) before and after. build_s: graph
    construction; solve_s: the nonlinear solve (:func:`_optimize`); covariance_s: marginals (0 when off). Seconds.
    iterations: the solver's (with ``gauss-newton``, plus Levenberg-Marquardt's where it had to take over)."""

    estimate: TrackEstimate
    velocity_site: NDArray[np.float64] | None
    epochs: Epochs
    iterations: int
    error_initial: float
    error_final: float
    build_s: float
    solve_s: float
    covariance_s: float
    fix: Fix


def from_fix(meas: RangeMeasurements, fix: Fix) -> RangeMeasurements:
    """The ranges from the fix's window on: before it the tag has no unique position (see initial_fix)."""
    keep = meas.t_s >= fix.t_start_s
    if not np.any(keep):
        raise InputError("no ranges after the initial fix's window")
    if not np.all(keep):
        log.info("smoother: %d ranges before the first fix are not used", int(np.sum(~keep)))
    return meas.select(keep)


def walk_start(meas: RangeMeasurements, anchors: Anchors, config: SmootherConfig, fix: Fix | None
               ) -> tuple[Fix, RangeMeasurements]:
    """A recorded walk's start: ``fix``, else the range-only multilateration over its first ranges; and its ranges
    from the fix's window on."""
    if len(meas) == 0:
        raise InputError("no measurements to smooth")
    meas.check_anchors(anchors)
    if fix is None:
        fix = initial_fix(meas, anchors, height_m=config.height.at(float(meas.t_s[0])))
    return fix, from_fix(meas, fix)


def _heights(config: SmootherConfig, t_s: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The known tag height at each time (2-D mode), None in 3-D."""
    return config.height.at_many(t_s)


def _initial_positions(
    meas: RangeMeasurements, anchors: Anchors, epochs: Epochs, config: SmootherConfig, fix: Fix
) -> NDArray[np.float64]:
    """RLS on the same ranges (no truth), interpolated at the epoch times: the solver needs a start near the
    answer."""
    rls = Rls(anchors, config=RlsConfig(height_m=config.height_m, height_profile=config.height_profile,
                                        output_epoch_s=0.0))
    est = rls.run(meas, fix=fix).estimate
    return np.column_stack([np.interp(epochs.t_s, est.t_s, est.p_site[:, i]) for i in range(3)])


def smooth_batch(
    meas: RangeMeasurements,
    anchors: Anchors,
    *,
    config: SmootherConfig = SmootherConfig(),
    initial_p_site: NDArray[np.float64] | None = None,
    fix: Fix | None = None,
) -> SmootherResult:
    """Smooth a recorded walk: the whole graph solved at once (``config.batch_solver``).

    initial_p_site: (E, 3) start per epoch (default: an RLS run over the same ranges). fix: the range-only
    multilateration for the first-epoch prior (default: from the first second of ranges in which enough anchors
    answered); ranges before its window are not used.
    """
    fix, meas = walk_start(meas, anchors, config, fix)
    fb = FactorBuilder(anchors, config)
    epochs = group_epochs(meas.t_s, meas.anchor_idx, epoch_s=config.epoch_s)
    if initial_p_site is None:
        initial_p_site = _initial_positions(meas, anchors, epochs, config, fix)
    init = np.asarray(initial_p_site, dtype=np.float64)
    if init.shape != (len(epochs), 3):
        raise InputError(f"initial_p_site must be ({len(epochs)}, 3), got {init.shape}")
    heights = _heights(fb.config, epochs.t_s)
    if heights is not None:
        init = init.copy()
        init[:, 2] = heights
    t_build = time.perf_counter()
    n = len(epochs)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    fb.add_anchors(graph, values)
    fb.add_first(graph, 0, fix.p_site)
    fb.add_walk(graph, epochs, meas)
    t_e = epochs.t_s
    insert = values.insert
    for key, p in zip(_keys("x", n), init):
        insert(key, p)
    if fb.constant_velocity:
        vel0 = np.zeros((n, 3))
        if n > 1:
            step_v = np.diff(init, axis=0) / np.maximum(np.diff(t_e), _MIN_STEP_S)[:, None]
            vel0[1:] = step_v
            vel0[0] = step_v[0]
        for key, v0 in zip(_keys("v", n), vel0):
            insert(key, v0)
    ordering = _chain_ordering(n, velocity=fb.constant_velocity, n_anchors=len(anchors))
    t0 = time.perf_counter()
    build_s = t0 - t_build
    result, iterations, err0, err1 = _optimize(graph, values, ordering, config)
    solve_s = time.perf_counter() - t0
    p = _extract(result, "x", n)
    if heights is not None:
        p[:, 2] = heights  # known, held to it within height_sigma_m: report it exactly
    v = _extract(result, "v", n) if fb.constant_velocity else None
    cov = None
    t1 = time.perf_counter()
    if config.covariance:
        cov = _marginal_covariances(graph, result, len(epochs), fb.planar)
    covariance_s = time.perf_counter() - t1
    log.info("batch smoother: %d epochs, %d factors, %d iterations, error %.1f -> %.1f, build %.3f s, "
             "solve %.3f s, covariance %.3f s", len(epochs), graph.size(), iterations, err0, err1,
             build_s, solve_s, covariance_s)
    return SmootherResult(TrackEstimate(t_e.copy(), p, cov), v, epochs, iterations, err0, err1,
                          build_s, solve_s, covariance_s, fix)


def _optimize(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, ordering: gtsam.Ordering, config: SmootherConfig,
) -> tuple[gtsam.Values, int, float, float]:
    """Minimise the graph's error from ``values``: the result, iterations, error before and after.

    Levenberg-Marquardt; or (``gauss-newton``) Gauss-Newton while every step lowers the error, else
    Levenberg-Marquardt from the start. From the RLS start,
    on the walks tried (clean, NLoS with Huber and Cauchy, 3-D, random walk), Gauss-Newton took as many iterations
    as Levenberg-Marquardt to the same estimate (within 3e-6 m) without the damped copy of every iteration's
    linear system that Levenberg-Marquardt solves (16 % of its time on the bench walk). A Gauss-Newton step that
    raises the error (a start far from the answer, a non-convex kernel), a singular system or no convergence
    within ``max_iterations`` hands over to Levenberg-Marquardt, which copes with all three; its iterations are
    added to the count.
    """
    if config.batch_solver == "levenberg-marquardt":
        return _levenberg_marquardt(graph, values, ordering, config, 0)
    gn_params = gtsam.GaussNewtonParams()
    gn_params.setMaxIterations(config.max_iterations)
    gn_params.setRelativeErrorTol(config.relative_error_tol)
    gn_params.setOrdering(ordering)
    raised: list[bool] = []
    # Round-off can raise the error by a hair once converged: not a failed step.
    gn_params.iterationHook = lambda _it, before, after: raised.append(
        not float(after) <= float(before) * (1.0 + 1e-9))
    gn = gtsam.GaussNewtonOptimizer(graph, values, gn_params)
    err0 = gn.error()
    try:
        result = gn.optimize()
        ok = not any(raised) and math.isfinite(gn.error()) and gn.iterations() < config.max_iterations
    except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException
        log.info("batch smoother: Gauss-Newton failed (%s)", str(exc).strip().splitlines()[0])
        ok = False
    if ok:
        return result, gn.iterations(), err0, gn.error()
    log.info("batch smoother: Gauss-Newton did not converge cleanly after %d iterations; Levenberg-Marquardt "
             "from the start", gn.iterations())
    return _levenberg_marquardt(graph, values, ordering, config, gn.iterations())


def _levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, ordering: gtsam.Ordering, config: SmootherConfig,
    iterations_before: int,
) -> tuple[gtsam.Values, int, float, float]:
    lm_params = gtsam.LevenbergMarquardtParams()
    lm_params.setMaxIterations(config.max_iterations)
    lm_params.setRelativeErrorTol(config.relative_error_tol)
    lm_params.setOrdering(ordering)
    lm = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params)
    err0 = lm.error()
    result = lm.optimize()
    return result, iterations_before + lm.iterations(), err0, lm.error()


def _extract(values: gtsam.Values, char: str, n: int) -> NDArray[np.float64]:
    """(n, 3) the values char(0) .. char(n - 1), in one call rather than n."""
    out = np.asarray(gtsam.utilities.extractVectors(values, char), dtype=np.float64)
    if out.shape != (n, 3):  # other keys of that character, or none: read them one by one
        read = values.atPoint3 if char == "x" else values.atVector
        out = np.array([read(key) for key in _keys(char, n)], dtype=np.float64).reshape(n, 3)
    return out


def _marginal_covariances(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int, planar: bool
) -> NDArray[np.float64]:
    marginals = gtsam.Marginals(graph, values)
    cov = np.array([marginals.marginalCovariance(X(k)) for k in range(n)])
    if planar:
        # z is held by the height prior, not estimated: report it as known.
        cov[:, 2, :] = 0.0
        cov[:, :, 2] = 0.0
    return cov


@dataclass(frozen=True, eq=False)
class EpochEstimate:
    """The live estimate after one epoch. p_site (3,) m; cov_site (3, 3) m^2 or None; velocity_site (3,) or None.
    update_s: wall-clock seconds the update took; update_cpu_s: CPU seconds of this thread in it (on a shared
    machine the difference is time the scheduler gave to other processes)."""

    t_s: float
    p_site: NDArray[np.float64]
    cov_site: NDArray[np.float64] | None
    velocity_site: NDArray[np.float64] | None
    update_s: float
    update_cpu_s: float = math.nan


# The timestamps the fixed-lag smoother's update takes, typed as gtsam's stub spells them (a Mapping's key type is
# invariant, so a dict[int, float] would not pass for it).
KeyTimes = dict[SupportsInt | SupportsIndex, SupportsFloat | SupportsIndex]


class FixedLagSmoother:
    """Incremental fixed-lag smoother (gtsam.IncrementalFixedLagSmoother, ISAM2 inside) with the batch factors.

    An exception to "estimators hold models, not estimates": ISAM2's Bayes tree is the estimate, and copying it per
    update would cost what the incremental solver saves. So this object owns it; :meth:`update` returns a value.
    Variables older than ``lag_s`` are marginalised out, a whole step of at most ``MARGINALIZE_STEP_S`` at a time
    (each is kept between ``lag_s`` and ``lag_s`` + one step); the anchors are re-stamped at every update so they
    never are. Why in steps: marginalising a variable makes ISAM2 re-eliminate every clique from it to the root,
    here the whole window (the anchors, in every range factor, sit at the root). Done every epoch, that was half of
    an update's cost (1.7 ms of 2.8 at 8 anchors, 10 Hz, a 3 s lag); once a step of 1 s, the updates between
    only touch the top of the tree. The newest estimate is the same (within 1e-15 m on the bench walk): what is
    marginalised a little later was linearised at the same point.

    Relinearisation: positions and anchors when their step since the last linearisation reaches
    ``RELINEARIZE_POSITION_M``, checked at every update; velocities never. A velocity appears only in the motion
    prior and the first-velocity prior, both linear in it, so relinearising it changes no factor, yet with one
    threshold for all it was most of the relinearised variables and of each update's cost (measured on a 5-minute
    walk at a 3 s lag: 24 variables relinearised per update on average, 15 without the velocities).
    """

    RELINEARIZE_POSITION_M = 0.01
    MARGINALIZE_STEP_S = 1.0  # at most: the lag is cut into whole steps of at most this

    def __init__(self, anchors: Anchors, *, config: SmootherConfig = SmootherConfig(), fix: Fix) -> None:
        self.anchors = anchors
        self.config = config
        self._fb = FactorBuilder(anchors, config)
        params = gtsam.ISAM2Params()
        thresholds = gtsam.ISAM2ThresholdMap()
        # ISAM2 looks each key's character up without a default: every character in the graph needs an entry.
        thresholds.insert(("x", np.full(3, self.RELINEARIZE_POSITION_M)))
        thresholds.insert(("a", np.full(3, self.RELINEARIZE_POSITION_M)))
        thresholds.insert(("v", np.full(3, np.inf)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = 1
        # Marginalisation removes factors every update: reuse their slots so a long live run stays bounded.
        params.findUnusedFactorSlots = True
        # Every key is stamped with the end of its step (a whole multiple of step_s); ISAM2 marginalises a key
        # whose stamp is more than its lag before the newest one's. Half a step more than lag_s: the stamps compare
        # as whole steps whatever the rounding, so a key goes once the newest is more than lag_s past its step.
        self._step_s = config.lag_s / max(1, math.ceil(config.lag_s / self.MARGINALIZE_STEP_S - 1e-9))
        self._smoother = gtsam.IncrementalFixedLagSmoother(config.lag_s + 0.5 * self._step_s, params)
        self._anchor_keys = _keys("a", len(anchors))
        self._fix = fix
        self._k = -1
        self._t_prev = math.nan
        self._p_prev = fix.p_site.copy()
        self._v_prev = np.zeros(3)
        self._last_var_m2 = 0.0  # mean per-axis variance of the last estimate (0 while covariances are off)

    @property
    def n_epochs(self) -> int:
        return self._k + 1

    def predicted(self, t_s: float) -> tuple[NDArray[np.float64], float]:
        """Where the tag is expected at t_s before that epoch's ranges (the update's linearisation point), and a
        1-sigma spread of that expectation, m: the last marginal's (when covariances are on) grown by the motion
        prior over the step."""
        if self._k < 0:
            p, spread = self._fix.p_site.copy(), self.config.first_sigma_m
        else:
            dt = max(t_s - self._t_prev, 0.0)
            cv = self._fb.constant_velocity
            p = self._p_prev + self._v_prev * dt if cv else self._p_prev.copy()
            grow2 = (self.config.accel_psd_m2_s3 * dt**3 / 3.0 if cv else (self.config.walk_speed_mps * dt) ** 2)
            spread = math.sqrt(self._last_var_m2 + grow2)
        h = self._fb.height_at(t_s)
        if h is not None:
            p[2] = h
        return p, spread

    def update(
        self, t_s: float, anchor_idx: NDArray[np.int64], range_m: NDArray[np.float64], sigma_m: NDArray[np.float64],
    ) -> EpochEstimate:
        """Add one epoch (the ranges it received, possibly none) and return the newest position."""
        t0 = time.perf_counter()
        c0 = time.thread_time()
        t_s = float(t_s)
        if self._k >= 0 and not t_s >= self._t_prev:
            raise InputError(f"epoch time {t_s} is before the previous one {self._t_prev}")
        anchor_idx = np.asarray(anchor_idx, dtype=np.int64).reshape(-1)
        idx = anchor_idx.tolist()  # on three values numpy's min and max take 6 us, a list's 1 us
        if idx and (min(idx) < 0 or max(idx) >= len(self.anchors)):
            raise InputError(f"anchor index out of range 0..{len(self.anchors) - 1}")
        k = self._k + 1
        fb = self._fb
        cv = fb.constant_velocity
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if k == 0:
            fb.add_anchors(graph, values)
            fb.add_first(graph, 0, self._fix.p_site)
            p_guess = self._fix.p_site.copy()
        else:
            p_guess = self._p_prev + self._v_prev * (t_s - self._t_prev) if cv else self._p_prev.copy()
            fb.add_motion(graph, k - 1, self._t_prev, k, t_s)
        h = fb.height_at(t_s)
        if h is not None:
            p_guess[2] = h
        fb.add_epoch(graph, k, anchor_idx, np.asarray(range_m, np.float64).reshape(-1),
                     np.asarray(sigma_m, np.float64).reshape(-1), t_s=t_s)
        xk = X(k)
        values.insert(xk, p_guess)
        stamp = math.ceil(t_s / self._step_s) * self._step_s
        stamps: KeyTimes = dict.fromkeys(self._anchor_keys, stamp)
        stamps[xk] = stamp
        if cv:
            vk = V(k)
            values.insert(vk, self._v_prev)
            stamps[vk] = stamp
        sm = self._smoother
        sm.update(graph, values, stamps)
        p = np.array(sm.calculateEstimatePoint3(xk), dtype=np.float64)  # a copy: it is written below
        if h is not None:
            p[2] = h
        v = np.asarray(sm.calculateEstimateVector(vk), dtype=np.float64) if cv else None
        cov = None
        if self.config.covariance:
            cov = np.array(sm.marginalCovariance(xk), dtype=np.float64)
            if h is not None:
                cov[2, :] = 0.0
                cov[:, 2] = 0.0
            self._last_var_m2 = float(np.trace(cov)) / (2.0 if h is not None else 3.0)
        self._k, self._t_prev, self._p_prev = k, t_s, p
        if v is not None:
            self._v_prev = v
        return EpochEstimate(t_s, p, cov, v, time.perf_counter() - t0, time.thread_time() - c0)


@dataclass(frozen=True, eq=False)
class FixedLagResult:
    """estimate: the live (newest) position after each epoch. update_s: (E,) wall-clock seconds per update;
    update_cpu_s: (E,) CPU seconds per update (see :class:`EpochEstimate`)."""

    estimate: TrackEstimate
    update_s: NDArray[np.float64]
    epochs: Epochs
    fix: Fix
    update_cpu_s: NDArray[np.float64] | None = None


def smooth_fixed_lag(
    meas: RangeMeasurements, anchors: Anchors, *, config: SmootherConfig = SmootherConfig(), fix: Fix | None = None,
) -> FixedLagResult:
    """Replay a recorded walk through the fixed-lag smoother, epoch by epoch, as the live tracker would."""
    fix, meas = walk_start(meas, anchors, config, fix)
    epochs = group_epochs(meas.t_s, meas.anchor_idx, epoch_s=config.epoch_s)
    fls = FixedLagSmoother(anchors, config=config, fix=fix)
    n = len(epochs)
    p = np.empty((n, 3))
    cov = np.empty((n, 3, 3)) if config.covariance else None
    dt = np.empty(n)
    cpu = np.empty(n)
    starts, t_e = epochs.start.tolist(), epochs.t_s.tolist()
    for k in range(n):
        lo, hi = starts[k], starts[k + 1]
        est = fls.update(t_e[k], meas.anchor_idx[lo:hi], meas.range_m[lo:hi], meas.sigma_m[lo:hi])
        p[k] = est.p_site
        if cov is not None and est.cov_site is not None:
            cov[k] = est.cov_site
        dt[k] = est.update_s
        cpu[k] = est.update_cpu_s
    return FixedLagResult(TrackEstimate(epochs.t_s.copy(), p, cov), dt, epochs, fix, cpu)
