"""The estimators fed one range at a time (the live path): their start-up and their epochs.

:class:`RlsStream` starts from its own multilateration over the first full round of anchors; :class:`FixedLagStream`
starts from another estimator's estimate (its ``prior``) and groups ranges into epochs by the rule of
:func:`fusion.types.group_epochs`, so a live run and a replay of its recording make the same epochs.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import Sequence, cast

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from fusion.estimator import StreamFix
from fusion.multilateration import Fix, initial_fix, initial_fixes
from fusion.rls import Rls, RlsState, RlsTracker
from fusion.rls_bank import RlsBank
from fusion.smoother import FixedLagSmoother, SmootherConfig
from fusion.types import MIN_EPOCH_STEP_S, Anchors, Height, RangeMeasurements, epoch_span_s

log = logging.getLogger(__name__)

# A smoother that cannot start yet keeps at most this much of its ranges (its start takes the earliest window).
MAX_START_BACKLOG_S = 10.0

_Range = tuple[float, int, float, float]  # (t_s, anchor_idx, range_m, sigma_m)


class StartFixes:
    """The start fixes of many tags, solved together on the thread that needs the first of them
    (:func:`fusion.multilateration.initial_fixes`: every tag's solver steps in one array operation).

    A live gateway's tags start within a round of each other; a fix each, on threads, cost 2-4 ms of CPU apiece and
    held the GIL against the lines' thread (50 tags: a second of stalled lines on a loaded host). Here a
    :class:`StartBuffer` hands its request in (:meth:`submit`) and asks for the fix a round later; the requests
    are solved together once ``group`` of them wait, or when a fix is asked for, whichever comes first. Each fix is
    the one it gets alone, so when a request is solved changes nothing, and a tag's hand-over stays where its
    ranges put it."""

    def __init__(self, anchors: Anchors, *, group: int = 16) -> None:
        # group: once this many requests wait they are solved at once, so that 50 tags starting together cost
        # several short stalls of the lines rather than one long one at the first hand-over
        if group < 1:
            raise ValueError(f"group must be >= 1, got {group}")
        self._anchors = anchors
        self._group = group
        self._pending: list[_FixJob] = []
        self._solved: dict[tuple[object, ...], Fix | Exception] = {}  # the latest solves, by request
        self._lock = threading.Lock()

    def submit(self, items: list[_Range], height: Height) -> "_FixJob":
        job = _FixJob(self, _start_measurements(items), height.at(items[0][0]), items[-1][0] - items[0][0],
                      tuple(items))
        with self._lock:
            # The same ranges asked again (a tag's corrected and raw-range estimators under --model raw) are
            # solved once.
            job.outcome = self._solved.get(job.key)
            if job.outcome is None:
                self._pending.append(job)
            full = len(self._pending) >= self._group
        if full:
            self.solve()
        return job

    def solve(self) -> None:
        """Every fix asked for so far."""
        with self._lock:
            jobs, self._pending = self._pending, []
        if not jobs:
            return
        unique: dict[tuple[object, ...], _FixJob] = {}
        for job in jobs:
            unique.setdefault(job.key, job)
        firsts = list(unique.values())
        fixes = initial_fixes([(j.meas, j.height_m, j.window_s) for j in firsts], self._anchors)
        by_key = {j.key: fix for j, fix in zip(firsts, fixes)}
        for job in jobs:
            job.outcome = by_key[job.key]
        with self._lock:
            if len(self._solved) > 4 * self._group:  # only a round's worth is ever asked again
                self._solved.clear()
            self._solved.update(by_key)


class _FixJob:
    """One tag's start fix, solved with the others' (:class:`StartFixes`); ``result`` as a Future's."""

    def __init__(self, owner: StartFixes, meas: RangeMeasurements, height_m: float | None, window_s: float,
                 items: tuple[_Range, ...]) -> None:
        self._owner = owner
        self.meas, self.height_m, self.window_s = meas, height_m, window_s
        self.key: tuple[object, ...] = (items, height_m, window_s)
        self.outcome: Fix | Exception | None = None

    def result(self) -> Fix:
        if self.outcome is None:
            self._owner.solve()
        if isinstance(self.outcome, Exception):
            raise self.outcome
        assert self.outcome is not None
        return self.outcome


def _start_measurements(items: list[_Range]) -> RangeMeasurements:
    t = np.array([b[0] for b in items])
    return RangeMeasurements.create(t_s=t, anchor_idx=np.array([b[1] for b in items], dtype=np.int64),
                                    range_m=[b[2] for b in items], sigma_m=np.array([b[3] for b in items]))


class StartBuffer:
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

    def __init__(self, anchors: Anchors, *, height: Height, max_window_s: float, max_buffer_s: float = 10.0,
                 executor: Executor | None = None, fixes: StartFixes | None = None) -> None:
        # executor: where the fix runs; None, a thread of its own (starting one costs the caller tens of ms on a
        # loaded host, so many tags share one pool). fixes: instead, solved with many tags' (StartFixes)
        self._executor = executor
        self._fixes = fixes
        self._anchors = anchors
        self._height = height
        self._max_window_s = max_window_s
        self._max_buffer_s = max_buffer_s
        self._need = min(height.dim + 1, len(anchors))
        self.items: deque[_Range] = deque()
        self._job: Future[Fix] | _FixJob | None = None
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
        if self._fixes is not None:
            self._job = self._fixes.submit(snapshot, self._height)
        elif self._executor is not None:
            self._job = self._executor.submit(self._fix, snapshot)
        else:
            pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="live-start-fix")
            self._job = pool.submit(self._fix, snapshot)
            pool.shutdown(wait=False)  # the thread ends with the job
        self._job_items = len(snapshot)
        self._job_wait = len({b[1] for b in snapshot})
        self._since_job = 0
        return None

    def _fix(self, items: list[_Range]) -> Fix:
        return initial_fix(_start_measurements(items), self._anchors, height_m=self._height.at(items[0][0]),
                           window_s=items[-1][0] - items[0][0])


class RlsStream:
    """The RLS one range at a time, for one tag.

    Until it has a start it buffers ranges (:class:`StartBuffer`: a fix over the first full round of anchors, at
    most ``init_window_s``, handed over a round later); then the buffered ranges run through the filter from that
    fix, as ``Rls.run(meas, fix=fix)`` does offline. From then on every range gives an estimate, accepted or rejected
    by the filter's own rules.
    """

    def __init__(self, rls: Rls, *, executor: Executor | None = None, fixes: StartFixes | None = None) -> None:
        self._rls = rls
        self._start = StartBuffer(rls.anchors, height=rls.height, max_window_s=rls.config.init_window_s,
                                  executor=executor, fixes=fixes)
        self._tracker: RlsTracker | None = None

    def update(self, t_s: float, anchor_idx: int, range_m: float, sigma_m: float,
               prior: StreamFix | None = None) -> StreamFix | None:
        tracker = self._tracker
        if tracker is None:
            fix = self._start.add(t_s, anchor_idx, range_m, sigma_m)
            if fix is None:
                return None
            tracker = self._tracker = RlsTracker(self._rls, self._rls.initial_state(self._start.items[0][0], fix))
            for t, i, r, s in self._start.items:
                tracker.update(t, i, r, s)
            self._start.items.clear()
        else:
            tracker.update(t_s, anchor_idx, range_m, sigma_m)
        return StreamFix(tracker.t_s, tracker.position(), tracker.cov_site())

    def update_diag(self, t_s: float, anchor_idx: int, range_m: float, sigma_m: float) -> DiagEstimate | None:
        """:meth:`update`'s estimate with the covariance's diagonal (3,) m^2 in place of the whole (the live
        path's; no (3, 3) array made per range)."""
        tracker = self._tracker
        if tracker is None:
            fix = self.update(t_s, anchor_idx, range_m, sigma_m)
            return None if fix is None else (fix.t_s, fix.p_tag_site, cast(NDArray[np.float64], fix.cov_site).diagonal().copy())
        tracker.update(t_s, anchor_idx, range_m, sigma_m)
        return tracker.t_s, tracker.position(), tracker.cov_diag()

    def state(self) -> RlsState | None:
        """The filter's state once started, else None."""
        return None if self._tracker is None else self._tracker.state()


class BankedRlsStream:
    """:class:`RlsStream` for one of many tags: the start is its own (the same buffer and fix), then the state lives
    in a slot of an :class:`~fusion.rls_bank.RlsBank` the tags share, so that :meth:`update_many` takes one range
    of each of several tags in one numpy step. The estimates are RlsStream's, range for range."""

    def __init__(self, rls: Rls, bank: RlsBank, *, executor: Executor | None = None,
                 fixes: StartFixes | None = None) -> None:
        self._rls = rls
        self._bank = bank
        self._start: StartBuffer | None = StartBuffer(rls.anchors, height=rls.height,
                                                      max_window_s=rls.config.init_window_s, executor=executor,
                                                      fixes=fixes)
        self._slot: int | None = None

    def update(self, t_s: float, anchor_idx: int, range_m: float, sigma_m: float,
               prior: StreamFix | None = None) -> StreamFix | None:
        return self.update_many([self], [t_s], [anchor_idx], [range_m], [sigma_m])[0]

    @staticmethod
    def update_many(streams: Sequence["BankedRlsStream"], t_s: Sequence[float], anchor_idx: Sequence[int],
                    range_m: Sequence[float], sigma_m: Sequence[float]) -> list[StreamFix | None]:
        """One range for each of ``streams`` (distinct tags), in one step per bank for the tags started."""
        return [None if f is None else StreamFix(f[0], f[1], _full_cov(f[2]))
                for f in BankedRlsStream._update_rows(streams, t_s, anchor_idx, range_m, sigma_m, diag=False)]

    @staticmethod
    def update_many_diag(streams: Sequence["BankedRlsStream"], t_s: Sequence[float], anchor_idx: Sequence[int],
                         range_m: Sequence[float], sigma_m: Sequence[float]) -> list[DiagFix | None]:
        """:meth:`update_many` with each estimate as (t_s, p_tag_site (3,), the covariance's diagonal (3,): xx, yy,
        zz, NaN for none), without a (3, 3) array per tag (the live path's estimates carry the diagonal)."""
        return BankedRlsStream._update_rows(streams, t_s, anchor_idx, range_m, sigma_m, diag=True)

    @staticmethod
    def _update_rows(streams: Sequence["BankedRlsStream"], t_s: Sequence[float], anchor_idx: Sequence[int],
                     range_m: Sequence[float], sigma_m: Sequence[float], *, diag: bool) -> list[DiagFix | None]:
        """The estimates as (t_s, p_tag_site (3,), the covariance's diagonal (3,) with ``diag``, else its upper
        triangle (6,): xx, xy, xz, yy, yz, zz); a bank's rows taken in one array operation."""
        cols = _TRI_DIAG if diag else slice(None)
        out: list[DiagFix | None] = [None] * len(streams)
        rows: dict[int, list[int]] = {}  # id of a bank -> rows of its started tags
        starting: list[tuple[int, BankedRlsStream, list[_Range]]] = []
        failed: Exception | None = None  # a tag's start fix that failed: raised once the others' work is done
        for j, st in enumerate(streams):
            start = st._start
            if start is None:
                rows.setdefault(id(st._bank), []).append(j)
                continue
            try:
                fix = start.add(t_s[j], anchor_idx[j], range_m[j], sigma_m[j])
            except Exception as exc:  # its buffer tries afresh next round
                failed = failed or exc
                continue
            if fix is not None:  # started: into the bank, its buffered ranges (this one the last) run through below
                items = list(start.items)
                st._slot = st._bank.add(st._rls, st._rls.initial_state(items[0][0], fix))
                st._start = None
                starting.append((j, st, items))
        for js in rows.values():
            bank = streams[js[0]]._bank
            ks = [cast(int, streams[j]._slot) for j in js]
            _bank_round(bank, ks, [t_s[j] for j in js], [anchor_idx[j] for j in js], [range_m[j] for j in js],
                        [sigma_m[j] for j in js])
            for j, row in zip(js, _bank_rows(bank, ks, cols)):
                out[j] = row
        for j, row in _replay_starts(starting, cols):
            out[j] = row
        if failed is not None:
            raise failed
        return out


def _bank_round(bank: RlsBank, ks: list[int], t_s: list[float], idx: list[int], range_m: list[float],
                sigma_m: list[float]) -> None:
    """One range for each of the distinct slots ``ks``: tag by tag in floats for a small round, else as arrays."""
    if len(ks) <= bank.small_round:
        bank.update_few(ks, t_s, idx, range_m, sigma_m)
    else:
        bank.update(np.array(ks, dtype=np.int64), np.array(t_s), np.array(idx), np.array(range_m), np.array(sigma_m))


DiagEstimate = tuple[float, NDArray[np.float64], NDArray[np.float64]]  # (t_s, p_tag_site (3,), variances (3,))


def _bank_rows(bank: RlsBank, ks: list[int], cols: list[int] | slice) -> list[DiagFix]:
    """(t_s, position (3,), covariance columns ``cols`` of the triangle) of the slots ``ks``, gathered at once."""
    slots = np.array(ks, dtype=np.int64)
    pos = bank.positions(slots)
    tri = bank.p[slots][:, cols]
    return [(t, pos[row], tri[row]) for row, t in enumerate(bank.t[slots].tolist())]


def _replay_starts(starting: list[tuple[int, "BankedRlsStream", list[_Range]]], cols: list[int] | slice,
                   ) -> list[tuple[int, DiagFix]]:
    """Run the buffered ranges of the tags that start now through their new slots, as ``Rls.run(meas, fix=fix)``
    does offline: the k-th range of every such tag of a bank in one round (50 tags handing over in one batch of
    lines took 40 ms one range at a time). Each tag's estimate after its last range, by its row."""
    out: list[tuple[int, DiagFix]] = []
    by_bank: dict[int, list[tuple[int, BankedRlsStream, list[_Range]]]] = {}
    for entry in starting:
        by_bank.setdefault(id(entry[1]._bank), []).append(entry)
    for group in by_bank.values():
        bank = group[0][1]._bank
        for k in range(max(len(items) for _, _, items in group)):
            live = [(cast(int, st._slot), items[k]) for _, st, items in group if k < len(items)]
            _bank_round(bank, [slot for slot, _ in live], *(list(col) for col in zip(*(r for _, r in live))))
        rows = _bank_rows(bank, [cast(int, st._slot) for _, st, _ in group], cols)
        out.extend((j, row) for (j, _, _), row in zip(group, rows))
    return out


DiagFix = tuple[float, NDArray[np.float64], NDArray[np.float64]]  # (t_s, p_tag_site (3,), cov diagonal or triangle)


_TRI_DIAG = [0, 3, 5]  # the diagonal's places in a covariance's upper triangle (xx, xy, xz, yy, yz, zz)


def _full_cov(tri: NDArray[np.float64]) -> NDArray[np.float64] | None:
    if np.isnan(tri[0]):
        return None
    a, b, c, d, e, f = tri.tolist()
    return np.array([[a, b, c], [b, d, e], [c, e, f]])


class FixedLagStream:
    """The fixed-lag smoother (GTSAM, ISAM2) fed one range at a time, for one tag.

    Ranges collect into epochs as :func:`fusion.types.group_epochs` forms them (a new epoch ``epoch_s`` after the
    first range of the current one, or when an anchor answers twice). An epoch is smoothed as soon as every anchor
    has answered in it, else when the range that opens the next one arrives (its estimate then comes one range
    late); the last epoch of a run, open at its end, is smoothed by :meth:`flush`.

    It starts once its ranges span ``start_window_s``, from their multilateration (as the same smoother starts
    offline), or from the ``prior`` it is handed where they do not fix, and after a failure starts afresh the same
    way. At most one epoch is smoothed per
    range: ranges waiting in a backlog (the start's, or several epochs' worth) are caught up an epoch per range, so no
    caller waits for more than one smoother update.
    """

    def __init__(self, anchors: Anchors, *, config: SmootherConfig, start_window_s: float = 1.0) -> None:
        self._anchors = anchors
        self._config = config
        self._start_window_s = start_window_s
        self._span_s = epoch_span_s(config.epoch_s)
        self._fls: FixedLagSmoother | None = None
        self._backlog: deque[_Range] = deque()  # ranges not yet in an epoch
        self._epoch: list[_Range] = []
        self._epoch_anchors: set[int] = set()
        self._t_prev_s = -math.inf

    def update(self, t_s: float, anchor_idx: int, range_m: float, sigma_m: float,
               prior: StreamFix | None = None) -> StreamFix | None:
        self._backlog.append((t_s, anchor_idx, range_m, sigma_m))
        if self._fls is None:
            fix = self._start(t_s, prior)
            if fix is None:
                return None
            while self._backlog and self._backlog[0][0] < fix.t_start_s:
                self._backlog.popleft()  # before the start's window: as walk_start leaves them out offline
            self._fls = FixedLagSmoother(self._anchors, config=self._config, fix=fix)
        return self._advance(self._fls)

    def _start(self, t_s: float, prior: StreamFix | None) -> Fix | None:
        """The smoother's start once its backlog spans ``start_window_s``: the range-only multilateration of that
        window (median range per anchor), the start ``oluc localize`` gives the same smoother offline; the
        ``prior`` only where the window cannot be fixed. Started from the prior alone (one round of ranges), a tag
        of the hall-8 walks began 14 m off and took 9 s to come back."""
        while self._backlog[0][0] < t_s - MAX_START_BACKLOG_S:
            self._backlog.popleft()
        if t_s - self._backlog[0][0] < self._start_window_s:
            return None
        items = np.array(self._backlog)
        meas = RangeMeasurements(items[:, 0], items[:, 1].astype(np.int64), items[:, 2], items[:, 3],
                                 np.full(len(items), np.nan))
        try:
            return initial_fix(meas, self._anchors, height_m=self._config.height.at(float(items[0, 0])),
                               window_s=self._start_window_s)
        except (InputError, np.linalg.LinAlgError) as exc:
            log.debug("smoother start: the window does not fix (%s); from the prior", exc)
        return None if prior is None else self._start_fix(prior)

    def flush(self) -> list[StreamFix]:
        """The end of the ranges (a walk stopped): smooth every epoch still waiting, the last open one included
        (as the batch smoother takes a run's last epoch), and return their estimates in order; none before the
        smoother has started."""
        fixes: list[StreamFix] = []
        while self._fls is not None and (self._backlog or self._epoch):
            fix = self._advance(self._fls) if self._backlog else None
            if fix is None and not self._backlog and self._epoch and self._fls is not None:
                fix = self._close(self._fls)
            if fix is not None:
                fixes.append(fix)
        return fixes

    def needs_prior(self) -> bool:
        """Whether :meth:`update` would use a prior now: until it has started (and after a failure); then it
        ignores one, and a caller need not make it."""
        return self._fls is None

    def _start_fix(self, prior: StreamFix) -> Fix:
        # The smoother's first-epoch prior and linearisation point; its own weak prior sigma (first_sigma_m) applies.
        cov = prior.cov_site if prior.cov_site is not None else np.full((3, 3), np.inf)
        return Fix(p_site=np.asarray(prior.p_tag_site, dtype=np.float64).copy(), cov_site=cov,
                   rms_residual_m=math.nan, n_iter=0, converged=True, n_anchors=len({b[1] for b in self._backlog}),
                   t_s=prior.t_s, t_start_s=self._backlog[0][0])

    def _advance(self, fls: FixedLagSmoother) -> StreamFix | None:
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

    def _close(self, fls: FixedLagSmoother) -> StreamFix | None:
        ep = np.array(self._epoch)
        self._epoch = []
        self._epoch_anchors = set()
        t_s = max(float(ep[:, 0].mean()), self._t_prev_s + MIN_EPOCH_STEP_S)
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
        return StreamFix(est.t_s, est.p_site, est.cov_site)
