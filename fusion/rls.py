"""The paper's recursive least squares (eqs. 3-5), one range at a time, on filterpy.

Per range z_n to anchor n at time k:
    x_k = x_{k-1} + K_k (z_n - ||A_n - x_{k-1}||)            (3)
    K_k = S_{k-1} H^T (H S_{k-1} H^T + R)^-1,  H = d||A_n - x|| / dx at x_{k-1}
    S_k = (I - K_k H) S_{k-1}                                (5)  (filterpy's Joseph form: the same, kept symmetric)
A plain RLS freezes once S shrinks; a walker moves, so between ranges S grows by a random-walk process noise
q * dt * I, q in m^2/s ("process noise sized for walking": over 1 s the position spread grows by sqrt(q) m).

The range is linearised at the prior: filterpy's linear update is handed z' = z - h(x) + H x, so that its residual
z' - H x is the nonlinear innovation z - h(x).

Before the filter a range passes :mod:`fusion.conditioning` (extreme-value rejection, moving average); inside it an
innovation gate drops ranges more than ``gate_sigma`` innovation sigmas off, unless the same anchor's last
``max_gate_rejects`` were dropped: then the filter has lost the track, its covariance is widened by the miss and the
range is taken. The count is per anchor: with one anchor's NLoS ranges dragging the filter, the other anchors' ranges
still pass and would reset a shared count, and the one anchor that was right would be gated out for good.
Each is configurable, off included.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from numpy.typing import NDArray

from calib.errors import InputError
from fusion.conditioning import ConditioningConfig, ConditioningState, RangeConditioner
from fusion.multilateration import Fix, initial_fix
from fusion.range_model import AnchorRange
from fusion.types import Anchors, HeightProfile, RangeMeasurements, TrackEstimate, group_epochs

log = logging.getLogger(__name__)

REJECT_GATE = "innovation_gate"
REJECT_BEFORE_FIX = "before_fix"  # before the first span in which enough anchors answered to fix the tag


@dataclass(frozen=True)
class RlsConfig:
    """height_m: known tag z for 2-D mode (None: 3-D); height_profile: a known z that changes with time (2-D mode,
    overrides height_m). process_psd_m2_s: random-walk diffusion q. gate_sigma: None switches the innovation gate
    off. init_*: the multilateration that starts the filter. output_epoch_s: one
    estimate per this many seconds in :meth:`Rls.run` (0: one per range)."""

    height_m: float | None = None
    height_profile: HeightProfile | None = None
    process_psd_m2_s: float = 1.0
    gate_sigma: float | None = 4.0
    max_gate_rejects: int = 10
    conditioning: ConditioningConfig = field(default_factory=ConditioningConfig)
    init_window_s: float = 1.0
    init_sigma_m: float = 1.0
    output_epoch_s: float = 0.1

    def __post_init__(self) -> None:
        if not self.process_psd_m2_s >= 0:
            raise InputError(f"process_psd_m2_s must be >= 0, got {self.process_psd_m2_s}")
        if self.gate_sigma is not None and not self.gate_sigma > 0:
            raise InputError(f"gate_sigma must be positive or None, got {self.gate_sigma}")
        if self.max_gate_rejects < 1:
            raise InputError("max_gate_rejects must be >= 1")
        if not self.init_sigma_m >= 0:
            raise InputError("init_sigma_m must be >= 0")


@dataclass(frozen=True, eq=False)
class RlsState:
    """t_s: time of the estimate. x: (D,) position, metres, site frame ((x, y) in 2-D mode). cov: (D, D) m^2."""

    t_s: float
    x: NDArray[np.float64]
    cov: NDArray[np.float64]
    conditioning: ConditioningState
    gate_rejects: tuple[int, ...] = ()  # per anchor: its ranges gated out in a row (empty: none)


@dataclass(frozen=True)
class RlsStep:
    """What one range did: accepted or the rule that rejected it; the innovation and its sigma, metres."""

    accepted: bool
    rejected: str | None = None
    innovation_m: float = math.nan
    innovation_sigma_m: float = math.nan


@dataclass(frozen=True, eq=False)
class RlsResult:
    estimate: TrackEstimate
    accepted: NDArray[np.bool_]  # (N,) per input range
    rejected: dict[str, int]
    fix: Fix


class Rls:
    """RLS tag tracker. Holds the anchor models and options; every estimate lives in an :class:`RlsState`."""

    def __init__(self, anchors: Anchors, *, config: RlsConfig = RlsConfig()) -> None:
        self.anchors = anchors
        self.config = config
        self._profile = config.height_profile
        planar = config.height_m is not None or self._profile is not None
        h0 = None if not planar else (config.height_m if self._profile is None else self._profile.at(0.0))
        self.models = tuple(AnchorRange(a, h0) for a in anchors.p_site)
        self.dim = 2 if planar else 3
        self._conditioner = RangeConditioner(len(anchors), config=config.conditioning)

    def height_at(self, t_s: float) -> float | None:
        """The known tag z at ``t_s`` (2-D mode), or None (3-D)."""
        return self._profile.at(t_s) if self._profile is not None else self.config.height_m

    def model(self, anchor_idx: int, t_s: float) -> AnchorRange:
        """The range model of one anchor at time ``t_s`` (its height changes with a height profile)."""
        if self._profile is None:
            return self.models[anchor_idx]
        return AnchorRange(self.anchors.p_site[anchor_idx], self._profile.at(t_s))

    def position(self, state: RlsState) -> NDArray[np.float64]:
        """(3,) site-frame position of a state."""
        return self.model(0, state.t_s).position(state.x)

    def cov_site(self, state: RlsState) -> NDArray[np.float64]:
        """(3, 3) covariance, zero z row/column in 2-D mode."""
        c = np.zeros((3, 3))
        c[: self.dim, : self.dim] = state.cov
        return c

    def initial_state(self, t_s: float, fix: Fix) -> RlsState:
        """Start from a multilateration fix; its covariance widened by ``init_sigma_m`` (the tag moved in the
        window the fix was taken over)."""
        cov = fix.cov_site[: self.dim, : self.dim]
        if not np.all(np.isfinite(cov)):
            cov = np.eye(self.dim) * 100.0
        cov = cov + np.eye(self.dim) * self.config.init_sigma_m**2
        return RlsState(float(t_s), fix.p_site[: self.dim].copy(), cov, self._conditioner.initial_state())

    def predict(self, state: RlsState, t_s: float) -> RlsState:
        dt = max(float(t_s) - state.t_s, 0.0)
        q = self.config.process_psd_m2_s * dt
        x, cov = kf_predict(state.x, state.cov, F=np.eye(self.dim), Q=np.eye(self.dim) * q)
        return RlsState(max(float(t_s), state.t_s), x, cov, state.conditioning, state.gate_rejects)

    def update(
        self, state: RlsState, t_s: float, anchor_idx: int, range_m: float, sigma_m: float
    ) -> tuple[RlsState, RlsStep]:
        """Predict to ``t_s`` and take one range (eqs. 3-5). Returns the new state and what the range did."""
        prior = self.predict(state, t_s)
        cstate, cond = self._conditioner.step(prior.conditioning, float(t_s), int(anchor_idx), float(range_m))
        if cond.range_m is None:
            return RlsState(prior.t_s, prior.x, prior.cov, cstate, prior.gate_rejects), RlsStep(False, cond.rejected)
        model = self.model(anchor_idx, prior.t_s)
        h = model.jacobian(prior.x)
        r_cov = model.covariance(sigma_m)
        innov = cond.range_m - model.evaluate(prior.x)
        s = float((h @ prior.cov @ h.T)[0, 0] + r_cov[0, 0])
        innov_sigma = math.sqrt(s)
        gate = self.config.gate_sigma
        cov_prior = prior.cov
        counts = list(prior.gate_rejects) or [0] * len(self.anchors)
        if gate is not None and abs(innov) > gate * innov_sigma:
            if counts[anchor_idx] + 1 < self.config.max_gate_rejects:
                counts[anchor_idx] += 1
                new = RlsState(prior.t_s, prior.x, prior.cov, cstate, tuple(counts))
                return new, RlsStep(False, REJECT_GATE, innov, innov_sigma)
            # Lost track: the filter was too sure of itself. Widen it by the size of the miss so that the ranges
            # that follow pass the gate and pull it back, instead of one in max_gate_rejects.
            cov_prior = cov_prior + np.eye(self.dim) * max(self.config.init_sigma_m**2, innov * innov)
        z_lin = np.array([innov + float((h @ prior.x)[0])])
        x, cov = kf_update(prior.x, cov_prior, z_lin, r_cov, h)
        cov = 0.5 * (cov + cov.T)
        counts[anchor_idx] = 0
        new = RlsState(prior.t_s, np.asarray(x).reshape(-1), cov, cstate, tuple(counts))
        return new, RlsStep(True, None, innov, innov_sigma)

    def run(self, meas: RangeMeasurements, *, fix: Fix | None = None) -> RlsResult:
        """Track a recorded walk. Starts from ``fix``, else from a multilateration over the first
        ``init_window_s`` seconds of the ranges themselves in which enough anchors answered; ranges before that
        window are not used. One estimate per ``output_epoch_s``: the state after the last range of the epoch, at
        that range's time."""
        if len(meas) == 0:
            raise InputError("no measurements to track")
        meas.check_anchors(self.anchors)
        if fix is None:
            fix = initial_fix(meas, self.anchors, height_m=self.height_at(float(meas.t_s[0])),
                              window_s=self.config.init_window_s)
        n = len(meas)
        accepted = np.zeros(n, dtype=bool)
        rejected: dict[str, int] = {}
        k0 = int(np.searchsorted(meas.t_s, fix.t_start_s, side="left"))
        if k0 >= n:
            raise InputError("no ranges after the initial fix's window")
        if k0:
            rejected[REJECT_BEFORE_FIX] = k0
        state = self.initial_state(float(meas.t_s[k0]), fix)
        epochs = group_epochs(meas.t_s[k0:], meas.anchor_idx[k0:], epoch_s=self.config.output_epoch_s)
        last = epochs.start[1:] - 1 + k0
        t_out = meas.t_s[last]
        p_out = np.empty((len(epochs), 3))
        c_out = np.empty((len(epochs), 3, 3))
        e = 0
        for k in range(k0, n):
            state, step = self.update(
                state, float(meas.t_s[k]), int(meas.anchor_idx[k]), float(meas.range_m[k]), float(meas.sigma_m[k])
            )
            accepted[k] = step.accepted
            if not step.accepted:
                key = str(step.rejected)
                rejected[key] = rejected.get(key, 0) + 1
            if k == last[e]:
                p_out[e] = self.position(state)
                c_out[e] = self.cov_site(state)
                e += 1
        if rejected:
            log.info("RLS rejected %s of %d ranges", rejected, n)
        return RlsResult(TrackEstimate(t_out, p_out, c_out), accepted, rejected, fix)
