"""Where the live path meets ``models`` (the cascade, as a :class:`Corrector`) and ``fusion`` (the estimators, as
:class:`Estimator` factories). The only module of ``app.live`` that imports either."""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.live.pipeline import (
    Correction,
    Corrector,
    EstimatorFactory,
    PassThroughCorrector,
    PositionEstimate,
    RangeMeasurement,
    SmootherFactory,
)
from calib.errors import InputError
from calib.site import Site
from fusion.localize import site_anchors
from fusion.multilateration import Fix, initial_fix
from fusion.rls import Rls, RlsConfig, RlsState
from fusion.smoother import FixedLagSmoother, SmootherConfig
from fusion.types import Anchors, RangeMeasurements
from models.artifact import load_model
from models.cascade import CascadeModel

log = logging.getLogger(__name__)

RAW_MODEL = "raw"  # ``--model raw``: no correction, every range taken as LoS
_MIN_EPOCH_STEP_S = 1e-3


class CascadeCorrector:
    """The trained cascade (numpy inference, no torch) as a :class:`Corrector`: p(LoS), the corrected range under
    the model's own ``combine`` rule and its sigma. A reading lacking a feature the model uses gives NaN."""

    def __init__(self, model: CascadeModel, *, name: str = "cascade") -> None:
        self.model = model
        self._name = name
        # The one-reading path reuses buffers inside the model; tags on other threads share the model.
        self._lock = threading.Lock()

    @property
    def name(self) -> str:
        return self._name

    def correct(
        self,
        *,
        anchor: NDArray,
        range_m: NDArray[np.float64],
        rss_dbm: NDArray[np.float64],
        fppl_dbm: NDArray[np.float64],
    ) -> Correction:
        r = np.asarray(range_m, dtype=np.float64).reshape(-1)
        if len(r) == 1:
            with self._lock:
                c = self.model.predict_one(float(r[0]), float(rss_dbm[0]), float(fppl_dbm[0]))
            return Correction(np.array([c.p_los]), np.array([c.range_m]), np.array([c.sigma_m]))
        cols = {"range_m": r, "rss_dbm": np.asarray(rss_dbm, dtype=np.float64).reshape(-1),
                "fppl_dbm": np.asarray(fppl_dbm, dtype=np.float64).reshape(-1)}
        cols["pm_db"] = cols["rss_dbm"] - cols["fppl_dbm"]
        out = self.model.predict(np.column_stack([cols[f] for f in self.model.features]))
        return Correction(out.p_los, out.range_m, out.sigma_m)


def load_corrector(model: str) -> Corrector:
    """The corrector for ``--model``: a model file (``oluc train``'s), or ``raw`` for ranges as the radio reports
    them. A missing, corrupt or foreign file is a ModelError naming it."""
    if model == RAW_MODEL:
        return PassThroughCorrector()
    path = Path(model)
    if not path.exists():
        raise InputError(f"no such model file (give a trained model, or '{RAW_MODEL}' for uncorrected ranges)",
                         path=model)
    cascade = load_model(path)
    log.info("model %s: features %s, combine %s", path, ", ".join(cascade.features), cascade.combine)
    return CascadeCorrector(cascade, name=path.name)


class _StartBuffer:
    """Ranges held until an estimator can start, and the range-only fix it starts from.

    The fix is a multilateration over the first full round of anchors: once every site anchor has answered, or one
    answers a second time, or ``max_window_s`` has passed, with enough distinct anchors (dim + 1), over the buffered
    ranges of the newest ``max_window_s``. A round rather than a fixed second: a tag polls its anchors every 0.1 s or
    so, and every range of the wait runs through the estimator at once when it starts, delaying the lines behind.

    The multilateration (tens of milliseconds: several Gauss-Newton starts) runs on a thread of its own while the
    ranges of one more round come in (as many ranges as it heard anchors), and :meth:`add` hands the fix over at the
    range that completes that round, waiting for it only if it is not done yet. The hand-over point depends on the
    ranges alone, never on the thread's timing, so a run gives the same estimates however fast it is fed.
    """

    def __init__(self, anchors: Anchors, *, height_m: float | None, max_window_s: float,
                 max_buffer_s: float = 10.0) -> None:
        self._anchors = anchors
        self._height_m = height_m
        self._max_window_s = max_window_s
        self._max_buffer_s = max_buffer_s
        self._need = min((3 if height_m is None else 2) + 1, len(anchors))
        self.items: deque[tuple[float, int, float, float]] = deque()  # (t_s, anchor_idx, range_m, sigma_m)
        self._job: Future[Fix] | None = None
        self._job_items = 0  # ranges the job's fix is taken over (the oldest in ``items``)
        self._job_wait = 0  # ranges to buffer before the hand-over: one round, one per anchor the fix heard
        self._since_job = 0

    def add(self, t_s: float, idx: int, range_m: float, sigma_m: float) -> Fix | None:
        """Buffer one range; the fix once it is ready to start from (then ``items`` holds every range to run through
        the estimator from it, oldest first), else None."""
        if self._job is not None:
            self.items.append((t_s, idx, range_m, sigma_m))
            self._since_job += 1
            if self._since_job < self._job_wait:
                return None
            job, self._job = self._job, None
            try:
                return job.result()
            except Exception:
                for _ in range(self._job_items):  # the next round tries afresh
                    self.items.popleft()
                raise
        again = any(b[1] == idx for b in self.items)
        self.items.append((t_s, idx, range_m, sigma_m))
        # Anchors that never answer must not grow the buffer without bound.
        while self.items and self.items[0][0] < t_s - self._max_buffer_s:
            self.items.popleft()
        heard = {b[1] for b in self.items}
        if len(heard) < self._need:
            return None
        if not (again or len(heard) == len(self._anchors) or t_s - self.items[0][0] >= self._max_window_s):
            return None
        while self.items[0][0] < t_s - self._max_window_s:
            self.items.popleft()
        if len({b[1] for b in self.items}) < self._need:
            return None  # the anchors that made up the number answered before the window
        snapshot = list(self.items)
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="live-start-fix")
        self._job = pool.submit(self._fix, snapshot)
        pool.shutdown(wait=False)  # the thread ends with the job
        self._job_items = len(snapshot)
        self._job_wait = len({b[1] for b in snapshot})
        self._since_job = 0
        return None

    def _fix(self, items: list[tuple[float, int, float, float]]) -> Fix:
        t = np.array([b[0] for b in items])
        meas = RangeMeasurements.create(t_s=t, anchor_idx=np.array([b[1] for b in items], dtype=np.int64),
                                        range_m=[b[2] for b in items], sigma_m=np.array([b[3] for b in items]))
        return initial_fix(meas, self._anchors, height_m=self._height_m, window_s=float(t[-1] - t[0]))


class LiveRls:
    """fusion's RLS one range at a time, for one tag.

    Until it has a start it buffers ranges (:class:`_StartBuffer`: a fix over the first full round of anchors, at
    most ``init_window_s``, handed over a round later); then the buffered ranges run through the filter from that
    fix, as ``Rls.run(meas, fix=fix)`` does offline. From then on every range gives an estimate, accepted or rejected
    by the filter's own rules.
    """

    def __init__(self, rls: Rls) -> None:
        self._rls = rls
        self._index = {a: i for i, a in enumerate(rls.anchors.ids)}
        self._start = _StartBuffer(rls.anchors, height_m=rls.config.height_m,
                                   max_window_s=rls.config.init_window_s)
        self._state: RlsState | None = None

    def update(self, m: RangeMeasurement) -> PositionEstimate | None:
        idx = self._index[m.anchor]
        if self._state is None:
            fix = self._start.add(m.t_host_s, idx, m.range_m, m.sigma_m)
            if fix is None:
                return None
            state = self._rls.initial_state(self._start.items[0][0], fix)
            for t_s, i, r, s in self._start.items:
                state, _ = self._rls.update(state, t_s, i, r, s)
            self._start.items.clear()
        else:
            state, _ = self._rls.update(self._state, m.t_host_s, idx, m.range_m, m.sigma_m)
        self._state = state
        return PositionEstimate(state.t_s, self._rls.position(state), np.diag(self._rls.cov_site(state)).copy())


class LiveSmoother:
    """fusion's fixed-lag smoother (GTSAM, ISAM2) fed one range at a time, for one tag.

    Ranges collect into epochs as :func:`fusion.types.group_epochs` forms them (a new epoch ``epoch_s`` after the
    first range of the current one, or when an anchor answers twice). An epoch is smoothed as soon as every anchor
    has answered in it, else when the range that opens the next one arrives (its estimate then comes one range
    late); the last epoch of a run stays open unless complete.

    It starts from the ``prior`` it is handed, the per-range estimator's estimate (no multilateration of its own),
    over the ranges of the newest ``start_window_s`` before it, and after a failure starts afresh the same way. At
    most one epoch is smoothed per range: ranges waiting in a backlog (the start's, or several epochs' worth) are
    caught up an epoch per range, so no line waits for more than one smoother update.
    """

    def __init__(self, anchors: Anchors, *, config: SmootherConfig, start_window_s: float = 1.0) -> None:
        self._anchors = anchors
        self._config = config
        self._index = {a: i for i, a in enumerate(anchors.ids)}
        self._start_window_s = start_window_s
        self._span_s = config.epoch_s * (1.0 - 1e-9)  # as group_epochs: rounds epoch_s apart must not merge
        self._fls: FixedLagSmoother | None = None
        self._backlog: deque[tuple[float, int, float, float]] = deque()  # ranges not yet in an epoch
        self._epoch: list[tuple[float, int, float, float]] = []
        self._epoch_anchors: set[int] = set()
        self._t_prev_s = -math.inf

    def update(self, m: RangeMeasurement, prior: PositionEstimate | None = None) -> PositionEstimate | None:
        t_s = m.t_host_s
        self._backlog.append((t_s, self._index[m.anchor], m.range_m, m.sigma_m))
        if self._fls is None:
            while self._backlog[0][0] < t_s - self._start_window_s:
                self._backlog.popleft()
            if prior is None:
                return None
            self._fls = FixedLagSmoother(self._anchors, config=self._config, fix=self._start_fix(prior))
        return self._advance(self._fls)

    def _start_fix(self, prior: PositionEstimate) -> Fix:
        # The smoother's first-epoch prior and linearisation point; its own weak prior sigma (first_sigma_m) applies.
        cov = np.diag(prior.cov_site) if prior.cov_site is not None else np.full((3, 3), np.inf)
        return Fix(np.asarray(prior.p_tag_site, dtype=np.float64).copy(), cov, math.nan, 0, True,
                   len({b[1] for b in self._backlog}), prior.t_host_s, self._backlog[0][0])

    def _advance(self, fls: FixedLagSmoother) -> PositionEstimate | None:
        """Move backlog ranges into epochs until one epoch is smoothed (its estimate returned) or the backlog is
        empty (None)."""
        while self._backlog:
            t_s, idx, _, _ = self._backlog[0]
            if self._epoch and (t_s - self._epoch[0][0] >= self._span_s or idx in self._epoch_anchors):
                return self._close(fls)  # this range opens the next epoch: it stays in the backlog
            self._epoch.append(self._backlog.popleft())
            self._epoch_anchors.add(idx)
            if self._config.epoch_s > 0 and len(self._epoch_anchors) == len(self._anchors):
                return self._close(fls)  # every anchor is in: the next range opens a new epoch whatever it is
        return None

    def _close(self, fls: FixedLagSmoother) -> PositionEstimate | None:
        ep = np.array(self._epoch)
        self._epoch = []
        self._epoch_anchors = set()
        # Lines that arrive in one read share a receive time, so two epochs can have the same time; a zero time step
        # makes the motion factor singular. A millisecond apart is as good as simultaneous for a walker.
        t_s = max(float(ep[:, 0].mean()), self._t_prev_s + _MIN_EPOCH_STEP_S)
        try:
            est = fls.update(t_s, ep[:, 1].astype(np.int64), ep[:, 2], ep[:, 3])
        except RuntimeError as exc:
            # ISAM2 keeps half an update it could not solve: start afresh (from the next prior) rather than feed a
            # broken graph. This epoch's ranges go with it.
            log.warning("smoother failed at t=%.3f s (%s); restarting it", t_s, str(exc).strip().splitlines()[0])
            self._fls = None
            self._t_prev_s = -math.inf
            return None
        self._t_prev_s = t_s
        cov = None if est.cov_site is None else np.diag(est.cov_site).copy()
        return PositionEstimate(est.t_s, est.p_site, cov)


def estimator_factory(site: Site) -> EstimatorFactory:
    """Per tag, a fresh RLS on ``site`` (2-D at the tag's height where the site gives one)."""
    anchors = site_anchors(site)

    def make(tag: str) -> LiveRls:
        return LiveRls(Rls(anchors, config=RlsConfig(height_m=site.tag_height_m(tag))))

    return make


def smoother_factory(site: Site) -> SmootherFactory:
    """Per tag, a fresh fixed-lag smoother on ``site`` (fusion's default options, 2-D where the site says)."""
    anchors = site_anchors(site)

    def make(tag: str) -> LiveSmoother:
        return LiveSmoother(anchors, config=SmootherConfig(height_m=site.tag_height_m(tag)))

    return make
