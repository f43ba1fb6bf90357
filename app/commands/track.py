"""``oluc track --port DEV [--port DEV2 ...] [--baud B] --site S --model MODEL [--record F] [--out TRAJ]
[--viewer-port 8080 | --no-viewer]``

A ``--port`` is a tag's port (its ``R``/``D``/arduino lines are that tag's) or a gateway's (its ``T`` lines name
their tags); an ``--anchor-port A1=DEV`` is anchor A1's device, each line's peer being the tag. Tags appear as their
first line arrives, each with its own estimators; one silent for 10 s is marked stale, never dropped. Every received
line is recorded as it arrives, one recording per port (for several ports the port named in the file name:
``<stem>.<tag>.uwb.log`` for a tag's port, ``<stem>.anchor-<A>.uwb.log`` for anchor A's port, which ``oluc replay``
reads back as anchor A's); Ctrl-C stops cleanly (what has been received is processed, files are closed) and prints
the final stats. The site's ``[range_offsets_m]`` are subtracted from the corrected ranges, then its
``[range_scale]`` divided out.

What it promises (issue 12):
- One tracker per port: a port (under any of its names: a symlink and its device) another tracker holds is an
  error naming the port and the holder's PID, exit 2, before anything is written (app.live.port_lock; the port is
  also opened with pyserial's ``exclusive``).
- A full disk loses nothing it need not: the recording and the trajectory keep what they cannot write in memory,
  exactly, and retry it with every later line, so they catch up byte for byte once there is space; the full disk is
  logged once per file, tracking goes on, the final stats are printed, and the exit is 2 with one line saying what
  each file lost (calib.io.appender).
- Under overload the secondary estimators (raw-range RLS, smoother) shed their work, never the lines: every line
  gets its RLS estimate and is counted as processed, bad, dropped or unprocessed (app.live.secondary).
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time
from pathlib import Path

from app.argtools import examples
from app.commands._common import add_live_inputs, add_live_output_options, print_json
from app.live.port_lock import PortLock, lock_port
from app.live.secondary import SecondaryBudget
from app.live.serial_reader import ReceivedLine, SerialReader
from app.live.session import PortSpec, TrajectorySink, build_routed_session, format_summary, run_until, tag_names
from app.live.wiring import banked_estimator_factory, live_sigma_scale, load_corrector, smoother_factory
from calib.errors import InputError
from calib.io.mcapfile import McapTrajectoryWriter
from calib.io.recording import RecordingWriter
from calib.io.site import read_site


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("track", help="track tags live from serial ports, recording every line",
                       epilog=examples("oluc track --port /dev/ttyUSB0 --site site.toml --model oluc.json --out traj.csv"))
    p.add_argument("--port", action="append", default=[], metavar="DEV",
                   help="serial port of one tag or of a gateway forwarding many tags' T lines (repeat for several)")
    p.add_argument("--anchor-port", action="append", default=[], metavar="A=DEV", type=_anchor_port,
                   help="serial port of anchor A's device (arduino-dw1000 DW1000Ranging anchor, or R lines): each "
                        "line's peer is the tag (repeatable, mixable with --port)")
    p.add_argument("--baud", type=int, default=115200, metavar="B", help="baud rate (default 115200)")
    add_live_inputs(p)
    p.add_argument("--record", metavar="F",
                   help="recording to append to (default: oluc-track-<date>-<time>.uwb.log here); with several "
                        "ports one file per tag, the tag id put before .uwb.log")
    p.add_argument("--mcap", metavar="F",
                   help="also record the estimates --out gets as MCAP for Foxglove (poses with covariance, the "
                        "anchors as a scene; see `oluc export mcap`), each appended and flushed as it is made "
                        "(default: none)")
    add_live_output_options(p)
    p.set_defaults(func=run)


ANCHOR_LABEL = "anchor-"  # an anchor port's label, in logs and its recording's name: anchor-A1


def _anchor_port(text: str) -> tuple[str, str]:
    anchor, sep, dev = text.partition("=")
    if not sep or not anchor.strip() or not dev.strip():
        raise argparse.ArgumentTypeError(f"expected ANCHOR=DEV, got {text!r}")
    return anchor.strip(), dev.strip()


def recording_paths(record: str | None, tags: list[str], *, now_s: float | None = None) -> dict[str, Path]:
    """Where each port's lines are recorded, by the port's label: ``record`` itself for one tag's or gateway's port,
    ``<stem>.<label>.uwb.log`` for several, and always for an anchor's port (label ``anchor-<A>``)."""
    if record is None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now_s))
        record = f"oluc-track-{stamp}.uwb.log"
    base = Path(record)
    if len(tags) == 1 and not tags[0].startswith(ANCHOR_LABEL):  # an anchor port's file always says its anchor
        return {tags[0]: base}
    name = base.name
    stem, suffix = (name[: -len(".uwb.log")], ".uwb.log") if name.endswith(".uwb.log") else (base.stem, base.suffix)
    return {t: base.with_name(f"{stem}.{t}{suffix}") for t in tags}


def run(args: argparse.Namespace) -> int:
    ports: list[str] = args.port + [dev for _, dev in args.anchor_port]
    if not ports:
        raise InputError("give at least one --port or --anchor-port")
    if len(set(map(os.path.abspath, ports))) != len(ports):
        raise InputError("each serial port may be given once (--port, --anchor-port)")
    anchors = [a for a, _ in args.anchor_port]
    if len(set(anchors)) != len(anchors):
        raise InputError("each anchor may have one --anchor-port")
    if args.baud <= 0:
        raise InputError(f"--baud must be > 0, got {args.baud}")
    locks: list[PortLock] = []
    try:
        # Before anything is opened or written: a port another tracker reads is an error now, not half a recording.
        for port in ports:
            locks.append(lock_port(port))
        return _track(args, ports)
    finally:
        for lock in locks:
            lock.release()


def _track(args: argparse.Namespace, ports: list[str]) -> int:
    site = read_site(args.site)
    for anchor, _ in args.anchor_port:
        if anchor not in site.anchors:
            raise InputError(f"--anchor-port {anchor}: the site has no anchor {anchor!r}", path=args.site)
    corrector = load_corrector(args.model)
    factory = banked_estimator_factory(site)  # the tags' RLS a round at a time (fusion.rls_bank)
    specs = [PortSpec(t) for t in tag_names(site, len(args.port))]
    specs += [PortSpec(f"{ANCHOR_LABEL}{a}", anchor=a) for a, _ in args.anchor_port]
    port_of = dict(zip((s.label for s in specs), ports))
    # retry: on a full disk the lines wait in memory and go out once there is space; the stats still come
    recorders = {t: RecordingWriter(p, retry=True)
                 for t, p in recording_paths(args.record, [s.label for s in specs]).items()}
    viewer = None
    if not args.no_viewer:
        from app.live.viewer import LiveViewer  # viser starts threads; only load it when a viewer is wanted

        viewer = LiveViewer(site, [s.label for s in specs if not s.anchor], port=args.viewer_port)

    def make_source(spec: PortSpec, q: queue.Queue[ReceivedLine]) -> SerialReader:
        return SerialReader(port_of[spec.label], q, tag=spec.label, anchor=spec.anchor, baud=args.baud,
                            recorder=recorders[spec.label])

    closers, statuses = [r.close for r in recorders.values()], [r.status for r in recorders.values()]
    sinks = []
    if args.mcap:
        mcap = McapTrajectoryWriter(args.mcap, anchors=site.anchors)  # live: appended and flushed per estimate
        sinks.append(TrajectorySink(mcap, smoothed=not args.no_smoother))
        closers.append(mcap.close)
        statuses.append(mcap.status)
    session = build_routed_session(
        specs, site=site, corrector=corrector, estimator_factory=factory,
        smoother_factory=None if args.no_smoother else smoother_factory(site, sigma_scale=live_sigma_scale(corrector)), secondary_budget=SecondaryBudget(),
        make_source=make_source, out=args.out,
        viewer=viewer, sinks=sinks, closers=closers, statuses=statuses,
    )
    for spec in specs:
        print(f"oluc track: {spec.label} on {port_of[spec.label]}, recording to {recorders[spec.label].path}",
              file=sys.stderr)
    if viewer is not None:
        print(f"oluc track: viewer at {viewer.url}", file=sys.stderr)
    print("oluc track: Ctrl-C to stop", file=sys.stderr)
    try:
        session.start()
        run_until(session)
    finally:
        final = session.close()
    outputs = [{"path": str(st.path), "entries": st.entries, "failures": st.failures, "error": st.error,
                "lost": st.lost_entries} for st in session.output_statuses()]
    if args.json:
        print_json({**session.summary_json(final), "outputs": outputs})
    else:
        print(format_summary(final))
    session.check_outputs()  # a file that lost entries (full disk): one line, exit 2, after the stats
    return 0
