"""The viewer's snapshot: built from pipeline updates, bad lines and stats, independent of any viewer."""

from __future__ import annotations

import math
import queue
import time

import numpy as np
import pytest

from app.live.pipeline import PassThroughCorrector, PositionEstimate, TagPipeline, TagUpdate
from app.live.serial_reader import ReceivedLine
from app.live.snapshot import ReplayProgress, SnapshotCollector, anchor_of_line
from calib.io.protocol import Reading, with_checksum

ANCHORS = {"A1": np.array([0.0, 0.0, 2.0]), "A2": np.array([8.0, 0.0, 2.0]), "A3": np.array([4.0, 7.0, 2.0])}


def update(tag: str, anchor: str, t_perf_s: float, p=None, *, p_los: float = 0.9, smoothed=None,
           follow_up: bool = False) -> TagUpdate:
    line = ReceivedLine(tag, t_perf_s, t_perf_s, b"R,0,A1,1.0,-80,-82")
    est = None if p is None else PositionEstimate(t_perf_s + 100.0, np.asarray(p, float), np.full(3, 0.01))
    sm = None if smoothed is None else PositionEstimate(t_perf_s + 100.0, np.asarray(smoothed, float))
    return TagUpdate(tag, line, Reading(0.0, anchor, 5.0, -80.0, -82.0, "R"), p_los, 4.8, 0.1, est, None, 1e-3,
                     smoothed=sm, follow_up=follow_up)


def test_tags_appear_with_their_first_line_and_carry_position_trail_and_ranges():
    c = SnapshotCollector(ANCHORS, trail_spacing_m=0.05)
    assert c.build(now_perf_s=0.0).tags == ()
    for i in range(10):
        c.sink(update("B", "A1", 0.1 * i, [0.02 * i, 1.0, 1.0]))  # 2 cm steps: every 3rd point kept
    c.sink(update("A", "A2", 1.0, [3.0, 3.0, 1.0], p_los=0.2))
    snap = c.build(now_perf_s=2.0)
    assert [t.name for t in snap.tags] == ["B", "A"]
    b, a = snap.tags
    np.testing.assert_allclose(b.p_tag_site, [0.18, 1.0, 1.0])
    np.testing.assert_allclose(b.cov_site, 0.01)
    assert b.t_host_s == pytest.approx(100.9)
    assert b.trail_site.shape == (4, 3) and b.trail_site.dtype == np.float32 and b.trail_total == 4
    np.testing.assert_allclose(b.trail_site[:, 0], [0.0, 0.06, 0.12, 0.18], atol=1e-6)
    assert [r.anchor for r in a.ranges] == ["A2"] and a.ranges[0].p_los == 0.2
    assert b.silent_s == pytest.approx(1.1) and not b.stale


def test_trail_keeps_the_newest_points_oldest_first_and_prefers_the_smoother():
    c = SnapshotCollector(ANCHORS, trail_points=3, trail_spacing_m=0.0)
    for i in range(5):
        c.sink(update("T1", "A1", float(i), [float(i), 0.0, 0.0]))
    (t,) = c.build(now_perf_s=5.0).tags
    np.testing.assert_allclose(t.trail_site[:, 0], [2.0, 3.0, 4.0])
    assert t.trail_total == 5
    c.sink(update("T1", "A1", 5.0, None, smoothed=[9.0, 9.0, 0.0], follow_up=True))
    (t,) = c.build(now_perf_s=5.0).tags
    np.testing.assert_allclose(t.trail_site, [[9.0, 9.0, 0.0]])
    assert t.silent_s == pytest.approx(1.0)  # a follow-up repeats an old line: not news of the tag


def test_a_tag_silent_for_ten_seconds_is_stale_not_dropped():
    c = SnapshotCollector(ANCHORS)
    c.sink(update("T1", "A1", 100.0, [1.0, 1.0, 1.0]))
    c.sink(update("T2", "A1", 105.0, [2.0, 1.0, 1.0]))
    snap = c.build(now_perf_s=110.5)
    assert [(t.name, t.stale) for t in snap.tags] == [("T1", True), ("T2", False)]
    np.testing.assert_allclose(snap.tags[0].p_tag_site, [1.0, 1.0, 1.0])  # kept, with its last position


def test_anchor_health_rate_nlos_share_and_bad_lines():
    c = SnapshotCollector(ANCHORS, window_s=5.0)
    for i in range(50):  # A1: 10 Hz over 5 s, 1 in 5 NLoS
        c.sink(update("T1", "A1", 0.1 * i, None, p_los=0.1 if i % 5 == 0 else 0.9))
    c.sink(update("T1", "A9", 1.0, None))  # not a site anchor: no row
    bad = with_checksum("R,10,A2,3.20,-80.1,-82.0")[:-2] + "00"  # checksum broken, fields intact
    for raw in (bad, "garbage", "R,10,A3,3.2,-80"):
        c.bad_line(ReceivedLine("T1", 0.0, 0.0, raw.encode()), None)  # type: ignore[arg-type]
    anchors = {a.name: a for a in c.build(now_perf_s=5.0).anchors}
    assert list(anchors) == ["A1", "A2", "A3"]
    assert anchors["A1"].rate_hz == pytest.approx(10.0)
    assert anchors["A1"].nlos_share == pytest.approx(0.2)
    assert anchors["A2"].bad_lines == 1 and anchors["A3"].bad_lines == 0 and anchors["A1"].bad_lines == 0
    assert anchors["A2"].rate_hz == 0.0 and math.isnan(anchors["A2"].nlos_share)
    np.testing.assert_allclose(anchors["A3"].p_anchor_site, ANCHORS["A3"])
    assert c.build(now_perf_s=20.0).anchors[0].rate_hz == 0.0  # the window moved on


@pytest.mark.parametrize("raw, anchor", [
    (b"R,10,A2,3.2,-80,-82\r\n", "A2"),
    (b"T,10,T7,A4,3.2,-80,-82*1F", "A4"),
    (b"D,10,A5,3.2,1,2,3,4,5,x", "A5"),
    (b"from: 1a2b\t Range: x m", "1A2B"),
    (b"R,10,A2,3.2", None),
    (b"hello", None),
])
def test_anchor_of_a_bad_line(raw, anchor):
    assert anchor_of_line(raw) == anchor


def test_pipeline_reports_bad_lines_to_the_collector_and_stats_fill_the_tag_rows():
    c = SnapshotCollector(ANCHORS)
    p = TagPipeline("T1", queue.Queue(), site=_site(), corrector=PassThroughCorrector(), estimator=_NoEstimate(),
                    sinks=[c.sink], bad_line_sinks=[c.bad_line])
    now = time.perf_counter()
    for raw in (b"R,10,A1,3.20,-80.0,-82.0", b"R,11,A2,x,-80.0,-82.0", b"OLUC DWM1000 tag fw 1.2 ready"):
        p.process(ReceivedLine("T1", 0.0, now, raw))
    snap = c.build([p.stats()], now_perf_s=now + 1.0)
    (t,) = snap.tags
    assert t.bad_lines == 1 and t.estimates == 0 and t.p_tag_site is None
    assert {a.name: a.bad_lines for a in snap.anchors} == {"A1": 0, "A2": 1, "A3": 0}


def test_replay_progress_and_port_lost():
    assert ReplayProgress(25, 100, False).fraction == 0.25
    assert ReplayProgress(99, 100, True).fraction == 1.0
    assert ReplayProgress(0, 0, False).fraction == 0.0
    c = SnapshotCollector(ANCHORS)
    p = TagPipeline("T1", queue.Queue(), site=_site(), corrector=PassThroughCorrector(), estimator=_NoEstimate(),
                    source=lambda: _Counters(connected=False))
    (live,) = c.build([p.stats()], now_perf_s=0.0).tags
    assert live.port_lost
    (replayed,) = c.build([p.stats()], now_perf_s=0.0, replay=ReplayProgress(10, 10, True)).tags
    assert not replayed.port_lost  # a replay's source ends with the recording


def _site():
    from calib.io.site import Site

    return Site(dict(ANCHORS))


class _NoEstimate:
    def update(self, m):
        return None


def _Counters(connected: bool):
    from app.live.serial_reader import SourceCounters

    return SourceCounters(lines=3, connects=1, connected=connected)
