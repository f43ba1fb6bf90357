"""The paper's recursive least squares (eqs. 3-5), one range at a time, in scalar arithmetic.

Per range z_n to anchor n at time k:
    x_k = x_{k-1} + K_k (z_n - ||A_n - x_{k-1}||)            (3)
    K_k = S_{k-1} H^T (H S_{k-1} H^T + R)^-1,  H = d||A_n - x|| / dx at x_{k-1}
    S_k = (I - K_k H) S_{k-1}                                (5)  (filterpy's Joseph form: the same, kept symmetric)
A plain RLS freezes once S shrinks; a walker moves, so between ranges S grows by a random-walk process noise
q * dt * I, q in m^2/s ("process noise sized for walking": over 1 s the position spread grows by sqrt(q) m).

The range is linearised at the prior (the residual is the nonlinear innovation z - h(x)). The state has at most 3
components and a range is one scalar, so eqs. 3-5 are a few dozen float operations: they are written out on Python
floats (:class:`_Filter`, the covariance as its 6 upper-triangle entries, S_k = P - u u^T / s with u = P H^T, which is
the Joseph form's value), with no array or state object per range in :meth:`Rls.run`. :mod:`fusion.rls_filterpy` keeps
the filterpy implementation this replaced; the tests hold the two to the same estimates.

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
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from fusion.conditioning import (
    REASONS,
    ConditioningConfig,
    ConditioningState,
    RangeConditioner,
    condition_arrays,
    count_codes,
)
from fusion.multilateration import Fix, initial_fix
from fusion.range_model import AnchorRange
from fusion.types import Anchors, Height, HeightProfile, RangeMeasurements, TrackEstimate, group_epochs

log = logging.getLogger(__name__)

REJECT_GATE = "innovation_gate"
REJECT_BEFORE_FIX = "before_fix"  # before the first span in which enough anchors answered to fix the tag
# Codes of :meth:`_Filter.sweep`: the conditioning's (fusion.conditioning.REASONS), then the gate's, then before-fix.
_CODE_GATE = len(REASONS)
_CODE_BEFORE_FIX = _CODE_GATE + 1
_CODE_NAMES = REASONS + (REJECT_GATE, REJECT_BEFORE_FIX)
# Below this distance the range's direction is undefined (fusion.range_model uses the same).
_MIN_DISTANCE_M = 1e-9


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

    @property
    def height(self) -> Height:
        """height_m and height_profile as the one height value the filter runs on."""
        return Height(self.height_m, self.height_profile)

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
        self.height = config.height
        self._profile = self.height.profile
        h0 = self.height.at(0.0)
        self.models = tuple(AnchorRange(a, h0) for a in anchors.p_site)
        self.dim = self.height.dim
        self._conditioner = RangeConditioner(len(anchors), config=config.conditioning)
        # update()'s sweep of one range: each anchor's coordinates as one-element columns
        self._anchor_xyz: list[tuple[list[float], list[float], list[float]]] = [
            ([x], [y], [z]) for x, y, z in anchors.p_site.tolist()]

    def height_at(self, t_s: float) -> float | None:
        """The known tag z at ``t_s`` (2-D mode), or None (3-D)."""
        return self.height.at(t_s)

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
        cov = state.cov + np.eye(self.dim) * (self.config.process_psd_m2_s * dt)
        return RlsState(max(float(t_s), state.t_s), state.x.copy(), cov, state.conditioning, state.gate_rejects)

    def update(
        self, state: RlsState, t_s: float, anchor_idx: int, range_m: float, sigma_m: float
    ) -> tuple[RlsState, RlsStep]:
        """Predict to ``t_s`` and take one range (eqs. 3-5). Returns the new state and what the range did."""
        flt = _Filter.from_state(self, state)
        cstate, cond = self._conditioner.step(state.conditioning, float(t_s), int(anchor_idx), float(range_m))
        if cond.range_m is not None and not sigma_m > 0:
            raise InputError(f"sigma_m must be positive, got {sigma_m}")
        xyz = self._anchor_xyz[anchor_idx]
        tag_z = self.height_at(max(float(t_s), state.t_s))
        codes, _, innov, innov_sigma = flt.sweep([float(t_s)], xyz, [cond.range_m], [float(sigma_m) ** 2],
                                                 [0.0 if tag_z is None else tag_z], [int(anchor_idx)], [False])
        code = codes[0]
        counts = state.gate_rejects if cond.range_m is None else tuple(flt.counts)
        new = RlsState(flt.t_s, flt.x_array(), flt.cov_array(), cstate, counts)
        if cond.range_m is None:
            return new, RlsStep(False, cond.rejected)
        if code == _CODE_GATE:
            return new, RlsStep(False, REJECT_GATE, innov, innov_sigma)
        return new, RlsStep(True, None, innov, innov_sigma)

    def walk_start(self, meas: RangeMeasurements, fix: Fix | None) -> tuple[Fix, int, NDArray[np.int64]]:
        """Where tracking a recorded walk starts: the fix (``fix``, else a multilateration over the first
        ``init_window_s`` seconds in which enough anchors answered), the index of the first range at or after its
        window, and the index of the last range of each output epoch from there."""
        if len(meas) == 0:
            raise InputError("no measurements to track")
        meas.check_anchors(self.anchors)
        if fix is None:
            fix = initial_fix(meas, self.anchors, height_m=self.height_at(float(meas.t_s[0])),
                              window_s=self.config.init_window_s)
        k0 = int(np.searchsorted(meas.t_s, fix.t_start_s, side="left"))
        if k0 >= len(meas):
            raise InputError("no ranges after the initial fix's window")
        epochs = group_epochs(meas.t_s[k0:], meas.anchor_idx[k0:], epoch_s=self.config.output_epoch_s)
        return fix, k0, epochs.start[1:] - 1 + k0

    def run(self, meas: RangeMeasurements, *, fix: Fix | None = None,
            picker: Callable[[RangeMeasurements], RangePicker] | None = None) -> RlsResult:
        """Track a recorded walk. Starts from ``fix``, else from a multilateration over the first
        ``init_window_s`` seconds of the ranges themselves in which enough anchors answered; ranges before that
        window are not used. One estimate per ``output_epoch_s``: the state after the last range of the epoch, at
        that range's time. picker: makes the per-range :data:`RangePicker` for the ranges the filter takes (from
        the fix's window on)."""
        fix, k0, last = self.walk_start(meas, fix)
        n = len(meas)
        flt = _Filter.from_state(self, self.initial_state(float(meas.t_s[k0]), fix))
        code = np.full(n, _CODE_BEFORE_FIX, dtype=np.int8)
        used = meas.select(slice(k0, n))
        p_out, c_out = self._track(flt, used, last - k0, code[k0:], None if picker is None else picker(used))
        accepted = code == 0
        rejected = count_codes(code, _CODE_NAMES)
        if rejected:
            log.info("RLS rejected %s of %d ranges", rejected, n)
        return RlsResult(TrackEstimate(meas.t_s[last], p_out, c_out), accepted, rejected, fix)

    def _track(
        self, flt: "_Filter", meas: RangeMeasurements, last: NDArray[np.int64], code_out: NDArray[np.int8],
        pick: RangePicker | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Run ``flt`` over every range of ``meas``; write each range's code into ``code_out``; return the position
        (E, 3) and covariance (E, 3, 3) after each range listed in ``last`` (increasing)."""
        r_cond, c_code = condition_arrays(meas.t_s, meas.anchor_idx, meas.range_m, n_anchors=len(self.anchors),
                                          config=self.config.conditioning)
        t_s = meas.t_s.tolist()
        idx = meas.anchor_idx.tolist()
        ax, ay, az = (self.anchors.p_site[meas.anchor_idx, j].tolist() for j in range(3))
        z_cond = [r if c == 0 else None for r, c in zip(r_cond.tolist(), c_code.tolist())]
        var = (meas.sigma_m * meas.sigma_m).tolist()
        # The tag's z at each range's time in 2-D mode (the state's time: times never go back within a walk).
        tag_z = (self._profile.at_many(np.maximum(meas.t_s, flt.t_s)).tolist() if self._profile is not None
                 else [self.config.height_m or 0.0] * len(meas))
        out_at = np.zeros(len(meas), dtype=bool)
        out_at[last] = True
        codes, rows, _, _ = flt.sweep(t_s, (ax, ay, az), z_cond, var, tag_z, idx, out_at.tolist(), pick)
        codes = [g or c for g, c in zip(codes, c_code.tolist())]
        code_out[:] = codes
        table = np.asarray(rows, dtype=np.float64).reshape(len(rows), 9)
        cov = np.zeros((len(rows), 3, 3))
        iu = np.triu_indices(3)
        cov[:, iu[0], iu[1]] = table[:, 3:]
        cov[:, iu[1], iu[0]] = table[:, 3:]
        return table[:, :3].copy(), cov


class RlsTracker:
    """One tag's RLS in flight, one range at a time, for the live path: the filter stays in Python floats between
    ranges, so a range costs the sweep of eqs. 3-5 and no state object (:meth:`Rls.update` builds an
    :class:`RlsState` and its arrays per range: two thirds of a live range's RLS time). The same arithmetic as
    :meth:`Rls.update`, range for range; :meth:`state` gives the state it has reached."""

    def __init__(self, rls: Rls, state: RlsState) -> None:
        self._rls = rls
        self._flt = _Filter.from_state(rls, state)
        self._cond = state.conditioning
        self._planar = rls.dim == 2

    @property
    def t_s(self) -> float:
        return self._flt.t_s

    def update(self, t_s: float, anchor_idx: int, range_m: float, sigma_m: float) -> None:
        """Predict to ``t_s`` and take one range to anchor ``anchor_idx`` (sigma_m > 0), as :meth:`Rls.update`."""
        rls, flt = self._rls, self._flt
        t = float(t_s)
        self._cond, cond = rls._conditioner.step(self._cond, t, int(anchor_idx), float(range_m))
        if cond.range_m is not None and not sigma_m > 0:
            raise InputError(f"sigma_m must be positive, got {sigma_m}")
        tag_z = rls.height_at(max(t, flt.t_s))
        flt.sweep([t], rls._anchor_xyz[anchor_idx], [cond.range_m], [float(sigma_m) ** 2],
                  [0.0 if tag_z is None else tag_z], [int(anchor_idx)], [False])

    def position(self) -> NDArray[np.float64]:
        """(3,) m, site frame (z the known height in 2-D mode)."""
        x0, x1, x2 = self._flt.x
        if self._planar:
            z = self._rls.height_at(self._flt.t_s)
            return np.array([x0, x1, 0.0 if z is None else z])
        return np.array([x0, x1, x2])

    def cov_site(self) -> NDArray[np.float64]:
        """(3, 3) m^2, zero z row and column in 2-D mode."""
        a, b, c, d, e, f = self._flt.p
        return np.array([[a, b, c], [b, d, e], [c, e, f]])

    def cov_diag(self) -> NDArray[np.float64]:
        """(3,) m^2: :meth:`cov_site`'s diagonal (z 0 in 2-D mode)."""
        p = self._flt.p
        return np.array([p[0], p[3], p[5]])

    def state(self) -> RlsState:
        flt = self._flt
        return RlsState(flt.t_s, flt.x_array(), flt.cov_array(), self._cond, tuple(flt.counts))


# (range index, anchor index, time s, predicted distance m, its variance m^2) -> (range m, variance m^2)
RangePicker = Callable[[int, int, float, float, float], tuple[float, float]]


class _Filter:
    """One tag's RLS state in Python floats: position x, covariance P as its upper triangle (xx, xy, xz, yy, yz,
    zz), time and the per-anchor gate counts. In 2-D mode the z entries stay 0 and the Jacobian's z part is 0, so
    the 3-D formulas give the 2-D filter exactly."""

    __slots__ = ("t_s", "x", "p", "counts", "planar", "psd", "gate", "max_rejects", "widen_min")

    def __init__(self, rls: Rls, t_s: float, x: list[float], p: list[float], counts: list[int]) -> None:
        self.t_s, self.x, self.p, self.counts = t_s, x, p, counts
        self.planar = rls.dim == 2
        cfg = rls.config
        self.psd, self.gate, self.max_rejects = cfg.process_psd_m2_s, cfg.gate_sigma, cfg.max_gate_rejects
        self.widen_min = cfg.init_sigma_m**2

    @classmethod
    def from_state(cls, rls: Rls, state: RlsState) -> "_Filter":
        x = state.x.tolist()
        c = state.cov.tolist()
        if c[0][1] != c[1][0] or (rls.dim == 3 and (c[0][2] != c[2][0] or c[1][2] != c[2][1])):
            c = (0.5 * (state.cov + state.cov.T)).tolist()  # a covariance given from outside, rounded unevenly
        if rls.dim == 2:
            x.append(0.0)
            p = [c[0][0], c[0][1], 0.0, c[1][1], 0.0, 0.0]
        else:
            p = [c[0][0], c[0][1], c[0][2], c[1][1], c[1][2], c[2][2]]
        counts = list(state.gate_rejects) or [0] * len(rls.anchors)
        return cls(rls, state.t_s, x, p, counts)

    def x_array(self) -> NDArray[np.float64]:
        return np.array(self.x[:2] if self.planar else self.x)

    def cov_array(self) -> NDArray[np.float64]:
        a, b, c, d, e, f = self.p
        if self.planar:
            return np.array([[a, b], [b, d]])
        return np.array([[a, b, c], [b, d, e], [c, e, f]])

    def sweep(
        self, t_s: list[float], anchor_xyz: tuple[list[float], list[float], list[float]], z_m: list[float | None],
        var_m2: list[float], tag_z: list[float], anchor_idx: list[int], out_at: list[bool],
        pick: RangePicker | None = None,
    ) -> tuple[list[int], list[tuple[float, ...]], float, float]:
        """Take ranges one after the other: predict to each ``t_s``, then the conditioned range ``z_m`` (None:
        conditioning rejected it; predict only) to the anchor at ``anchor_xyz``, variance ``var_m2``; ``tag_z`` is
        the known height in 2-D mode. ``pick``: per range the range and variance to take instead, from the
        predicted distance and its variance (the class-aware RLS, :mod:`fusion.nlos`). Returns per range its code (0 accepted or predict-only, _CODE_GATE gated
        out), the (x, y, z, P triangle) rows after the ranges flagged in ``out_at``, and the last range's
        innovation and its sigma. All in locals: this loop is the RLS's whole cost."""
        a, b, c, d, e, f = self.p
        x0, x1, x2 = self.x
        t_prev, counts, planar = self.t_s, self.counts, self.planar
        psd, gate, max_rejects, widen_min = self.psd, self.gate, self.max_rejects, self.widen_min
        codes = [0] * len(t_s)
        rows: list[tuple[float, ...]] = []
        innov = innov_sigma = math.nan
        for k, (t, ax, ay, az, z, zt, i) in enumerate(zip(t_s, *anchor_xyz, z_m, tag_z, anchor_idx)):
            if t > t_prev:
                q = psd * (t - t_prev)
                a += q
                d += q
                if not planar:
                    f += q
                t_prev = t
            if z is not None:
                gated = False
                dx, dy, dz = x0 - ax, x1 - ay, (zt if planar else x2) - az
                dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                if dist < _MIN_DISTANCE_M:
                    h0, h1, h2 = 1.0, 0.0, 0.0
                else:
                    h0, h1, h2 = dx / dist, dy / dist, (0.0 if planar else dz / dist)
                u0, u1, u2 = a * h0 + b * h1 + c * h2, b * h0 + d * h1 + e * h2, c * h0 + e * h1 + f * h2
                s = h0 * u0 + h1 * u1 + h2 * u2
                if pick is None:
                    vk = var_m2[k]
                else:
                    z, vk = pick(k, i, t, dist, s)
                s += vk
                innov = z - dist
                innov_sigma = math.sqrt(s)
                if gate is not None and abs(innov) > gate * innov_sigma:
                    n_rej = counts[i] + 1
                    if n_rej < max_rejects:
                        counts[i] = n_rej
                        codes[k] = _CODE_GATE
                        gated = True
                    else:
                        # Lost track: the filter was too sure of itself. Widen it by the size of the miss so that
                        # the ranges that follow pass the gate and pull it back, instead of one in max_gate_rejects.
                        w = max(widen_min, innov * innov)
                        a += w
                        d += w
                        if not planar:
                            f += w
                        u0, u1, u2 = a * h0 + b * h1 + c * h2, b * h0 + d * h1 + e * h2, c * h0 + e * h1 + f * h2
                        s = h0 * u0 + h1 * u1 + h2 * u2 + vk
                if not gated:
                    k0, k1, k2 = u0 / s, u1 / s, u2 / s
                    x0, x1, x2 = x0 + k0 * innov, x1 + k1 * innov, x2 + k2 * innov
                    a, b, c, d, e, f = a - k0 * u0, b - k0 * u1, c - k0 * u2, d - k1 * u1, e - k1 * u2, f - k2 * u2
                    counts[i] = 0
            if out_at[k]:
                rows.append((x0, x1, zt if planar else x2, a, b, c, d, e, f))
        self.p, self.x, self.t_s = [a, b, c, d, e, f], [x0, x1, x2], t_prev
        return codes, rows, innov, innov_sigma
