"""``oluc replay RECORDING --site S --model MODEL [--speed X] [--via-pty] [--truth TRUTH] [--out TRAJ]
[--viewer-port 8080 | --no-viewer]``

The live path fed from a recording (a ``*.uwb.log`` file or a run directory with ``uwb.log``) at ``--speed`` times
real time; ``--via-pty`` sends it through a pseudo-terminal read by the real serial reader. With the viewer on, the
view stays up after the end until Ctrl-C, except with ``--json``: a script waits for its object. The viewer shows
the replay's progress and ``--truth`` (or the run directory's truth.csv) beside the estimates.
"""

from __future__ import annotations

import argparse
import queue
import sys
from pathlib import Path

from app.argtools import examples
from app.commands._common import add_live_inputs, add_live_output_options, print_json
from app.live.replay import (
    DirectFeeder,
    DirectSource,
    PtyReplaySource,
    check_speed,
    load_recording,
    merge_recordings,
    recording_anchor,
)
from app.live.serial_reader import ReceivedLine
from app.live.session import PortSpec, build_routed_session, format_summary, run_until, tag_names
from app.live.snapshot import ReplayProgress
from app.live.wiring import banked_estimator_factory, live_sigma_scale, load_corrector, smoother_factory
from calib.errors import InputError, OlucError
from calib.io.site import read_site
from calib.io.trajectory import Trajectory, read_trajectory


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the live path on a recording",
                       epilog=examples("oluc replay run/ --site run/site.toml --model oluc.json --speed 4", "oluc replay run/uwb.log --site run/site.toml --model raw --no-viewer --speed inf --json"))
    p.add_argument("recording", metavar="RECORDING", nargs="+",
                   help="*.uwb.log recording, or a run directory with uwb.log; several (the ports of one `oluc "
                        "track` run) are replayed together on one clock, a file named *.anchor-<A>.uwb.log as "
                        "anchor A's port")
    add_live_inputs(p)
    p.add_argument("--truth", metavar="TRUTH",
                   help="true trajectory (t,x,y,z[,tag]) shown in the viewer beside the estimates (default: the "
                        "run directory's truth.csv where it has one)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="times real time (default 1; 'inf' as fast as possible, not with --via-pty)")
    p.add_argument("--via-pty", action="store_true", help="through a pseudo-terminal and the real serial reader")
    add_live_output_options(p, json_note="; the command then exits when the replay ends, the viewer too")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    speed = check_speed(args.speed, via_pty=args.via_pty)
    recordings = [load_recording(r) for r in args.recording]
    t0_s = min(lines[0].t_host_s for _, lines in recordings)
    site = read_site(args.site)
    corrector = load_corrector(args.model)
    factory = banked_estimator_factory(site)  # the tags' RLS a round at a time (fusion.rls_bank)
    n_tag_ports = sum(1 for p, _ in recordings if not recording_anchor(p))
    labels = iter(tag_names(site, max(n_tag_ports, 1)))
    specs = []
    for path, _ in recordings:
        anchor = recording_anchor(path)
        if anchor and anchor not in site.anchors:
            raise InputError(f"recording of anchor {anchor}'s port, but the site has no anchor {anchor!r}",
                             path=path)
        specs.append(PortSpec(f"anchor-{anchor}", anchor=anchor) if anchor else PortSpec(next(labels)))
    lines_of = {spec.label: lines for spec, (_, lines) in zip(specs, recordings)}
    truth = _truth(args)
    default_tag = next((s.label for s in specs if not s.anchor), "")
    viewer = None
    if not args.no_viewer:
        from app.live.viewer import LiveViewer, truth_tracks  # viser starts threads: only for a viewer

        tracks = truth_tracks(truth, default_tag=default_tag) if truth is not None else None
        viewer = LiveViewer(site, [s.label for s in specs if not s.anchor], port=args.viewer_port, truth=tracks)
    sources: list[DirectSource | PtyReplaySource] = []
    feeder: list[DirectFeeder] = []  # direct: one feeder for every port, their lines merged on the host clock

    def make_source(spec: PortSpec, q: queue.Queue[ReceivedLine]) -> DirectSource | PtyReplaySource:
        if args.via_pty:  # a pty per port, as the ports were
            src: DirectSource | PtyReplaySource = PtyReplaySource(lines_of[spec.label], q, tag=spec.label,
                                                                  speed=speed, anchor=spec.anchor, t0_s=t0_s)
        else:
            if not feeder:
                merged, ports = merge_recordings([((s.label, s.anchor), lines_of[s.label]) for s in specs])
                feeder.append(DirectFeeder(merged, q, tag="replay", speed=speed, t0_s=t0_s, ports=ports))
            src = DirectSource(lines_of[spec.label], q, tag=spec.label, speed=speed, feeder=feeder[0])
        sources.append(src)
        return src

    def progress() -> ReplayProgress:
        done = sum(s.counters().lines for s in sources)
        total = sum(len(lines) for _, lines in recordings)
        return ReplayProgress(done, total, all(s.finished() for s in sources) and session.idle())

    session = build_routed_session(specs, site=site, corrector=corrector, estimator_factory=factory,
                                   smoother_factory=None if args.no_smoother else smoother_factory(site, sigma_scale=live_sigma_scale(corrector)),
                                   make_source=make_source,
                                   out=args.out, viewer=viewer, progress=progress)
    for (path, lines), source in zip(recordings, sources):
        how = f"through {source.reader.port}" if isinstance(source, PtyReplaySource) else "directly"
        print(f"oluc replay: {len(lines)} lines of {path} at {speed:g}x, {how}", file=sys.stderr)
    if viewer is not None:
        print(f"oluc replay: viewer at {viewer.url}", file=sys.stderr)
    said_done = False

    def all_finished() -> bool:
        return all(s.finished() for s in sources) and session.idle()

    def finished() -> bool:
        nonlocal said_done
        if not all_finished():
            return False
        if viewer is None or args.json:
            return True
        if not said_done:  # inside the one run_until, so a Ctrl-C right after this line is still handled
            print("oluc replay: finished; the viewer stays up, Ctrl-C to quit", file=sys.stderr)
            said_done = True
        return False

    try:
        session.start()
        run_until(session, finished=finished)
        interrupted = not said_done and not all_finished()
    finally:
        final = session.close()
    for source in sources:
        error = getattr(source, "error", None)
        if error is not None:
            raise OlucError(error)
    if args.json:
        print_json({**session.summary_json(final), "interrupted": interrupted})
    else:
        print(format_summary(final))
    session.check_outputs()  # --out on a full disk: one line, exit 2, after the stats
    return 130 if interrupted else 0


def _truth(args: argparse.Namespace) -> Trajectory | None:
    """``--truth``, else the run directory's truth.csv; read (and so checked) even without a viewer."""
    path = args.truth
    if path is None:
        run_truth = Path(args.recording[0]) / "truth.csv"
        if args.no_viewer or not run_truth.is_file():
            return None
        path = run_truth
        print(f"oluc replay: truth from {path}", file=sys.stderr)
    elif args.no_viewer:
        print("oluc replay: --truth is shown in the viewer; with --no-viewer it is only checked", file=sys.stderr)
    return read_trajectory(path)
