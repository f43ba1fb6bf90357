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

import dataclasses
import datetime as dt
import logging
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calib import dw1000
from calib.atomic import atomic_dir, output_errors, write_text_atomic
from calib.clock import ClockModel
from calib.clockfile import write_clock
from calib.measurement import UwbTable
from calib.mocap import SITE_TO_MOTIVE, RigidBodyTrack, write_motive_csv
from calib.protocol import with_checksum
from calib.recording import RecordingWriter
from calib.sim.fields import make_field
from calib.sim.geometry import blockage
from calib.sim.motion import (
    Walk,
    WalkStyle,
    random_waypoints,
    rotation_zyx,
    stand_still,
    walk_path,
)
from calib.sim.radio import DEFAULT_PROFILE, FieldValues, LinkGeometry, RadioProfile, measure
from calib.sim.scenarios import STATIONARY_SETUP_S, STATIONARY_STEP_AWAY_S, Scenario, get_scenario
from calib.site import Site, TagSpec, write_site
from calib.trajectory import Trajectory
from calib.uwbcsv import write_uwb_csv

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
                     ) -> tuple[Walk, NDArray[np.float64], list[tuple[float, float]]]:
    """A tripod at K placements: the walk (tag only), the placements (K, 3), and the logged windows."""
    k = sc.stationary_points
    x0, x1, y0, y1 = sc.area_xy
    anchors = np.array(list(sc.anchors_m.values()))
    pts = []
    while len(pts) < k:
        p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(1.0, 1.5)])
        if np.min(np.linalg.norm(anchors[:, :2] - p[:2], axis=1)) >= 1.0:
            pts.append(p)
    placements = np.array(pts)
    yaw = np.radians(rng.choice([0.0, 90.0, 180.0, 270.0], k) + rng.normal(0.0, 3.0, k))
    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    idx = np.minimum((t / (duration_s / k)).astype(int), k - 1)
    walk = Walk(t, np.full((n, 3), np.nan), np.zeros(n), placements[idx],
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


def _write_truth(traj: Trajectory, path: Path) -> None:
    """A trajectory CSV (``t,x,y,z``, what :func:`calib.trajectory.read_trajectory` reads) with 10 decimals: a
    fixed format costs a third of the shortest round-trip reprs ``write_trajectory`` writes, and a 5-minute walk
    has 36,000 rows. 1e-10 s and 1e-10 m are far below anything the truth is used for."""
    rows = np.column_stack([traj.t_s, traj.p_site]).tolist()
    text = "t,x,y,z\n" + "".join("%.10f,%.10f,%.10f,%.10f\n" % tuple(r) for r in rows)
    write_text_atomic(path, text)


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
) -> SimSummary:
    """Simulate ``scenario`` and write its run directory to ``out_dir``. Deterministic for a seed.

    The directory appears whole or not at all (:func:`calib.atomic.atomic_dir`): an existing one is replaced at the
    end only when it is empty or an earlier simulated run (:func:`is_simulated_run`), files added to it since
    (labels, estimates of the old data) included; any other is refused before anything is simulated."""
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    duration_s = float((sc.minutes if minutes is None else minutes) * 60.0)
    if not duration_s >= sc.min_minutes * 60.0 - 1e-9:
        raise ValueError(f"{sc.name} needs at least {sc.min_minutes:g} minutes, got {duration_s / 60.0:g}")
    final = Path(out_dir)
    with atomic_dir(final, may_replace=is_simulated_run) as out:
        return _simulate_into(sc, out, final, seed=seed, duration_s=duration_s, profile=profile, rig=rig)


# What every simulated run directory holds (mocap.csv only where the scenario has mocap).
SIM_FILES = ("uwb.log", "site.toml", "labels.uwb.csv", "truth.csv", "clock.toml")


def is_simulated_run(path: Path) -> bool:
    """A directory ``simulate`` wrote: it may be replaced by a new simulation."""
    return all((path / name).is_file() for name in SIM_FILES)


def _simulate_into(sc: Scenario, out: Path, final: Path, *, seed: int, duration_s: float, profile: RadioProfile,
                   rig: RigProfile) -> SimSummary:
    """Simulate into the (new, empty) folder ``out``, which becomes ``final`` once the run is complete."""
    env_ss, run_ss = _seed(seed, sc.venue), _seed(seed, sc.name)
    rng_motion, rng_people, rng_radio, rng_rig, rng_clock = (np.random.default_rng(s) for s in run_ss.spawn(5))
    rate = rig.mocap_rate_hz

    # Clocks.
    offset = float(rng_clock.uniform(*rig.host_offset_s) * rng_clock.choice([-1.0, 1.0]))
    clock = Clock(offset, float(rng_clock.uniform(-rig.host_drift_ppm_max, rig.host_drift_ppm_max)), 0.0)
    tag_ppm = float(rng_clock.uniform(-rig.tag_clock_ppm_max, rig.tag_clock_ppm_max))
    boot_ms = float(rng_clock.uniform(5_000.0, 90_000.0))

    # Motion of the walker (the tag) and of everyone else.
    placements = None
    # The log starts a second into the take, so host stamps stay positive whatever the clock offset's sign.
    windows = [(1.0, duration_s - 0.5)]
    if sc.walk == "stationary":
        walk, placements, windows = _stationary_walk(sc, duration_s, rate, rng_motion)
    elif sc.walk == "random":
        path = random_waypoints(rng_motion, area_xy=sc.area_xy, length_m=duration_s * 1.6 + 20.0)
        walk = walk_path(path, duration_s=duration_s, rate_hz=rate, style=sc.style, rng=rng_motion, closed=False)
    elif sc.path_xy is not None:
        walk = walk_path(sc.path_xy, duration_s=duration_s, rate_hz=rate, style=sc.style, rng=rng_motion, closed=True)
    else:
        raise ValueError(f"scenario {sc.name!r} walks a path but defines none")
    others = _people(sc, duration_s, rng_people)
    if walk.p_tag_site is None or walk.r_tag_site is None:
        raise ValueError("the walker carries no tag")

    # TDMA: the tag's crystal paces the slots; anchors in turn.
    anchor_ids = list(sc.anchors_m)
    n_anc = len(anchor_ids)
    slot_s = 1.0 / (rig.ranging_rate_hz * n_anc) / (1.0 + tag_ppm * 1e-6)
    t_first = 1.0 + float(rng_rig.uniform(0.0, slot_s))
    k = np.arange(int((duration_s - 1.0) / slot_s))
    t_nominal = t_first + k * slot_s + rig.tdma_jitter_s * rng_rig.standard_normal(len(k))
    in_window = np.zeros(len(k), dtype=bool)
    for a, b in windows:
        in_window |= (t_nominal >= a) & (t_nominal <= b)
    k, t_nominal = k[in_window], t_nominal[in_window]
    anchor_idx = k % n_anc
    n = len(k)
    # Arrival at the host, its stamp in microseconds, and the instant that stamp means on the mocap clock.
    latency = rig.serial_latency_s + rng_rig.exponential(1.0, n) * rig.serial_latency_jitter_s
    t_host = np.round(clock.to_host(t_nominal + latency), 6)
    t_host = np.maximum.accumulate(t_host)
    tau = clock.to_mocap(t_host)
    t_range = tau - latency  # when the exchange happened

    # Geometry at the exchange.
    p_anchor_all = np.array([sc.anchors_m[a] for a in anchor_ids], dtype=np.float64)
    yaw_anchor = sc.anchor_yaw_rad()
    r_anchor_all = rotation_zyx(np.array([yaw_anchor[a] for a in anchor_ids]), np.zeros(n_anc), np.zeros(n_anc))
    p_tag = _interp_rows(t_range, walk.t_s, walk.p_tag_site)
    r_tag = walk.r_tag_site[_nearest(t_range, walk.t_s)]
    p_anc = p_anchor_all[anchor_idx]
    people_xy = [_interp_rows(t_range, w.t_s, w.p_body_site[:, :2]) for w in others]
    if sc.walk != "stationary":
        people_xy.insert(0, _interp_rows(t_range, walk.t_s, walk.p_body_site[:, :2]))
    block = blockage(profile, p_tag, p_anc, sc.boxes, people_xy)
    diff = p_anc - p_tag
    d = np.linalg.norm(diff, axis=1)
    u = diff / d[:, None]
    geom = LinkGeometry(
        range_m=d,
        u_tag_body=np.einsum("nji,nj->ni", r_tag, u),
        u_anchor_body=np.einsum("nji,nj->ni", r_anchor_all[anchor_idx], -u),
        h_tag_m=p_tag[:, 2],
        h_anchor_m=p_anc[:, 2],
        d_horizontal_m=np.linalg.norm(diff[:, :2], axis=1),
    )
    # The venue's smooth fields, one set per anchor, seen at the tag's position.
    z = np.zeros((4, n))
    env_rngs = [np.random.default_rng(s) for s in env_ss.spawn(n_anc)]
    corr = (profile.shadowing_corr_m, profile.multipath_corr_m, profile.multipath_bias_corr_m, profile.late_corr_m)
    for j in range(n_anc):
        sel = anchor_idx == j
        for f, c in enumerate(corr):
            z[f, sel] = make_field(env_rngs[j], corr_length_m=c)(p_tag[sel])
    radio = measure(profile, geom, block, FieldValues(*z), rng_radio)

    # True range at the exchange, not at the stamp: the stamp lags by the serial latency (~3 ms), which at walking
    # speed is millimetres of label error the learner would otherwise be taught.
    p_tag_true = _interp_rows(t_range, walk.t_s, walk.p_tag_site)
    if placements is not None:
        # Tape: what the operator measured, not where the tripod stood.
        tape = placements + np.column_stack([
            rng_rig.normal(0.0, rig.tape_error_m, (len(placements), 2)),
            rng_rig.normal(0.0, rig.tape_height_error_m, len(placements)),
        ])
        which = np.minimum((tau / (duration_s / len(placements))).astype(int), len(placements) - 1)
        p_tag_labelled = tape[which]
    else:
        tape = None
        p_tag_labelled = p_tag_true
    true_range = np.linalg.norm(p_anc - p_tag_labelled, axis=1)

    # The tag's serial lines.
    rec = radio.received
    t_dev_ms = np.floor(boot_ms + t_range * 1000.0 * (1.0 + tag_ppm * 1e-6))
    corrupt = rng_rig.random(n) < rig.corrupt_line_prob
    flip_at = rng_rig.random(n)
    written = rec & ~corrupt
    lines: list[tuple[float, bytes]] = []
    rng_txt, rss_txt, fp_txt = [], [], []
    for i in np.flatnonzero(rec).tolist():
        r_s = f"{radio.range_m[i]:.3f}"
        if sc.serial == "D":
            regs = (radio.fp_ampl1[i], radio.fp_ampl2[i], radio.fp_ampl3[i], radio.cir_pwr[i], radio.rxpacc[i])
            payload = f"D,{int(t_dev_ms[i])},{anchor_ids[anchor_idx[i]]},{r_s}," + ",".join(str(int(v)) for v in regs)
            payload += f",{profile.prf_mhz}"
        else:
            rs, fs = f"{radio.rss_dbm[i]:.2f}", f"{radio.fppl_dbm[i]:.2f}"
            payload = f"R,{int(t_dev_ms[i])},{anchor_ids[anchor_idx[i]]},{r_s},{rs},{fs}"
            if not corrupt[i]:
                rss_txt.append(rs)
                fp_txt.append(fs)
        line = with_checksum(payload)
        if corrupt[i]:
            # One byte of the payload garbled on the wire; the checksum no longer matches.
            j = int(flip_at[i] * len(payload))
            line = line[:j] + chr(ord(line[j]) ^ 0x04) + line[j + 1 :]
        else:
            rng_txt.append(r_s)
        # Serial.println ends the line in CR LF; the recorder keeps everything before the LF.
        lines.append((float(t_host[i]), line.encode("ascii") + b"\r"))
    log_path = out / "uwb.log"
    with output_errors(log_path), RecordingWriter(log_path) as writer:
        # The firmware's greeting, as the port opens: not a reading; every reader counts it as a banner, not a bad line.
        t_boot = round(float(t_host[0]) - 0.3, 6) if n else 0.0
        writer.write(t_boot, b"OLUC DWM1000 tag fw 1.2 ready\r")
        for t_line, raw in lines:
            writer.write(t_line, raw)

    # Labels: exactly what a reader parses from the log, plus the truth.
    w = np.flatnonzero(written)
    cols: dict[str, object] = dict(
        t=np.array([float(f"{v:.6f}") for v in t_host[w].tolist()]),
        anchor=np.array([anchor_ids[j] for j in anchor_idx[w]], dtype=object),
        range_m=np.array([float(s) for s in rng_txt]),
        t_dev_ms=t_dev_ms[w],
        true_range_m=true_range[w],
        nlos=block.nlos[w].astype(np.int8),
    )
    if sc.serial == "D":
        regs = {"fp_ampl1": radio.fp_ampl1[w], "fp_ampl2": radio.fp_ampl2[w], "fp_ampl3": radio.fp_ampl3[w],
                "cir_pwr": radio.cir_pwr[w], "rxpacc": radio.rxpacc[w],
                "prf_mhz": np.full(len(w), float(profile.prf_mhz))}
        cols.update(regs)
        cols["rss_dbm"] = dw1000.rss_dbm(regs["cir_pwr"], regs["rxpacc"], regs["prf_mhz"])
        cols["fppl_dbm"] = dw1000.fppl_dbm(regs["fp_ampl1"], regs["fp_ampl2"], regs["fp_ampl3"], regs["rxpacc"],
                                           regs["prf_mhz"])
    else:
        cols["rss_dbm"] = np.array([float(s) for s in rss_txt])
        cols["fppl_dbm"] = np.array([float(s) for s in fp_txt])
    if placements is not None:
        which_w = np.minimum((tau[w] / (duration_s / len(placements))).astype(int), len(placements) - 1)
        cols["group"] = np.array([f"P{p + 1}|{anchor_ids[j]}" for p, j in zip(which_w, anchor_idx[w])], dtype=object)
        extra = {"exact_range_m": [repr(float(v)) for v in np.linalg.norm(p_anc[w] - p_tag_true[w], axis=1)]}
    else:
        cols["group"] = np.full(len(w), f"{sc.name}/seed{seed}", dtype=object)
        extra = {}
    labels = UwbTable.from_arrays(extra=extra, source=str(final / "labels.uwb.csv"), **cols)
    write_uwb_csv(labels, out / "labels.uwb.csv")

    # Truth: the tag antenna at the frame times, on the host clock (the tape positions for the tripod set).
    if tape is not None:
        which_f = np.minimum((walk.t_s / (duration_s / len(tape))).astype(int), len(tape) - 1)
        truth_p = tape[which_f]
    else:
        truth_p = walk.p_tag_site
    _write_truth(Trajectory(clock.to_host(walk.t_s), truth_p), out / "truth.csv")

    # Site.
    lever = {TAG_BODY: np.zeros(3)} | {f"Anchor{i + 1}": np.zeros(3) for i in range(n_anc)} if sc.mocap else {}
    obstacles: dict[str, object] = {}
    if sc.boxes:
        obstacles["boxes"] = [b.to_toml() for b in sc.boxes]
    if sc.bystanders or sc.standing_people_xy:
        # People move: a geometry labeller reading the site cannot use them (calib.labels skips "people").
        obstacles["people"] = {
            "walking": sc.bystanders,
            "standing_xy": [[float(x), float(y)] for x, y in sc.standing_people_xy],
        }
    extra_tables: dict[str, object] = {}
    if sc.mocap:
        extra_tables["mocap"] = {
            "tag_body": TAG_BODY,
            "anchor_bodies": {a: f"Anchor{i + 1}" for i, a in enumerate(anchor_ids)},
            "up_axis": "Y",
            "site_from_motive": [[float(v) for v in row] for row in SITE_TO_MOTIVE.T],
        }
    points = {f"P{i + 1}": tape[i] for i in range(len(tape))} if tape is not None else {}
    height = float(np.median(walk.p_tag_site[:, 2]))
    window = (float(clock.to_host(np.array([1.0]))[0]), float(clock.to_host(np.array([duration_s - 1.0]))[0]))
    site = Site(
        anchors={a: p_anchor_all[i] for i, a in enumerate(anchor_ids)},
        lever_arms_m=lever,
        tags={TAG_ID: TagSpec(round(height, 3))},
        points=points,
        eval_window_s=None if tape is not None else window,
        obstacles=obstacles,
        extra=extra_tables,
    )
    write_site(site, out / "site.toml")
    write_clock(ClockModel(clock.offset_s, clock.drift_ppm, clock.t0_s), out / "clock.toml")

    files = ["uwb.log", "site.toml", "labels.uwb.csv", "truth.csv", "clock.toml"]
    mocap_path = out / "mocap.csv"
    if sc.mocap:
        nf = len(walk.t_s)
        lost = _lost_mask(nf, rate, rig, rng_rig)
        bodies = [RigidBodyTrack(
            TAG_BODY, 1, walk.p_tag_site + rig.mocap_jitter_m * rng_rig.standard_normal((nf, 3)), walk.r_tag_site,
            ~lost, np.clip(rng_rig.normal(0.00035, 0.00006, nf), 0.00005, None),
        )]
        for i, a in enumerate(anchor_ids):
            # A tripod does not move: its solved pivot is the surveyed one in every frame (its ~10 um solver
            # noise is far below anything downstream), which also lets the export format it once.
            bodies.append(RigidBodyTrack(
                f"Anchor{i + 1}", i + 2, np.broadcast_to(p_anchor_all[i], (nf, 3)),
                np.broadcast_to(r_anchor_all[i], (nf, 3, 3)), np.ones(nf, dtype=bool),
                np.full(nf, round(float(rng_rig.uniform(0.00012, 0.00030)), 6)),
            ))
        write_motive_csv(mocap_path, bodies, rate_hz=rate, take_name=f"Take {_capture_start(seed, sc.name)[:-7]}",
                         capture_start=_capture_start(seed, sc.name))
        files.insert(1, "mocap.csv")

    nl = block.nlos[w]
    return SimSummary(sc.name, final, duration_s, n, int(rec.sum()), len(w), float(nl.mean()) if len(w) else 0.0,
                      tuple(files))
