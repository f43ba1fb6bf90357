"""The browser view of a live session (viser): anchors, each tag's OLUC estimate with the raw-range estimate beside it,
a trail, per-anchor range rings coloured by p(LoS), GUI controls and a stats panel.

The viewer is passive. ``sink`` (called on the pipeline threads) only stores the newest state under a lock, so the
estimate latency never includes drawing; ``render`` (called by the session at a fixed rate) pushes that state to viser.
Every property set is a message that viser's own thread handles, taking the GIL from the pipeline threads, so a
render sends few: each tag's rings are one node, the stats panel is refreshed twice a second and only when it changed.

Scene node names, for anyone looking for them: ``/anchors/<id>``, ``/tags/<tag>/oluc``, ``/tags/<tag>/raw``,
``/tags/<tag>/trail``, ``/tags/<tag>/rings`` (the rings of all anchors heard within ``ring_stale_s``). The tag marker shows the per-range OLUC estimate (the
freshest); the trail the smoother's estimates where a smoother runs.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import viser
from numpy.typing import NDArray

from app.live.pipeline import TagStats, TagUpdate
from calib.io.site import Site

log = logging.getLogger(__name__)

_TAG_COLOURS = ((220, 40, 40), (40, 90, 220), (230, 150, 20), (150, 50, 200), (20, 160, 140))
_RAW_COLOUR = (130, 130, 130)
_ANCHOR_COLOUR = (40, 40, 40)
_RING_SEGMENTS = 64


def los_colour(p_los: float) -> tuple[int, int, int]:
    """Red for NLoS (p = 0) through amber to green for LoS (p = 1); grey when unknown."""
    if not math.isfinite(p_los):
        return _RAW_COLOUR
    p = min(max(p_los, 0.0), 1.0)
    return (int(round(230 * (1.0 - p))), int(round(60 + 140 * p)), 40)


@functools.lru_cache(maxsize=4)
def _unit_circle(n: int) -> NDArray[np.float64]:
    """(n + 1, 2) points of the unit circle, first = last. Cached: every ring of every render uses it."""
    theta = np.linspace(0.0, 2.0 * math.pi, n + 1)
    return np.column_stack([np.cos(theta), np.sin(theta)])


def ring_segments(p_anchor_site: NDArray[np.float64], range_m: float, z_m: float,
                  n: int = _RING_SEGMENTS) -> NDArray[np.float32]:
    """The circle where the sphere of radius ``range_m`` around the anchor cuts the plane z = ``z_m``.

    Returns (n, 2, 3) float32 segment end points, m, site frame; a point circle when the plane misses the sphere.
    """
    dz = float(p_anchor_site[2]) - z_m
    r_h = math.sqrt(max(range_m * range_m - dz * dz, 0.0))
    unit = _unit_circle(n)
    pts = np.empty((n + 1, 3))
    pts[:, :2] = p_anchor_site[:2] + r_h * unit
    pts[:, 2] = z_m
    return np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)


@dataclass(frozen=True, slots=True)
class _AnchorRange:
    t_perf_s: float
    raw_range_m: float
    range_m: float
    p_los: float


class _TagState:
    def __init__(self, trail_points: int) -> None:
        self.estimate: NDArray[np.float64] | None = None
        self.raw_estimate: NDArray[np.float64] | None = None
        self.trail: deque[NDArray[np.float64]] = deque(maxlen=trail_points)
        self.smoothed_trail: deque[NDArray[np.float64]] = deque(maxlen=trail_points)
        self.raw_trail: deque[NDArray[np.float64]] = deque(maxlen=trail_points)
        self.ranges: dict[str, _AnchorRange] = {}
        self.dirty = False


@dataclass
class _TagNodes:
    oluc: viser.IcosphereHandle
    raw: viser.IcosphereHandle
    label: viser.LabelHandle
    trail: viser.PointCloudHandle
    rings: viser.LineSegmentsHandle


class LiveViewer:
    """A viser server showing ``tags`` on ``site``. Bound to ``host``:``port`` (0 picks a free port)."""

    def __init__(
        self,
        site: Site,
        tags: Sequence[str],
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        trail_points: int = 3000,
        ring_stale_s: float = 3.0,
        stats_interval_s: float = 0.5,
    ) -> None:
        self.site = site
        self.tags = tuple(tags)
        self._anchors = {a: np.asarray(p, dtype=np.float64) for a, p in site.anchors.items()}
        self._ring_stale_s = ring_stale_s
        self._lock = threading.Lock()
        self._state = {t: _TagState(trail_points) for t in self.tags}
        self._paused = False
        self._show_corrected = True
        self._stats_interval_s = stats_interval_s
        self._stats_t_s = -math.inf
        self._trail_reset = False
        # viser prints a banner on stdout, and stdout may be carrying a --json answer.
        with contextlib.redirect_stdout(sys.stderr):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self._build_scene()
        self._build_gui()
        log.info("viewer at %s", self.url)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}/"

    # -- scene -----------------------------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        scene = self.server.scene
        p = np.array(list(self._anchors.values()), dtype=np.float64).reshape(-1, 3)
        lo, hi = p.min(axis=0), p.max(axis=0)
        centre = 0.5 * (lo + hi)
        size = float(max(hi[0] - lo[0], hi[1] - lo[1], 2.0))
        scene.set_up_direction("+z")
        scene.add_grid("/floor", width=size + 4.0, height=size + 4.0, cell_size=0.5, section_size=1.0,
                       position=(float(centre[0]), float(centre[1]), 0.0))
        for a, pa in self._anchors.items():
            scene.add_icosphere(f"/anchors/{a}", radius=0.1, color=_ANCHOR_COLOUR, position=tuple(pa))
            scene.add_label(f"/anchors/{a}/label", a, position=(0.0, 0.0, 0.15))
        self.server.initial_camera.look_at = (float(centre[0]), float(centre[1]), 1.0)
        self.server.initial_camera.position = (float(centre[0]) - 0.45 * size, float(centre[1]) - 0.75 * size,
                                               float(centre[2]) + 0.7 * size)
        self._nodes: dict[str, _TagNodes] = {}
        for i, tag in enumerate(self.tags):
            colour = _TAG_COLOURS[i % len(_TAG_COLOURS)]
            base = f"/tags/{tag}"
            oluc = scene.add_icosphere(f"{base}/oluc", radius=0.2, color=colour, visible=False)
            raw = scene.add_icosphere(f"{base}/raw", radius=0.12, color=_RAW_COLOUR, visible=False)
            label = scene.add_label(f"{base}/oluc/label", tag, position=(0.0, 0.0, 0.25))
            trail = scene.add_point_cloud(f"{base}/trail", points=np.zeros((0, 3), np.float32), colors=colour,
                                          point_size=0.04, point_shape="circle")
            rings = scene.add_line_segments(f"{base}/rings", points=ring_segments(np.zeros(3), 1.0, 0.0),
                                            colors=_RAW_COLOUR, thickness=3.0, thickness_units="screen",
                                            visible=False)
            self._nodes[tag] = _TagNodes(oluc, raw, label, trail, rings)

    def _build_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Controls"):
            self._pause_button = gui.add_button("Pause", hint="freeze the view; tracking goes on")
            self._reset_button = gui.add_button("Reset trail")
            self._corrected_box = gui.add_checkbox(
                "Corrected ranges", True, hint="rings and trail from OLUC-corrected ranges, else raw ranges")
        with gui.add_folder("Stats"):
            self._stats_md = gui.add_markdown("waiting for data")
        self._pause_button.on_click(lambda _event: self.set_paused(not self._paused))
        self._reset_button.on_click(lambda _event: self.reset_trail())
        self._corrected_box.on_update(lambda _event: self.set_show_corrected(self._corrected_box.value))

    # -- controls (the GUI calls these; so can code) ---------------------------------------------------------------

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def show_corrected(self) -> bool:
        return self._show_corrected

    def set_paused(self, paused: bool) -> None:
        with self._lock:
            self._paused = paused
            for st in self._state.values():
                st.dirty = True
        self._pause_button.label = "Resume" if paused else "Pause"

    def reset_trail(self) -> None:
        with self._lock:
            for st in self._state.values():
                st.trail.clear()
                st.smoothed_trail.clear()
                st.raw_trail.clear()
                st.dirty = True

    def set_show_corrected(self, show: bool) -> None:
        with self._lock:
            self._show_corrected = show
            for st in self._state.values():
                st.dirty = True
        if self._corrected_box.value != show:
            self._corrected_box.value = show

    # -- data in ---------------------------------------------------------------------------------------------------

    def sink(self, update: TagUpdate) -> None:
        """Store one update (pipeline thread). Cheap: no drawing here."""
        st = self._state.get(update.tag)
        if st is None:
            return
        with self._lock:
            if not update.follow_up:  # a follow-up comes later, and may be older than the anchor's newest range
                st.ranges[update.reading.anchor] = _AnchorRange(
                    time.perf_counter(), update.reading.range_m, update.range_m, update.p_los)
            if update.estimate is not None:
                st.estimate = update.estimate.p_tag_site
                st.trail.append(update.estimate.p_tag_site)
            if update.smoothed is not None:
                st.smoothed_trail.append(update.smoothed.p_tag_site)
            if update.raw_estimate is not None:
                st.raw_estimate = update.raw_estimate.p_tag_site
                st.raw_trail.append(update.raw_estimate.p_tag_site)
            st.dirty = True

    # -- drawing ---------------------------------------------------------------------------------------------------

    def render(self, stats: Sequence[TagStats] = ()) -> None:
        """Push the newest state to the browser (session thread, a few times a second)."""
        now_s = time.perf_counter()
        if now_s - self._stats_t_s >= self._stats_interval_s:
            self._stats_t_s = now_s
            text = format_stats_markdown(stats, paused=self._paused)
            if text != self._stats_md.content:
                self._stats_md.content = text
        with self._lock:
            if self._paused:
                return
            frames = []
            for tag, st in self._state.items():
                if not st.dirty:
                    continue
                st.dirty = False
                # The smoother's track where it runs: steadier than the per-range one the tag marker shows.
                trail = (st.smoothed_trail or st.trail) if self._show_corrected else st.raw_trail
                frames.append((tag, st.estimate, st.raw_estimate,
                               np.array(trail, dtype=np.float32).reshape(-1, 3), dict(st.ranges)))
            show_corrected = self._show_corrected
        with self.server.atomic():
            for tag, est, raw_est, trail, ranges in frames:
                self._draw_tag(tag, est, raw_est, trail, ranges, show_corrected, now_s)

    def _draw_tag(self, tag: str, est: NDArray | None, raw_est: NDArray | None, trail: NDArray[np.float32],
                  ranges: dict[str, _AnchorRange], show_corrected: bool, now_s: float) -> None:
        nodes = self._nodes[tag]
        if est is not None:
            nodes.oluc.position = tuple(float(v) for v in est)
            if not nodes.oluc.visible:
                nodes.oluc.visible = True
        if raw_est is not None:
            nodes.raw.position = tuple(float(v) for v in raw_est)
            if not nodes.raw.visible:
                nodes.raw.visible = True
        nodes.trail.points = trail
        ref = est if show_corrected and est is not None else raw_est if raw_est is not None else est
        z_m = float(ref[2]) if ref is not None else 1.0
        segments, colours = [], []
        for a, ar in ranges.items():
            if now_s - ar.t_perf_s > self._ring_stale_s:
                continue  # an anchor not heard from lately: no ring
            r = ar.range_m if show_corrected and math.isfinite(ar.range_m) else ar.raw_range_m
            segments.append(ring_segments(self._anchors[a], r, z_m))
            colours.append(los_colour(ar.p_los) if show_corrected else _RAW_COLOUR)
        if segments:
            nodes.rings.points = np.concatenate(segments)
            nodes.rings.colors = np.repeat(np.array(colours, dtype=np.uint8), 2 * _RING_SEGMENTS,
                                           axis=0).reshape(-1, 2, 3)
        if nodes.rings.visible != bool(segments):
            nodes.rings.visible = bool(segments)

    def close(self) -> None:
        with contextlib.redirect_stdout(sys.stderr):
            self.server.stop()


def format_stats_markdown(stats: Sequence[TagStats], *, paused: bool = False) -> str:
    if not stats:
        return "waiting for data"

    def f(v: float, fmt: str) -> str:
        return "n/a" if not math.isfinite(v) else format(v, fmt)

    rows = ["| tag | rate | latency p50 / p99 | NLoS | bad lines | drops |", "|---|---|---|---|---|---|"]
    for s in stats:
        link = "" if s.connected or s.connects == 0 else " (port lost)"
        rows.append(
            f"| {s.tag}{link} | {f(s.rate_hz, '.1f')} Hz | {f(s.latency_p50_ms, '.2f')} / {f(s.latency_p99_ms, '.2f')} ms "
            f"| {f(100.0 * s.nlos_share, '.0f')} % | {s.n_bad} | {s.drops} |"
        )
    return ("**paused**\n\n" if paused else "") + "\n".join(rows)
