"""The RLS on filterpy, one numpy update per range: the reference :mod:`fusion.rls` is checked against.

This is the implementation the tracker had before it was rewritten in scalar arithmetic (issue 19). It stays so
that the tests can hold the fast one to it (same estimates to 1e-9, same rejections) and the benchmark can time
both on the same walk. It shares :class:`fusion.rls.Rls`'s models, options and state types; only ``predict``,
``update`` and ``run`` are its own.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update

from fusion.multilateration import Fix
from fusion.rls import REJECT_BEFORE_FIX, REJECT_GATE, RangePicker, Rls, RlsResult, RlsState, RlsStep
from fusion.types import RangeMeasurements, TrackEstimate

log = logging.getLogger(__name__)


class FilterpyRls(Rls):
    """:class:`Rls` with filterpy's predict and update (Joseph form) per range."""

    def predict(self, state: RlsState, t_s: float) -> RlsState:
        dt = max(float(t_s) - state.t_s, 0.0)
        q = self.config.process_psd_m2_s * dt
        x, cov = kf_predict(state.x, state.cov, F=np.eye(self.dim), Q=np.eye(self.dim) * q)
        return RlsState(max(float(t_s), state.t_s), x, cov, state.conditioning, state.gate_rejects)

    def update(
        self, state: RlsState, t_s: float, anchor_idx: int, range_m: float, sigma_m: float
    ) -> tuple[RlsState, RlsStep]:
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
            cov_prior = cov_prior + np.eye(self.dim) * max(self.config.init_sigma_m**2, innov * innov)
        z_lin = np.array([innov + float((h @ prior.x)[0])])
        x, cov = kf_update(prior.x, cov_prior, z_lin, r_cov, h)
        cov = 0.5 * (cov + cov.T)
        counts[anchor_idx] = 0
        new = RlsState(prior.t_s, np.asarray(x).reshape(-1), cov, cstate, tuple(counts))
        return new, RlsStep(True, None, innov, innov_sigma)

    def run(self, meas: RangeMeasurements, *, fix: Fix | None = None,
            picker: Callable[[RangeMeasurements], RangePicker] | None = None) -> RlsResult:
        """As :meth:`Rls.run`, one filterpy update per range; the ranges as given (``picker`` is the fast
        filter's alone: the reference has no per-range choice to hold it to)."""
        if picker is not None:
            raise ValueError("the filterpy reference takes no range picker")
        fix, k0, last = self.walk_start(meas, fix)
        n = len(meas)
        accepted = np.zeros(n, dtype=bool)
        rejected: dict[str, int] = {}
        if k0:
            rejected[REJECT_BEFORE_FIX] = k0
        state = self.initial_state(float(meas.t_s[k0]), fix)
        t_out = meas.t_s[last]
        p_out = np.empty((len(last), 3))
        c_out = np.empty((len(last), 3, 3))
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
