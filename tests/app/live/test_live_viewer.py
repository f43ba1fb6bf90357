"""The viser viewer: scene nodes, GUI text and controls on the server side (from snapshots), and a real page in
headless Chromium."""

from __future__ import annotations

import queue
import subprocess
import time

import numpy as np
import pytest
from browser_support import chromium_cmd
from live_support import LatestRangesLS, synthetic_walk
from PIL import Image

from app.live.pipeline import Correction, TagPipeline
from app.live.serial_reader import ReceivedLine
from app.live.snapshot import SnapshotCollector
from app.live.viewer import STALE_COLOUR, LiveViewer, los_colour, ring_segments
from calib.io.site import Site

SITE = Site({"A1": np.array([0.0, 0.0, 2.0]), "A2": np.array([8.0, 0.0, 2.2]), "A3": np.array([4.0, 7.0, 2.1])})


class NlosA2:
    """A2 is always called NLoS (p = 0.1) and corrected by -0.3 m; the others are LoS and left alone."""

    name = "test"

    def correct(self, *, anchor, measured) -> Correction:
        range_m = measured["range_m"]
        nlos = anchor == "A2"
        return Correction(np.where(nlos, 0.1, 0.95), np.where(nlos, range_m - 0.3, range_m),
                          np.full(len(range_m), 0.05))


@pytest.fixture
def viewer():
    v = LiveViewer(SITE, ["T1"], port=0, trail_interval_s=0.0, tables_interval_s=0.0)
    yield v
    v.close()


@pytest.fixture
def collector():
    return SnapshotCollector(SITE.anchors)


def feed(collector: SnapshotCollector, minutes: float = 0.05) -> TagPipeline:
    p = TagPipeline("T1", queue.Queue(), site=SITE, corrector=NlosA2(), estimator=LatestRangesLS(),
                    raw_estimator=LatestRangesLS(), sinks=[collector.sink])
    walk = synthetic_walk(minutes=minutes)
    for raw, t in zip(walk.lines, walk.line_t_s):
        p.process(ReceivedLine("T1", float(t), time.perf_counter(), raw))
    return p


def show(viewer: LiveViewer, collector: SnapshotCollector, p: TagPipeline):
    snap = collector.build([p.stats()], now_perf_s=time.perf_counter())
    viewer.show(snap)
    return snap


def _rings_by_anchor(rings) -> dict[str, tuple[np.ndarray, tuple[int, int, int], float]]:
    """Split the ring node into rings (64 segments each): anchor nearest the centre -> (centre, colour, radius)."""
    pts = np.asarray(rings.points, dtype=np.float64).reshape(-1, 64, 2, 3)
    cols = np.asarray(rings.colors).reshape(-1, 64, 2, 3)
    out = {}
    for ring, col in zip(pts, cols):
        centre = ring[:, 0].mean(axis=0)
        a = min(SITE.anchors, key=lambda k: np.linalg.norm(SITE.anchors[k][:2] - centre[:2]))
        out[a] = (centre, tuple(int(c) for c in col[0, 0]), float(np.linalg.norm(ring[0, 0, :2] - centre[:2])))
    return out


def test_ring_is_the_horizontal_cut_of_the_range_sphere():
    pa = np.array([1.0, 2.0, 3.0])
    seg = ring_segments(pa, 5.0, 0.0, n=32)
    assert seg.shape == (32, 2, 3) and seg.dtype == np.float32
    r_h = np.linalg.norm(seg[:, 0, :2] - pa[:2], axis=1)
    np.testing.assert_allclose(r_h, 4.0, rtol=1e-6)
    np.testing.assert_allclose(seg[:, 0, 2], 0.0)
    np.testing.assert_allclose(seg[1:, 0], seg[:-1, 1])  # a closed chain
    assert np.allclose(ring_segments(pa, 1.0, 0.0)[:, :, :2], pa[:2])  # plane out of reach: a point
    assert los_colour(1.0)[1] > los_colour(1.0)[0] and los_colour(0.0)[0] > los_colour(0.0)[1]


def test_scene_has_anchors_tag_raw_estimate_trail_and_rings(viewer, collector):
    scene = viewer.server.scene
    for a in SITE.anchors:
        np.testing.assert_allclose(scene.get_handle_by_name(f"/anchors/{a}").position, SITE.anchors[a])
    viewer.show(collector.build(now_perf_s=time.perf_counter()))
    assert scene.get_handle_by_name("/tags/T1/oluc") is None  # no tag before its first line
    p = feed(collector)
    snap = show(viewer, collector, p)
    tag = scene.get_handle_by_name("/tags/T1/oluc")
    assert tag.visible and viewer.raw_tags == ("T1",)
    np.testing.assert_allclose(scene.get_handle_by_name("/raw").points, [snap.tags[0].p_raw_site], atol=1e-5)
    assert scene.get_handle_by_name("/tags/T1/oluc/label").text == "T1"
    np.testing.assert_allclose(tag.position, snap.tags[0].p_tag_site)
    trail = scene.get_handle_by_name("/tags/T1/trail")
    assert 10 < trail.points.shape[0] == snap.tags[0].trail_total <= p.stats().estimates
    assert viewer.rings_tag == "T1"  # the only tag: its rings are shown
    rings = scene.get_handle_by_name("/rings")
    assert rings.visible and rings.points.shape == (3 * 64, 2, 3)  # one ring per anchor heard
    per_anchor = _rings_by_anchor(rings)
    assert per_anchor["A2"][1] == los_colour(0.1) and per_anchor["A1"][1] == los_colour(0.95)
    # Each ring is centred on its anchor, in the plane of the tag estimate.
    z = tag.position[2]
    for a, (centre, _, _) in per_anchor.items():
        np.testing.assert_allclose(centre, [*SITE.anchors[a][:2], z], atol=1e-5)
    assert ">T1</td><td style='padding-right:0.5em'>live<" in viewer._tags_html.content
    assert ">A2</td><td style='padding-right:0.5em'>" in viewer._anchors_html.content


def test_pause_reset_and_raw_corrected_toggle(viewer, collector):
    scene = viewer.server.scene
    p = feed(collector)
    show(viewer, collector, p)
    tag = scene.get_handle_by_name("/tags/T1/oluc")
    trail = scene.get_handle_by_name("/tags/T1/trail")
    rings = scene.get_handle_by_name("/rings")

    viewer.set_paused(True)
    before = np.array(tag.position)
    feed(collector, minutes=0.02)
    show(viewer, collector, p)
    np.testing.assert_array_equal(tag.position, before)  # frozen while paused
    assert viewer._pause_button.label == "Resume" and "<b>paused</b>" in viewer._tags_html.content
    viewer.set_paused(False)
    show(viewer, collector, p)
    assert not np.array_equal(tag.position, before)

    viewer.reset_trail()
    show(viewer, collector, p)
    assert trail.points.shape == (0, 3)
    feed(collector, minutes=0.02)
    show(viewer, collector, p)
    assert 0 < trail.points.shape[0] < 20  # only the points since the reset

    dz = SITE.anchors["A2"][2] - tag.position[2]
    _, _, corrected_radius = _rings_by_anchor(rings)["A2"]
    viewer.set_show_corrected(False)
    show(viewer, collector, p)
    _, colour, raw_radius = _rings_by_anchor(rings)["A2"]
    # The corrector took 0.3 m off every A2 range: the rings' slant ranges differ by that.
    assert np.hypot(raw_radius, dz) - np.hypot(corrected_radius, dz) == pytest.approx(0.3, abs=1e-4)
    assert colour == (130, 130, 130)
    assert viewer._corrected_box.value is False
    assert STALE_COLOUR != tuple(scene.get_handle_by_name("/tags/T1/oluc").color)


@pytest.mark.slow
def test_viewer_page_connects_and_renders_in_headless_chromium(viewer, collector, tmp_path):
    connected: list[int] = []
    viewer.server.on_client_connect(lambda client: connected.append(client.client_id))
    p = feed(collector)
    show(viewer, collector, p)
    # The page is a JS app that connects over a websocket and draws with WebGL (software-rendered here): on a busy
    # machine it may not have drawn within the virtual-time budget, so a blank frame is retried with a longer one.
    for attempt, budget_ms in enumerate((5000, 10000, 20000)):
        shot = tmp_path / f"viewer{attempt}.png"
        cmd = chromium_cmd(tmp_path / f"profile{attempt}", f"--screenshot={shot}", "--window-size=1000,700",
                           f"--virtual-time-budget={budget_ms}", viewer.url)
        run = subprocess.run(cmd, capture_output=True, timeout=180)
        assert run.returncode == 0, run.stderr.decode(errors="replace")[-2000:]
        img = np.asarray(Image.open(shot).convert("RGB"), dtype=np.float64)
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        # The first tag is drawn blue (31, 119, 180), shaded darker or lighter; nothing else in the scene is blue.
        blue = (b > 100) & (b > r + 60) & (b > g + 25)
        if connected and blue.sum() > 20:
            break
    assert connected, "the page never opened a websocket to the viewer"
    assert img.shape[:2] == (700, 1000)
    assert img.std() > 5.0, "blank screenshot"
    assert blue.sum() > 20, "the tag is not on the page"
    tag = viewer.server.scene.get_handle_by_name("/tags/T1/oluc")
    assert tag is not None and tag.visible
    assert 0.0 < tag.position[0] < 8.0 and 0.0 < tag.position[1] < 7.0
