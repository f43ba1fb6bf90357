"""What the viewer shows, as one small typed value: :class:`ViewSnapshot` (tags, anchors, replay progress).

The viewer reads nothing else, so it does not care how the live path keeps its state. :class:`SnapshotCollector`
builds a snapshot from today's live path: it is a pipeline sink (every :class:`~app.live.pipeline.TagUpdate`), takes
the bad lines a pipeline reports, and merges the pipelines' :class:`~app.live.pipeline.TagStats` at build time. A
tag appears with its first good line (or its first stats); one without a good line for ``stale_after_s`` is stale,
never dropped.

Times: ``*_perf_s`` on :func:`time.perf_counter` (receipt), ``t_host_s`` on the host clock the estimates carry.
"""

from __future__ import annotations

import math
import re
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from app.live.pipeline import TagStats, TagUpdate
from app.live.serial_reader import ReceivedLine
from calib.io.protocol import BadLine

STALE_AFTER_S = 10.0


@dataclass(frozen=True, slots=True)
class RangeSnapshot:
    """The newest range of one tag to one anchor: raw and corrected range, m; p(LoS), NaN when unclassified."""

    anchor: str
    raw_range_m: float
    range_m: float
    p_los: float


@dataclass(frozen=True, slots=True)
class TagSnapshot:
    """One tag. Positions (3,) float64, m, site frame, None before the first estimate; cov_site (3,) diagonal, m^2.
    Trails (N, 3) float32, oldest first; ``trail_total`` counts every point ever added (so that a viewer can tell
    new points from old, and hide those before a reset). silent_s: since the tag's last good line (inf before it)."""

    name: str
    p_tag_site: NDArray[np.float64] | None
    cov_site: NDArray[np.float64] | None
    t_host_s: float
    p_raw_site: NDArray[np.float64] | None
    trail_site: NDArray[np.float32]
    trail_total: int
    raw_trail_site: NDArray[np.float32]
    raw_trail_total: int
    silent_s: float
    stale: bool
    port_lost: bool = False
    rate_hz: float = math.nan
    latency_p99_ms: float = math.nan
    nlos_share: float = math.nan
    lines: int = 0
    bad_lines: int = 0
    drops: int = 0
    estimates: int = 0
    ranges: tuple[RangeSnapshot, ...] = ()


@dataclass(frozen=True, slots=True)
class AnchorSnapshot:
    """One anchor's health over the recent window: good lines/s from it (all tags), its bad lines (the run; lines
    whose anchor field still named it), share of its ranges called NLoS (NaN when none classified)."""

    name: str
    p_anchor_site: NDArray[np.float64]
    rate_hz: float
    bad_lines: int
    nlos_share: float


@dataclass(frozen=True, slots=True)
class ReplayProgress:
    lines_done: int
    lines_total: int
    finished: bool

    @property
    def fraction(self) -> float:
        """0..1 of the recording's lines delivered; 1 once finished."""
        if self.finished:
            return 1.0
        return min(self.lines_done / self.lines_total, 1.0) if self.lines_total > 0 else 0.0


@dataclass(frozen=True, slots=True)
class ViewSnapshot:
    tags: tuple[TagSnapshot, ...]
    anchors: tuple[AnchorSnapshot, ...]
    replay: ReplayProgress | None = None


# -- building one from the live path ------------------------------------------------------------------------------

class _Trail:
    """The newest ``capacity`` points at least ``spacing_m`` apart, in a ring buffer: a copy is one array. ``add``
    runs once per line on the pipeline threads, so it compares in plain floats, not numpy."""

    def __init__(self, capacity: int, spacing_m: float) -> None:
        self._buf = np.zeros((capacity, 3), np.float32)
        self._spacing2 = spacing_m * spacing_m
        self._last = (math.inf, math.inf, math.inf)
        self.total = 0

    def add(self, p: NDArray[np.float64]) -> None:
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        lx, ly, lz = self._last
        if (x - lx) ** 2 + (y - ly) ** 2 + (z - lz) ** 2 < self._spacing2:
            return  # a tag standing still must not fill its trail with one spot
        self._last = (x, y, z)
        self._buf[self.total % len(self._buf)] = self._last
        self.total += 1

    def points(self) -> NDArray[np.float32]:
        cap = len(self._buf)
        if self.total <= cap:
            return self._buf[: self.total].copy()
        i = self.total % cap
        return np.concatenate([self._buf[i:], self._buf[:i]])


class _TagState:
    def __init__(self, trail_points: int, spacing_m: float) -> None:
        self.estimate: NDArray[np.float64] | None = None
        self.cov: NDArray[np.float64] | None = None
        self.t_host_s = math.nan
        self.raw_estimate: NDArray[np.float64] | None = None
        self.trail = _Trail(trail_points, spacing_m)
        self.smoothed_trail = _Trail(trail_points, spacing_m)
        self.raw_trail = _Trail(trail_points, spacing_m)
        # anchor -> (t_rx_perf_s, raw_range_m, range_m, p_los): tuples, the sink runs once per line
        self.ranges: dict[str, tuple[float, float, float, float]] = {}
        self.last_perf_s = -math.inf


@dataclass
class _AnchorState:
    """Running counts over ``recent`` (kept as lines come and go, not recounted per snapshot)."""

    recent: deque[tuple[float, int]] = field(default_factory=deque)  # (t_rx_perf_s, 1 NLoS, 0 LoS, -1 unclassified)
    n_classified: int = 0
    n_nlos: int = 0
    bad: int = 0
    first_perf_s: float = math.inf

    def add(self, t_perf_s: float, p_los: float) -> None:
        c = (1 if p_los < 0.5 else 0) if math.isfinite(p_los) else -1
        self.first_perf_s = min(self.first_perf_s, t_perf_s)
        self.recent.append((t_perf_s, c))
        if c >= 0:
            self.n_classified += 1
            self.n_nlos += c

    def trim(self, t_min_s: float) -> None:
        while self.recent and self.recent[0][0] < t_min_s:
            _, c = self.recent.popleft()
            if c >= 0:
                self.n_classified -= 1
                self.n_nlos -= c


_FIELD_ANCHOR = {b"R": (6, 2), b"D": (10, 2), b"T": (7, 3)}  # kind -> (fields, index of the anchor id)
_FROM = re.compile(rb"^from:\s*([0-9A-Fa-f]+)")


def anchor_of_line(raw: bytes) -> str | None:
    """The anchor a bad line came from, where its shape still shows it (the anchor field of an ``R``/``D``/``T``
    line with the right number of fields, the ``from:`` address of an arduino-dw1000 line), else None."""
    line = raw.rstrip(b"\r\n")
    star = line.rfind(b"*")
    if star >= 0 and len(line) - star == 3:
        line = line[:star]
    m = _FROM.match(line)
    if m is not None:
        return m.group(1).decode("ascii").upper()
    fields = line.split(b",")
    shape = _FIELD_ANCHOR.get(fields[0])
    if shape is None or len(fields) != shape[0]:
        return None
    try:
        return fields[shape[1]].decode("ascii").strip() or None
    except UnicodeDecodeError:
        return None


class SnapshotCollector:
    """Collects the live path's updates (``sink``, ``bad_line``: pipeline threads, cheap) and builds a
    :class:`ViewSnapshot` from them and the pipelines' stats (``build``: the viewer's thread)."""

    def __init__(
        self,
        anchors: Mapping[str, NDArray[np.float64]],
        *,
        trail_points: int = 2000,
        trail_spacing_m: float = 0.05,
        stale_after_s: float = STALE_AFTER_S,
        window_s: float = 5.0,
        ring_stale_s: float = 3.0,
    ) -> None:
        self._anchor_pos = {a: np.asarray(p, dtype=np.float64) for a, p in anchors.items()}
        self._trail_points = trail_points
        self._trail_spacing_m = trail_spacing_m
        self._stale_after_s = stale_after_s
        self._window_s = window_s
        self._ring_stale_s = ring_stale_s
        self._lock = threading.Lock()
        self._tags: dict[str, _TagState] = {}
        self._anchors = {a: _AnchorState() for a in self._anchor_pos}

    def _tag(self, tag: str) -> _TagState:
        st = self._tags.get(tag)
        if st is None:
            st = self._tags[tag] = _TagState(self._trail_points, self._trail_spacing_m)
        return st

    def sink(self, update: TagUpdate) -> None:
        """One pipeline update (a pipeline sink)."""
        t_perf_s = update.line.t_rx_perf_s
        anchor = update.reading.anchor
        with self._lock:
            st = self._tag(update.tag)
            if not update.follow_up:  # a follow-up repeats its line, which may be older than the anchor's newest
                st.last_perf_s = max(st.last_perf_s, t_perf_s)
                st.ranges[anchor] = (t_perf_s, update.reading.range_m, update.range_m, update.p_los)
                an = self._anchors.get(anchor)
                if an is not None:
                    an.add(t_perf_s, update.p_los)
            if update.estimate is not None:
                st.estimate, st.cov = update.estimate.p_tag_site, update.estimate.cov_site
                st.t_host_s = update.estimate.t_host_s
                st.trail.add(update.estimate.p_tag_site)
            if update.smoothed is not None:
                st.smoothed_trail.add(update.smoothed.p_tag_site)
            if update.raw_estimate is not None:
                st.raw_estimate = update.raw_estimate.p_tag_site
                st.raw_trail.add(update.raw_estimate.p_tag_site)

    def bad_line(self, line: ReceivedLine, error: BadLine) -> None:
        """A line the parser refused: counted against its anchor, the port's on an anchor-side port, else where the
        line still names a site anchor."""
        anchor = line.anchor or anchor_of_line(line.raw)
        an = self._anchors.get(anchor) if anchor is not None else None
        if an is not None:
            with self._lock:
                an.bad += 1

    def build(self, stats: Sequence[TagStats] = (), *, now_perf_s: float,
              replay: ReplayProgress | None = None) -> ViewSnapshot:
        by_tag = {s.tag: s for s in stats}
        with self._lock:
            for s in stats:
                self._tag(s.tag)
            tags = tuple(self._tag_snapshot(name, st, by_tag.get(name), now_perf_s, replay)
                         for name, st in self._tags.items())
            anchors = tuple(self._anchor_snapshot(a, now_perf_s) for a in self._anchors)
        return ViewSnapshot(tags, anchors, replay)

    def _tag_snapshot(self, name: str, st: _TagState, s: TagStats | None, now_perf_s: float,
                      replay: ReplayProgress | None) -> TagSnapshot:
        silent_s = now_perf_s - st.last_perf_s
        # The smoother's track where one runs: steadier than the per-range one the marker shows.
        trail = st.smoothed_trail if st.smoothed_trail.total else st.trail
        ranges = tuple(RangeSnapshot(a, raw, rng, p) for a, (t, raw, rng, p) in st.ranges.items()
                       if now_perf_s - t <= self._ring_stale_s)
        # A replay's source ends with its recording: that is not a lost port.
        port_lost = s is not None and replay is None and not s.connected and s.connects > 0
        return TagSnapshot(
            name=name, p_tag_site=st.estimate, cov_site=st.cov, t_host_s=st.t_host_s, p_raw_site=st.raw_estimate,
            trail_site=trail.points(), trail_total=trail.total, raw_trail_site=st.raw_trail.points(),
            raw_trail_total=st.raw_trail.total, silent_s=silent_s,
            stale=math.isfinite(silent_s) and silent_s >= self._stale_after_s, port_lost=port_lost,
            rate_hz=s.rate_hz if s is not None else math.nan,
            latency_p99_ms=s.latency_p99_ms if s is not None else math.nan,
            nlos_share=s.nlos_share if s is not None else math.nan,
            lines=s.lines if s is not None else 0, bad_lines=s.n_bad if s is not None else 0,
            drops=s.drops if s is not None else 0, estimates=s.estimates if s is not None else 0, ranges=ranges,
        )

    def _anchor_snapshot(self, name: str, now_perf_s: float) -> AnchorSnapshot:
        an = self._anchors[name]
        an.trim(now_perf_s - self._window_s)
        # Until a whole window has passed since its first range, divide by the time that has.
        span_s = min(self._window_s, now_perf_s - an.first_perf_s)
        rate_hz = len(an.recent) / span_s if span_s > 0.0 else 0.0
        nlos = an.n_nlos / an.n_classified if an.n_classified else math.nan
        return AnchorSnapshot(name, self._anchor_pos[name], float(rate_hz), an.bad, nlos)

