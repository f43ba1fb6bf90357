"""Helpers for the live-path tests (tests/test_live_*.py): a synthetic walk as tag lines, ptys, a test estimator."""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import struct
import subprocess
import termios
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np
from numpy.typing import NDArray

from app.live.pipeline import PositionEstimate, RangeMeasurement
from calib.io.protocol import with_checksum
from calib.io.site import Site, TagSpec, write_site

ANCHORS_3 = {"A1": (0.0, 0.0, 2.0), "A2": (8.0, 0.0, 2.2), "A3": (4.0, 7.0, 2.1)}
TAG_HEIGHT_M = 1.1


def make_site(path: Path, anchors: dict[str, tuple[float, float, float]] = ANCHORS_3, tag: str = "T1") -> Site:
    site = Site({a: np.array(p) for a, p in anchors.items()}, tags={tag: TagSpec(TAG_HEIGHT_M)})
    write_site(site, path)
    return site


@dataclass(frozen=True)
class Walk:
    """A synthetic walk: epoch times (s), truth positions (E, 3) m, and the tag's lines (one per anchor per epoch)."""

    t_s: NDArray[np.float64]
    p_site: NDArray[np.float64]
    lines: list[bytes]  # without the line end
    line_t_s: NDArray[np.float64]


def synthetic_walk(*, minutes: float, rate_hz: float = 10.0, anchors: dict = ANCHORS_3, seed: int = 0,
                   noise_m: float = 0.03) -> Walk:
    """An ellipse walked at ~1 m/s inside the anchors; every epoch ranges each anchor once (R lines, checksum)."""
    rng = np.random.default_rng(seed)
    n = int(round(minutes * 60.0 * rate_hz))
    t = np.arange(n) / rate_hz
    phase = 2.0 * math.pi * t / 25.0
    p = np.column_stack([4.0 + 2.5 * np.cos(phase), 3.0 + 2.0 * np.sin(phase), np.full(n, TAG_HEIGHT_M)])
    ids = list(anchors)
    pa = np.array([anchors[a] for a in ids])
    lines: list[bytes] = []
    line_t: list[float] = []
    for k in range(n):
        d = np.linalg.norm(pa - p[k], axis=1) + rng.normal(0.0, noise_m, len(ids))
        for j, a in enumerate(ids):
            rss = -78.0 - 0.8 * d[j] + rng.normal(0.0, 0.5)
            fppl = rss - 2.0 - abs(rng.normal(0.0, 0.5))
            lines.append(with_checksum(f"R,{int(t[k] * 1000) + 3 * j},{a},{d[j]:.2f},{rss:.2f},{fppl:.2f}").encode())
            line_t.append(t[k] + 0.003 * j)
    return Walk(t, p, lines, np.array(line_t))


class LatestRangesLS:
    """Test estimator: Gauss-Newton on the newest range to each anchor, 2-D at a fixed height (needs >= 3 anchors).

    Small and obviously correct so that live-path tests do not depend on fusion's estimators."""

    def __init__(self, height_m: float = TAG_HEIGHT_M) -> None:
        self.height_m = height_m
        self.latest: dict[str, tuple[NDArray[np.float64], float]] = {}
        self.xy: NDArray[np.float64] | None = None
        self.n_updates = 0

    def update(self, m: RangeMeasurement) -> PositionEstimate | None:
        self.n_updates += 1
        self.latest[m.anchor] = (m.p_anchor_site, m.range_m)
        if len(self.latest) < 3:
            return None
        if self.xy is None or not np.isfinite(self.xy).all():
            self.xy = np.mean([pa[:2] for pa, _ in self.latest.values()], axis=0)
        for _ in range(5):
            rows, res = [], []
            for pa, r in self.latest.values():
                d = np.array([self.xy[0] - pa[0], self.xy[1] - pa[1], self.height_m - pa[2]])
                dist = max(float(np.linalg.norm(d)), 1e-6)
                rows.append(d[:2] / dist)
                res.append(r - dist)
            step, *_ = np.linalg.lstsq(np.array(rows), np.array(res), rcond=None)
            self.xy = self.xy + step
        return PositionEstimate(m.t_host_s, np.array([self.xy[0], self.xy[1], self.height_m]), None)


def open_raw_pty() -> tuple[int, int, str]:
    """(master fd, slave fd, slave path), the slave in raw mode (no echo, no CR/LF translation)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def unread(fd: int) -> int:
    """Bytes waiting in a pty's input queue (slave fd)."""
    return int(struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0])


def wait_drained(slave_fd: int, *, settle_s: float = 0.1, timeout_s: float = 10.0) -> None:
    """Until the pty's input queue has stayed empty for ``settle_s``: the reader has taken what was written.

    Only where nothing better tells (a fragment before an unplug): bytes written to the master reach the queue
    through a kernel work item, so an empty queue right after a write does not yet mean they were read."""
    deadline = time.monotonic() + timeout_s
    empty_since = None
    while True:
        now = time.monotonic()
        if unread(slave_fd) > 0:
            empty_since = None
        elif empty_since is None:
            empty_since = now
        elif now - empty_since >= settle_s:
            return
        if now > deadline:
            raise TimeoutError(f"reader left {unread(slave_fd)} bytes unread")
        time.sleep(0.002)


def point_link(link: Path, target: str) -> None:
    """Atomically (re)point ``link`` at ``target``: a re-plugged USB tag showing up at the same path."""
    tmp = link.with_name(link.name + ".tmp")
    if tmp.is_symlink():
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)


def write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


@contextlib.contextmanager
def stopped(proc: subprocess.Popen, fds: Callable[[], Iterable[int]] = tuple) -> Iterator[subprocess.Popen]:
    """On the way out, an assertion's included: ``proc`` killed if it still runs, and the file descriptors that
    ``fds()`` gives then (a test that replugs its pty swaps them) closed, one already closed passed over."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for fd in fds():
            try:
                os.close(fd)
            except OSError:
                pass
