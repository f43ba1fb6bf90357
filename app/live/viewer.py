"""The browser view of a live session (viser), drawn from :class:`~app.live.snapshot.ViewSnapshot` alone.

Scene: anchors, a metre grid with its scale written along two edges, each tag's OLUC estimate (a sphere in the tag's
colour, its name beside it), its trail and its raw-range estimate (a grey dot), the range rings of one chosen tag
(coloured by p(LoS)), and where a truth trajectory is given each tag's true path and true position now (a diamond in
the tag's colour). Stale tags
(silent for 10 s) turn grey and say so. GUI: replay progress, a legend, the table of tags and the anchors' health.

Cost: every property set is a message that viser's thread handles, taking the GIL from the pipeline threads, so
:meth:`LiveViewer.show` sends few, in one ``atomic`` batch: one position per tag (its name is a child of its marker),
one point cloud for all raw-range estimates and one for all true positions; a marker moves only when it moved a
millimetre, a trail
is sent at most every ``trail_interval_s`` per tag, colours and label text only when a tag turns stale or back, and
the tables every ``tables_interval_s`` when their text changed.

Scene node names: ``/anchors/<id>``, ``/tags/<tag>/oluc`` (with ``/label``), ``/tags/<tag>/trail``,
``/truth/<tag>/path``, ``/raw`` and ``/truth/now`` (a point per tag, in the order of ``raw_tags`` and ``truth_tags``),
``/rings``, ``/floor``, ``/scale/<axis>/<m>``.
"""

from __future__ import annotations

import colorsys
import contextlib
import functools
import html
import logging
import math
import sys
import time
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
import viser
from numpy.typing import NDArray

from app.live.snapshot import AnchorSnapshot, ReplayProgress, TagSnapshot, ViewSnapshot
from calib.io.site import Site
from calib.io.trajectory import Trajectory

log = logging.getLogger(__name__)

# matplotlib's tab20 without its two greys (grey means stale here); further tags get golden-angle hues.
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120), (152, 223, 138),
            (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (219, 219, 141), (158, 218, 229))
RAW_COLOUR = (130, 130, 130)
STALE_COLOUR = (175, 175, 175)
_ANCHOR_COLOUR = (40, 40, 40)
_RING_SEGMENTS = 64
_MOVE_M = 1e-3  # a marker that moved less is not sent again
_TRUTH_POINTS = 2000  # a truth path is drawn through at most this many points


def tag_colour(index: int) -> tuple[int, int, int]:
    """The colour of the ``index``-th tag (in order of appearance)."""
    if index < len(_PALETTE):
        return _PALETTE[index]
    h = (index * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.75, 0.85)
    return (int(r * 255), int(g * 255), int(b * 255))


def los_colour(p_los: float) -> tuple[int, int, int]:
    """Red for NLoS (p = 0) through amber to green for LoS (p = 1); grey when unknown."""
    if not math.isfinite(p_los):
        return RAW_COLOUR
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


def grid_steps(size_m: float) -> tuple[float, float]:
    """(cell, section) sizes, m, for a floor ``size_m`` across: about 5-15 labelled sections."""
    for cell, section in ((0.5, 1.0), (1.0, 2.0), (1.0, 5.0), (2.0, 10.0), (5.0, 25.0)):
        if size_m / section <= 15:
            return cell, section
    return 10.0, 50.0


@dataclass(frozen=True)
class TruthTrack:
    """A tag's true trajectory: t_s (N,) host clock, s, increasing; p_site (N, 3), m, site frame."""

    t_s: NDArray[np.float64]
    p_site: NDArray[np.float64]
    edge_s: float = 0.5  # within this of either end, the end's position (the last range comes after the last pose)

    def at(self, t_s: float) -> NDArray[np.float64] | None:
        """The true position at ``t_s`` (linear between samples), None outside the track."""
        if (not math.isfinite(t_s) or len(self.t_s) == 0
                or not self.t_s[0] - self.edge_s <= t_s <= self.t_s[-1] + self.edge_s):
            return None
        return np.array([np.interp(t_s, self.t_s, self.p_site[:, k]) for k in range(3)])


def truth_tracks(traj: Trajectory, *, default_tag: str) -> dict[str, TruthTrack]:
    """Per tag, from a truth trajectory: one track per ``tag`` value, or all of it as ``default_tag``'s where the
    file has no tag column. Samples at one time are kept once (np.interp wants increasing times)."""
    names = [default_tag] if traj.tag is None else list(dict.fromkeys(str(t) for t in traj.tag))
    out = {}
    for name in names:
        part = traj if traj.tag is None else traj.for_tag(name)
        t, first = np.unique(part.t_s, return_index=True)
        out[name] = TruthTrack(t, part.p_site[first])
    return out


class _TagNodes:
    def __init__(self, scene: viser.SceneApi, tag: str, colour: tuple[int, int, int]) -> None:
        base = f"/tags/{tag}"
        self.colour = colour
        self.oluc = scene.add_icosphere(f"{base}/oluc", radius=0.2, color=colour, subdivisions=2, visible=False)
        self.label = scene.add_label(f"{base}/oluc/label", tag, position=(0.0, 0.0, 0.3), anchor="bottom-center")
        # float16 (viser's default): 1.6 cm steps at 16-32 m from the origin, finer than a trail's 5 cm dots, and
        # half the bytes of float32.
        self.trail = scene.add_point_cloud(f"{base}/trail", points=np.zeros((0, 3), np.float32), colors=colour,
                                           point_size=0.05, point_shape="circle")
        self.p_sent: NDArray[np.float64] | None = None
        self.trail_sent = -1  # trail_total last sent (-1: never)
        self.trail_raw = False  # the trail sent was the raw one
        self.trail_t_s = -math.inf
        self.stale = False


def _set_value(handle: object, value: object) -> None:
    """Set a viser GUI input's value (which sends it to the page)."""
    # viser's handles take ``value`` both from _GuiInputHandle (a property with a setter) and from their props
    # class (GuiCheckboxProps etc. declare a ``value`` field); mypy resolves the setter away and calls it read-only.
    handle.value = value  # type: ignore[attr-defined]


def _moved(p: NDArray[np.float64] | None, sent: NDArray[np.float64] | None) -> bool:
    return p is not None and (sent is None or float(np.max(np.abs(p - sent))) >= _MOVE_M)


def _cloud_moved(points: NDArray[np.float64], sent: NDArray[np.float64]) -> bool:
    return points.shape != sent.shape or (len(points) > 0 and float(np.max(np.abs(points - sent))) >= _MOVE_M)


class LiveViewer:
    """A viser server showing a site and the tags of each :meth:`show`n snapshot. Bound to ``host``:``port`` (0
    picks a free port). ``tags``: the tags expected, in the order their colours go (others get theirs as they
    appear). ``truth``: true tracks by tag, drawn as each tag's path and true position at its newest estimate."""

    def __init__(
        self,
        site: Site,
        tags: Sequence[str] = (),
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        truth: Mapping[str, TruthTrack] | None = None,
        trail_interval_s: float = 0.5,
        tables_interval_s: float = 0.5,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.site = site
        self._anchors = {a: np.asarray(p, dtype=np.float64) for a, p in site.anchors.items()}
        self._truth = dict(truth or {})
        self._trail_interval_s = trail_interval_s
        self._tables_interval_s = tables_interval_s
        self._clock = clock
        self._tables_t_s = -math.inf
        self._paused = False
        self._show_corrected = True
        self._show_raw = True
        self._trail_reset: dict[str, tuple[int, int]] = {}  # tag -> (trail_total, raw_trail_total) at the reset
        self._colour_of: dict[str, tuple[int, int, int]] = {}
        for t in [*tags, *self._truth]:
            self.colour_of(t)
        self._nodes: dict[str, _TagNodes] = {}
        self._last: ViewSnapshot | None = None
        self.raw_tags: tuple[str, ...] = ()  # whose raw-range estimate each point of /raw is
        self.truth_tags: tuple[str, ...] = ()  # whose true position each point of /truth/now is
        self._raw_sent = np.zeros((0, 3))
        self._truth_sent = np.zeros((0, 3))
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

    def colour_of(self, tag: str) -> tuple[int, int, int]:
        c = self._colour_of.get(tag)
        if c is None:
            c = self._colour_of[tag] = tag_colour(len(self._colour_of))
        return c

    # -- scene -----------------------------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        scene = self.server.scene
        p = np.array(list(self._anchors.values()), dtype=np.float64).reshape(-1, 3)
        if self._truth:
            p = np.vstack([p, *(tr.p_site for tr in self._truth.values())])
        lo, hi = p.min(axis=0), p.max(axis=0)
        centre = 0.5 * (lo + hi)
        size = float(max(hi[0] - lo[0], hi[1] - lo[1], 2.0))
        scene.set_up_direction("+z")
        self.cell_m, self.section_m = grid_steps(size + 4.0)
        self._build_grid(lo, hi)
        for a, pa in self._anchors.items():
            scene.add_icosphere(f"/anchors/{a}", radius=0.1, color=_ANCHOR_COLOUR, position=tuple(pa))
            scene.add_label(f"/anchors/{a}/label", a, position=(0.0, 0.0, 0.15))
        for tag, tr in self._truth.items():
            step = max(1, len(tr.t_s) // _TRUTH_POINTS)
            pts = tr.p_site[::step].astype(np.float32)
            if len(pts) >= 2:
                scene.add_line_segments(f"/truth/{tag}/path", points=np.stack([pts[:-1], pts[1:]], axis=1),
                                        colors=self.colour_of(tag), thickness=1.5,
                                        thickness_units="screen")
        self.server.initial_camera.look_at = (float(centre[0]), float(centre[1]), 1.0)
        self.server.initial_camera.position = (float(centre[0]) - 0.45 * size, float(centre[1]) - 0.75 * size,
                                               float(centre[2]) + 0.7 * size)
        self._raw_cloud = scene.add_point_cloud("/raw", points=np.zeros((0, 3), np.float32), colors=RAW_COLOUR,
                                                point_size=0.15, point_shape="circle", precision="float32")
        self._truth_cloud = scene.add_point_cloud("/truth/now", points=np.zeros((0, 3), np.float32),
                                                  colors=RAW_COLOUR, point_size=0.3, point_shape="diamond",
                                                  precision="float32")
        self._rings = scene.add_line_segments("/rings", points=ring_segments(np.zeros(3), 1.0, 0.0),
                                              colors=RAW_COLOUR, thickness=3.0, thickness_units="screen",
                                              visible=False)

    def _build_grid(self, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> None:
        """A grid on z = 0 over the site, its sections on whole multiples of ``section_m``, labelled in metres
        along its south and west edges."""
        s = self.section_m
        x0, x1 = math.floor((lo[0] - 1.0) / s) * s, math.ceil((hi[0] + 1.0) / s) * s
        y0, y1 = math.floor((lo[1] - 1.0) / s) * s, math.ceil((hi[1] + 1.0) / s) * s
        scene = self.server.scene
        scene.add_grid("/floor", width=x1 - x0, height=y1 - y0, cell_size=self.cell_m, section_size=s,
                       position=(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0))
        for x in np.arange(x0, x1 + 0.5 * s, s):
            scene.add_label(f"/scale/x/{x:g}", f"{x:g} m", position=(float(x), y0 - 0.3, 0.0), anchor="top-center")
        for y in np.arange(y0 + s, y1 + 0.5 * s, s):
            scene.add_label(f"/scale/y/{y:g}", f"{y:g} m", position=(x0 - 0.3, float(y), 0.0), anchor="center-right")

    def _build_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Replay", visible=False) as self._replay_folder:
            self._replay_bar = gui.add_progress_bar(0.0)
            self._replay_md = gui.add_markdown("replay starting")
        with gui.add_folder("Legend"):
            self._legend = gui.add_html(legend_html([], cell_m=self.cell_m, section_m=self.section_m,
                                                    truth=bool(self._truth)))
        with gui.add_folder("Tags"):
            self._tags_html = gui.add_html("waiting for data")
        with gui.add_folder("Anchors"):
            self._anchors_html = gui.add_html("waiting for data")
        with gui.add_folder("Controls", expand_by_default=False):
            self._pause_button = gui.add_button("Pause", hint="freeze the view; tracking goes on")
            self._reset_button = gui.add_button("Reset trail")
            self._corrected_box = gui.add_checkbox(
                "Corrected ranges", True, hint="rings and trails from OLUC-corrected ranges, else raw ranges")
            self._raw_box = gui.add_checkbox("Raw-range estimates", True, hint="grey: the same estimator on raw ranges")
            self._rings_dropdown = gui.add_dropdown("Rings of", ("none",), initial_value="none")
        self._pause_button.on_click(lambda _event: self.set_paused(not self._paused))
        self._reset_button.on_click(lambda _event: self.reset_trail())
        self._corrected_box.on_update(lambda _event: self.set_show_corrected(self._corrected_box.value))
        self._raw_box.on_update(lambda _event: self._set_show_raw(self._raw_box.value))

    # -- controls (the GUI calls these; so can code) ---------------------------------------------------------------

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def show_corrected(self) -> bool:
        return self._show_corrected

    @property
    def rings_tag(self) -> str | None:
        v = self._rings_dropdown.value
        return None if v == "none" else v

    def set_rings_tag(self, tag: str | None) -> None:
        _set_value(self._rings_dropdown, "none" if tag is None else tag)

    def set_paused(self, paused: bool) -> None:
        self._paused = paused
        self._pause_button.label = "Resume" if paused else "Pause"

    def reset_trail(self) -> None:
        """Trails start afresh from the next snapshot's points."""
        snap = self._last
        for t in snap.tags if snap is not None else ():
            self._trail_reset[t.name] = (t.trail_total, t.raw_trail_total)
        for nodes in self._nodes.values():
            nodes.trail_sent = -1
            nodes.trail_t_s = -math.inf

    def set_show_corrected(self, show: bool) -> None:
        self._show_corrected = show
        for nodes in self._nodes.values():
            nodes.trail_sent = -1
            nodes.trail_t_s = -math.inf
        if self._corrected_box.value != show:
            _set_value(self._corrected_box, show)

    def _set_show_raw(self, show: bool) -> None:
        self._show_raw = show
        self._raw_cloud.visible = show

    # -- drawing ---------------------------------------------------------------------------------------------------

    def show(self, snap: ViewSnapshot, *, flush: bool = False) -> None:
        """Bring the browser up to ``snap`` (the session's thread, about 10 times a second). ``flush``: every
        table and trail now, whatever their throttles (the last snapshot of a run)."""
        self._last = snap
        now_s = self._clock()
        with self.server.atomic():
            for tag in snap.tags:
                if tag.name not in self._nodes:
                    self._add_tag(tag.name)
            if flush or now_s - self._tables_t_s >= self._tables_interval_s:
                self._tables_t_s = now_s
                self._draw_tables(snap)
            if self._paused:
                return
            for tag in snap.tags:
                self._draw_tag(tag, self._nodes[tag.name])
            self._draw_trails(snap, now_s, flush=flush)
            if self._show_raw:
                self._draw_raw(snap)
            if self._truth:
                self._draw_truth_now(snap)
            self._draw_rings(snap)

    def _add_tag(self, tag: str) -> None:
        self._nodes[tag] = _TagNodes(self.server.scene, tag, self.colour_of(tag))
        options = tuple(self._nodes)
        current = self._rings_dropdown.value
        self._rings_dropdown.options = ("none", *options)
        # Rings of one tag: one tag's rings read well, fifty tags' do not.
        _set_value(self._rings_dropdown, options[0] if current == "none" and len(options) == 1 else current)

    def _draw_tag(self, tag: TagSnapshot, nodes: _TagNodes) -> None:
        if tag.stale != nodes.stale:
            nodes.stale = tag.stale
            colour = STALE_COLOUR if tag.stale else nodes.colour
            nodes.oluc.color = colour
            nodes.trail.colors = np.array(colour, np.uint8)
            nodes.label.text = f"{tag.name} (stale)" if tag.stale else tag.name
        p_site = tag.p_tag_site
        if p_site is not None and _moved(p_site, nodes.p_sent):
            nodes.p_sent = p_site
            x_m, y_m, z_m = (float(v) for v in p_site)
            nodes.oluc.position = (x_m, y_m, z_m)
            if not nodes.oluc.visible:
                nodes.oluc.visible = True

    def _draw_trails(self, snap: ViewSnapshot, now_s: float, *, flush: bool = False) -> None:
        """The trails that changed and waited ``trail_interval_s``, longest-waiting first, a fifth of the tags (at
        least 4) per call: so that fifty trails are not all sent in the same refresh. ``flush``: every changed one."""
        due = [(self._nodes[t.name].trail_t_s, i) for i, t in enumerate(snap.tags)
               if self._trail_due(t, now_s, flush=flush)]
        budget = len(due) if flush else max(4, math.ceil(len(snap.tags) / 5))
        for _, i in sorted(due)[:budget]:
            self._send_trail(snap.tags[i], self._nodes[snap.tags[i].name], now_s)

    def _trail_due(self, tag: TagSnapshot, now_s: float, *, flush: bool) -> bool:
        nodes = self._nodes[tag.name]
        raw = not self._show_corrected
        total = tag.raw_trail_total if raw else tag.trail_total
        if total == nodes.trail_sent and raw == nodes.trail_raw:
            return False
        return flush or now_s - nodes.trail_t_s >= self._trail_interval_s

    def _draw_raw(self, snap: ViewSnapshot) -> None:
        tags = tuple(t for t in snap.tags if t.p_raw_site is not None)
        points = np.array([t.p_raw_site for t in tags], dtype=np.float64).reshape(-1, 3)
        if _cloud_moved(points, self._raw_sent):
            self._raw_sent = points
            self.raw_tags = tuple(t.name for t in tags)
            self._raw_cloud.points = points.astype(np.float32)

    def _draw_truth_now(self, snap: ViewSnapshot) -> None:
        found = [(t.name, p) for t in snap.tags if t.name in self._truth
                 if (p := self._truth[t.name].at(t.t_host_s)) is not None]
        points = np.array([p for _, p in found], dtype=np.float64).reshape(-1, 3)
        if _cloud_moved(points, self._truth_sent):
            self._truth_sent = points
            self.truth_tags = tuple(name for name, _ in found)
            self._truth_cloud.points = points.astype(np.float32)
            self._truth_cloud.colors = np.array([self.colour_of(n) for n in self.truth_tags], np.uint8).reshape(-1, 3)

    def _send_trail(self, tag: TagSnapshot, nodes: _TagNodes, now_s: float) -> None:
        raw = not self._show_corrected
        total = tag.raw_trail_total if raw else tag.trail_total
        points = tag.raw_trail_site if raw else tag.trail_site
        reset = self._trail_reset.get(tag.name)
        if reset is not None:
            keep = total - reset[1 if raw else 0]
            points = points[len(points) - min(max(keep, 0), len(points)):]
        nodes.trail.points = points
        nodes.trail_sent, nodes.trail_raw, nodes.trail_t_s = total, raw, now_s

    def _draw_rings(self, snap: ViewSnapshot) -> None:
        name = self.rings_tag
        tag = next((t for t in snap.tags if t.name == name), None)
        segments, colours = [], []
        if tag is not None and tag.ranges:
            ref = tag.p_tag_site if self._show_corrected or tag.p_raw_site is None else tag.p_raw_site
            z_m = float(ref[2]) if ref is not None else 1.0
            for r in tag.ranges:
                pa = self._anchors.get(r.anchor)
                if pa is None:
                    continue
                rng = r.range_m if self._show_corrected and math.isfinite(r.range_m) else r.raw_range_m
                segments.append(ring_segments(pa, rng, z_m))
                colours.append(los_colour(r.p_los) if self._show_corrected else RAW_COLOUR)
        if segments:
            self._rings.points = np.concatenate(segments)
            self._rings.colors = np.repeat(np.array(colours, dtype=np.uint8), 2 * _RING_SEGMENTS,
                                           axis=0).reshape(-1, 2, 3)
        if self._rings.visible != bool(segments):
            self._rings.visible = bool(segments)

    def _draw_tables(self, snap: ViewSnapshot) -> None:
        entries = [(t.name, STALE_COLOUR if t.stale else self.colour_of(t.name), t.stale) for t in snap.tags]
        legend = legend_html(entries, cell_m=self.cell_m, section_m=self.section_m, truth=bool(self._truth))
        errors = {t.name: _truth_error(self._truth.get(t.name), t) for t in snap.tags}
        tags = tags_table_html(snap.tags, colours={t.name: self.colour_of(t.name) for t in snap.tags},
                               errors_m=errors, replay=snap.replay, paused=self._paused)
        anchors = anchors_table_html(snap.anchors)
        for handle, text in ((self._legend, legend), (self._tags_html, tags), (self._anchors_html, anchors)):
            if handle.content != text:
                handle.content = text
        if snap.replay is not None:
            if not self._replay_folder.visible:
                self._replay_folder.visible = True
            value = round(100.0 * snap.replay.fraction, 1)
            if self._replay_bar.value != value:
                _set_value(self._replay_bar, value)
            text = replay_text(snap.replay)
            if self._replay_md.content != text:
                self._replay_md.content = text

    def close(self) -> None:
        with contextlib.redirect_stdout(sys.stderr):
            self.server.stop()


def _truth_error(truth: TruthTrack | None, tag: TagSnapshot) -> float:
    """2-D distance, m, of the tag's newest estimate from the truth at its time; NaN where either is missing."""
    if truth is None or tag.p_tag_site is None:
        return math.nan
    p = truth.at(tag.t_host_s)
    return math.nan if p is None else float(np.hypot(*(tag.p_tag_site[:2] - p[:2])))


# -- the GUI's text (plain functions: tested without a server) ----------------------------------------------------


def _swatch(colour: tuple[int, int, int]) -> str:
    r, g, b = colour
    return (f'<span style="display:inline-block;width:0.8em;height:0.8em;border-radius:50%;'
            f'background:rgb({r},{g},{b});margin-right:0.3em"></span>')


def _f(v: float, fmt: str, unit: str = "") -> str:
    return "n/a" if not math.isfinite(v) else format(v, fmt) + unit


def legend_html(entries: Sequence[tuple[str, tuple[int, int, int], bool]], *, cell_m: float, section_m: float,
                truth: bool) -> str:
    """One line per tag (colour, name, "stale"), then the symbols and the grid's scale."""
    rows = [f"<div>{_swatch(c)}{html.escape(name)}{' (stale)' if stale else ''}</div>" for name, c, stale in entries]
    rows.append(f"<div>{_swatch(RAW_COLOUR)}raw-range estimate</div>")
    rows.append(f"<div>{_swatch(STALE_COLOUR)}stale: silent for 10 s</div>")
    if truth:
        rows.append("<div>thin line, diamond: truth in the tag's colour</div>")
    rows.append(f"<div>grid: cells {cell_m:g} m, sections {section_m:g} m</div>")
    return '<div class="oluc-legend" style="font-size:0.85em">' + "".join(rows) + "</div>"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], css_class: str) -> str:
    th = "".join(f"<th style='text-align:left;padding-right:0.5em'>{h}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td style='padding-right:0.5em'>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{css_class}" style="font-size:0.8em"><tr>{th}</tr>{body}</table>'


def _tag_state(t: TagSnapshot, replay: ReplayProgress | None) -> str:
    if t.port_lost:
        return "port lost"
    if t.stale:
        return f"stale ({t.silent_s:.0f} s)"
    if replay is not None and replay.finished:
        return "replay finished"
    return "waiting" if t.p_tag_site is None else "live"


def tags_table_html(tags: Sequence[TagSnapshot], *, colours: Mapping[str, tuple[int, int, int]],
                    errors_m: Mapping[str, float], replay: ReplayProgress | None, paused: bool = False) -> str:
    """The table of tags: state, position, its 1-sigma, error against truth, rate, NLoS share, bad lines, drops,
    p99 latency."""
    if not tags:
        return "waiting for data"
    rows = []
    for t in tags:
        pos = "n/a" if t.p_tag_site is None else f"{t.p_tag_site[0]:.2f}, {t.p_tag_site[1]:.2f}"
        sigma = math.nan if t.cov_site is None else math.sqrt(max(float(t.cov_site[0] + t.cov_site[1]), 0.0))
        colour = STALE_COLOUR if t.stale else colours.get(t.name, RAW_COLOUR)
        rows.append([_swatch(colour) + html.escape(t.name), _tag_state(t, replay), pos, _f(sigma, ".2f"),
                     _f(errors_m.get(t.name, math.nan), ".2f"), _f(t.rate_hz, ".1f"),
                     _f(100.0 * t.nlos_share, ".0f", " %"), str(t.bad_lines), str(t.drops),
                     _f(t.latency_p99_ms, ".1f")])
    head = ["tag", "state", "x, y m", "σ m", "err m", "Hz", "NLoS", "bad", "drops", "p99 ms"]
    return ("<b>paused</b>" if paused else "") + _table(head, rows, "oluc-tags")


def anchors_table_html(anchors: Sequence[AnchorSnapshot]) -> str:
    """Each anchor's health: good lines/s (all tags), bad lines, NLoS share."""
    rows = [[html.escape(a.name), _f(a.rate_hz, ".1f"), str(a.bad_lines), _f(100.0 * a.nlos_share, ".0f", " %")]
            for a in anchors]
    return _table(["anchor", "Hz", "bad lines", "NLoS"], rows, "oluc-anchors")


def replay_text(p: ReplayProgress) -> str:
    if p.finished:
        return f"**replay finished**: {p.lines_done} of {p.lines_total} lines"
    return f"replay {100.0 * p.fraction:.0f} %: {p.lines_done} of {p.lines_total} lines"
