"""Simulate one session and write its run directory (BRIEF sec. 2): what a real rig writes, plus labels and truth.

Files: ``uwb.log`` (the tag's serial output as a recording), ``site.toml``, ``mocap.csv`` (Motive export; not for
scenarios without mocap), and for scoring ``labels.uwb.csv``, ``truth.csv`` and ``clock.toml``.

Time: the simulator's reference time is the mocap clock, t_mocap (the Motive export's Time column, 0 at the first
frame). The host stamps each line when it arrives, on its own clock: t_host = t_mocap + offset_s +
drift_ppm 1e-6 (t_mocap - t0_s) of the arrival instant (clock.toml), in microseconds as the recorder writes them.
A range is measured a serial latency before it arrives. Its label is the antenna distance at the instant the
exchange happened (the physically true range of that measurement, what a training label must be), with the tag's
pivot linearly interpolated between mocap frames; labels and truth.csv carry host-clock times. A label generator
that reads only the export sees the stamp, not the exchange: it recovers the latency as part of the clock offset.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime as dt
import logging
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from calib.io.atomic import atomic_dir, write_text_atomic
from calib.io.clockfile import write_clock
from calib.io.mocap import SITE_TO_MOTIVE, RigidBodyTrack, write_motive_csv
from calib.io.site import Site, TagSpec, write_site
from calib.io.trajectory import Trajectory
from calib.io.uwbcsv import write_uwb_csv
from calib.labelling.clock import ClockModel
from calib.records import dw1000
from calib.records.measurement import UwbTable
from calib.sim.fields import make_field
from calib.sim.geometry import blockage
from calib.sim.motion import (
    TagWalk,
    Walk,
    WalkStyle,
    aisle_waypoints,
    random_waypoints,
    rotation_zyx,
    stand_still,
    walk_path,
)
from calib.sim.radio import (
    DEFAULT_PROFILE,
    Blockage,
    FieldValues,
    LinkGeometry,
    RadioOutput,
    RadioProfile,
    measure,
)
from calib.sim.scenarios import STATIONARY_SETUP_S, STATIONARY_STEP_AWAY_S, Scenario, get_scenario
from calib.sim.serial import LineFields, SerialLines, serial_lines, write_log

log = logging.getLogger(__name__)

TAG_ID = "T1"
TAG_BODY = "Tag"


@dataclass(frozen=True)
class RigProfile:
    """The rest of the rig: mocap, clocks, TDMA schedule, serial link."""

    mocap_rate_hz: float = 120.0
    mocap_jitter_m: float = 0.0002  # Motive's pivot noise for the hand-held tag; a tenth of it for anchors
    mocap_lost_per_s: float = 0.05  # tag occlusions: bursts per second ...
    mocap_lost_mean_s: float = 0.15  # ... and their mean length
    ranging_rate_hz: float = 10.0  # per anchor: the TDMA cycle visits each anchor this often
    tdma_jitter_s: float = 0.0004
    tag_clock_ppm_max: float = 20.0
    host_offset_s: tuple[float, float] = (0.15, 0.6)  # |offset| range; the sign is random
    host_drift_ppm_max: float = 40.0
    serial_latency_s: float = 0.0025  # USB CDC: frame and scheduling delay ...
    serial_latency_jitter_s: float = 0.0007  # ... plus an exponential part with this mean
    corrupt_line_prob: float = 1e-4  # a flipped byte: the checksum rejects the line
    tape_error_m: float = 0.015  # lab-stationary: tape-measured tag positions, horizontal sd
    tape_height_error_m: float = 0.01

    def noiseless(self) -> "RigProfile":
        """Exact mocap, no latency and no corrupt lines (the clocks still differ: that is no noise)."""
        return dataclasses.replace(
            self, mocap_jitter_m=0.0, mocap_lost_per_s=0.0, tdma_jitter_s=0.0, serial_latency_s=0.0,
            serial_latency_jitter_s=0.0, corrupt_line_prob=0.0, tape_error_m=0.0, tape_height_error_m=0.0,
        )


DEFAULT_RIG = RigProfile()


@dataclass(frozen=True)
class Clock:
    """t_host = t_mocap + offset_s + drift_ppm 1e-6 (t_mocap - t0_s)."""

    offset_s: float
    drift_ppm: float
    t0_s: float = 0.0

    def to_host(self, t_mocap_s: NDArray[np.float64]) -> NDArray[np.float64]:
        return t_mocap_s + self.offset_s + self.drift_ppm * 1e-6 * (t_mocap_s - self.t0_s)

    def to_mocap(self, t_host_s: NDArray[np.float64]) -> NDArray[np.float64]:
        k = self.drift_ppm * 1e-6
        return (t_host_s - self.offset_s + k * self.t0_s) / (1.0 + k)


@dataclass(frozen=True)
class SimSummary:
    """What a run produced, for the command's report."""

    scenario: str
    out_dir: Path
    duration_s: float
    n_ranges: int  # exchanges attempted
    n_lines: int  # readings written to uwb.log (corrupt ones included)
    n_labelled: int
    nlos_fraction: float
    files: tuple[str, ...]
    n_tags: int = 1


def _seed(*parts: int | str) -> np.random.SeedSequence:
    # zlib.crc32, not hash(): string hashes are salted per process.
    return np.random.SeedSequence([p if isinstance(p, int) else zlib.crc32(p.encode()) for p in parts])


def _interp_rows(
    t_query: NDArray[np.float64], t: NDArray[np.float64], values: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Linear interpolation of (F, k) samples at t_query (N,), column by column."""
    return np.column_stack([np.interp(t_query, t, values[:, j]) for j in range(values.shape[1])])


def _nearest(t_query: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.int64]:
    i = np.clip(np.searchsorted(t, t_query), 1, len(t) - 1)
    return np.where(t_query - t[i - 1] <= t[i] - t_query, i - 1, i)


def _stationary_walk(sc: Scenario, duration_s: float, rate_hz: float, rng: np.random.Generator
                     ) -> tuple[TagWalk, NDArray[np.float64], list[tuple[float, float]]]:
    """A tripod at K placements: the walk (tag only), the placements (K, 3), and the logged windows."""
    k = sc.stationary_points
    x0, x1, y0, y1 = sc.area_xy
    anchors = np.array(list(sc.anchors_m.values()))
    pts: list[NDArray[np.float64]] = []
    while len(pts) < k:
        p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(1.0, 1.5)])
        if np.min(np.linalg.norm(anchors[:, :2] - p[:2], axis=1)) >= 1.0:
            pts.append(p)
    placements = np.array(pts)
    yaw = np.radians(rng.choice([0.0, 90.0, 180.0, 270.0], k) + rng.normal(0.0, 3.0, k))
    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    idx = np.minimum((t / (duration_s / k)).astype(int), k - 1)
    walk = TagWalk(t, np.full((n, 3), np.nan), np.zeros(n), placements[idx],
                   rotation_zyx(yaw[idx], np.zeros(n), np.zeros(n)))
    dwell = duration_s / k
    # The operator pauses the log while moving the tripod and stepping away.
    windows = [(i * dwell + STATIONARY_SETUP_S, (i + 1) * dwell - STATIONARY_STEP_AWAY_S) for i in range(k)]
    return walk, placements, windows


def _people(sc: Scenario, duration_s: float, rng: np.random.Generator, *, rate_hz: float = 20.0) -> list[Walk]:
    """Everyone but the walker, sampled at ``rate_hz`` (they only block paths; linear in between is plenty)."""
    out = []
    for _ in range(sc.bystanders):
        wait_s = float(rng.uniform(0.0, min(20.0, duration_s / 4.0)))
        style = WalkStyle(speed_mps=float(rng.uniform(0.7, 1.1)), stand_s=wait_s)
        path = random_waypoints(rng, area_xy=sc.area_xy, length_m=duration_s * 1.6 + 20.0, leg_m=(3.0, 7.0))
        out.append(walk_path(path, duration_s=duration_s, rate_hz=rate_hz, style=style, rng=rng, closed=False,
                             with_tag=False))
    for xy in sc.standing_people_xy:
        out.append(stand_still(xy, duration_s=duration_s, rate_hz=rate_hz, rng=rng))
    return out


def _write_truth(traj: Trajectory, path: Path, *, tags: tuple[list[Trajectory], list[str]] | None = None) -> None:
    """A trajectory CSV (``t,x,y,z``, what :func:`calib.io.trajectory.read_trajectory` reads) with 10 decimals: a
    fixed format costs a third of the shortest round-trip reprs ``write_trajectory`` writes, and a 5-minute walk
    has 36,000 rows. 1e-10 s and 1e-10 m are far below anything the truth is used for. ``tags``: one trajectory
    per tag and their ids instead of ``traj``: ``t,x,y,z,tag``, tag after tag."""
    if tags is None:
        rows = np.column_stack([traj.t_s, traj.p_site]).tolist()
        write_text_atomic(path, "t,x,y,z\n" + "".join("%.10f,%.10f,%.10f,%.10f\n" % tuple(r) for r in rows))
        return
    parts = ["t,x,y,z,tag\n"]
    for tr, tag in zip(*tags):
        fmt = "%.10f,%.10f,%.10f,%.10f," + tag.replace("%", "%%") + "\n"
        parts.append("".join(fmt % tuple(r) for r in np.column_stack([tr.t_s, tr.p_site]).tolist()))
    write_text_atomic(path, "".join(parts))


def _capture_start(seed: int, name: str) -> str:
    base = dt.datetime(2023, 3, 17, 9, 0, 0)
    minutes = zlib.crc32(f"{name}/{seed}".encode()) % (8 * 60)
    t = base + dt.timedelta(minutes=minutes, milliseconds=zlib.crc32(name.encode()) % 60000)
    return t.strftime("%Y-%m-%d %I.%M.%S.") + f"{t.microsecond // 1000:03d} " + t.strftime("%p")


def _lost_mask(n: int, rate_hz: float, rig: RigProfile, rng: np.random.Generator) -> NDArray[np.bool_]:
    lost = np.zeros(n, dtype=bool)
    if rig.mocap_lost_per_s <= 0:
        return lost
    n_bursts = rng.poisson(rig.mocap_lost_per_s * n / rate_hz)
    starts = rng.integers(0, n, n_bursts)
    lengths = np.maximum(1, np.round(rng.exponential(rig.mocap_lost_mean_s * rate_hz, n_bursts))).astype(int)
    for s, ln in zip(starts.tolist(), lengths.tolist()):
        lost[s : s + ln] = True
    return lost


def simulate(
    scenario: str | Scenario,
    out_dir: str | Path,
    *,
    seed: int = 0,
    minutes: float | None = None,
    profile: RadioProfile = DEFAULT_PROFILE,
    rig: RigProfile = DEFAULT_RIG,
    tags: int = 1,
) -> SimSummary:
    """Simulate ``scenario`` and write its run directory to ``out_dir``. Deterministic for a seed. ``tags``: how
    many people carry a tag (scenarios with ``max_tags`` above 1); with more than one, a gateway forwards every
    tag's ranges as T lines over one port, and truth.csv and labels.uwb.csv carry a ``tag`` column.

    The directory appears whole or not at all (:func:`calib.io.atomic.atomic_dir`): an existing one is replaced at the
    end only when it is empty or an earlier simulated run (:func:`is_simulated_run`), files added to it since
    (labels, estimates of the old data) included; any other is refused before anything is simulated."""
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    duration_s = float((sc.minutes if minutes is None else minutes) * 60.0)
    if not duration_s >= sc.min_minutes * 60.0 - 1e-9:
        raise ValueError(f"{sc.name} needs at least {sc.min_minutes:g} minutes, got {duration_s / 60.0:g}")
    if not 1 <= tags <= sc.max_tags:
        raise ValueError(f"{sc.name} takes 1 to {sc.max_tags} tags, got {tags}")
    final = Path(out_dir)
    with atomic_dir(final, may_replace=is_simulated_run) as out:
        return _simulate_into(sc, out, final, seed=seed, duration_s=duration_s, n_tags=tags, profile=profile,
                              rig=rig)


# What every simulated run directory holds (mocap.csv only where the scenario has mocap).
SIM_FILES = ("uwb.log", "site.toml", "labels.uwb.csv", "truth.csv", "clock.toml")


def is_simulated_run(path: Path) -> bool:
    """A directory ``simulate`` wrote: it may be replaced by a new simulation."""
    return all((path / name).is_file() for name in SIM_FILES)


@dataclass(frozen=True)
class _Clocks:
    """The host's clock against the mocap's, and the crystal that paces the TDMA and stamps ``t_ms`` (the tag's;
    the gateway's where one coordinator serves many tags)."""

    host: Clock
    tag_ppm: float
    boot_ms: float


def _draw_clocks(rig: RigProfile, rng: np.random.Generator) -> _Clocks:
    offset = float(rng.uniform(*rig.host_offset_s) * rng.choice([-1.0, 1.0]))
    clock = Clock(offset, float(rng.uniform(-rig.host_drift_ppm_max, rig.host_drift_ppm_max)), 0.0)
    tag_ppm = float(rng.uniform(-rig.tag_clock_ppm_max, rig.tag_clock_ppm_max))
    return _Clocks(clock, tag_ppm, float(rng.uniform(5_000.0, 90_000.0)))


@dataclass(frozen=True, eq=False)
class _Motion:
    """Who moves: ``walks`` one per tag (the tag carriers), ``others`` everyone else; the tripod placements (K, 3)
    of a stationary set, and the windows the log runs in (mocap clock)."""

    walks: list[TagWalk]
    others: list[Walk]
    placements: NDArray[np.float64] | None
    windows: list[tuple[float, float]]


def _tag_walk(sc: Scenario, duration_s: float, rate: float, rng: np.random.Generator) -> TagWalk:
    """One tag carrier's walk of a moving scenario."""
    style, closed = sc.style, False
    if sc.walk == "random":
        path = random_waypoints(rng, area_xy=sc.area_xy, length_m=duration_s * 1.6 + 20.0)
    elif sc.walk == "aisles":
        # Each person at their own pace, starting after their own pause.
        style = dataclasses.replace(sc.style, speed_mps=float(rng.uniform(0.85, 1.15)),
                                    stand_s=float(rng.uniform(1.0, min(10.0, duration_s / 8.0))))
        xs, ys = sc.aisles_xy
        path = aisle_waypoints(rng, xs, ys, length_m=duration_s * 1.6 + 20.0)
    elif sc.path_xy is not None:
        path, closed = sc.path_xy, True
    else:
        raise ValueError(f"scenario {sc.name!r} walks a path but defines none")
    walk = walk_path(path, duration_s=duration_s, rate_hz=rate, style=style, rng=rng, closed=closed)
    if not isinstance(walk, TagWalk):
        raise ValueError("the walker carries no tag")
    return walk


def _motion(sc: Scenario, duration_s: float, n_tags: int, rate: float, rng_motion: np.random.Generator,
            rng_people: np.random.Generator) -> _Motion:
    placements = None
    # The log starts a second into the take, so host stamps stay positive whatever the clock offset's sign.
    windows = [(1.0, duration_s - 0.5)]
    if sc.walk == "stationary":
        walk, placements, windows = _stationary_walk(sc, duration_s, rate, rng_motion)
        walks = [walk]
    else:
        walks = [_tag_walk(sc, duration_s, rate, rng_motion) for _ in range(n_tags)]
    others = _people(sc, duration_s, rng_people)
    return _Motion(walks, others, placements, windows)


@dataclass(frozen=True, eq=False)
class _Exchanges:
    """The TDMA schedule's exchanges in the log windows, (N,) each: which tag and anchor, the serial latency, the
    host stamp (s, host clock), the instant the stamp means on the mocap clock (tau) and the exchange's instant."""

    tag_idx: NDArray[np.int64]
    anchor_idx: NDArray[np.int64]
    latency_s: NDArray[np.float64]
    t_host_s: NDArray[np.float64]
    tau_s: NDArray[np.float64]
    t_range_s: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.tag_idx)


def _schedule(duration_s: float, windows: list[tuple[float, float]], n_tags: int, n_anc: int, clocks: _Clocks,
              rig: RigProfile, rng: np.random.Generator) -> _Exchanges:
    """TDMA: one crystal paces a superframe of ``1 / ranging_rate_hz`` in which every tag in turn ranges with every
    anchor in turn (slot = tag, then anchor), so each link is measured at the ranging rate whatever the number of
    tags. One serial port carries every line, so the host stamps come in slot order."""
    slot_s = 1.0 / (rig.ranging_rate_hz * n_anc * n_tags) / (1.0 + clocks.tag_ppm * 1e-6)
    # The slot timer's jitter stays well inside a slot, or tags would collide on the air.
    jitter_s = min(rig.tdma_jitter_s, slot_s / 8.0)
    t_first = 1.0 + float(rng.uniform(0.0, slot_s))
    k = np.arange(int((duration_s - 1.0) / slot_s))
    t_nominal = t_first + k * slot_s + jitter_s * rng.standard_normal(len(k))
    in_window = np.zeros(len(k), dtype=bool)
    for a, b in windows:
        in_window |= (t_nominal >= a) & (t_nominal <= b)
    k, t_nominal = k[in_window], t_nominal[in_window]
    n = len(k)
    # Arrival at the host, its stamp in microseconds, and the instant that stamp means on the mocap clock.
    latency = rig.serial_latency_s + rng.exponential(1.0, n) * rig.serial_latency_jitter_s
    t_arrive = np.round(clocks.host.to_host(t_nominal + latency), 6)
    t_host = np.maximum.accumulate(t_arrive)
    tau = clocks.host.to_mocap(t_host)
    # A line queued behind the one before it on the port (slots closer than the latency's jitter) waited longer.
    queued = t_host > t_arrive
    latency = np.where(queued, tau - t_nominal, latency)
    return _Exchanges((k // n_anc) % n_tags, k % n_anc, latency, t_host, tau, tau - latency)


def _per_tag_rows(ex: _Exchanges, walks: list[TagWalk], attr: str) -> NDArray[np.float64]:
    """A walk's (F, 3) samples at each exchange's instant, linearly interpolated, from the walk of its tag."""
    out = np.empty((len(ex), 3))
    for k, w in enumerate(walks):
        sel = ex.tag_idx == k
        out[sel] = _interp_rows(ex.t_range_s[sel], w.t_s, getattr(w, attr))
    return out


def _tag_rotations(ex: _Exchanges, walks: list[TagWalk]) -> NDArray[np.float64]:
    out = np.empty((len(ex), 3, 3))
    for k, w in enumerate(walks):
        sel = ex.tag_idx == k
        out[sel] = w.r_tag_site[_nearest(ex.t_range_s[sel], w.t_s)]
    return out


@dataclass(frozen=True, eq=False)
class _Links:
    """What each exchange saw and measured. p_tag, p_anc: (N, 3) antenna positions, site frame."""

    p_tag: NDArray[np.float64]
    p_anc: NDArray[np.float64]
    block: Blockage
    radio: RadioOutput


@dataclass(frozen=True, eq=False)
class _Geometry:
    """Each exchange's geometry, whatever the radio: antenna positions (N, 3), the link as the radio model sees it,
    and every body's position (N, 2) at each exchange."""

    p_tag: NDArray[np.float64]
    p_anc: NDArray[np.float64]
    link: LinkGeometry
    people_xy: list[NDArray[np.float64]]


def _link_geometry(sc: Scenario, mo: _Motion, ex: _Exchanges) -> _Geometry:
    anchor_ids = list(sc.anchors_m)
    n_anc = len(anchor_ids)
    p_anchor_all = np.array([sc.anchors_m[a] for a in anchor_ids], dtype=np.float64)
    yaw_anchor = sc.anchor_yaw_rad()
    r_anchor_all = rotation_zyx(np.array([yaw_anchor[a] for a in anchor_ids]), np.zeros(n_anc), np.zeros(n_anc))
    p_tag = _per_tag_rows(ex, mo.walks, "p_tag_site")
    r_tag = _tag_rotations(ex, mo.walks)
    p_anc = p_anchor_all[ex.anchor_idx]
    # Every body blocks every link, the tag carrier's own included (a tripod has no carrier).
    people_xy = [_interp_rows(ex.t_range_s, w.t_s, w.p_body_site[:, :2]) for w in mo.others]
    if sc.walk != "stationary":
        people_xy[:0] = [_interp_rows(ex.t_range_s, w.t_s, w.p_body_site[:, :2]) for w in mo.walks]
    diff = p_anc - p_tag
    d = np.linalg.norm(diff, axis=1)
    u = diff / d[:, None]
    link = LinkGeometry(
        range_m=d,
        u_tag_body=np.einsum("nji,nj->ni", r_tag, u),
        u_anchor_body=np.einsum("nji,nj->ni", r_anchor_all[ex.anchor_idx], -u),
        h_tag_m=p_tag[:, 2],
        h_anchor_m=p_anc[:, 2],
        d_horizontal_m=np.linalg.norm(diff[:, :2], axis=1),
    )
    return _Geometry(p_tag, p_anc, link, people_xy)


def _env_fields(geo: _Geometry, ex: _Exchanges, n_anc: int, env_ss: np.random.SeedSequence,
                profile: RadioProfile) -> FieldValues:
    """The venue's smooth fields, one set per anchor, seen at the tag's position."""
    z = np.zeros((4, len(ex)))
    # env_ss.spawn(n_anc)'s children, built so that calling this again gives the same ones.
    env_rngs = [np.random.default_rng(np.random.SeedSequence(env_ss.entropy, spawn_key=env_ss.spawn_key + (j,),
                                                             pool_size=env_ss.pool_size)) for j in range(n_anc)]
    corr = (profile.shadowing_corr_m, profile.multipath_corr_m, profile.multipath_bias_corr_m, profile.late_corr_m)
    for j in range(n_anc):
        sel = ex.anchor_idx == j
        for f, c in enumerate(corr):
            z[f, sel] = make_field(env_rngs[j], corr_length_m=c)(geo.p_tag[sel])
    return FieldValues(*z)


def _measure_links(sc: Scenario, geo: _Geometry, ex: _Exchanges, env_ss: np.random.SeedSequence,
                   profile: RadioProfile, rng_radio: np.random.Generator, cache: dict | None = None) -> _Links:
    """The radio's output on every link. ``cache``: keeps the blockage and the fields between calls with profiles
    that differ in nothing they depend on (the ceiling's variants)."""
    cache = {} if cache is None else cache
    body = (profile.torso_radius_m, profile.torso_top_m, profile.head_radius_m, profile.head_top_m,
            profile.body_fp_loss_db_per_m)
    key_b = ("block", tuple(sorted((k, dataclasses.astuple(v)) for k, v in profile.materials.items())), body)
    if key_b not in cache:
        cache[key_b] = blockage(profile, geo.p_tag, geo.p_anc, sc.boxes, geo.people_xy)
    key_f = ("fields", profile.shadowing_corr_m, profile.multipath_corr_m, profile.multipath_bias_corr_m,
             profile.late_corr_m)
    if key_f not in cache:
        cache[key_f] = _env_fields(geo, ex, len(sc.anchors_m), env_ss, profile)
    block = cache[key_b]
    radio = measure(profile, geo.link, block, cache[key_f], rng_radio)
    return _Links(geo.p_tag, geo.p_anc, block, radio)


def _labelled_positions(mo: _Motion, ex: _Exchanges, duration_s: float, rig: RigProfile, rng: np.random.Generator
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
    """(the tag antenna at each exchange, where its label puts it, the tape positions of a stationary set)."""
    # True range at the exchange, not at the stamp: the stamp lags by the serial latency (~3 ms), which at walking
    # speed is millimetres of label error the learner would otherwise be taught.
    p_true = _per_tag_rows(ex, mo.walks, "p_tag_site")
    if mo.placements is None:
        return p_true, p_true, None
    # Tape: what the operator measured, not where the tripod stood.
    k = len(mo.placements)
    tape = mo.placements + np.column_stack([
        rng.normal(0.0, rig.tape_error_m, (k, 2)),
        rng.normal(0.0, rig.tape_height_error_m, k),
    ])
    which = np.minimum((ex.tau_s / (duration_s / k)).astype(int), k - 1)
    return p_true, tape[which], tape


def _labels(sc: Scenario, ex: _Exchanges, links: _Links, ln: SerialLines, true_range: NDArray[np.float64],
            t_dev_ms: NDArray[np.float64], tag_ids: list[str], profile: RadioProfile) -> dict[str, NDArray]:
    """Labels: exactly what a reader parses from the log, plus the truth."""
    anchor_ids = list(sc.anchors_m)
    w = np.flatnonzero(ln.written)
    radio = links.radio
    cols: dict[str, NDArray] = dict(
        t=np.array([float(f"{v:.6f}") for v in ex.t_host_s[w].tolist()]),
        anchor=np.array([anchor_ids[j] for j in ex.anchor_idx[w]], dtype=object),
        range_m=np.array([float(s) for s in ln.range_txt]),
        t_dev_ms=t_dev_ms[w],
        true_range_m=true_range[w],
        nlos=links.block.nlos[w].astype(np.int8),
    )
    if len(tag_ids) > 1:
        cols["tag"] = np.array(tag_ids, dtype=object)[ex.tag_idx[w]]
    if sc.serial == "D":
        regs = {"fp_ampl1": radio.fp_ampl1[w], "fp_ampl2": radio.fp_ampl2[w], "fp_ampl3": radio.fp_ampl3[w],
                "cir_pwr": radio.cir_pwr[w], "rxpacc": radio.rxpacc[w],
                "prf_mhz": np.full(len(w), float(profile.prf_mhz))}
        cols.update(regs)
        cols["rss_dbm"] = dw1000.rss_dbm(regs["cir_pwr"], regs["rxpacc"], regs["prf_mhz"])
        cols["fppl_dbm"] = dw1000.fppl_dbm(regs["fp_ampl1"], regs["fp_ampl2"], regs["fp_ampl3"], regs["rxpacc"],
                                           regs["prf_mhz"])
    else:
        cols["rss_dbm"] = np.array([float(s) for s in ln.rss_txt])
        cols["fppl_dbm"] = np.array([float(s) for s in ln.fppl_txt])
    return cols


def _label_table(sc: Scenario, cols: dict[str, NDArray], ex: _Exchanges, mo: _Motion, w: NDArray[np.intp],
                 exact_range: NDArray[np.float64], *, duration_s: float, seed: int, source: str) -> UwbTable:
    anchor_ids = list(sc.anchors_m)
    if mo.placements is not None:
        k = len(mo.placements)
        which_w = np.minimum((ex.tau_s[w] / (duration_s / k)).astype(int), k - 1)
        cols["group"] = np.array([f"P{p + 1}|{anchor_ids[j]}" for p, j in zip(which_w, ex.anchor_idx[w])],
                                 dtype=object)
        extra = {"exact_range_m": [repr(float(v)) for v in exact_range[w]]}
    elif "tag" in cols:
        # One session per tag carrier, for grouped splits.
        cols["group"] = np.array([f"{sc.name}/seed{seed}/{t}" for t in cols["tag"]], dtype=object)
        extra = {}
    else:
        cols["group"] = np.full(len(w), f"{sc.name}/seed{seed}", dtype=object)
        extra = {}
    return UwbTable.from_arrays(extra=extra, source=source, **cols)


def _write_truth_of(mo: _Motion, tape: NDArray[np.float64] | None, clock: Clock, duration_s: float,
                    tag_ids: list[str], path: Path) -> None:
    """Truth: each tag antenna at the frame times, on the host clock (the tape positions for the tripod set)."""
    if tape is not None:
        walk = mo.walks[0]
        which_f = np.minimum((walk.t_s / (duration_s / len(tape))).astype(int), len(tape) - 1)
        _write_truth(Trajectory(clock.to_host(walk.t_s), tape[which_f]), path)
        return
    trajs = [Trajectory(clock.to_host(w.t_s), w.p_tag_site) for w in mo.walks]
    _write_truth(trajs[0], path, tags=None if len(tag_ids) == 1 else (trajs, tag_ids))


def _site(sc: Scenario, mo: _Motion, tape: NDArray[np.float64] | None, clock: Clock, duration_s: float,
          tag_ids: list[str]) -> Site:
    anchor_ids = list(sc.anchors_m)
    n_anc = len(anchor_ids)
    lever = {TAG_BODY: np.zeros(3)} | {f"Anchor{i + 1}": np.zeros(3) for i in range(n_anc)} if sc.mocap else {}
    obstacles: dict[str, object] = {}
    if sc.boxes:
        obstacles["boxes"] = [b.to_toml() for b in sc.boxes]
    if sc.bystanders or sc.standing_people_xy or len(tag_ids) > 1:
        # People move: a geometry labeller reading the site cannot use them (calib.labelling.labels skips "people").
        people: dict[str, object] = {
            "walking": sc.bystanders,
            "standing_xy": [[float(x), float(y)] for x, y in sc.standing_people_xy],
        }
        if len(tag_ids) > 1:
            people["tag_carriers"] = len(tag_ids)
        obstacles["people"] = people
    extra_tables: dict[str, object] = {}
    if sc.mocap:
        extra_tables["mocap"] = {
            "tag_body": TAG_BODY,
            "anchor_bodies": {a: f"Anchor{i + 1}" for i, a in enumerate(anchor_ids)},
            "up_axis": "Y",
            "site_from_motive": [[float(v) for v in row] for row in SITE_TO_MOTIVE.T],
        }
    points = {f"P{i + 1}": tape[i] for i in range(len(tape))} if tape is not None else {}
    heights = {t: round(float(np.median(w.p_tag_site[:, 2])), 3) for t, w in zip(tag_ids, mo.walks)}
    window = (float(clock.to_host(np.array([1.0]))[0]), float(clock.to_host(np.array([duration_s - 1.0]))[0]))
    return Site(
        anchors={a: np.array(sc.anchors_m[a], dtype=np.float64) for a in anchor_ids},
        lever_arms_m=lever,
        tags={t: TagSpec(h) for t, h in heights.items()},
        points=points,
        eval_window_s=None if tape is not None else window,
        obstacles=obstacles,
        extra=extra_tables,
    )


def _write_mocap(sc: Scenario, walk: TagWalk, path: Path, *, seed: int, rig: RigProfile, rng: np.random.Generator
                 ) -> None:
    rate = rig.mocap_rate_hz
    anchor_ids = list(sc.anchors_m)
    n_anc = len(anchor_ids)
    p_anchor_all = np.array([sc.anchors_m[a] for a in anchor_ids], dtype=np.float64)
    yaw_anchor = sc.anchor_yaw_rad()
    r_anchor_all = rotation_zyx(np.array([yaw_anchor[a] for a in anchor_ids]), np.zeros(n_anc), np.zeros(n_anc))
    nf = len(walk.t_s)
    lost = _lost_mask(nf, rate, rig, rng)
    bodies = [RigidBodyTrack(
        TAG_BODY, 1, walk.p_tag_site + rig.mocap_jitter_m * rng.standard_normal((nf, 3)), walk.r_tag_site,
        ~lost, np.clip(rng.normal(0.00035, 0.00006, nf), 0.00005, None),
    )]
    for i, a in enumerate(anchor_ids):
        # A tripod does not move: its solved pivot is the surveyed one in every frame (its ~10 um solver
        # noise is far below anything downstream), which also lets the export format it once.
        bodies.append(RigidBodyTrack(
            f"Anchor{i + 1}", i + 2, np.broadcast_to(p_anchor_all[i], (nf, 3)),
            np.broadcast_to(r_anchor_all[i], (nf, 3, 3)), np.ones(nf, dtype=bool),
            np.full(nf, round(float(rng.uniform(0.00012, 0.00030)), 6)),
        ))
    write_motive_csv(path, bodies, rate_hz=rate, take_name=f"Take {_capture_start(seed, sc.name)[:-7]}",
                     capture_start=_capture_start(seed, sc.name))


def tag_ids_for(n_tags: int) -> list[str]:
    """The tags' ids: T1 .. TN."""
    return [TAG_ID] if n_tags == 1 else [f"T{k + 1}" for k in range(n_tags)]


@dataclass(frozen=True, eq=False)
class _Prepared:
    """Everything of a run that does not depend on the radio profile, and the generators' states after it."""

    sc: Scenario
    seed: int
    duration_s: float
    tag_ids: list[str]
    clocks: _Clocks
    motion: _Motion
    exchanges: _Exchanges
    geometry: _Geometry
    env_ss: np.random.SeedSequence
    radio_ss: np.random.SeedSequence
    rng_rig: np.random.Generator  # after the schedule: copy it before use

    def rig_rng(self) -> np.random.Generator:
        return copy.deepcopy(self.rng_rig)


def _prepare(sc: Scenario, *, seed: int, duration_s: float, n_tags: int, rig: RigProfile) -> _Prepared:
    env_ss, run_ss = _seed(seed, sc.venue), _seed(seed, sc.name)
    motion_ss, people_ss, radio_ss, rig_ss, clock_ss = run_ss.spawn(5)
    rng_rig = np.random.default_rng(rig_ss)
    clocks = _draw_clocks(rig, np.random.default_rng(clock_ss))
    mo = _motion(sc, duration_s, n_tags, rig.mocap_rate_hz, np.random.default_rng(motion_ss),
                 np.random.default_rng(people_ss))
    ex = _schedule(duration_s, mo.windows, n_tags, len(sc.anchors_m), clocks, rig, rng_rig)
    return _Prepared(sc, seed, duration_s, tag_ids_for(n_tags), clocks, mo, ex, _link_geometry(sc, mo, ex), env_ss,
                     radio_ss, rng_rig)


@dataclass(frozen=True, eq=False)
class _Measured:
    links: _Links
    lines: SerialLines
    labels: UwbTable
    rows: NDArray[np.intp]  # the exchanges labelled
    tape: NDArray[np.float64] | None
    rng_rig: np.random.Generator  # where the serial lines left it


def _measure_run(pr: _Prepared, profile: RadioProfile, rig: RigProfile, *, source: str, entries: bool = True,
                 cache: dict | None = None) -> _Measured:
    """The radio, the serial output and the labels of a prepared run under ``profile``."""
    rng_rig = pr.rig_rng()
    ex = pr.exchanges
    links = _measure_links(pr.sc, pr.geometry, ex, pr.env_ss, profile, np.random.default_rng(pr.radio_ss), cache)
    p_true, p_labelled, tape = _labelled_positions(pr.motion, ex, pr.duration_s, rig, rng_rig)
    true_range = np.linalg.norm(links.p_anc - p_labelled, axis=1)
    t_dev_ms = np.floor(pr.clocks.boot_ms + ex.t_range_s * 1000.0 * (1.0 + pr.clocks.tag_ppm * 1e-6))
    fields = LineFields(pr.tag_ids, list(pr.sc.anchors_m), ex.tag_idx, ex.anchor_idx, ex.t_host_s, t_dev_ms)
    ln = serial_lines(pr.sc.serial, fields, links.radio, corrupt_prob=rig.corrupt_line_prob, prf_mhz=profile.prf_mhz,
                      rng=rng_rig, with_entries=entries)
    cols = _labels(pr.sc, ex, links, ln, true_range, t_dev_ms, pr.tag_ids, profile)
    w = np.flatnonzero(ln.written)
    labels = _label_table(pr.sc, cols, ex, pr.motion, w, np.linalg.norm(links.p_anc - p_true, axis=1),
                          duration_s=pr.duration_s, seed=pr.seed, source=source)
    return _Measured(links, ln, labels, w, tape, rng_rig)


def label_variants(scenario: str, profiles: Mapping[str, RadioProfile], *, seed: int, minutes: float | None = None,
                   tags: int = 1, rig: RigProfile = DEFAULT_RIG) -> dict[str, UwbTable]:
    """The rows of labels.uwb.csv that ``simulate(scenario, ..., seed=seed, minutes=minutes, tags=tags,
    profile=p)`` would write, for each profile p, without writing anything: the motion, the schedule and the
    geometry are computed once, and the blockage and the fields once for profiles that share what they depend on."""
    sc = get_scenario(scenario)
    duration_s = float((sc.minutes if minutes is None else minutes) * 60.0)
    pr = _prepare(sc, seed=seed, duration_s=duration_s, n_tags=tags, rig=rig)
    cache: dict = {}
    return {name: _measure_run(pr, p, rig, source=f"{scenario}/{name}", entries=False, cache=cache).labels
            for name, p in profiles.items()}


def _simulate_into(sc: Scenario, out: Path, final: Path, *, seed: int, duration_s: float, n_tags: int,
                   profile: RadioProfile, rig: RigProfile) -> SimSummary:
    """Simulate into the (new, empty) folder ``out``, which becomes ``final`` once the run is complete."""
    pr = _prepare(sc, seed=seed, duration_s=duration_s, n_tags=n_tags, rig=rig)
    m = _measure_run(pr, profile, rig, source=str(final / "labels.uwb.csv"))
    write_log(out / "uwb.log", m.lines.entries)
    write_uwb_csv(m.labels, out / "labels.uwb.csv")
    host = pr.clocks.host
    _write_truth_of(pr.motion, m.tape, host, duration_s, pr.tag_ids, out / "truth.csv")
    write_site(_site(sc, pr.motion, m.tape, host, duration_s, pr.tag_ids), out / "site.toml")
    write_clock(ClockModel(host.offset_s, host.drift_ppm, host.t0_s), out / "clock.toml")
    files = ["uwb.log", "site.toml", "labels.uwb.csv", "truth.csv", "clock.toml"]
    if sc.mocap:
        # The rig's generator goes on from where the serial lines left it.
        _write_mocap(sc, pr.motion.walks[0], out / "mocap.csv", seed=seed, rig=rig, rng=m.rng_rig)
        files.insert(1, "mocap.csv")
    nl = m.links.block.nlos[m.rows]
    return SimSummary(sc.name, final, duration_s, len(pr.exchanges), int(m.links.radio.received.sum()),
                      len(m.labels), float(nl.mean()) if len(nl) else 0.0, tuple(files), n_tags)
