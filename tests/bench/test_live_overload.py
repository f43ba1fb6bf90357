"""Overload: the secondary estimators (raw-range RLS, smoother) shed their work, never the lines (issue 12).

Every line gets its RLS estimate on the line thread however slow the smoother is, and every line and range is
counted: processed, dropped, or shed by the secondary estimators.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from bench_support import load_bench
from test_live_pipeline import SITE, FixedCorrector, R, Recorder

from app.live.pipeline import PositionEstimate, RangeMeasurement, TagPipeline, TagUpdate
from app.live.secondary import SecondaryBudget, SecondaryWorker
from app.live.serial_reader import ReceivedLine


class BlockedSmoother:
    """A smoother stuck until ``go`` is set (a GTSAM update that takes forever); then an estimate per range."""

    def __init__(self) -> None:
        self.go = threading.Event()
        self.calls = 0

    def update(self, m: RangeMeasurement, prior: PositionEstimate | None) -> PositionEstimate | None:
        self.go.wait(30.0)
        self.calls += 1
        return PositionEstimate(m.t_host_s, np.zeros(3), None)


def _wait(cond, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_a_stuck_smoother_never_holds_up_a_line_and_every_range_is_counted():
    sunk: list[TagUpdate] = []
    sm, raw = BlockedSmoother(), Recorder()
    p = TagPipeline("T1", queue.Queue(), site=SITE, corrector=FixedCorrector(), estimator=Recorder(),
                    raw_estimator=raw, smoother=sm, sinks=[sunk.append],
                    secondary_budget=SecondaryBudget(max_behind_s=1e-3, max_anchor_hz=1e6, max_age_s=None))
    p.start()
    n = 300
    for i in range(n):
        p.lines.put(ReceivedLine("T1", 10.0 + 0.001 * i, time.perf_counter(), R(f"A{i % 3 + 1}", 3.0, t_ms=i)))
    # The smoother is stuck in its first update, yet every line has had its RLS estimate.
    _wait(lambda: sum(u.estimate is not None for u in sunk) == n)
    assert p.stats().estimates == n and sm.calls == 0
    sm.go.set()
    _wait(p.idle)
    p.stop()
    s = p.stats()
    # Behind (the ranges waited longer than max_behind_s), the worker kept the newest range of each anchor.
    assert s.shed > 0 and sm.calls + s.shed == n and s.smoothed == sm.calls
    assert len(raw.seen) == sm.calls  # the raw-range estimator sheds with it, never on the line thread
    assert [u.line.raw for u in sunk if u.smoothed is not None][-3:] == [R(f"A{i % 3 + 1}", 3.0, t_ms=i)
                                                                         for i in range(n - 3, n)]
    assert (s.good, s.n_bad, s.unprocessed, s.errors) == (n, 0, 0, 0)
    # The secondary estimates come in follow-ups (marked, so the viewer keeps each anchor's newest range).
    follow = [u for u in sunk if u.follow_up]
    assert len(follow) == sm.calls and all(u.estimate is None and u.raw_estimate is not None for u in follow)
    assert all(u.raw_estimate is None for u in sunk if not u.follow_up)


@dataclass(frozen=True)
class Item:
    anchor: str
    t_host_s: float
    t_rx_perf_s: float


def test_each_anchor_feeds_the_secondary_estimators_at_most_max_anchor_hz_by_host_time():
    fed: list[Item] = []
    w = SecondaryWorker("T1", fed.append, budget=SecondaryBudget(max_anchor_hz=20.0, max_behind_s=1e9, max_age_s=None))
    # 2 s of 3 anchors at 100 Hz each (600 lines/s): 20 Hz of each gets through, whatever the threads' timing.
    items = [Item(f"A{k % 3 + 1}", 0.01 * (k // 3) + 0.001 * (k % 3), 0.0) for k in range(600)]
    for it in items:
        w.submit(it)
    w.start()
    w.stop()
    assert w.fed == len(fed) == 3 * 40 and w.shed == 600 - 120
    for a in ("A1", "A2", "A3"):
        t = np.array([it.t_host_s for it in fed if it.anchor == a])
        assert np.diff(t) == pytest.approx(np.full(39, 0.05))
    # An ordinary tag (10 Hz) is never thinned.
    fed.clear()
    w = SecondaryWorker("T1", fed.append, budget=SecondaryBudget(max_age_s=None))  # thinning alone, whatever the host
    w.start()
    for k in range(60):
        w.submit(Item(f"A{k % 3 + 1}", 0.1 * (k // 3) + 0.003 * (k % 3), time.perf_counter()))
    w.stop()
    assert (w.fed, w.shed) == (60, 0)


def test_a_stuck_secondary_estimator_holds_at_most_max_backlog_ranges():
    go = threading.Event()
    fed: list[Item] = []

    def stuck(it: Item) -> None:
        go.wait(30.0)
        fed.append(it)

    w = SecondaryWorker("T1", stuck, budget=SecondaryBudget(max_backlog=50, max_anchor_hz=1e6, max_behind_s=1e9,
                                                                 max_age_s=None))
    w.start()
    w.submit(Item("A1", 0.0, time.perf_counter()))
    _wait(lambda: w.backlog() == 0)  # the first is being worked on (stuck)
    for k in range(1, 501):
        w.submit(Item("A1", float(k), time.perf_counter()))
    assert w.backlog() == 50 and w.shed == 450
    go.set()
    w.stop()
    assert [it.t_host_s for it in fed] == [0.0] + [float(k) for k in range(451, 501)]


def test_a_range_whose_turn_comes_after_max_age_is_shed_so_smoothed_estimates_are_timely_or_not_made():
    go = threading.Event()
    fed: list[tuple[Item, float]] = []
    clock = time.perf_counter

    def step(it: Item) -> None:
        go.wait(30.0)
        fed.append((it, clock() - it.t_rx_perf_s))

    w = SecondaryWorker("T1", step, budget=SecondaryBudget(max_age_s=0.05, max_anchor_hz=1e6, max_behind_s=1e9,
                                                           duty=1.0))
    w.start()
    w.submit(Item("A1", 0.0, clock()))
    _wait(lambda: w.backlog() == 0)  # the first is being worked on, stuck
    for k in range(1, 11):
        w.submit(Item(f"A{k % 3 + 1}", float(k), clock()))
    time.sleep(0.1)  # those ten wait past max_age_s while the first one's step holds the worker
    go.set()
    _wait(lambda: w.fed == 1 and w.idle())
    assert w.shed == 10
    w.submit(Item("A1", 11.0, clock()))  # a fresh one is taken as ever
    _wait(lambda: w.fed == 2)
    w.stop()
    assert [it.t_host_s for it, _ in fed] == [0.0, 11.0] and fed[1][1] < 1.0
    with pytest.raises(ValueError, match="max_age_s"):
        SecondaryBudget(max_age_s=0.0)


def test_the_worker_rests_to_keep_within_its_duty():
    # A step that takes 20 ms at duty 0.25 rests 60 ms after it: 5 steps take >= 0.4 s (a lower bound, not timing).
    def slow(_: Item) -> None:
        time.sleep(0.02)

    w = SecondaryWorker("T1", slow, budget=SecondaryBudget(duty=0.25, max_anchor_hz=1e6, max_behind_s=1e9, max_age_s=None))
    w.start()
    t0 = time.perf_counter()
    for k in range(5):
        w.submit(Item("A1", float(k), time.perf_counter()))
    _wait(lambda: w.fed == 5)
    assert time.perf_counter() - t0 >= 4 * 0.08
    w.stop()


@pytest.mark.slow
def test_1000_lines_per_s_with_the_smoother_every_line_recorded_estimated_and_counted():
    """The acceptance run (bench/bench_live_latency.py --lines-per-s 1000 --seconds 10): the real reader on a pty,
    recording, RLS and smoother. The counts are exact; the latency bound here is loose (a busy 2-core machine),
    the bench gives the figure (target p99 <= 20 ms). Before the fix: 1629 lines dropped, p99 5.5 s."""
    bench = load_bench("bench_live_latency")
    r = bench.run_once(seconds=10.0, n_anchors=8, rate_hz=125.0, model="raw", smoother=True, viewer=False, seed=0)
    assert r["lines"] == 10000
    assert r["recorded_exact"]
    assert (r["drops"], r["unprocessed"], r["bad"], r["errors"], r["unaccounted"]) == (0, 0, 0, 0, 0)
    assert r["timed"] == 10000 - r["rls_start_lines"] and r["rls_start_lines"] <= 2 * 8
    assert r["smoothed"] > 100 and r["shed"] > 0
    # Loose: on a 2-core machine shared with other work (load 6 seen) the p99 reached 0.4 s; before the fix the
    # latency grew without bound (p99 5.5 s over these 10 s).
    assert r["written_all_p99_ms"] < 2000.0
