"""The RLS of many tags at once: every tag's state in arrays, one range of each of several tags per step, eqs. 3-5
in numpy over the tags (:mod:`fusion.rls` has the scalar filter and the equations).

A live gateway carries tens of tags; their ranges come interleaved, so a batch of lines holds about one range of
each. :class:`RlsBank` takes such a round in one call: the predict, the linearised range, the innovation gate (with
its per-anchor reject counts and the widening on a lost track) and the update, each one array operation over the
tags of the round. The range conditioning in front (:mod:`fusion.conditioning`: a few tuple operations per range) stays
per tag. The arithmetic is the scalar filter's, operation for operation: the tests hold the two to the same states.

All tags of a bank share the anchors and the options of one :class:`~fusion.rls.RlsConfig` but for the height:
each slot is 3-D or 2-D at its own constant known height (a height profile is for recorded walks and takes the
scalar filter).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, TypeVar

import numpy as np
from numpy.typing import NDArray

from fusion.conditioning import ConditioningState
from fusion.rls import Rls, RlsState
from fusion.types import Anchors

_MIN_DISTANCE_M = 1e-9  # as fusion.rls: below it the range's direction is undefined
# Below this many tags a round costs less tag by tag than as ~60 array operations of ~1-2 us each (measured: a round
# of one tag 200 us as arrays, 10 us in floats; break-even near 12).
SMALL_ROUND = 8
T = TypeVar("T", bound=np.generic)


class _Row(NamedTuple):
    """One slot's values for a step in floats: mode, known height m, x (3,) m, p (6,) m^2, t s, the anchor's
    position (3,) m, and that anchor's gate-reject count."""

    planar: bool
    z_m: float
    x: list[float]
    p: list[float]
    t_s: float
    a_xyz: list[float]
    gate_count: int


class RlsBank:
    """Slots of RLS states (``add``), updated a round at a time (``update``). Shapes: x (K, 3) m, site frame (z 0 in
    2-D mode); p (K, 6) m^2, the covariance's upper triangle (xx, xy, xz, yy, yz, zz); t (K,) s."""

    def __init__(self, rls: Rls, *, capacity: int = 16, small_round: int = SMALL_ROUND) -> None:
        # small_round: a round of at most this many tags steps tag by tag in Python floats (the same operations,
        # the same results), below the fixed cost of the array operations
        self._small_round = small_round
        self._rls = rls
        self._config = dataclasses.replace(rls.config, height_m=None, height_profile=None)
        self.anchors: Anchors = rls.anchors
        self._a_xyz = np.asarray(rls.anchors.p_site, dtype=np.float64)
        self._conditioner = rls._conditioner
        self._n = 0
        self._cond: list[ConditioningState] = []
        # empty until _grow gives them room
        self.x: NDArray[np.float64] = np.zeros((0, 3))
        self.p: NDArray[np.float64] = np.zeros((0, 6))
        self.t: NDArray[np.float64] = np.zeros(0)
        self.z_m: NDArray[np.float64] = np.zeros(0)
        self.planar: NDArray[np.bool_] = np.zeros(0, dtype=np.bool_)
        self.counts: NDArray[np.int64] = np.zeros((0, len(self.anchors)), dtype=np.int64)
        self._grow(max(capacity, 1))

    def _grow(self, capacity: int) -> None:
        n = self._n

        def more(a: NDArray[T], width: int | None = None) -> NDArray[T]:
            out = np.zeros((capacity,) if width is None else (capacity, width), dtype=a.dtype)
            out[:n] = a[:n]
            return out

        self.x = more(self.x, 3)
        self.p = more(self.p, 6)
        self.t = more(self.t)
        self.z_m = more(self.z_m)
        self.planar = more(self.planar)
        self.counts = more(self.counts, len(self.anchors))

    def __len__(self) -> int:
        return self._n

    def add(self, rls: Rls, state: RlsState) -> int:
        """A tag's slot, starting from ``state`` of ``rls`` (same anchors and options as the bank's but for a
        constant height). ValueError for another configuration or a height profile."""
        if rls.anchors.ids != self.anchors.ids or not np.array_equal(rls.anchors.p_site, self._a_xyz):
            raise ValueError("a tag of an RlsBank must have the bank's anchors")
        if rls.config.height_profile is not None:
            raise ValueError("an RlsBank slot has a constant height; a height profile takes the scalar RLS")
        if dataclasses.replace(rls.config, height_m=None) != self._config:
            raise ValueError("a tag of an RlsBank must have the bank's RLS options (its height apart)")
        if self._n == len(self.t):
            self._grow(2 * len(self.t))
        k = self._n
        c = 0.5 * (state.cov + state.cov.T)
        planar = rls.dim == 2
        self.planar[k] = planar
        self.z_m[k] = (rls.config.height_m or 0.0) if planar else 0.0
        if planar:
            self.x[k] = (state.x[0], state.x[1], 0.0)
            self.p[k] = (c[0, 0], c[0, 1], 0.0, c[1, 1], 0.0, 0.0)
        else:
            self.x[k] = state.x
            self.p[k] = (c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2])
        self.t[k] = state.t_s
        self.counts[k] = list(state.gate_rejects) or 0
        self._cond.append(state.conditioning)
        self._n += 1
        return k

    def update(self, slots: NDArray[np.int64], t_s: NDArray[np.float64], anchor_idx: NDArray[np.int64],
               range_m: NDArray[np.float64], sigma_m: NDArray[np.float64]) -> None:
        """One range for each of ``slots`` (distinct), all (M,): predict each to its ``t_s``, then take the range
        as the scalar filter does. ValueError for repeated slots or a sigma that is not > 0 on a range taken."""
        s = np.asarray(slots, dtype=np.int64)
        slot_list = s.tolist()
        if len(set(slot_list)) != len(slot_list):
            raise ValueError("RlsBank.update takes one range per slot")
        if len(slot_list) <= self._small_round:
            self.update_few(slot_list, np.asarray(t_s, dtype=np.float64).tolist(),
                            np.asarray(anchor_idx, dtype=np.int64).tolist(),
                            np.asarray(range_m, dtype=np.float64).tolist(),
                            np.asarray(sigma_m, dtype=np.float64).tolist())
            return
        t = np.asarray(t_s, dtype=np.float64)
        idx = np.asarray(anchor_idx, dtype=np.int64)
        z = self._condition(s, t, idx, np.asarray(range_m, dtype=np.float64))
        var = np.asarray(sigma_m, dtype=np.float64) ** 2
        ok = ~np.isnan(z)
        if np.any(ok & ~(var > 0)):
            raise ValueError("sigma_m must be positive")
        self._sweep(s, t, idx, z, var, ok)

    @property
    def small_round(self) -> int:
        """Rounds of at most this many tags step tag by tag (:meth:`update_few`)."""
        return self._small_round

    def update_few(self, slots: list[int], t_s: list[float], anchor_idx: list[int], range_m: list[float],
                   sigma_m: list[float]) -> None:
        """:meth:`update` for a small round given as lists (distinct slots, not checked here), tag by tag in Python
        floats: the same operations and results, without the fixed cost of the array operations."""
        c = self._conditioner.config
        stateless = c.smoothing_window == 1 and c.max_rate_mps is None
        zs = []
        for k, t, i, r, sig in zip(slots, t_s, anchor_idx, range_m, sigma_m):
            if stateless:
                z = math.nan if r <= c.min_range_m or (c.max_range_m is not None and r > c.max_range_m) else r
            else:
                self._cond[k], cond = self._conditioner.step(self._cond[k], t, i, r)
                z = math.nan if cond.range_m is None else cond.range_m
            if not math.isnan(z) and not sig * sig > 0:
                raise ValueError("sigma_m must be positive")
            zs.append(z)
        self._step_few(slots, t_s, anchor_idx, zs, [sig * sig for sig in sigma_m])

    def position(self, slot: int) -> NDArray[np.float64]:
        """(3,) m, site frame, of one slot (z the known height in 2-D mode)."""
        p = self.x[slot].copy()
        if self.planar[slot]:
            p[2] = self.z_m[slot]
        return p

    def _condition(self, s: NDArray[np.int64], t: NDArray[np.float64], idx: NDArray[np.int64],
                   r: NDArray[np.float64]) -> NDArray[np.float64]:
        """The conditioned ranges (NaN: rejected). Without smoothing and the rate rule a range's fate is its own
        (the range limits), so a round is one array operation; else each tag's anchors' histories step in turn."""
        c = self._conditioner.config
        if c.smoothing_window == 1 and c.max_rate_mps is None:
            bad = r <= c.min_range_m
            if c.max_range_m is not None:
                bad |= r > c.max_range_m
            return np.where(bad, np.nan, r)
        z = np.empty(len(s))
        for j, (k, tj, i, rj) in enumerate(zip(s.tolist(), t.tolist(), idx.tolist(), r.tolist())):
            self._cond[k], cond = self._conditioner.step(self._cond[k], tj, i, rj)
            z[j] = np.nan if cond.range_m is None else cond.range_m
        return z

    def _sweep(self, s: NDArray[np.int64], t: NDArray[np.float64], idx: NDArray[np.int64], z: NDArray[np.float64],
               var: NDArray[np.float64], ok: NDArray[np.bool_]) -> None:
        cfg = self._config
        planar, zt = self.planar[s], self.z_m[s]
        x0, x1, x2 = self.x[s].T  # one gather each, then the columns as views
        a, b, c, d, e, f = self.p[s].T
        t_prev = self.t[s]
        q = np.where(t > t_prev, cfg.process_psd_m2_s * (t - t_prev), 0.0)
        a, d = a + q, d + q
        f = np.where(planar, f, f + q)
        t_prev = np.maximum(t, t_prev)
        ax, ay, az = (self._a_xyz[idx, j] for j in range(3))
        dx, dy, dz = x0 - ax, x1 - ay, np.where(planar, zt, x2) - az
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        small = dist < _MIN_DISTANCE_M
        safe = np.where(small, 1.0, dist)
        h0 = np.where(small, 1.0, dx / safe)
        h1 = np.where(small, 0.0, dy / safe)
        h2 = np.where(small | planar, 0.0, dz / safe)
        innov = np.where(ok, z - dist, 0.0)
        u0, u1, u2 = a * h0 + b * h1 + c * h2, b * h0 + d * h1 + e * h2, c * h0 + e * h1 + f * h2
        sv = h0 * u0 + h1 * u1 + h2 * u2 + var
        count = self.counts[s, idx]
        gated = np.zeros(len(s), dtype=bool)
        if cfg.gate_sigma is not None:
            miss = ok & (np.abs(innov) > cfg.gate_sigma * np.sqrt(sv))
            gated = miss & (count + 1 < cfg.max_gate_rejects)
            widen = miss & ~gated  # lost track: widen by the miss (see fusion.rls)
            if widen.any():
                w = np.where(widen, np.maximum(cfg.init_sigma_m**2, innov * innov), 0.0)
                a, d = np.where(widen, a + w, a), np.where(widen, d + w, d)
                f = np.where(widen & ~planar, f + w, f)
                u0, u1, u2 = a * h0 + b * h1 + c * h2, b * h0 + d * h1 + e * h2, c * h0 + e * h1 + f * h2
                sv = h0 * u0 + h1 * u1 + h2 * u2 + var
        take = ok & ~gated
        k0, k1, k2 = (np.where(take, u / sv, 0.0) for u in (u0, u1, u2))
        self.x[s] = np.column_stack((x0 + k0 * innov, x1 + k1 * innov, x2 + k2 * innov))
        self.p[s] = np.column_stack((a - k0 * u0, b - k0 * u1, c - k0 * u2, d - k1 * u1, e - k1 * u2, f - k2 * u2))
        self.t[s] = t_prev
        self.counts[s, idx] = np.where(gated, count + 1, np.where(take, 0, count))

    def _step_few(self, ks: list[int], ts: list[float], idxs: list[int], zs: list[float], vs: list[float]) -> None:
        """:meth:`_sweep` tag by tag in Python floats, operation for operation (z NaN: rejected, predict only); the
        slots' rows are read and written back in one array operation each."""
        planar_l, zt_l = self.planar[ks].tolist(), self.z_m[ks].tolist()
        x_l, p_l, t_l = self.x[ks].tolist(), self.p[ks].tolist(), self.t[ks].tolist()
        a_l = self._a_xyz[idxs].tolist()
        cnt_l = self.counts[ks, idxs].tolist()
        for row in range(len(ks)):
            slot = _Row(planar_l[row], zt_l[row], x_l[row], p_l[row], t_l[row], a_l[row], cnt_l[row])
            x_l[row], p_l[row], t_l[row], cnt_l[row] = self._step_one(slot, ts[row], zs[row], vs[row])
        self.x[ks], self.p[ks], self.t[ks], self.counts[ks, idxs] = x_l, p_l, t_l, cnt_l

    def _step_one(self, row: "_Row", t: float, z: float, var: float) -> tuple[list[float], list[float], float, int]:
        """One slot's step (its row's values in, the new x, p, t and gate count of its anchor out)."""
        cfg = self._config
        planar, zt, t_prev, count = row.planar, row.z_m, row.t_s, row.gate_count
        x0, x1, x2 = row.x
        a, b, c, d, e, f = row.p
        q = cfg.process_psd_m2_s * (t - t_prev) if t > t_prev else 0.0
        a, d = a + q, d + q
        if not planar:
            f = f + q
        t_prev = max(t, t_prev)
        ax, ay, az = row.a_xyz
        dx, dy, dz = x0 - ax, x1 - ay, (zt if planar else x2) - az
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        ok = not math.isnan(z)
        if dist < _MIN_DISTANCE_M:
            h0, h1, h2 = 1.0, 0.0, 0.0
        else:
            h0, h1, h2 = dx / dist, dy / dist, (0.0 if planar else dz / dist)
        innov = z - dist if ok else 0.0
        u0, u1, u2 = a * h0 + b * h1 + c * h2, b * h0 + d * h1 + e * h2, c * h0 + e * h1 + f * h2
        sv = h0 * u0 + h1 * u1 + h2 * u2 + var
        gated = False
        if cfg.gate_sigma is not None and ok and abs(innov) > cfg.gate_sigma * math.sqrt(sv):
            gated = count + 1 < cfg.max_gate_rejects
            if not gated:  # lost track: widen by the miss (see fusion.rls)
                w = max(cfg.init_sigma_m**2, innov * innov)
                a, d = a + w, d + w
                if not planar:
                    f = f + w
                u0, u1, u2 = a * h0 + b * h1 + c * h2, b * h0 + d * h1 + e * h2, c * h0 + e * h1 + f * h2
                sv = h0 * u0 + h1 * u1 + h2 * u2 + var
        take = ok and not gated
        k0, k1, k2 = (u0 / sv, u1 / sv, u2 / sv) if take else (0.0, 0.0, 0.0)
        return ([x0 + k0 * innov, x1 + k1 * innov, x2 + k2 * innov],
                [a - k0 * u0, b - k0 * u1, c - k0 * u2, d - k1 * u1, e - k1 * u2, f - k2 * u2], t_prev,
                count + 1 if gated else (0 if take else count))

    def positions(self, slots: NDArray[np.int64]) -> NDArray[np.float64]:
        """(M, 3) m, site frame (z the known height in 2-D mode)."""
        s = np.asarray(slots, dtype=np.int64)
        p = self.x[s].copy()
        p[:, 2] = np.where(self.planar[s], self.z_m[s], p[:, 2])
        return p

    def cov_diag(self, slots: NDArray[np.int64]) -> NDArray[np.float64]:
        """(M, 3) the covariance's diagonal, m^2 (z 0 in 2-D mode)."""
        return self.p[np.asarray(slots, dtype=np.int64)][:, [0, 3, 5]].copy()

    def cov_site(self, slot: int) -> NDArray[np.float64]:
        a, b, c, d, e, f = self.p[slot].tolist()
        return np.array([[a, b, c], [b, d, e], [c, e, f]])
