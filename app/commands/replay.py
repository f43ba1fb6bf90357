"""``oluc replay RECORDING --site S --model MODEL [--speed X] [--via-pty] [--truth TRUTH] [--out TRAJ]
[--viewer-port 8080 | --no-viewer]``

The live path fed from a recording (a ``*.uwb.log`` file or a run directory with ``uwb.log``) at ``--speed`` times
real time; ``--via-pty`` sends it through a pseudo-terminal read by the real serial reader. With the viewer on, the
view stays up after the end until Ctrl-C, except with ``--json``: a script waits for its object. The viewer shows
the replay's progress and ``--truth`` (or the run directory's truth.csv) beside the estimates.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.argtools import examples
from app.commands._common import add_live_output_options, print_json
from app.live.replay import DirectSource, PtyReplaySource, check_speed, load_recording
from app.live.session import build_session, format_summary, run_until, tag_names
from app.live.snapshot import ReplayProgress
from app.live.wiring import estimator_factory, load_corrector, smoother_factory
from calib.errors import OlucError
from calib.site import read_site
from calib.trajectory import Trajectory, read_trajectory


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the live path on a recording",
                       epilog=examples("oluc replay run/ --site run/site.toml --model oluc.json --speed 4", "oluc replay run/uwb.log --site run/site.toml --model raw --no-viewer --speed inf --json"))
    p.add_argument("recording", metavar="RECORDING", help="*.uwb.log recording, or a run directory with uwb.log")
    p.add_argument("--site", required=True, metavar="S", help="site.toml with the anchors")
    p.add_argument("--model", required=True, metavar="MODEL",
                   help="trained model file, or 'raw' to track on uncorrected ranges")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="times real time (default 1; 'inf' as fast as possible, not with --via-pty)")
    p.add_argument("--via-pty", action="store_true", help="through a pseudo-terminal and the real serial reader")
    p.add_argument("--truth", metavar="TRUTH",
                   help="true trajectory (t,x,y,z[,tag]) shown in the viewer beside the estimates (default: the "
                        "run directory's truth.csv where it has one)")
    add_live_output_options(p)
    p.add_argument("--json", action="store_true",
                   help="at the end, the final stats as one JSON object on stdout; the command then exits when the "
                        "replay ends, the viewer too")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    speed = check_speed(args.speed, via_pty=args.via_pty)
    path, lines = load_recording(args.recording)
    site = read_site(args.site)
    corrector = load_corrector(args.model)
    factory = estimator_factory(site)
    (tag,) = tag_names(site, 1)
    truth = _truth(args)
    viewer = None
    if not args.no_viewer:
        from app.live.viewer import LiveViewer, truth_tracks  # viser starts threads: only for a viewer

        tracks = truth_tracks(truth, default_tag=tag) if truth is not None else None
        viewer = LiveViewer(site, [tag], port=args.viewer_port, truth=tracks)
    sources: list[DirectSource | PtyReplaySource] = []

    def make_source(t: str, q):  # type: ignore[no-untyped-def]
        src = PtyReplaySource(lines, q, tag=t, speed=speed) if args.via_pty else DirectSource(lines, q, tag=t,
                                                                                               speed=speed)
        sources.append(src)
        return src

    def progress() -> ReplayProgress:
        src = sources[0]
        return ReplayProgress(src.counters().lines, src.n_lines, src.finished() and session.idle())

    session = build_session([tag], site=site, corrector=corrector, estimator_factory=factory,
                            smoother_factory=None if args.no_smoother else smoother_factory(site),
                            make_source=make_source, out=args.out, viewer=viewer, progress=progress)
    (source,) = sources
    how = f"through {source.reader.port}" if isinstance(source, PtyReplaySource) else "directly"
    print(f"oluc replay: {len(lines)} lines of {path} at {speed:g}x, {how}", file=sys.stderr)
    if viewer is not None:
        print(f"oluc replay: viewer at {viewer.url}", file=sys.stderr)
    said_done = False

    def finished() -> bool:
        nonlocal said_done
        if not (source.finished() and session.idle()):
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
        interrupted = not said_done and not (source.finished() and session.idle())
    finally:
        final = session.close()
    error = getattr(source, "error", None)
    if error is not None:
        raise OlucError(error)
    if args.json:
        print_json({"tags": [s.as_dict() for s in final], "interrupted": interrupted})
    else:
        print(format_summary(final))
    session.check_outputs()  # --out on a full disk: one line, exit 2, after the stats
    return 130 if interrupted else 0


def _truth(args: argparse.Namespace) -> Trajectory | None:
    """``--truth``, else the run directory's truth.csv; read (and so checked) even without a viewer."""
    path = args.truth
    if path is None:
        run_truth = Path(args.recording) / "truth.csv"
        if args.no_viewer or not run_truth.is_file():
            return None
        path = run_truth
        print(f"oluc replay: truth from {path}", file=sys.stderr)
    elif args.no_viewer:
        print("oluc replay: --truth is shown in the viewer; with --no-viewer it is only checked", file=sys.stderr)
    return read_trajectory(path)
