"""Many tags on a few ports: every port's lines go into one queue, are parsed in batches on one thread, corrected
in one call per batch and routed to their tag's pipeline, which is made on the tag's first line.

Which tag a line belongs to: a gateway's ``T`` line names it; on an anchor-side port (``--anchor-port A1=DEV``,
:attr:`ReceivedLine.anchor` set) the line's peer (``from: <addr>`` of arduino-dw1000's ``DW1000Ranging``, or the
``<anchor>`` field of an ``R`` line) is the tag and the port's anchor is the anchor; any other line is the port's
own tag (the reader's label).

One receive clock: every reader stamps its lines with the same host clock when their bytes are read, so the ranges
of one tag from several anchor ports are combined on that clock as they come. How late a stamp can be, and so how
far two ports' lines can be out of order: a reader blocks for the first byte and then takes whatever has arrived,
handing a line on as soon as its LF is in, so a stamp is late by the port's transfer time plus its thread's
scheduling delay (milliseconds; the pty and USB-CDC ports here deliver within a few ms), never by a fixed-size
read filling up. Per tag the router keeps the times non-decreasing (a line stamped before the tag's last line is
taken at the last line's time): the error that adds is bounded by the same delay, millimetres at walking speed.

Lines are processed on this one thread for all tags (a thread per tag cost a context switch per line and made the
tags contend for the GIL); the secondary estimators (raw-range RLS, smoother) of every tag share one
:class:`~app.live.secondary.SecondaryWorker`, so their share of the time is bounded for all tags together, and under
overload it is their work that is shed, never a line.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from app.live._loop import serve
from app.live._throttle import Throttle
from app.live.pipeline import (
    BadLineSink,
    Corrector,
    PositionEstimate,
    Prepared,
    RangeMeasurement,
    TagPipeline,
    _Secondary,
    parse_counted,
    stop_worker,
)
from app.live.serial_reader import ReceivedLine
from calib.io.protocol import Reading
from calib.records.features import MEASURED

log = logging.getLogger(__name__)

PipelineFactory = Callable[[str], TagPipeline]  # tag id -> its pipeline (no thread of its own, not started)


@dataclass(frozen=True, slots=True)
class RoutedSecondary:
    """One tag's secondary work in the worker all tags share: the anchor key is (tag, anchor), so that the worker
    thins and coalesces each tag's anchors on their own."""

    item: _Secondary
    pipeline: TagPipeline

    @property
    def anchor(self) -> str:
        return f"{self.pipeline.tag}\x1f{self.item.anchor}"

    @property
    def t_host_s(self) -> float:
        return self.item.t_host_s

    @property
    def t_rx_perf_s(self) -> float:
        return self.item.t_rx_perf_s


def route(line: ReceivedLine, reading: Reading) -> tuple[str, Reading]:
    """The tag a parsed line belongs to, and the reading with the anchor it was ranged to (see the module)."""
    if line.anchor:
        return reading.anchor, dataclasses.replace(reading, anchor=line.anchor, tag=reading.anchor)
    if reading.tag:
        return reading.tag, reading
    return line.tag, reading


class TagRouter:
    """Takes lines from ``lines`` on its own thread (``start``/``stop``) or synchronously (:meth:`process_batch`).
    ``make_pipeline`` makes a tag's pipeline on its first good line."""

    def __init__(self, lines: "queue.Queue[ReceivedLine]", *, corrector: Corrector, make_pipeline: PipelineFactory,
                 max_batch: int = 512, bad_line_sinks: Sequence[BadLineSink] = (),
                 shed_raw_behind_s: float | None = None, clock: Callable[[], float] = time.perf_counter) -> None:
        # shed_raw_behind_s: live (a secondary budget), a batch whose first line was received longer ago than this
        # gets no raw-range estimates and hands nothing to the smoother: the raw-range RLS, a secondary estimator
        # for comparison, cost the router as much as the lines' own RLS, the hand-over a tenth of a line, and under
        # overload secondary work is shed, never a line. None (replay, tests): every line gets its raw-range
        # estimate and feeds the smoother.
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if shed_raw_behind_s is not None and not shed_raw_behind_s > 0.0:
            raise ValueError(f"shed_raw_behind_s must be > 0 or None, got {shed_raw_behind_s}")
        self._shed_raw_behind_s = shed_raw_behind_s
        self._clock = clock
        self.shed = 0  # lines whose secondary work (raw-range estimate, smoother range) was shed, behind
        self.lines = lines
        self._corrector = corrector
        self._make = make_pipeline
        self._max_batch = max_batch
        self._bad_line_sinks = tuple(bad_line_sinks)  # told every line the parser refused (the viewer's anchors)
        self._lock = threading.Lock()
        self._pipelines: dict[str, TagPipeline] = {}
        self._spare: dict[str, TagPipeline] = {}  # made ahead (:meth:`prepare`), not yet seen
        self._routed: Counter[str] = Counter()  # good lines per tag
        self._t_last_s: dict[str, float] = {}
        self.bad: dict[str, Counter[str]] = {}  # per port label: bad lines by reason
        self.banners: Counter[str] = Counter()  # per port label
        self.errors = 0
        self.unprocessed = 0
        self._bad_log = Throttle(1.0)
        self._error_log = Throttle(1.0)
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tag-router", daemon=True)

    # -- what it holds ---------------------------------------------------------------------------------------------

    def pipelines(self) -> list[TagPipeline]:
        with self._lock:
            return list(self._pipelines.values())

    def lines_of(self, tag: str) -> int:
        with self._lock:
            return self._routed[tag]

    @property
    def n_bad(self) -> int:
        with self._lock:
            return sum(sum(c.values()) for c in self.bad.values())

    def port_counts(self, label: str) -> tuple[dict[str, int], int]:
        """A port's bad lines by reason and its banners."""
        with self._lock:
            return dict(self.bad.get(label, {})), self.banners[label]

    def prepare(self, tags: Sequence[str]) -> None:
        """Make the pipelines of tags expected (the site's) now, before the lines: made on the first line, 50 tags'
        took 75-180 ms of the router's time with every line behind them. A tag counts as seen only from its first
        line, as before."""
        for tag in tags:
            if tag not in self._pipelines and tag not in self._spare:
                self._spare[tag] = self._make(tag)

    def _pipeline(self, tag: str) -> TagPipeline:
        p = self._pipelines.get(tag)
        if p is None:
            p = self._spare.pop(tag, None) or self._make(tag)
            with self._lock:
                self._pipelines[tag] = p
            log.info("tag %s: first line", tag)
        return p

    # -- processing ------------------------------------------------------------------------------------------------

    def _parse(self, line: ReceivedLine) -> Reading | None:
        return parse_counted(line, line.tag, count_banner=self._count_banner, count_bad=self._count_bad,
                             throttle=self._bad_log, sinks=self._bad_line_sinks)

    def _count_banner(self, line: ReceivedLine) -> None:
        with self._lock:
            self.banners[line.tag] += 1

    def _count_bad(self, line: ReceivedLine, reason: str) -> int:
        with self._lock:
            self.bad.setdefault(line.tag, Counter())[reason] += 1
            return sum(sum(c.values()) for c in self.bad.values())

    def process_batch(self, batch: list[ReceivedLine]) -> None:
        """Parse and route every line, correct the good ones in one call, then run each tag's estimators in the
        lines' order."""
        todo: list[tuple[TagPipeline, ReceivedLine, Reading, np.ndarray]] = []
        routed: Counter[str] = Counter()
        for line in batch:
            reading = self._parse(line)
            if reading is None:
                continue
            tag, reading = route(line, reading)
            t_last = self._t_last_s.get(tag, -float("inf"))
            if line.t_host_s < t_last:
                line = dataclasses.replace(line, t_host_s=t_last)
            self._t_last_s[tag] = line.t_host_s
            pipeline = self._pipeline(tag)
            routed[tag] += 1
            p_anchor = pipeline.anchor_position(reading)
            if p_anchor is not None:
                todo.append((pipeline, line, reading, p_anchor))
        with self._lock:  # once a batch, not once a line
            self._routed.update(routed)
        if not todo:
            return
        readings = [r for _, _, r, _ in todo]
        c = self._corrector.correct(
            anchor=np.array([r.anchor for r in readings], dtype=object),
            measured={m: np.array([getattr(r, m) for r in readings], dtype=np.float64) for m in MEASURED})
        p_los, range_m, sigma_m = (np.asarray(a, dtype=np.float64).tolist() for a in (c.p_los, c.range_m, c.sigma_m))
        preps = [(pipeline, pipeline.prepare(line, reading, p_anchor, p_los[i], range_m[i], sigma_m[i]))
                 for i, (pipeline, line, reading, p_anchor) in enumerate(todo)]
        # Rounds: the k-th line of each tag in the batch. A round's tags are distinct, so their estimators that can
        # (the banked RLS) take it in one step; each tag's lines stay in their order.
        seen: Counter[str] = Counter()
        rounds: dict[int, list[int]] = {}
        for i, (pipeline, _) in enumerate(preps):
            rounds.setdefault(seen[pipeline.tag], []).append(i)
            seen[pipeline.tag] += 1
        behind = self._shed_raw_behind_s
        raw = behind is None or self._clock() - batch[0].t_rx_perf_s <= behind
        for items in rounds.values():
            self._run_round([preps[i] for i in items], raw=raw)

    def _run_round(self, preps: list[tuple[TagPipeline, Prepared]], *, raw: bool = True) -> None:
        estimates = self._together([j for j, (p, prep) in enumerate(preps) if p.batched and prep.usable], preps,
                                   lambda p: p.estimator, lambda prep: prep.corrected)
        raw_rows = [j for j, (p, _) in enumerate(preps) if p.raw_batched]
        if raw:
            raws = self._together(raw_rows, preps, lambda p: p.raw_estimator, lambda prep: prep.raw)
        else:  # behind: these lines' secondary work is shed (raw-range estimates done, without one)
            raws = dict.fromkeys(raw_rows)
            with self._lock:
                self.shed += len(preps)
            for pipeline, _ in preps:  # each tag's stats say what its smoothed track lacks, as the worker's do
                pipeline.count_shed()
        for j, (pipeline, prep) in enumerate(preps):
            try:
                if j in estimates:
                    est = estimates[j]
                else:
                    est = pipeline.estimator.update(prep.corrected) if prep.usable else None
                pipeline.finish(prep, est, raw_estimate=raws.get(j), raw_done=j in raws, secondary=raw)
            except Exception:  # a bug in an estimator must not end tracking, nor the other tags'
                self._failed(pipeline.tag, 1)

    def _together(self, together: list[int], preps: list[tuple[TagPipeline, Prepared]],
                  which: Callable[[TagPipeline], object], measurement: Callable[[Prepared], RangeMeasurement],
                  ) -> dict[int, PositionEstimate | None]:
        """The estimates of the round's lines ``together`` (their places in the round), whose estimator (``which``)
        takes many tags in one step (the banked RLS); a failed step is counted and leaves those lines without one."""
        if not together:
            return {}
        ests = [which(preps[j][0]) for j in together]
        update_many = getattr(type(ests[0]), "update_many")  # a static method over the estimators of one kind
        try:
            made = update_many(ests, [measurement(preps[j][1]) for j in together])
        except Exception:  # counted; the round's lines still reach the outputs, without this estimate
            self._failed(preps[together[0]][0].tag, len(together))
            return dict.fromkeys(together)
        return dict(zip(together, made))

    def _failed(self, tag: str, n: int) -> None:
        with self._lock:
            self.errors += n
        if self._error_log.tick() is not None:
            log.exception("%s: processing a line failed", tag)

    # -- thread ----------------------------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def idle(self) -> bool:
        return self.lines.unfinished_tasks == 0

    def stop(self, *, timeout_s: float = 10.0) -> None:
        """Process what is queued, then end; lines left queued past ``timeout_s`` are counted as unprocessed. Stop
        the sources first."""
        n_left = stop_worker(self._stopping, self._thread, self.lines, timeout_s)
        if n_left:
            with self._lock:
                self.unprocessed += n_left
            log.error("%d lines were still queued at shutdown (recorded, not processed)", n_left)

    def _take(self) -> list[ReceivedLine]:
        try:
            batch = [self.lines.get(timeout=0.05)]
        except queue.Empty:
            return []
        while len(batch) < self._max_batch:
            try:
                batch.append(self.lines.get_nowait())
            except queue.Empty:
                break
        return batch

    def _run(self) -> None:
        serve(self._take, self._work, self._stopping)  # _take waits for a line itself

    def _work(self, batch: list[ReceivedLine]) -> None:
        try:
            self.process_batch(batch)
        except Exception:
            with self._lock:
                self.errors += 1
            if self._error_log.tick() is not None:
                log.exception("processing a batch of %d lines failed", len(batch))
        finally:
            for _ in batch:
                self.lines.task_done()
