"""What the viewer costs per update with many tags: ``python bench/bench_viewer.py [--tags 50] [--updates 200]``.

Each update is one 0.1 s refresh of a 50-tag x 8-anchor x 10 Hz session (4,000 lines/s): first every tag's 8 lines
go into the :class:`~app.live.snapshot.SnapshotCollector` (the pipelines' sink, timed per line), then the session's
thread builds the snapshot and the viewer sends it (:meth:`LiveViewer.show`, every tag moved, trails at their
0.5 s throttle, the tables at theirs). Wall times count the neighbours on a shared host (the load average is
printed beside); the thread's CPU time (``time.thread_time``) for the same work counts this code alone. No browser is
connected (one would add viser's websocket sends, on its own thread).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from app.live.pipeline import PositionEstimate, TagUpdate
from app.live.serial_reader import ReceivedLine
from app.live.snapshot import SnapshotCollector
from app.live.viewer import LiveViewer
from calib.io.protocol import Reading
from calib.io.site import Site

REFRESH_S = 0.1


def _site(n_anchors: int) -> Site:
    return Site({f"A{i + 1}": np.array([15.0 + 15.0 * math.cos(2 * math.pi * i / n_anchors),
                                        10.0 + 10.0 * math.sin(2 * math.pi * i / n_anchors), 3.0])
                 for i in range(n_anchors)})


def _updates(n_tags: int, n_anchors: int, step: int, t0_s: float) -> list[TagUpdate]:
    """One refresh's lines: each tag ranges every anchor once and moves 0.14 m (1.4 m/s walking)."""
    out = []
    for i in range(n_tags):
        a = 0.01 * step + 2 * math.pi * i / n_tags
        p = np.array([15.0 + 10.0 * math.cos(a), 10.0 + 7.0 * math.sin(a), 1.1])
        for k in range(n_anchors):
            t = t0_s + REFRESH_S * k / n_anchors
            est = PositionEstimate(t, p, np.full(3, 0.01))
            out.append(TagUpdate(f"T{i + 1}", ReceivedLine(f"T{i + 1}", t, t, b""),
                                 Reading(0.0, f"A{k + 1}", 5.0, -80.0, -82.0, "R"), 0.9, 5.0, 0.1, est, est, 1e-3))
    return out


def run(n_tags: int = 50, n_anchors: int = 8, n_updates: int = 200) -> dict[str, float]:
    site = _site(n_anchors)
    viewer = LiveViewer(site, port=0)
    collector = SnapshotCollector(site.anchors)
    sink_s, build_s, show_s, cpu_s = [], [], [], []
    try:
        for step in range(n_updates):
            now = time.perf_counter()
            batch = _updates(n_tags, n_anchors, step, now)
            t0 = time.perf_counter()
            for u in batch:
                collector.sink(u)
            t1, c1 = time.perf_counter(), time.thread_time()
            snap = collector.build(now_perf_s=now + REFRESH_S)
            t2 = time.perf_counter()
            viewer.show(snap)
            t3, c3 = time.perf_counter(), time.thread_time()
            cpu_s.append(c3 - c1)
            sink_s.append((t1 - t0) / len(batch))
            build_s.append(t2 - t1)
            show_s.append(t3 - t2)
    finally:
        viewer.close()
    total = np.add(build_s, show_s)
    return {
        "tags": n_tags, "anchors": n_anchors, "updates": n_updates,
        "sink_us_per_line_median": 1e6 * float(np.median(sink_s)),
        "build_ms_median": 1e3 * float(np.median(build_s)),
        "show_ms_median": 1e3 * float(np.median(show_s)), "show_ms_p95": 1e3 * float(np.percentile(show_s, 95)),
        "update_ms_median": 1e3 * float(np.median(total)), "update_ms_p95": 1e3 * float(np.percentile(total, 95)),
        "update_cpu_ms_median": 1e3 * float(np.median(cpu_s)), "update_cpu_ms_mean": 1e3 * float(np.mean(cpu_s)),
        # The share of one core the session's thread spends on the viewer at 10 refreshes a second.
        "core_share_at_10_hz": float(np.mean(cpu_s)) / REFRESH_S,
        "load_1min": os.getloadavg()[0],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tags", type=int, default=50)
    p.add_argument("--anchors", type=int, default=8)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    r = run(args.tags, args.anchors, args.updates)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"viewer, {r['tags']} tags x {r['anchors']} anchors, {r['updates']} updates (load {r['load_1min']:.1f}): "
              f"update median {r['update_ms_median']:.2f} ms, p95 {r['update_ms_p95']:.2f} ms "
              f"(snapshot {r['build_ms_median']:.2f} ms, show {r['show_ms_median']:.2f} ms), CPU median "
              f"{r['update_cpu_ms_median']:.2f} ms mean {r['update_cpu_ms_mean']:.2f} ms; "
              f"sink {r['sink_us_per_line_median']:.1f} us/line; {100 * r['core_share_at_10_hz']:.1f} % of a core "
              f"at 10 Hz", file=sys.stderr if args.json else sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
