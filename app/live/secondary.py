"""The secondary estimators off the line path: their own thread per tag, a bounded share of the time, shedding
their work when behind.

The secondary estimators are the raw-range RLS (what the estimator makes of the radio's own numbers, for
comparison) and the fixed-lag smoother. Why off the line path: a smoother update (GTSAM's ISAM2, which holds the GIL)
takes milliseconds, growing with the epochs in its lag; run after every line on the line's thread, it made the lines
wait for it, and past a few hundred lines a second their latency grew without bound and the queue dropped lines. The
raw-range RLS costs as much as the line's own RLS, and at 1000 lines/s, both on the line thread, it no longer kept up
on a busy machine. Under overload their work is shed, never the lines: each line gets its RLS estimate on the line
thread and hands its ranges to this worker, which never blocks it (an append to a deque).

First, each anchor feeds the secondary estimators at most ``max_anchor_hz`` ranges a second of host time (twice a
tag's usual 10 Hz): an ISAM2 update costs more the more epochs its lag holds, and a tag ranging far faster would fill
the lag with epochs (at 1000 lines/s, 375 of them: 10-40 ms an update). This thinning depends on the ranges' times
alone, never on the threads' timing. Then the worker takes whatever has piled up. When the oldest range waiting is
more than ``max_behind_s`` old it is behind: it keeps the newest range of each anchor among those waiting (one round,
the freshest) and sheds the rest; and a range whose turn comes more than ``max_age_s`` after its line was received is
shed then (its age counted from the newest range taken with it: one that woke no one waits for its epoch's
last by design), so that a smoothed estimate is either timely or not made; every range left out is counted. Once its steps
since the last rest add up to a millisecond it rests, so that its steps take
at most ``duty`` of the wall time: while a smoother update runs it holds the GIL, and every line arriving meanwhile
waits for it, so the share bounds how many lines it can delay. At an ordinary rate (a tag's 10 rounds a second) it
never falls behind and sees every range, as when they ran on the line thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Generic, Protocol, TypeVar

from app.live._loop import serve

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SecondaryBudget:
    """duty: at most this share of the wall time in smoother updates, (0, 1]. max_behind_s: ranges waiting longer
    than this when the worker gets to them are coalesced to the newest per anchor, s. max_anchor_hz: at most this
    many ranges a second of each anchor go to the smoother (by host time), Hz. max_backlog: at most this many ranges
    wait; beyond, the oldest is shed (a stuck estimator must not grow the memory without bound). max_age_s: a range
    received longer ago than this when its turn comes is shed, s (None: never): it bounds the latency of the
    smoothed estimates the worker still makes (50 tags at 4,000 lines/s ask for 500 smoother updates a second,
    about 5 times what the duty leaves room for: coalescing alone kept a backlog of every tag's newest epoch, and the
    smoothed estimates came 0.5-3 s late)."""

    duty: float = 0.3
    max_behind_s: float = 0.25
    max_anchor_hz: float = 20.0
    max_backlog: int = 4096
    max_age_s: float | None = 0.03

    def __post_init__(self) -> None:
        if not 0.0 < self.duty <= 1.0:
            raise ValueError(f"duty must be in (0, 1], got {self.duty}")
        if not self.max_behind_s > 0.0:
            raise ValueError(f"max_behind_s must be > 0, got {self.max_behind_s}")
        if not self.max_anchor_hz > 0.0:
            raise ValueError(f"max_anchor_hz must be > 0, got {self.max_anchor_hz}")
        if self.max_backlog < 1:
            raise ValueError(f"max_backlog must be >= 1, got {self.max_backlog}")
        if self.max_age_s is not None and not self.max_age_s > 0.0:
            raise ValueError(f"max_age_s must be > 0 or None, got {self.max_age_s}")


class Pending(Protocol):
    """What the worker needs to know of a queued range: its anchor, its host time (s) and when its line was received
    (perf clock, s)."""

    @property
    def anchor(self) -> str: ...

    @property
    def t_host_s(self) -> float: ...

    @property
    def t_rx_perf_s(self) -> float: ...


P = TypeVar("P", bound=Pending)


class SecondaryWorker(Generic[P]):
    """Runs ``step(item)`` for queued items on its own thread (``start``/``stop``), within ``budget``.
    ``step`` must not raise (the pipeline's counts and logs its own failures)."""

    REST_AFTER_S = 1e-3  # steps of less than this, in all, before a rest
    POLL_S = 0.05  # idle, it looks for items that did not wake it this often

    def __init__(self, name: str, step: Callable[[P], None], *, budget: SecondaryBudget = SecondaryBudget(),
                 clock: Callable[[], float] = time.perf_counter, on_shed: Callable[[P], None] | None = None) -> None:
        self._step = step
        # Told of each item shed (``shed`` counts them all): a worker shared by many tags, whose stats count their own.
        self._on_shed = on_shed
        self._budget = budget
        self._clock = clock
        self._pending: deque[P] = deque()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._busy = False
        self._lock = threading.Lock()
        self.fed = 0  # items stepped
        self.shed = 0  # items left out under overload
        self._min_gap_s = 1.0 / budget.max_anchor_hz
        self._last_fed_s: dict[str, float] = {}  # host time of each anchor's last range fed
        self._unrested_s = 0.0  # time in steps since the last rest
        self._polled_at_s: float | None = None  # when the last wait ended at its poll, not woken
        self._thread = threading.Thread(target=self._run, name=f"smoother-{name}", daemon=True)

    def submit(self, item: P, *, wake: bool = True) -> None:
        """Queue one item; never blocks. Past ``max_backlog`` waiting, the oldest is shed. ``wake``: take it now;
        without, it waits for the next item that wakes the worker, or its poll (``POLL_S``)."""
        if len(self._pending) >= self._budget.max_backlog:
            with self._lock:  # the worker counts its shedding too: one lock for the count
                if self._pending:
                    self._shed_one(self._pending.popleft())
        self._pending.append(item)
        if wake and not self._wake.is_set():  # set stays set until the worker, idle, clears it and takes the queue
            self._wake.set()

    def start(self) -> None:
        self._thread.start()

    def stop(self, *, timeout_s: float = 10.0) -> None:
        """Work off what is queued (shedding as usual, without resting), then end the thread."""
        self._stopping.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    @property
    def stopped(self) -> bool:
        """Whether its thread has ended (a step stuck past ``stop``'s timeout keeps it running)."""
        return not self._thread.is_alive()

    def idle(self) -> bool:
        with self._lock:
            return not self._pending and not self._busy

    def backlog(self) -> int:
        return len(self._pending)

    def _take(self) -> list[P]:
        with self._lock:
            batch = [self._pending.popleft() for _ in range(len(self._pending))]
            self._busy = bool(batch)
        return batch

    def _run(self) -> None:
        serve(self._take, self._work, self._stopping, idle=self._wait)

    def _wait(self) -> None:
        woken = self._wake.wait(self.POLL_S)
        self._wake.clear()
        self._polled_at_s = None if woken else self._clock()

    def _work(self, batch: list[P]) -> None:
        """Thin, coalesce when behind, then step what is left, resting after each step to keep within the duty."""
        batch = self._thin(batch)
        if len(batch) > 1 and self._clock() - batch[0].t_rx_perf_s > self._budget.max_behind_s:
            batch = self._coalesce(batch)
        max_age_s = self._budget.max_age_s
        # Age from the batch's newest receipt (or the poll that took it), not each range's own: a range that woke
        # no one waited for the one that closes its epoch by design, and that one's smoothed estimate needs it.
        newest_rx_s = max((item.t_rx_perf_s for item in batch), default=0.0)
        if self._polled_at_s is not None:  # taken at the poll: they were due then
            newest_rx_s, self._polled_at_s = max(newest_rx_s, self._polled_at_s), None
        stale = 0
        for item in batch:
            t0 = self._clock()
            if max_age_s is not None and t0 - newest_rx_s > max_age_s:
                stale += 1  # its estimate would come too late to be of use: the worker moves on to fresher ones
                continue
            self._step(item)
            self.fed += 1
            if not self._stopping.is_set():
                self._rest(self._clock() - t0)
        with self._lock:
            self.shed += stale
            self._busy = False

    def _thin(self, batch: list[P]) -> list[P]:
        """Leave out a range that comes less than 1 / max_anchor_hz after the last one fed of its anchor."""
        keep: list[P] = []
        last = self._last_fed_s
        # A hair under the gap: a 20 Hz anchor's ranges, 50 ms apart give or take float rounding, all pass.
        gap_s = self._min_gap_s * (1.0 - 1e-6)
        shed: list[P] = []
        for item in batch:
            t_prev = last.get(item.anchor)
            if t_prev is None or item.t_host_s - t_prev >= gap_s or item.t_host_s < t_prev:
                last[item.anchor] = item.t_host_s
                keep.append(item)
            else:
                shed.append(item)
        with self._lock:
            for item in shed:
                self._shed_one(item)
        return keep

    def _coalesce(self, batch: list[P]) -> list[P]:
        """The newest item of each anchor, in their order."""
        seen: set[str] = set()
        keep: list[P] = []
        shed: list[P] = []
        for item in reversed(batch):
            if item.anchor not in seen:
                seen.add(item.anchor)
                keep.append(item)
            else:
                shed.append(item)
        keep.reverse()
        n_shed = len(shed)
        with self._lock:
            for item in shed:
                self._shed_one(item)
        log.debug("smoother behind by %.3f s: shed %d of %d ranges", self._clock() - batch[0].t_rx_perf_s,
                  n_shed, len(batch))
        return keep

    def _shed_one(self, item: P) -> None:
        """Count one item left out (the lock held)."""
        self.shed += 1
        if self._on_shed is not None:
            self._on_shed(item)

    def _rest(self, busy_s: float) -> None:
        """Rest for the steps' time since the last rest once it reaches ``REST_AFTER_S``: a range that closed no
        epoch costs tens of microseconds, and a rest after each (a timed wait, a wake-up) cost more than the step."""
        duty = self._budget.duty
        if duty >= 1.0:
            return
        self._unrested_s += busy_s
        if self._unrested_s >= self.REST_AFTER_S:
            rest_s, self._unrested_s = self._unrested_s * (1.0 - duty) / duty, 0.0
            self._stopping.wait(rest_s)
