"""Wiring for ``oluc track`` and ``oluc replay``: one line source and one pipeline per tag, the trajectory file and
the viewer, started and shut down in the order that loses nothing.

Shutdown order: stop the sources (a reader records and passes on the fragment it holds), let every pipeline drain
its queue, then close the viewer and the files.

Before the sources start, the objects of the start-up (modules, model, viewer: ~100k) are frozen out of Python's
cyclic garbage collector: a full collection scans every tracked object with the GIL held, 50-90 ms here, stalling
every thread. The run itself allocates little (no full collection came within 30 s of lines, viewer on), but one in
a long run would stall the lines that long; frozen, a collection scans only what the run made (0.02 ms).
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import queue
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Callable, Mapping, Optional, Protocol, Sequence, Union

from numpy.typing import NDArray

from app.live.pipeline import (
    Corrector,
    EstimatorFactory,
    Sink,
    SmootherFactory,
    TagPipeline,
    TagStats,
    TagUpdate,
    _Secondary,
    raw_same,
)
from app.live.router import RoutedSecondary, TagRouter
from app.live.secondary import SecondaryBudget, SecondaryWorker
from app.live.serial_reader import ReceivedLine, SourceCounters
from app.live.snapshot import ReplayProgress, SnapshotCollector, ViewSnapshot
from calib.errors import OlucError
from calib.io.appender import AppendStatus
from calib.io.site import Site
from calib.io.trajectory import TrajectoryWriter
from fusion.site_offsets import site_range_offsets, site_range_scales

if TYPE_CHECKING:  # the viewer pulls in viser, which a run without one should not load
    from app.live.viewer import LiveViewer

log = logging.getLogger(__name__)


class OutputError(OlucError):
    """An output file (recording, trajectory) could not be written in full: the disk was full, or went away."""


StatusFn = Callable[[], "AppendStatus | None"]


class LineSource(Protocol):
    def start(self) -> None: ...

    def stop(self, *, timeout_s: float = ...) -> None: ...

    def counters(self) -> SourceCounters: ...


SourceFactory = Callable[[str, "queue.Queue[ReceivedLine]"], LineSource]  # (tag, queue) -> source


def tag_names(site: Site, n: int) -> list[str]:
    """Tag ids for ``n`` ports: the site's own tags in file order when it names enough, else T1..Tn."""
    if len(site.tags) >= n:
        return list(site.tags)[:n]
    return [f"T{i + 1}" for i in range(n)]


class EstimateWriter(Protocol):
    """What takes estimates one at a time: the trajectory CSV (:class:`~calib.io.trajectory.TrajectoryWriter`),
    the MCAP file. t_s: host clock, s; p_site (3,) m; cov_site (3,) m^2 diagonal or None."""

    def write(self, t_s: float, p_site: NDArray, cov_site: NDArray | None = None, tag: str = "") -> None: ...


class TrajectorySink:
    """Appends each OLUC estimate to one trajectory file (``tag`` column); a lock serialises the tags' threads.
    ``smoothed``: write the smoother's estimates (one per epoch, from the updates that carry them) rather than the
    per-range ones."""

    def __init__(self, writer: EstimateWriter, *, smoothed: bool) -> None:
        self._writer = writer
        self._smoothed = smoothed
        self._lock = threading.Lock()

    def __call__(self, update: TagUpdate) -> None:
        est = update.smoothed if self._smoothed else update.estimate
        if est is None:
            return
        with self._lock:
            self._writer.write(est.t_host_s, est.p_tag_site, est.cov_site, tag=update.tag)


ProgressFn = Callable[[], ReplayProgress]


class LiveSession:
    """Sources, pipelines, viewer and files of one live run. ``collector`` gathers what the viewer shows
    (:meth:`snapshot`); ``progress``, a replay's progress."""

    def __init__(
        self,
        *,
        pipelines: Sequence[TagPipeline] = (),
        sources: Sequence[LineSource],
        viewer: LiveViewer | None = None,
        closers: Sequence[Callable[[], None]] = (),
        statuses: Sequence[StatusFn] = (),
        router: TagRouter | None = None,
        secondary: SecondaryWorker | None = None,
        port_sources: Mapping[str, LineSource] | None = None,
        collector: SnapshotCollector | None = None,
        progress: ProgressFn | None = None,
    ) -> None:
        self.collector = collector
        self.progress = progress
        self._port_sources = dict(port_sources or {})  # a port's own tag (its label) -> its source
        self._pipelines = tuple(pipelines)
        self.router = router
        self._secondary = secondary
        self.sources = tuple(sources)
        self.viewer = viewer
        self._closers = tuple(closers)
        self._statuses = tuple(statuses)
        self._closed = False
        self._frozen = False

    def start(self) -> None:
        gc.collect()  # before the first line: what is garbage now must not be frozen with the rest
        gc.freeze()
        self._frozen = True
        # Workers first, so that nothing a source delivers waits for one.
        for p in self._pipelines:
            p.start()
        if self._secondary is not None:
            self._secondary.start()
        if self.router is not None:
            self.router.start()
        for s in self.sources:
            s.start()

    @property
    def pipelines(self) -> tuple[TagPipeline, ...]:
        """Every tag's pipeline; with a router, those of the tags seen so far."""
        if self.router is None:
            return self._pipelines
        return tuple(self.router.pipelines())

    def stats(self) -> list[TagStats]:
        """Each tag's stats. With a router, a tag that is also a port's own tag (a tag's port, not a gateway's or
        an anchor's) carries that port's counters: every line it received, its bad lines, drops and connects, as a
        port of one tag always did; another tag's ``lines`` counts its good lines."""
        stats = [p.stats() for p in self.pipelines]
        if self.router is None:
            return stats
        out = []
        for st in stats:
            src = self._port_sources.get(st.tag)
            if src is not None:
                c = src.counters()
                bad, banners = self.router.port_counts(st.tag)
                st = dataclasses.replace(st, lines=c.lines, drops=c.drops, connects=c.connects,
                                         connected=c.connected, bad=bad, banners=banners)
            out.append(st)
        return out

    def totals(self) -> dict[str, int]:
        """Over all ports: ``lines`` received, ``bad_lines`` (not readings; banners apart), ``dropped_lines``
        (dropped by a reader whose queue was full, or left unprocessed at shutdown)."""
        stats = [p.stats() for p in self.pipelines]
        counters = [s.counters() for s in self.sources]
        bad = sum(st.n_bad for st in stats) + (0 if self.router is None else self.router.n_bad)
        dropped = sum(c.drops for c in counters) + sum(st.unprocessed for st in stats)
        if self.router is not None:
            dropped += self.router.unprocessed
        return {"lines": sum(c.lines for c in counters), "bad_lines": bad, "dropped_lines": dropped}

    def secondary_shed(self) -> int:
        """Ranges the secondary estimators left out under overload: the shared worker's, and the lines whose
        secondary work a router behind shed (0 without either)."""
        return ((0 if self._secondary is None else self._secondary.shed)
                + (0 if self.router is None else self.router.shed))

    def summary_json(self, stats: Sequence[TagStats]) -> dict[str, object]:
        """``track --json``'s object (BRIEF sec. 6): the totals and, per tag, ``lines``, ``estimates``,
        ``latency_p50_ms``, ``latency_p99_ms`` (NaN as null), with the tag's other counters beside them."""
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        tags = {}
        for st in stats:
            d = st.as_dict()
            d.update(latency_p50_ms=num(st.latency_p50_ms), latency_p99_ms=num(st.latency_p99_ms),
                     nlos_share=num(st.nlos_share), nlos_share_total=num(st.nlos_share_total))
            tags[st.tag] = d
        return {**self.totals(), "tags": tags}

    def snapshot(self, stats: Sequence[TagStats] | None = None) -> ViewSnapshot:
        """What the viewer shows now (an empty one without a collector)."""
        replay = self.progress() if self.progress is not None else None
        if self.collector is None:
            return ViewSnapshot((), (), replay)
        return self.collector.build(self.stats() if stats is None else stats, now_perf_s=time.perf_counter(),
                                    replay=replay)

    def render(self) -> None:
        if self.viewer is not None:
            self.viewer.show(self.snapshot())

    def idle(self) -> bool:
        return ((self.router is None or self.router.idle()) and all(p.idle() for p in self.pipelines)
                and (self._secondary is None or self._secondary.idle()))

    def close(self) -> list[TagStats]:
        """Stop everything in order; returns the final stats. Safe to call twice."""
        if self._closed:
            return self.stats()
        self._closed = True
        for s in self.sources:
            s.stop()
        if self.router is not None:
            self.router.stop()
        for p in self.pipelines:
            p.stop()
        if self._secondary is not None:
            self._secondary.stop()
            for p in self.pipelines if self._secondary.stopped else ():  # a stuck one still owns the smoothers
                p.flush_smoother()
        final = self.stats()
        if self.viewer is not None:
            try:
                self.viewer.show(self.snapshot(final), flush=True)
            finally:
                self.viewer.close()
        try:
            for close in self._closers:
                try:
                    close()
                except OSError as exc:  # one file failing to close must not keep the others open, nor the stats
                    log.error("closing an output failed: %s", exc)
        finally:
            if self._frozen:
                self._frozen = False
                gc.unfreeze()  # the process may go on (tests, a second run): give the collector its objects back
        return final

    def output_statuses(self) -> list[AppendStatus]:
        """What each retrying output file (recording, trajectory) wrote, failed, holds or lost."""
        return [st for fn in self._statuses if (st := fn()) is not None]

    def check_outputs(self) -> None:
        """After :meth:`close`: OutputError, one line naming each file that had a write failure and what it lost,
        where any had one."""
        bad = [st for st in self.output_statuses() if st.failures]
        if not bad:
            return
        parts = []
        for st in bad:
            if st.complete:
                parts.append(f"{st.path}: complete after retrying")
            else:
                parts.append(f"{st.path}: the last {st.lost_entries + st.pending_entries} of {st.entries} entries "
                             f"could not be written")
        raise OutputError(f"writing failed ({bad[0].error}): " + "; ".join(parts))


def _outputs(out: str | Path | None, smoothed: bool, viewer: LiveViewer | None, site: Site, sinks: Sequence[Sink],
             closers: Sequence[Callable[[], None]], statuses: Sequence[StatusFn],
             ) -> tuple[list[Sink], list[Callable[[], None]], list[StatusFn], SnapshotCollector | None]:
    """The trajectory file and the viewer's collector first, then ``sinks``; their closers and statuses."""
    all_sinks: list[Sink] = []
    all_closers: list[Callable[[], None]] = []
    all_statuses: list[StatusFn] = []
    if out is not None:
        # retry: a full disk holds the rows in memory and retries them, never a traceback or half a row
        writer = TrajectoryWriter(out, with_cov=True, with_tag=True, retry=True)
        all_sinks.append(TrajectorySink(writer, smoothed=smoothed))
        all_closers.append(writer.close)
        all_statuses.append(writer.status)
    collector = None
    if viewer is not None:
        collector = SnapshotCollector(site.anchors)
        all_sinks.append(collector.sink)
    all_sinks.extend(sinks)
    all_closers.extend(closers)
    all_statuses.extend(statuses)
    return all_sinks, all_closers, all_statuses, collector


def build_session(
    tags: Sequence[str],
    *,
    site: Site,
    corrector: Corrector,
    estimator_factory: EstimatorFactory,
    smoother_factory: SmootherFactory | None = None,
    secondary_budget: SecondaryBudget | None = None,
    make_source: SourceFactory,
    out: str | Path | None = None,
    viewer: LiveViewer | None = None,
    sinks: Sequence[Sink] = (),
    closers: Sequence[Callable[[], None]] = (),
    statuses: Sequence[StatusFn] = (),
    queue_size: int = 2048,
    raw_sigma_m: float = 0.10,
    progress: ProgressFn | None = None,
) -> LiveSession:
    """One bounded queue, source and pipeline per tag. Per tag: ``estimator_factory`` makes the OLUC and the raw
    estimators, ``smoother_factory`` (optional) the smoother. With ``secondary_budget`` (live) the raw-range
    estimator and the smoother run on a thread of their own, shedding their work under overload, else on the line's
    thread, seeing every range (replay). ``out`` gets the smoother's estimates where there is one, else the OLUC ones; ``viewer`` shows them all. ``sinks`` run after those outputs, so a sink that times an
    update sees it when the file and the viewer have it. ``progress``: a replay's, for the viewer."""
    all_sinks, all_closers, all_statuses, collector = _outputs(out, smoother_factory is not None, viewer, site,
                                                               sinks, closers, statuses)
    pipelines, sources = [], []
    same = raw_same(corrector, raw_sigma_m, {})  # no range offsets on this path
    for tag in tags:
        q: queue.Queue[ReceivedLine] = queue.Queue(maxsize=queue_size)
        source = make_source(tag, q)
        pipelines.append(TagPipeline(
            tag, q, site=site, corrector=corrector, estimator=estimator_factory(tag),
            raw_estimator=None if same else estimator_factory(tag), raw_is_estimate=same,
            smoother=None if smoother_factory is None else smoother_factory(tag), secondary_budget=secondary_budget,
            sinks=all_sinks, bad_line_sinks=() if collector is None else (collector.bad_line,),
            source=source.counters, raw_sigma_m=raw_sigma_m,
        ))
        sources.append(source)
    return LiveSession(pipelines=pipelines, sources=sources, viewer=viewer, closers=all_closers,
                       statuses=all_statuses, collector=collector, progress=progress)


@dataclass(frozen=True)
class PortSpec:
    """One port of a routed session. label: the port's own tag (its lines without a tag id are that tag's) and its
    name in logs; anchor: the anchor whose device it is (``--anchor-port``), "" for a tag's or a gateway's port."""

    label: str
    anchor: str = ""


PortSourceFactory = Callable[[PortSpec, "queue.Queue[ReceivedLine]"], LineSource]

# Live, a router batch whose first line waited longer than this (the RLS estimate's latency target) sheds its
# secondary work: raw-range estimates and smoother ranges (TagRouter's shed_raw_behind_s).
RAW_SHED_BEHIND_S = 0.010


def build_routed_session(
    ports: Sequence[PortSpec],
    *,
    site: Site,
    corrector: Corrector,
    estimator_factory: EstimatorFactory,
    smoother_factory: SmootherFactory | None = None,
    secondary_budget: SecondaryBudget | None = None,
    make_source: PortSourceFactory,
    raw_estimator_factory: EstimatorFactory | None = None,
    out: str | Path | None = None,
    viewer: LiveViewer | None = None,
    sinks: Sequence[Sink] = (),
    closers: Sequence[Callable[[], None]] = (),
    statuses: Sequence[StatusFn] = (),
    queue_size: int = 65536,
    raw_sigma_m: float = 0.10,
    stale_after_s: float = 10.0,
    progress: ProgressFn | None = None,
) -> LiveSession:
    """Every port into one queue, one :class:`~app.live.router.TagRouter`, a pipeline per tag as it appears (its
    own estimators and smoother), the site's ``[range_offsets_m]`` and ``[range_scale]`` applied. ``raw_estimator_factory`` (default
    ``estimator_factory``) makes the raw-range estimators. With ``secondary_budget`` the secondary
    estimators of all tags share one worker within it; without (replay) they run on the router's thread. Outputs
    as :func:`build_session`."""
    all_sinks, all_closers, all_statuses, collector = _outputs(out, smoother_factory is not None, viewer, site,
                                                               sinks, closers, statuses)
    q: queue.Queue[ReceivedLine] = queue.Queue(maxsize=queue_size)
    sources = [make_source(port, q) for port in ports]
    own = {port.label: src for port, src in zip(ports, sources) if not port.anchor}
    offsets, scales = site_range_offsets(site), site_range_scales(site)
    same = raw_estimator_factory is None and raw_same(corrector, raw_sigma_m, offsets, scales)
    worker: SecondaryWorker[RoutedSecondary] | None = None
    if secondary_budget is not None:
        worker = SecondaryWorker("tags", lambda r: r.pipeline.secondary(r.item), budget=secondary_budget,
                                 on_shed=lambda r: r.pipeline.count_shed())
    router: TagRouter

    def make_pipeline(tag: str) -> TagPipeline:
        pipeline: TagPipeline
        submit = None
        if worker is not None:
            shared = worker

            def submit(item: _Secondary) -> None:
                shared.submit(RoutedSecondary(item, pipeline), wake=item.wake)

        pipeline = TagPipeline(
            tag, queue.Queue(), site=site, corrector=corrector, estimator=estimator_factory(tag),
            raw_estimator=None if same else (raw_estimator_factory or estimator_factory)(tag), raw_is_estimate=same,
            smoother=None if smoother_factory is None else smoother_factory(tag),
            secondary_submit=submit, range_offsets_m=offsets, range_scales=scales, sinks=all_sinks,
            source=lambda: SourceCounters(lines=router.lines_of(tag), connects=1, connected=True),
            raw_sigma_m=raw_sigma_m, stale_after_s=stale_after_s)
        return pipeline

    router = TagRouter(q, corrector=corrector, make_pipeline=make_pipeline,
                       bad_line_sinks=() if collector is None else (collector.bad_line,),
                       shed_raw_behind_s=None if secondary_budget is None else RAW_SHED_BEHIND_S)
    router.prepare(list(site.tags))
    return LiveSession(sources=sources, viewer=viewer, closers=all_closers, statuses=all_statuses, router=router,
                       secondary=worker, port_sources=own, collector=collector, progress=progress)


SignalHandler = Union[Callable[[int, Optional[FrameType]], Any], int, signal.Handlers, None]  # signal.signal's


def run_until(session: LiveSession, *, finished: Callable[[], bool] | None = None,
              refresh_s: float = 0.1) -> bool:
    """On the main thread: refresh the viewer until ``finished()`` or Ctrl-C / SIGTERM. True when interrupted."""
    terminated = threading.Event()
    previous: dict[signal.Signals, SignalHandler] = {}
    if threading.current_thread() is threading.main_thread():
        # A flag rather than KeyboardInterrupt: the interrupt must not land inside a viser call or a file write.
        # The old handlers come back before shutdown, so a second Ctrl-C still breaks a shutdown that hangs.
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda _sig, _frame: terminated.set())
    try:
        while not terminated.is_set():
            if finished is not None and finished():
                return False
            session.render()
            terminated.wait(refresh_s)
        return True
    except KeyboardInterrupt:
        return True
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def format_summary(stats: Sequence[TagStats]) -> str:
    def ms(v: float) -> str:
        return "n/a" if not math.isfinite(v) else f"{v:.2f} ms"

    lines = []
    for s in stats:
        bad = ", ".join(f"{k} {v}" for k, v in sorted(s.bad.items())) or "none"
        nlos = "n/a" if not math.isfinite(s.nlos_share_total) else f"{100 * s.nlos_share_total:.1f} %"
        unprocessed = f", unprocessed {s.unprocessed}" if s.unprocessed else ""
        banners = f", {s.banners} device banner{'s' if s.banners != 1 else ''}" if s.banners else ""
        lines.append(
            f"{s.tag}: {s.lines} lines, {s.good} good, bad: {bad}{banners}; {s.estimates} estimates, {s.smoothed} smoothed "
            f"(secondary estimators shed {s.shed} ranges); drops {s.drops}{unprocessed}; reconnects {s.reconnects}; "
            f"NLoS {nlos}; latency p50 {ms(s.latency_p50_ms)} p99 {ms(s.latency_p99_ms)}"
        )
    return "\n".join(lines)
