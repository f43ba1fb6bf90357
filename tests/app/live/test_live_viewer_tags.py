"""The viewer with many tags: names, colours, stale greying, legend, tables, replay progress, truth; in Chromium."""

from __future__ import annotations

import html
import math
import re
import subprocess

import numpy as np
import pytest
from browser_support import chromium_cmd
from live_support import LatestRangesLS, make_site, synthetic_walk

from app.live.pipeline import PassThroughCorrector, PositionEstimate, TagUpdate
from app.live.replay import DirectSource
from app.live.serial_reader import ReceivedLine
from app.live.session import build_session, run_until
from app.live.snapshot import ReplayProgress, SnapshotCollector
from app.live.viewer import STALE_COLOUR, LiveViewer, TruthTrack, grid_steps, tag_colour, truth_tracks
from calib.io.protocol import Reading
from calib.io.recording import RecordedLine
from calib.io.site import Site
from calib.io.trajectory import Trajectory

ANCHORS = {f"A{i + 1}": np.array([10.0 * math.cos(i * math.pi / 4), 8.0 * math.sin(i * math.pi / 4), 2.5])
           for i in range(8)}
SITE = Site(ANCHORS)
N_TAGS = 20


def _update(tag: str, t_perf_s: float, p, *, anchor: str = "A1") -> TagUpdate:
    line = ReceivedLine(tag, t_perf_s, t_perf_s, b"")
    est = PositionEstimate(t_perf_s, np.asarray(p, float), np.full(3, 0.04))
    return TagUpdate(tag, line, Reading(0.0, anchor, 5.0, -80.0, -82.0, "R"), 0.9, 5.0, 0.1, est, est, 1e-3)


def walk_tags(collector: SnapshotCollector, n_tags: int, t0_s: float, steps: int = 10) -> None:
    """Each tag on its own circle, one estimate per 0.1 s."""
    for k in range(steps):
        for i in range(n_tags):
            a = 0.3 * k + i
            collector.sink(_update(f"T{i + 1}", t0_s + 0.1 * k, [3.0 * math.cos(a), 2.0 * math.sin(a), 1.1],
                                   anchor=f"A{1 + (i + k) % 8}"))


@pytest.fixture
def viewer():
    v = LiveViewer(SITE, port=0, trail_interval_s=0.0, tables_interval_s=0.0)
    yield v
    v.close()


def test_twenty_tags_have_named_nodes_distinct_colours_a_legend_and_tables(viewer):
    c = SnapshotCollector(ANCHORS, trail_spacing_m=0.0)
    walk_tags(c, N_TAGS, 0.0)
    snap = c.build(now_perf_s=1.0)
    viewer.show(snap)
    scene = viewer.server.scene
    # A fifth of the trails per refresh (at least 4), so that they are not all sent at once.
    assert sum(len(scene.get_handle_by_name(f"/tags/T{i + 1}/trail").points) > 0 for i in range(N_TAGS)) == 4
    for _ in range(4):
        viewer.show(snap)
    colours = set()
    for i in range(N_TAGS):
        name = f"T{i + 1}"
        marker = scene.get_handle_by_name(f"/tags/{name}/oluc")
        assert marker.visible
        np.testing.assert_allclose(marker.position, snap.tags[i].p_tag_site, atol=1e-9)
        assert scene.get_handle_by_name(f"/tags/{name}/oluc/label").text == name
        assert scene.get_handle_by_name(f"/tags/{name}/trail").points.shape == (10, 3)
        colours.add(tuple(marker.color))
    assert len(colours) == N_TAGS and STALE_COLOUR not in colours
    assert all(tag_colour(i) != tag_colour(j) for i in range(60) for j in range(i))
    legend = viewer._legend.content
    assert all(f"{html.escape(f'T{i + 1}')}</div>" in legend for i in range(N_TAGS))
    assert "grid: cells 1 m, sections 2 m" in legend
    tags = viewer._tags_html.content
    assert tags.count("<tr>") == 1 + N_TAGS and tags.count(">live<") == N_TAGS
    anchors = viewer._anchors_html.content
    assert anchors.count("<tr>") == 1 + 8
    # 20 tags x 10 lines over 1 s (the window so far), anchor 1 + (i + k) % 8 for tag i's k-th line.
    rates = re.findall(r">A\d</td><td style='padding-right:0.5em'>([\d.]+)<", anchors)
    want = np.bincount([(i + k) % 8 for i in range(N_TAGS) for k in range(10)], minlength=8)
    assert [float(r) for r in rates] == [float(n) for n in want]
    # The grid's scale is written on the floor, in metres.
    assert scene.get_handle_by_name("/scale/x/10").text == "10 m"
    assert scene.get_handle_by_name("/scale/y/4").text == "4 m"
    assert grid_steps(8.0) == (0.5, 1.0) and grid_steps(200.0) == (5.0, 25.0)


def test_a_silent_tag_turns_grey_says_stale_and_comes_back(viewer):
    c = SnapshotCollector(ANCHORS)
    walk_tags(c, 3, 0.0)
    viewer.show(c.build(now_perf_s=1.0))
    scene = viewer.server.scene
    walk_tags(c, 2, 9.0)  # T3 says nothing more
    viewer.show(c.build(now_perf_s=11.0))
    t3 = scene.get_handle_by_name("/tags/T3/oluc")
    assert tuple(t3.color) == STALE_COLOUR and scene.get_handle_by_name("/tags/T3/oluc/label").text == "T3 (stale)"
    assert tuple(np.asarray(scene.get_handle_by_name("/tags/T3/trail").colors).reshape(-1, 3)[0]) == STALE_COLOUR
    assert tuple(scene.get_handle_by_name("/tags/T1/oluc").color) == tag_colour(0)
    assert t3.visible  # greyed, not dropped
    assert "T3 (stale)</div>" in viewer._legend.content and ">stale (10 s)<" in viewer._tags_html.content
    walk_tags(c, 3, 11.0)
    viewer.show(c.build(now_perf_s=12.0))
    assert tuple(t3.color) == tag_colour(2) and scene.get_handle_by_name("/tags/T3/oluc/label").text == "T3"
    assert "(stale)" not in viewer._tags_html.content


def test_replay_shows_progress_and_ends_with_replay_finished_not_port_lost(tmp_path):
    site = make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=0.1)
    lines = [RecordedLine(float(t), raw) for t, raw in zip(walk.line_t_s, walk.lines)]
    viewer = LiveViewer(site, ["T1"], port=0, tables_interval_s=0.0)
    sources: list[DirectSource] = []

    def make_source(tag, q):
        sources.append(DirectSource(lines, q, tag=tag, speed=math.inf))
        return sources[-1]

    def progress() -> ReplayProgress:
        return ReplayProgress(sources[0].counters().lines, sources[0].n_lines,
                              sources[0].finished() and session.idle())

    session = build_session(["T1"], site=site, corrector=PassThroughCorrector(),
                            estimator_factory=lambda tag: LatestRangesLS(), make_source=make_source, viewer=viewer,
                            progress=progress)
    try:
        viewer.show(session.snapshot())
        assert viewer._replay_folder.visible and viewer._replay_bar.value == 0.0
        assert viewer._replay_md.content == f"replay 0 %: 0 of {len(lines)} lines"
        session.start()
        run_until(session, finished=lambda: progress().finished, refresh_s=0.01)
        session.render()
        assert viewer._replay_bar.value == 100.0
        assert viewer._replay_md.content == f"**replay finished**: {len(lines)} of {len(lines)} lines"
        assert sources[0].counters().connected is False  # the source has ended ...
        assert "port lost" not in viewer._tags_html.content  # ... which in a replay is no lost port
        assert ">replay finished<" in viewer._tags_html.content
    finally:
        session.close()
    assert ReplayProgress(30, 120, False).fraction == 0.25


def test_truth_is_drawn_per_tag_with_its_position_now_and_the_error(viewer):
    t = np.linspace(0.0, 10.0, 101)
    traj = Trajectory(np.concatenate([t, t]), np.vstack([np.column_stack([t, 0 * t, 0 * t + 1.1]),
                                                         np.column_stack([0 * t, t, 0 * t + 1.1])]),
                      tag=np.array(["T1"] * 101 + ["T2"] * 101, dtype=object))
    tracks = truth_tracks(traj, default_tag="X")
    assert list(tracks) == ["T1", "T2"]
    v = LiveViewer(SITE, port=0, truth=tracks, tables_interval_s=0.0)
    try:
        scene = v.server.scene
        path = scene.get_handle_by_name("/truth/T2/path")
        np.testing.assert_allclose(path.points[-1, 1], [0.0, 10.0, 1.1], atol=1e-6)
        c = SnapshotCollector(ANCHORS)
        c.sink(_update("T1", 4.25, [4.25, 0.3, 1.1]))  # estimate time 4.25 s: truth (4.25, 0, 1.1)
        v.show(c.build(now_perf_s=4.3))
        assert v.truth_tags == ("T1",)  # T2 has not been heard yet: its path only
        now = scene.get_handle_by_name("/truth/now")
        np.testing.assert_allclose(now.points, [[4.25, 0.0, 1.1]], atol=1e-6)
        assert tuple(np.asarray(now.colors).reshape(-1, 3)[0]) == tag_colour(0)
        assert ">0.30</td>" in v._tags_html.content  # the error column: 0.3 m off the truth
        assert "truth in the tag's colour" in v._legend.content
        assert tuple(np.asarray(path.colors).reshape(-1, 3)[0]) == v.colour_of("T2") == tag_colour(1)  # truth's tags take the colours
    finally:
        v.close()
    single = truth_tracks(Trajectory(np.array([0.0, 1.0, 1.0]), np.zeros((3, 3))), default_tag="T1")
    assert list(single) == ["T1"] and TruthTrack(single["T1"].t_s, single["T1"].p_site).at(1.6) is None
    assert single["T1"].at(1.4) is not None and len(single["T1"].t_s) == 2  # an end holds; one time kept once


def test_trails_are_sent_at_most_every_interval_and_still_markers_are_not_resent():
    now = [0.0]
    v = LiveViewer(SITE, port=0, trail_interval_s=0.5, clock=lambda: now[0])
    try:
        c = SnapshotCollector(ANCHORS, trail_spacing_m=0.0)
        walk_tags(c, 1, 0.0, steps=3)
        v.show(c.build(now_perf_s=0.3))
        trail = v.server.scene.get_handle_by_name("/tags/T1/trail")
        assert trail.points.shape == (3, 3)
        walk_tags(c, 1, 0.3, steps=2)
        now[0] = 0.2
        v.show(c.build(now_perf_s=0.5))
        assert trail.points.shape == (3, 3)  # not yet
        now[0] = 0.6
        v.show(c.build(now_perf_s=0.6))
        assert trail.points.shape == (5, 3)
        sent = []
        marker = v.server.scene.get_handle_by_name("/tags/T1/oluc")
        orig = type(marker).position.fset

        def spy(self, value):
            sent.append(value)
            orig(self, value)

        type(marker).position = property(type(marker).position.fget, spy)
        try:
            v.show(c.build(now_perf_s=0.7))  # nothing moved
            assert sent == []
        finally:
            type(marker).position = property(type(marker).position.fget, orig)
    finally:
        v.close()


@pytest.mark.slow
def test_page_shows_twenty_tags_the_legend_and_the_anchor_table_in_headless_chromium(viewer, tmp_path):
    """Checked by content: the scene's node names through viser's server API and the page's text (its DOM)."""
    c = SnapshotCollector(ANCHORS)
    walk_tags(c, N_TAGS, 0.0)
    viewer.show(c.build(now_perf_s=1.0))
    connected: list[int] = []
    viewer.server.on_client_connect(lambda client: connected.append(client.client_id))
    cmd = chromium_cmd(tmp_path / "profile", "--window-size=1400,1000", "--virtual-time-budget=8000", "--dump-dom",
                       viewer.url)
    run = subprocess.run(cmd, capture_output=True, timeout=180)
    assert run.returncode == 0, run.stderr.decode(errors="replace")[-2000:]
    assert connected, "the page never opened a websocket to the viewer"
    page = run.stdout.decode(errors="replace")
    text = re.sub(r"\s+", " ", html.unescape(re.sub(r"<[^>]+>", " ", page)))
    for i in range(N_TAGS):
        assert re.search(rf"\bT{i + 1}\b", text), f"T{i + 1} is not on the page"
        assert viewer.server.scene.get_handle_by_name(f"/tags/T{i + 1}/oluc/label").text == f"T{i + 1}"
    assert 'class="oluc-legend"' in page and "raw-range estimate" in text and "grid: cells 1 m" in text
    assert 'class="oluc-anchors"' in page and all(f"A{k}" in text for k in range(1, 9))
    assert "bad lines" in text and "NLoS" in text
    assert page.count("<tr>") >= 1 + N_TAGS + 1 + 8 or page.count("<tr") >= 1 + N_TAGS + 1 + 8


def test_oluc_replay_truth_reaches_the_viewer_and_its_end_reads_replay_finished(tmp_path, monkeypatch, capsys):
    import json

    import app.commands.replay as replay_cmd
    from app.cli import main
    from calib.io.recording import RecordingWriter
    from calib.io.trajectory import write_trajectory

    monkeypatch.setattr(replay_cmd, "banked_estimator_factory", lambda site: (lambda tag: LatestRangesLS()))
    monkeypatch.setattr(replay_cmd, "smoother_factory", lambda site, **kw: None)
    make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=0.1)
    with RecordingWriter(tmp_path / "uwb.log") as w:
        for t, raw in zip(walk.line_t_s, walk.lines):
            w.write(float(t), raw)
    write_trajectory(Trajectory(walk.t_s, walk.p_site), tmp_path / "truth.csv")
    seen: dict[str, object] = {}

    def close(self):
        seen.update(replay=self._replay_md.content, tags=self._tags_html.content, truth=self.truth_tags,
                    path=self.server.scene.get_handle_by_name("/truth/T1/path") is not None)
        original_close(self)

    original_close = LiveViewer.close

    monkeypatch.setattr(LiveViewer, "close", close)
    # The run directory's truth.csv is taken without --truth; --truth names one explicitly.
    for extra in ([], ["--truth", str(tmp_path / "truth.csv")]):
        seen.clear()
        assert main(["replay", str(tmp_path), "--site", str(tmp_path / "site.toml"), "--model", "raw", "--speed",
                     "inf", "--viewer-port", "0", "--json", *extra]) == 0
        (stats,) = json.loads(capsys.readouterr().out)["tags"].values()
        assert stats["good"] == len(walk.lines)
        assert seen["replay"] == f"**replay finished**: {len(walk.lines)} of {len(walk.lines)} lines"
        assert "port lost" not in seen["tags"] and ">replay finished<" in seen["tags"]
        assert seen["truth"] == ("T1",) and seen["path"] is True
        err = re.search(r">live<|>replay finished</td><td[^>]*>[^<]*</td><td[^>]*>[^<]*</td><td[^>]*>([\d.]+)<",
                        seen["tags"])
        assert err is not None and float(err.group(1)) < 0.5  # the error column against the truth


def test_bench_viewer_runs_and_reports_the_cost_per_update():
    from bench.bench_viewer import run

    r = run(n_tags=5, n_anchors=3, n_updates=5)
    assert r["tags"] == 5 and r["updates"] == 5
    assert 0.0 < r["build_ms_median"] and 0.0 < r["show_ms_median"] <= r["show_ms_p95"]
    assert 0.0 < r["sink_us_per_line_median"] and r["update_cpu_ms_median"] > 0.0


def test_flush_sends_the_tables_and_every_trail_whatever_the_throttles():
    v = LiveViewer(SITE, port=0, trail_interval_s=100.0, tables_interval_s=100.0)
    try:
        c = SnapshotCollector(ANCHORS, trail_spacing_m=0.0)
        walk_tags(c, 1, 0.0, steps=2)
        v.show(c.build(now_perf_s=0.2))
        walk_tags(c, 12, 0.2, steps=2)
        v.show(c.build(now_perf_s=0.4))
        assert v._tags_html.content.count("<tr>") == 2  # the tables wait for their interval
        v.show(c.build(now_perf_s=0.4, replay=ReplayProgress(5, 5, True)), flush=True)
        assert v._tags_html.content.count("<tr>") == 13 and v._replay_md.content.startswith("**replay finished**")
        trails = [len(v.server.scene.get_handle_by_name(f"/tags/T{i + 1}/trail").points) for i in range(12)]
        assert trails == [4] + [2] * 11
    finally:
        v.close()
