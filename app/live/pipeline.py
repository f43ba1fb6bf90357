"""Per tag: received line -> protocol parser -> corrector -> estimators -> sinks, on one worker thread.

The pipeline depends on two small protocols so that it runs with any model and any estimator:

- a :class:`Corrector` maps raw readings (arrays) to p(LoS), the corrected range and its sigma;
- an :class:`Estimator` takes one corrected range at a time and may return a position estimate.

Each tag runs two estimators side by side: one on corrected ranges (the OLUC estimate) and one on the raw ranges
(what the same estimator makes of the radio's own numbers); optionally a :class:`Smoother`, slower, on the corrected
ranges. The sinks get a line's two estimates first; only then does the smoother run, and where the line closed one
of its epochs its estimate follows in a second update: the smoother never delays the per-range estimates. Given a
:class:`~app.live.secondary.SecondaryBudget` (``oluc track``), the raw-range estimator and the smoother run on a
thread of their own within that budget and shed their work when they fall behind (see :mod:`app.live.secondary`);
their estimates then come in follow-up updates (``estimate`` None). Every line still gets its RLS estimate, and every
line is counted (good, bad, dropped by the source, or unprocessed at shutdown). Without a budget (``oluc replay``,
tests) both run on the line's thread and see every range. Bad lines
are counted by reason and logged at most once a second; they never stop the worker.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable, Mapping, Protocol, Sequence

import numpy as np
from numpy.typing import NDArray

from app.live._throttle import Throttle
from app.live.secondary import SecondaryBudget, SecondaryWorker
from app.live.serial_reader import ReceivedLine, SourceCounters
from calib.io.protocol import BadLine, Banner, Reading, parse_line
from calib.io.site import Site
from calib.records.correction import Correction

log = logging.getLogger(__name__)


# -- correction ---------------------------------------------------------------------------------------------------



def stop_worker(stopping: threading.Event, thread: threading.Thread, q: queue.Queue, timeout_s: float) -> int:
    """Tell a worker to stop (it processes what is queued first), wait for it up to ``timeout_s``, and empty its
    queue of what it left: how many lines that was (unprocessed)."""
    stopping.set()
    if thread.is_alive():
        thread.join(timeout_s)
    return drain(q)


def drain(q: queue.Queue) -> int:
    """Empty ``q`` without processing it (a stopped worker's leftovers); how many items it held."""
    n = 0
    while True:
        try:
            q.get_nowait()
        except queue.Empty:
            return n
        q.task_done()
        n += 1

def parse_counted(line: ReceivedLine, name: str, *, count_banner: Callable[[ReceivedLine], None],
                  count_bad: Callable[[ReceivedLine, str], int], throttle: Throttle,
                  sinks: Sequence[BadLineSink]) -> Reading | None:
    """The line's reading, or None for a banner (``count_banner``, logged) or a bad line (``count_bad`` by reason,
    which returns the bad lines so far; a warning at most once per ``throttle``; every sink told). ``name``: the
    tag or port, for the log."""
    try:
        return parse_line(line.raw)
    except Banner as exc:
        count_banner(line)
        log.info("%s: device banner %s", name, exc.text[:60])
    except BadLine as exc:
        n_bad = count_bad(line, exc.reason)
        if (n := throttle.tick()) is not None:
            log.warning("%s: bad line (%s) %r; %d bad lines so far%s", name, exc, line.raw[:60], n_bad,
                        f", {n} not shown" if n else "")
        for sink in sinks:
            sink(line, exc)
    return None


# The smoother's default epoch (fusion's SmootherConfig.epoch_s, just under: fusion.types.epoch_span_s): a range
# this long after the first of an epoch opens the next one by time alone.
WAKE_SPAN_S = 0.1 * (1.0 - 1e-9)


def raw_same(corrector: Corrector, raw_sigma_m: float, range_offsets_m: Mapping[str, float],
             range_scales: Mapping[str, float] | None = None) -> bool:
    """Whether the raw ranges are the corrected ones: no model (``--model raw``), its sigma the raw ranges' and no
    range offset or scale. The same estimator then makes the same raw-range estimate, range for range, as the
    estimate."""
    return (isinstance(corrector, PassThroughCorrector) and corrector.sigma_m == raw_sigma_m
            and not any(float(v) != 0.0 for v in range_offsets_m.values())
            and not any(float(v) != 1.0 for v in (range_scales or {}).values()))


def is_batched(estimator: object) -> bool:
    """Whether ``estimator`` takes one range of each of many tags in one step (``update_many``)."""
    batched = getattr(estimator, "batched", None)
    return batched is not None and bool(batched())


class Corrector(Protocol):
    """Raw readings in, :class:`~calib.records.correction.Correction` (the type files and fusion use too) out. Inputs: (N,)
    anchor ids, and (N,) arrays of the measured quantities by name (:data:`calib.records.features.MEASURED`; powers in dBm,
    NaN where not measured).

    Optionally ``correct_one(anchor, range_m, rss_dbm, fppl_dbm) -> (p_los, range_m, sigma_m)``: one reading, the
    numbers ``correct`` gives for a batch of one, without its arrays (six per line on a tag's pipeline)."""

    @property
    def name(self) -> str: ...

    def correct(self, *, anchor: NDArray, measured: Mapping[str, NDArray[np.float64]]) -> Correction: ...


@dataclass(frozen=True)
class PassThroughCorrector:
    """No model: every range is taken as LoS and as reported, with one fixed sigma."""

    sigma_m: float = 0.10

    @property
    def name(self) -> str:
        return "raw"

    def correct(self, *, anchor: NDArray, measured: Mapping[str, NDArray[np.float64]]) -> Correction:
        return Correction.uncorrected(measured["range_m"], sigma_m=self.sigma_m)

    def correct_one(self, anchor: str, range_m: float, rss_dbm: float, fppl_dbm: float,
                    ) -> tuple[float, float, float]:
        return 1.0, float(range_m), self.sigma_m


# -- estimation ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RangeMeasurement:
    """One range to one anchor, ready for an estimator.

    t_host_s: host receive time, s. p_anchor_site: (3,) float64, m, site frame. range_m, sigma_m: m. p_los: [0, 1].
    """

    t_host_s: float
    anchor: str
    p_anchor_site: NDArray[np.float64]
    range_m: float
    sigma_m: float
    p_los: float


@dataclass(frozen=True, slots=True)
class PositionEstimate:
    """t_host_s: s, host clock. p_tag_site: (3,) float64, m, site frame. cov_site: (3,) diagonal, m^2, or None."""

    t_host_s: float
    p_tag_site: NDArray[np.float64]
    cov_site: NDArray[np.float64] | None = None


class Estimator(Protocol):
    """Stateful per tag: one measurement in, the current estimate out (None while it cannot tell yet)."""

    def update(self, m: RangeMeasurement) -> PositionEstimate | None: ...


EstimatorFactory = Callable[[str], Estimator]  # tag id -> a fresh estimator for that tag


class Smoother(Protocol):
    """Stateful per tag, run after the estimators: one corrected range and the corrected estimator's estimate after
    it (``prior``, None while it has none: a smoother starts from it) in; its own estimate out where the range closed
    one of its epochs, else None."""

    def update(self, m: RangeMeasurement, prior: PositionEstimate | None) -> PositionEstimate | None: ...

    # Optionally ``flush() -> list[PositionEstimate]``: at the end of the ranges, the estimates of the epochs it
    # still holds (the last one, open until the range that opens the next), in order.


SmootherFactory = Callable[[str], Smoother]  # tag id -> a fresh smoother for that tag


# -- outputs ------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TagUpdate:
    """What one good line produced, in up to two updates. range_m/sigma_m/p_los: the correction.

    The line's update: estimate, on corrected ranges; raw_estimate, the same estimator on raw ranges; smoothed None.
    Where the line closed a smoother epoch a second update follows, once the smoother has run: the same line and
    correction, smoothed set, estimate and raw_estimate None (so a sink takes each estimate exactly once). With the
    secondary estimators on their own thread (a budget given) raw_estimate comes in that second update too, not in
    the first; where the raw ranges are the corrected ones (``raw_is_estimate``) it is the estimate, in the first.
    latency_s: line receipt -> this update's estimates made."""

    tag: str
    line: ReceivedLine
    reading: Reading
    p_los: float
    range_m: float
    sigma_m: float
    estimate: PositionEstimate | None
    raw_estimate: PositionEstimate | None
    latency_s: float
    smoothed: PositionEstimate | None = None
    follow_up: bool = False  # the second update of a line (its secondary estimates), not the line's own


Sink = Callable[[TagUpdate], None]
BadLineSink = Callable[[ReceivedLine, BadLine], None]  # a line the parser refused, and why (banners are not told)


@dataclass(frozen=True)
class TagStats:
    """A snapshot of one tag's counters. Rates, latency percentiles and ``nlos_share`` cover the recent window;
    ``nlos_share_total`` the whole run. ``good`` counts lines the parser accepted."""

    tag: str
    lines: int
    good: int
    bad: Mapping[str, int]
    unknown_anchor: int
    uncorrectable: int
    drops: int
    connects: int
    connected: bool
    estimates: int
    errors: int
    rate_hz: float
    latency_p50_ms: float
    latency_p99_ms: float
    nlos_share: float
    nlos_share_total: float
    smoothed: int = 0
    queued: int = 0
    shed: int = 0  # ranges the secondary estimators (raw-range RLS, smoother) left out under overload; each line
    # still had its RLS estimate
    unprocessed: int = 0  # lines still queued when the pipeline stopped (its worker stuck past its timeout)
    banners: int = 0  # the device's greetings and boot messages: neither readings nor bad lines
    stale: bool = False  # no good line for ``stale_after_s``: kept, shown as such, never dropped

    @property
    def n_bad(self) -> int:
        return sum(self.bad.values())

    @property
    def reconnects(self) -> int:
        return max(self.connects - 1, 0)

    def as_dict(self) -> dict[str, object]:
        return {
            "tag": self.tag, "lines": self.lines, "good": self.good, "bad": dict(self.bad), "n_bad": self.n_bad,
            "unknown_anchor": self.unknown_anchor, "uncorrectable": self.uncorrectable, "drops": self.drops,
            "reconnects": self.reconnects, "estimates": self.estimates, "smoothed": self.smoothed,
            "shed": self.shed, "unprocessed": self.unprocessed, "errors": self.errors, "banners": self.banners,
            "rate_hz": self.rate_hz, "latency_p50_ms": self.latency_p50_ms, "latency_p99_ms": self.latency_p99_ms,
            "nlos_share": self.nlos_share, "nlos_share_total": self.nlos_share_total, "stale": self.stale,
        }


@dataclass
class _Counts:
    good: int = 0
    bad: Counter = field(default_factory=Counter)
    unknown_anchor: Counter = field(default_factory=Counter)
    uncorrectable: int = 0
    estimates: int = 0
    smoothed: int = 0
    errors: int = 0
    n_nlos: int = 0
    n_classified: int = 0
    unprocessed: int = 0
    banners: int = 0
    shed: int = 0  # ranges a secondary worker shared with other tags left out


@dataclass(frozen=True, slots=True)
class _Secondary:
    """One line's work for the secondary estimators: the corrected range for the smoother (None where it is not
    usable), the corrected estimate after it (the smoother's prior), the raw range for the raw-range estimator and
    the line's update."""

    m: RangeMeasurement | None
    prior: PositionEstimate | None
    raw: RangeMeasurement | None  # None where the line's raw-range estimate was made already (a router's round)
    update: TagUpdate
    wake: bool = True  # whether the worker should take it now (it may close a smoother epoch), not with the next

    @property
    def anchor(self) -> str:
        return self.update.reading.anchor

    @property
    def t_host_s(self) -> float:
        return self.update.line.t_host_s

    @property
    def t_rx_perf_s(self) -> float:
        return self.update.line.t_rx_perf_s


@dataclass(frozen=True, slots=True)
class Prepared:
    """A line between :meth:`TagPipeline.prepare` and :meth:`TagPipeline.finish`: its corrected range (the site's
    offset subtracted), whether the estimators can take it, and its raw range for the raw-range estimator."""

    line: ReceivedLine
    reading: Reading
    corrected: RangeMeasurement
    usable: bool
    raw: RangeMeasurement


class TagPipeline:
    """Processes one tag's lines from ``lines`` on a worker thread (``start``/``stop``), or synchronously
    (``process``). ``source`` reports the line source's counters (lines received, drops, connects) for the stats."""

    def __init__(
        self,
        tag: str,
        lines: "queue.Queue[ReceivedLine]",
        *,
        site: Site,
        corrector: Corrector,
        estimator: Estimator,
        raw_estimator: Estimator | None = None,
        smoother: Smoother | None = None,
        secondary_budget: SecondaryBudget | None = None,
        secondary_submit: Callable[[_Secondary], None] | None = None,
        range_offsets_m: Mapping[str, float] | None = None,
        range_scales: Mapping[str, float] | None = None,
        sinks: Sequence[Sink] = (),
        bad_line_sinks: Sequence[BadLineSink] = (),
        source: Callable[[], SourceCounters] | None = None,
        raw_sigma_m: float = 0.10,
        raw_is_estimate: bool = False,
        stats_window_s: float = 5.0,
        latency_window: int = 2000,
        stale_after_s: float = 10.0,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if not raw_sigma_m > 0.0:
            raise ValueError(f"raw_sigma_m must be > 0, got {raw_sigma_m}")
        self.tag = tag
        self.lines = lines
        self._anchors = {a: np.asarray(p, dtype=np.float64) for a, p in site.anchors.items()}
        self._corrector = corrector
        self._correct_one: Callable[[str, float, float, float], tuple[float, float, float]] | None = getattr(
            corrector, "correct_one", None)
        self._estimator = estimator
        self._raw_estimator = raw_estimator
        # The caller's word that the raw ranges are the corrected ones (sigma included) into the same estimator
        # (raw_same): each line's estimate is then its raw-range estimate too, and no raw-range estimator runs.
        self._raw_is_estimate = raw_is_estimate and raw_estimator is None
        self._smoother = smoother
        self._sinks = tuple(sinks)
        self._bad_line_sinks = tuple(bad_line_sinks)
        self._source = source
        self._raw_sigma_m = raw_sigma_m
        self._window_s = stats_window_s
        self._stale_after_s = stale_after_s
        self._clock = clock
        self._lock = threading.Lock()
        self._counts = _Counts()
        self._recent: deque[tuple[float, bool | None]] = deque()  # (t_perf_s, nlos or None if unclassified)
        self._latency_s: deque[float] = deque(maxlen=latency_window)
        self._t_first_s: float | None = None
        self._bad_log = Throttle(1.0)
        self._error_log = Throttle(1.0)
        self._uncorrectable_warned = False
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"pipeline-{tag}", daemon=True)
        # With a budget, the raw-range estimator and the smoother (the secondary estimates, for comparison and
        # the smoothed track) run on a thread of their own, off the line path: at 1000 lines/s the raw-range RLS
        # alone doubled a line's cost, and with the smoother the line thread no longer kept up.
        self._worker: SecondaryWorker[_Secondary] | None = None
        self._submit: Callable[[_Secondary], None] | None = secondary_submit  # a worker shared by many tags
        if secondary_submit is None and secondary_budget is not None and (
                smoother is not None or raw_estimator is not None):
            worker = self._worker = SecondaryWorker(tag, self.secondary, budget=secondary_budget, clock=clock)
            self._submit = lambda item: worker.submit(item, wake=item.wake)
        self._n_anchors = len(self._anchors)
        self._since_wake: set[str] = set()  # anchors handed to the secondary worker since it was last woken
        self._t_first_since_wake_s: float | None = None  # host time of the first of them
        # whether the estimators take one range of each of many tags in one step (the banked RLS), for a router
        self.batched = is_batched(estimator)
        self.raw_batched = is_batched(raw_estimator)
        self._offsets_m = dict(range_offsets_m or {})
        self._scales = dict(range_scales or {})
        self._t_last_line_s: float | None = None  # perf clock of the last good line, for staleness
        self._last_smoothed_update: TagUpdate | None = None  # the update of the last range the smoother took

    # -- synchronous path ------------------------------------------------------------------------------------------

    def process(self, line: ReceivedLine) -> TagUpdate | None:
        """One line through parser, corrector and estimators; the update goes to every sink, then the smoother runs
        (here, or queued for its own thread) and its estimate, if any, follows to every sink. Returns the line's
        update (the first); None for a bad line."""
        reading = self._parse(line)
        if reading is None:
            return None
        p_anchor = self.anchor_position(reading)
        if p_anchor is None:
            return None
        one = self._correct_one
        if one is not None:
            p_los, range_m, sigma_m = one(reading.anchor, reading.range_m, reading.rss_dbm, reading.fppl_dbm)
            return self.process_corrected(line, reading, p_anchor, p_los, range_m, sigma_m)
        c = self._corrector.correct(anchor=np.array([reading.anchor], dtype=object),
                                    measured={m: np.array([v]) for m, v in reading.measured().items()})
        return self.process_corrected(line, reading, p_anchor, float(c.p_los[0]), float(c.range_m[0]),
                                      float(c.sigma_m[0]))

    def _parse(self, line: ReceivedLine) -> Reading | None:
        return parse_counted(line, self.tag, count_banner=self._count_banner, count_bad=self._count_bad,
                             throttle=self._bad_log, sinks=self._bad_line_sinks)

    def _count_banner(self, line: ReceivedLine) -> None:
        with self._lock:
            self._counts.banners += 1

    def _count_bad(self, line: ReceivedLine, reason: str) -> int:
        with self._lock:
            self._counts.bad[reason] += 1
            return sum(self._counts.bad.values())

    def anchor_position(self, reading: Reading) -> NDArray[np.float64] | None:
        """Counts a good line; its anchor's position (3,), m, site frame, or None (counted, warned once) for an
        anchor the site does not have."""
        p_anchor = self._anchors.get(reading.anchor)
        with self._lock:
            self._counts.good += 1
            self._t_last_line_s = self._clock()
            if p_anchor is None:
                first = reading.anchor not in self._counts.unknown_anchor
                self._counts.unknown_anchor[reading.anchor] += 1
        if p_anchor is None:
            if first:
                log.warning("%s: anchor %r is not in the site file; its ranges are ignored", self.tag, reading.anchor)
            return None
        return p_anchor

    def process_corrected(self, line: ReceivedLine, reading: Reading, p_anchor: NDArray[np.float64], p_los: float,
                          range_m: float, sigma_m: float) -> TagUpdate:
        """A good line (counted by :meth:`anchor_position`) and its correction through the estimators; the site's
        range offset of its anchor is subtracted from the corrected range here."""
        prep = self.prepare(line, reading, p_anchor, p_los, range_m, sigma_m)
        return self.finish(prep, self._estimator.update(prep.corrected) if prep.usable else None)

    @property
    def estimator(self) -> Estimator:
        """The estimator on corrected ranges (the OLUC estimate)."""
        return self._estimator

    def prepare(self, line: ReceivedLine, reading: Reading, p_anchor: NDArray[np.float64], p_los: float,
                range_m: float, sigma_m: float) -> Prepared:
        """A corrected line before its estimate: the site's range offset subtracted, whether it is usable. Then
        :meth:`finish` with the estimate of ``estimator`` on ``corrected`` (None where not usable), which a caller
        holding many tags may compute for several at once."""
        range_m = (range_m - self._offsets_m.get(reading.anchor, 0.0)) / self._scales.get(reading.anchor, 1.0)
        usable = math.isfinite(range_m) and math.isfinite(sigma_m) and sigma_m > 0.0 and math.isfinite(p_los)
        corrected = RangeMeasurement(line.t_host_s, reading.anchor, p_anchor, range_m, sigma_m, p_los)
        raw = RangeMeasurement(line.t_host_s, reading.anchor, p_anchor, reading.range_m, self._raw_sigma_m, 1.0)
        return Prepared(line, reading, corrected, usable, raw)

    @property
    def raw_estimator(self) -> Estimator | None:
        """The estimator on raw ranges, if any."""
        return self._raw_estimator

    def finish(self, prep: Prepared, estimate: PositionEstimate | None, *,
               raw_estimate: PositionEstimate | None = None, raw_done: bool = False,
               secondary: bool = True) -> TagUpdate:
        """The rest of a line's work once its estimate is made: the raw-range estimate (unless ``raw_done``: the
        caller made it, ``raw_estimate``, for many tags at once), the counts, the outputs, then the secondary
        estimators (not with ``secondary`` False: a caller behind sheds that work, and counts it)."""
        line, reading, corrected, usable = prep.line, prep.reading, prep.corrected, prep.usable
        p_los, range_m, sigma_m = corrected.p_los, corrected.range_m, corrected.sigma_m
        if not usable and not self._uncorrectable_warned:
            self._uncorrectable_warned = True
            log.warning("%s: model %s cannot correct a %s line (a feature it needs is missing, e.g. FP power); "
                        "such ranges feed only the raw estimate", self.tag, self._corrector.name, reading.kind)
        raw_estimator = self._raw_estimator
        if self._raw_is_estimate:
            raw_estimate = estimate
        raw = None if raw_done or raw_estimator is None else prep.raw
        if raw is not None and raw_estimator is not None and self._submit is None:
            raw_estimate = raw_estimator.update(raw)
            raw = None
        t_done_s = self._clock()
        latency_s = t_done_s - line.t_rx_perf_s
        nlos = (p_los < 0.5) if math.isfinite(p_los) else None
        with self._lock:
            cnt = self._counts
            if not usable:
                cnt.uncorrectable += 1
            if estimate is not None:
                cnt.estimates += 1
                self._latency_s.append(latency_s)
            if nlos is not None:
                cnt.n_classified += 1
                cnt.n_nlos += int(nlos)
            if self._t_first_s is None:
                self._t_first_s = t_done_s
            self._recent.append((t_done_s, nlos))
            self._trim(t_done_s)
        update = TagUpdate(self.tag, line, reading, p_los, range_m, sigma_m, estimate, raw_estimate, latency_s)
        self._emit(update)
        smooth = usable and self._smoother is not None and secondary
        if self._submit is not None:
            if smooth or raw is not None:
                # The wake rule mirrors the smoother's epochs: only the ranges it takes count (an uncorrectable
                # one, for the raw-range estimate alone, would end the mirror's epoch where the smoother's goes on).
                wake = self._wakes(reading.anchor, line.t_host_s) if smooth or self._smoother is None else False
                self._submit(_Secondary(corrected if usable else None, estimate, raw, update, wake))
        elif smooth:
            self._run_secondary(_Secondary(corrected, estimate, None, update))
        return update

    def _wakes(self, anchor: str, t_host_s: float) -> bool:
        """Whether this range should wake the secondary worker: it may close a smoother epoch (every anchor of
        the site has answered since the last wake, this one answers again, or it comes an epoch, ``WAKE_SPAN_S``,
        after the first range since the last wake: the smoother's own rules at its default epoch), so its smoothed
        estimate must not wait. Any other waits for the next such range, or the worker's poll (50 ms): one
        wake-up an epoch rather than one a line, which cost more than the range's work (the raw-range estimate
        comes that much later, in its follow-up update)."""
        seen = self._since_wake
        t_first = self._t_first_since_wake_s
        if anchor in seen or (t_first is not None and t_host_s - t_first >= WAKE_SPAN_S):
            seen.clear()
            seen.add(anchor)  # it opens the next epoch
            self._t_first_since_wake_s = t_host_s
            return True
        seen.add(anchor)
        if t_first is None:
            self._t_first_since_wake_s = t_host_s
        if len(seen) >= self._n_anchors:
            seen.clear()
            self._t_first_since_wake_s = None
            return True
        return False

    def _run_secondary(self, item: _Secondary) -> None:
        """The raw-range estimate (where the item still needs one) and the smoother's; one update with what they
        gave."""
        raw_estimate = None
        if item.raw is not None and self._raw_estimator is not None:
            raw_estimate = self._raw_estimator.update(item.raw)
        smoothed = None
        if item.m is not None and self._smoother is not None:
            self._last_smoothed_update = item.update
            smoothed = self._smoother.update(item.m, item.prior)
            if smoothed is not None:
                with self._lock:
                    self._counts.smoothed += 1
        if raw_estimate is not None or smoothed is not None:
            u = item.update  # built field by field: dataclasses.replace costs more than the rest of this update
            self._emit(TagUpdate(u.tag, u.line, u.reading, u.p_los, u.range_m, u.sigma_m, None, raw_estimate,
                                 self._clock() - u.line.t_rx_perf_s, smoothed, True))

    def flush_smoother(self) -> None:
        """The end of the ranges: the smoother's estimates of the epochs it still holds (its last, open one), each
        in a follow-up update of the last line it took. Call once the secondary worker has stopped."""
        flush = getattr(self._smoother, "flush", None)
        u = self._last_smoothed_update
        if flush is None or u is None:
            return
        for smoothed in flush():
            with self._lock:
                self._counts.smoothed += 1
            self._emit(TagUpdate(u.tag, u.line, u.reading, u.p_los, u.range_m, u.sigma_m, None, None,
                                 self._clock() - u.line.t_rx_perf_s, smoothed, True))

    def count_shed(self) -> None:
        """One of this tag's ranges left out by a secondary worker it shares with other tags (its own counts its own)."""
        with self._lock:
            self._counts.shed += 1

    def secondary(self, item: _Secondary) -> None:
        """The secondary thread's step: a failure is counted and logged, and the thread goes on."""
        try:
            self._run_secondary(item)
        except Exception:
            with self._lock:
                self._counts.errors += 1
            if self._error_log.tick() is not None:
                log.exception("%s: a secondary estimator failed", self.tag)

    def _emit(self, update: TagUpdate) -> None:
        for sink in self._sinks:
            try:
                sink(update)
            except Exception:  # an output failing (viewer, disk) must not stop tracking
                with self._lock:
                    self._counts.errors += 1
                if self._error_log.tick() is not None:
                    log.exception("%s: an output failed", self.tag)

    def _trim(self, now_s: float) -> None:
        while self._recent and self._recent[0][0] < now_s - self._window_s:
            self._recent.popleft()

    # -- worker thread ---------------------------------------------------------------------------------------------

    def start(self) -> None:
        if self._worker is not None:
            self._worker.start()
        self._thread.start()

    def stop(self, *, timeout_s: float = 10.0) -> None:
        """Process what is queued, then end the worker (and the smoother's, after it). Stop the line source first,
        or this never drains. Lines a stuck worker leaves queued past ``timeout_s`` are counted as unprocessed."""
        n_left = stop_worker(self._stopping, self._thread, self.lines, timeout_s)
        if n_left:
            with self._lock:
                self._counts.unprocessed += n_left
            log.error("%s: %d lines were still queued at shutdown (recorded, not processed)", self.tag, n_left)
        if self._worker is not None:
            self._worker.stop(timeout_s=timeout_s)
        # A shared worker's session flushes once it stopped; a worker still stepping the smoother owns it.
        if (self._worker is not None and self._worker.stopped) or self._submit is None:
            self.flush_smoother()

    def idle(self) -> bool:
        """True when the worker has processed every line put into its queue (and the smoother's thread, if any,
        every range handed to it)."""
        return self.lines.unfinished_tasks == 0 and (self._worker is None or self._worker.idle())

    def _run(self) -> None:
        while True:
            try:
                line = self.lines.get(timeout=0.05)
            except queue.Empty:
                if self._stopping.is_set():
                    return
                continue
            try:
                self.process(line)
            except Exception:  # a bug in a model or estimator must not end tracking; it is counted and logged
                with self._lock:
                    self._counts.errors += 1
                if self._error_log.tick() is not None:
                    log.exception("%s: processing a line failed", self.tag)
            finally:
                self.lines.task_done()

    # -- stats -----------------------------------------------------------------------------------------------------

    def stats(self) -> TagStats:
        now_s = self._clock()
        src = self._source() if self._source is not None else SourceCounters()
        with self._lock:
            self._trim(now_s)
            cnt = self._counts
            recent = list(self._recent)
            lat_ms = np.asarray(self._latency_s, dtype=np.float64) * 1e3
            t_last = self._t_last_line_s
            counts = (cnt.good, dict(cnt.bad), sum(cnt.unknown_anchor.values()), cnt.uncorrectable, cnt.estimates,
                      cnt.errors, cnt.n_nlos, cnt.n_classified, cnt.smoothed, cnt.unprocessed, cnt.banners, cnt.shed)
        (good, bad, unknown, uncorrectable, estimates, errors, n_nlos, n_classified, n_smoothed, unprocessed, banners,
         shed) = counts
        # Until a whole window has passed since the first reading, divide by the time that has.
        span_s = min(self._window_s, now_s - self._t_first_s) if self._t_first_s is not None else 0.0
        rate_hz = len(recent) / span_s if span_s > 0.0 else 0.0
        classified = [n for _, n in recent if n is not None]
        return TagStats(
            tag=self.tag, lines=src.lines, good=good, bad=bad, unknown_anchor=unknown, uncorrectable=uncorrectable,
            drops=src.drops, connects=src.connects, connected=src.connected, estimates=estimates, errors=errors,
            rate_hz=float(rate_hz),
            latency_p50_ms=float(np.percentile(lat_ms, 50)) if lat_ms.size else math.nan,
            latency_p99_ms=float(np.percentile(lat_ms, 99)) if lat_ms.size else math.nan,
            nlos_share=float(np.mean(classified)) if classified else math.nan,
            nlos_share_total=n_nlos / n_classified if n_classified else math.nan,
            smoothed=n_smoothed,
            queued=self.lines.qsize(),
            shed=shed + (0 if self._worker is None else self._worker.shed),
            unprocessed=unprocessed,
            banners=banners,
            stale=t_last is not None and now_s - t_last > self._stale_after_s,
        )
