"""The per-tag pipeline: parser -> corrector -> estimators -> sinks, bad lines, stats, worker thread."""

from __future__ import annotations

import logging
import math
import queue
import time
from dataclasses import dataclass

import numpy as np
import pytest
from live_support import LatestRangesLS, synthetic_walk

from app.live._throttle import Throttle
from app.live.pipeline import (
    Correction,
    PassThroughCorrector,
    PositionEstimate,
    RangeMeasurement,
    TagPipeline,
    TagUpdate,
)
from app.live.serial_reader import ReceivedLine
from calib.protocol import with_checksum
from calib.site import Site

SITE = Site({"A1": np.array([0.0, 0.0, 2.0]), "A2": np.array([8.0, 0.0, 2.2]), "A3": np.array([4.0, 7.0, 2.1])})


class Recorder:
    """Estimator double: keeps what it was given, estimates the anchor it last heard (so outputs are traceable)."""

    def __init__(self) -> None:
        self.seen: list[RangeMeasurement] = []

    def update(self, m: RangeMeasurement) -> PositionEstimate | None:
        self.seen.append(m)
        return PositionEstimate(m.t_host_s, m.p_anchor_site + np.array([0.0, 0.0, -1.0]), np.full(3, 0.01))


@dataclass(frozen=True)
class FixedCorrector:
    """Subtracts 0.2 m from every range, calls anchor A2 NLoS; NaN range where FP power is missing."""

    @property
    def name(self) -> str:
        return "fixed"

    def correct(self, *, anchor, measured) -> Correction:
        range_m = measured["range_m"]
        p = np.where(anchor == "A2", 0.1, 0.9)
        r = np.where(np.isfinite(measured["fppl_dbm"]), range_m - 0.2, np.nan)
        return Correction(p, r, np.full(len(range_m), 0.05))


def line(raw: bytes, t: float = 10.0, t_rx: float = 100.0, tag: str = "T1") -> ReceivedLine:
    return ReceivedLine(tag, t, t_rx, raw)


def R(anchor: str, range_m: float, t_ms: int = 0) -> bytes:
    return with_checksum(f"R,{t_ms},{anchor},{range_m:.2f},-80.00,-82.00").encode() + b"\r"


def bad_checksum(good: bytes) -> bytes:
    """The same line with its checksum off by one."""
    body, hh = good.rstrip(b"\r").rsplit(b"*", 1)
    return body + b"*" + f"{(int(hh, 16) + 1) % 256:02X}".encode() + b"\r"


def make(**kw) -> tuple[TagPipeline, Recorder, Recorder]:
    est, raw = Recorder(), Recorder()
    kw.setdefault("corrector", FixedCorrector())
    p = TagPipeline("T1", queue.Queue(maxsize=100), site=SITE, estimator=est, raw_estimator=raw, **kw)
    return p, est, raw


def test_a_good_line_reaches_both_estimators_and_every_sink():
    got: list[TagUpdate] = []
    p, est, raw = make(sinks=[got.append], clock=lambda: 100.004)
    u = p.process(line(R("A2", 4.0), t=12.5))
    assert u is not None and got == [u]
    (m,), (mr,) = est.seen, raw.seen
    assert (m.anchor, m.t_host_s, m.range_m, m.sigma_m, m.p_los) == ("A2", 12.5, pytest.approx(3.8), 0.05, 0.1)
    np.testing.assert_array_equal(m.p_anchor_site, SITE.anchors["A2"])
    assert (mr.range_m, mr.sigma_m, mr.p_los) == (4.0, 0.10, 1.0)
    assert u.estimate is not None and u.raw_estimate is not None
    assert u.latency_s == pytest.approx(0.004)
    s = p.stats()
    assert (s.good, s.n_bad, s.estimates, s.nlos_share_total) == (1, 0, 1, 1.0)
    assert s.latency_p50_ms == pytest.approx(4.0)


class EveryOtherSmoother:
    """Smoother double: notes what the sinks had received when it ran; an estimate on every second range."""

    def __init__(self, sunk: list[TagUpdate]) -> None:
        self.sunk = sunk
        self.calls: list[tuple[RangeMeasurement, PositionEstimate | None, int]] = []

    def update(self, m: RangeMeasurement, prior: PositionEstimate | None) -> PositionEstimate | None:
        self.calls.append((m, prior, len(self.sunk)))
        if len(self.calls) % 2:
            return None
        return PositionEstimate(m.t_host_s, np.array([1.0, 2.0, 1.1]), None)


def test_the_sinks_get_the_estimates_before_the_smoother_runs_and_its_estimate_after():
    sunk: list[TagUpdate] = []
    now = [100.0]
    sm = EveryOtherSmoother(sunk)
    p, est, _ = make(sinks=[sunk.append], smoother=sm, clock=lambda: now[0])
    now[0] = 100.002
    first = p.process(line(R("A1", 3.0, t_ms=1), t_rx=100.0))
    now[0] = 100.010
    second = p.process(line(R("A3", 3.0, t_ms=2), t_rx=100.005))
    # The smoother ran after the line's update had reached the sinks, with the corrected estimate as its prior.
    assert [n for _, _, n in sm.calls] == [1, 2]
    assert sm.calls[0][1] is first.estimate and sm.calls[0][0].range_m == pytest.approx(2.8)
    # The second line closed a "smoother epoch": its estimate follows as a second update, on its own.
    assert sunk[:2] == [first, second] and len(sunk) == 3
    follow = sunk[2]
    assert follow.line is second.line and follow.smoothed is not None and follow.smoothed.t_host_s == 10.0
    assert follow.estimate is None and follow.raw_estimate is None and second.smoothed is None
    assert second.latency_s == pytest.approx(0.005) and follow.latency_s == pytest.approx(0.005)
    assert (p.stats().estimates, p.stats().smoothed) == (2, 1)


def test_bad_lines_are_counted_by_reason_and_never_fatal(caplog):
    p, est, _ = make()
    bad = [
        b"\x00\xff\xfe\x80 noise",                      # format
        bad_checksum(R("A1", 3.0)),                     # checksum
        b"R,100,A1,3.2",                                # format: a cut-off line
        b"R,100,A1,x.yz,-80.00,-82.00",                 # number
        b"\r",                                          # empty
        b"R,100,A1,3.20,-80.00,-82.00*G1",              # checksum field not hex
    ]
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="app.live.pipeline"):
        for _ in range(50):
            for raw in bad:
                assert p.process(line(raw)) is None
            assert p.process(line(R("A1", 3.0))) is not None
    elapsed_s = time.monotonic() - t0
    s = p.stats()
    assert dict(s.bad) == {"format": 100, "checksum": 100, "number": 50, "empty": 50}
    assert s.good == 50 and len(est.seen) == 50
    # At most one message a second, however fast bad lines come.
    assert 1 <= len(caplog.records) <= 1 + math.floor(elapsed_s)


def test_unknown_anchor_and_uncorrectable_lines_are_counted():
    p, est, raw = make()
    assert p.process(line(R("Z9", 3.0))) is None
    no_fp = b"from: A1\t Range: 3.10 m\t RX power: -80.00 dBm"  # DW1000Ranging without FP power
    u = p.process(line(no_fp))
    assert u is not None and u.estimate is None and u.raw_estimate is not None
    assert est.seen == [] and [m.range_m for m in raw.seen] == [3.1]
    s = p.stats()
    assert (s.good, s.unknown_anchor, s.uncorrectable, s.estimates) == (2, 1, 1, 0)


def test_stats_rate_and_recent_nlos_share_follow_the_window():
    now = [0.0]
    p, _, _ = make(clock=lambda: now[0], stats_window_s=1.0)
    for k in range(20):  # 20 lines in 1 s: A1 LoS, A2 NLoS alternating
        now[0] = 0.05 * k
        p.process(line(R("A1" if k % 2 else "A2", 3.0), t_rx=now[0]))
    now[0] = 0.999
    s = p.stats()
    assert s.rate_hz == pytest.approx(20.0, rel=0.06) and s.nlos_share == pytest.approx(0.5)
    for k in range(10):  # then 10 Hz of LoS only
        now[0] = 1.0 + 0.1 * k
        p.process(line(R("A1", 3.0), t_rx=now[0]))
    now[0] = 2.0
    s = p.stats()
    assert s.rate_hz == pytest.approx(10.0) and s.nlos_share == 0.0 and s.nlos_share_total == pytest.approx(10 / 30)


def test_worker_drains_the_queue_and_survives_a_failing_sink():
    calls = []

    def flaky(u: TagUpdate) -> None:
        calls.append(u)
        if len(calls) % 3 == 0:
            raise OSError("disk full")

    p, est, _ = make(sinks=[flaky])
    p.start()
    for i in range(30):
        p.lines.put(line(R("A1", 3.0 + 0.01 * i, t_ms=i), t_rx=time.perf_counter()))
    p.lines.put(line(b"garbage"))
    p.stop()  # drains first
    s = p.stats()
    assert len(calls) == 30 and s.errors == 10 and s.n_bad == 1 and s.estimates == 30
    assert [m.range_m for m in est.seen] == pytest.approx([2.8 + 0.01 * i for i in range(30)])


def test_tags_are_independent():
    a, b = make()[0], make()[0]
    walk = synthetic_walk(minutes=0.1)
    for raw in walk.lines:
        a.process(line(raw))
        b.process(line(b"\x00 not a line"))
    assert a.stats().good == len(walk.lines) and a.stats().n_bad == 0
    assert b.stats().good == 0 and b.stats().n_bad == len(walk.lines)


def test_pass_through_with_a_real_estimator_tracks_the_walk():
    walk = synthetic_walk(minutes=0.5, seed=3)
    p = TagPipeline("T1", queue.Queue(), site=SITE, corrector=PassThroughCorrector(), estimator=LatestRangesLS())
    ests = [u.estimate for raw, t in zip(walk.lines, walk.line_t_s) if (u := p.process(line(raw, t=t)))]
    ests = [e for e in ests if e is not None]
    assert len(ests) == len(walk.lines) - 2  # from the third anchor on
    t = np.array([e.t_host_s for e in ests])
    p_est = np.array([e.p_tag_site for e in ests])
    truth = np.column_stack([np.interp(t, walk.t_s, walk.p_site[:, k]) for k in range(3)])
    err = np.linalg.norm(p_est[:, :2] - truth[:, :2], axis=1)
    assert np.sqrt(np.mean(err[30:] ** 2)) < 0.15


def test_throttle_lets_one_through_per_interval_and_counts_the_rest():
    now = [0.0]
    th = Throttle(1.0, clock=lambda: now[0])
    out = []
    for k in range(25):
        now[0] = 0.1 * k
        out.append(th.tick())
    assert [i for i, v in enumerate(out) if v is not None] == [0, 10, 20]
    assert out[10] == 9 and out[20] == 9


def test_impossible_values_are_bad_lines_by_rule_not_uncorrectable_ranges():
    p, est, raw = make()
    for bad in (b"R,1,A1,1e300,-80.00,-82.00", b"R,1,A1,-5.00,-80.00,-82.00", b"D,1,A1,3.0,8000,9000,7000,6000,0,64"):
        assert p.process(line(bad)) is None
    s = p.stats()
    assert dict(s.bad) == {"range_m out of [-1, 1000] m": 2, "rxpacc below 1": 1}
    assert s.good == 0 and s.uncorrectable == 0 and est.seen == [] and raw.seen == []
