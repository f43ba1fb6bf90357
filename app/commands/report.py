"""``oluc report INPUT... --out report.html``"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from app.argtools import examples
from calib.errors import InputError
from calib.io.atomic import check_output_file
from calib.io.inputfile import open_regular, read_regular


def _layout() -> str:
    from app.report.inputs import RUN_LAYOUT  # calib, fusion and numpy: no matplotlib or plotly at start-up

    return RUN_LAYOUT


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="self-contained HTML report comparing methods (runs, trajectories) or drawing data sets",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="One HTML file (figures, interactive plots and plotly.js inside it; opens offline) and TUM "
                    "copies of every reported trajectory in <OUT stem>_tum/ beside it, for evo.\n\n" + _layout(),
        epilog=examples("oluc report runs/walk1 runs/walk2 --out report.html --model models/oluc.json",
                        "oluc report runs/walk1/estimates/oluc+gtsam.csv mine.csv --truth runs/walk1/truth.csv "
                        "--out cmp.html",
                        "oluc report data/lab.uwb.csv --out data.html"))
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="run directories, trajectory CSVs and/or labelled UWB CSVs (layouts above)")
    p.add_argument("--out", required=True, metavar="HTML", help="the report file (required)")
    p.add_argument("--title", default="OLUC report", help="page title (default: %(default)s)")
    p.add_argument("--truth", metavar="TRUTH", help="truth CSV the trajectory-file inputs are scored against "
                                                    "(default: the truth.csv of the run each lies in, or beside it)")
    p.add_argument("--site", metavar="S", help="site.toml for trajectory-file inputs: anchors and [eval] window_s "
                                               "(default: the site.toml beside their truth)")
    p.add_argument("--loop", action="store_true",
                   help="report loop closure for every walk, not only for those whose truth closes "
                        "(default: off)")
    p.add_argument("--model", action="append", default=[], metavar="MODEL",
                   help="model file the estimates were made with; its SHA-256 goes into the report's provenance "
                        "(repeatable; default: none)")
    p.add_argument("--commands", metavar="FILE",
                   help="text file of the commands that made the inputs, one a line, copied into the provenance "
                        "(default: none)")
    p.set_defaults(func=run)


def _command_line(args: argparse.Namespace) -> str:
    argv = ["oluc", "report", *args.inputs, "--out", args.out]
    if args.title != "OLUC report":
        argv += ["--title", args.title]
    for opt in ("truth", "site", "commands"):
        if getattr(args, opt):
            argv += [f"--{opt}", getattr(args, opt)]
    if args.loop:
        argv.append("--loop")
    for m in args.model:
        argv += ["--model", m]
    return shlex.join(argv)


# A list of command lines; a larger file is something else.
_MAX_COMMANDS_BYTES = 1 << 20


def _check_readable(path: Path) -> None:
    """A file the report reads or hashes: a regular file (not a directory, not a named pipe no one writes)."""
    try:
        open_regular(path).close()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None


def _read_commands(path: Path) -> list[str]:
    raw = read_regular(path, _MAX_COMMANDS_BYTES)
    if len(raw) > _MAX_COMMANDS_BYTES:
        raise InputError(f"larger than {_MAX_COMMANDS_BYTES >> 20} MiB: not a list of commands", path=path)
    try:
        return raw.decode("utf-8-sig").splitlines()
    except UnicodeDecodeError as exc:
        raise InputError("not UTF-8 text", path=path, line=raw[: exc.start].count(b"\n") + 1) from None


def run(args: argparse.Namespace) -> int:
    from app.report import build_report, tum_dir_of  # matplotlib and plotly only when a report is made

    paths = [Path(p) for p in args.inputs]
    extra = [Path(p) for p in (args.truth, args.site, args.commands, *args.model) if p]
    for p in paths + extra:
        if not p.exists():
            raise InputError("no such file or directory", path=p)
    for p in extra:
        _check_readable(p)
    commands = _read_commands(Path(args.commands)) if args.commands else []
    out = Path(args.out)
    check_output_file(out)
    runs = build_report(paths, out, title=args.title, loop=args.loop,
                        truth=Path(args.truth) if args.truth else None, site=Path(args.site) if args.site else None,
                        models=[Path(m) for m in args.model], command=_command_line(args),
                        commands=[c for c in commands if c.strip()])
    n = sum(len(r.methods) for r in runs)
    print(f"report written to {out}")
    if n:
        print(f"TUM copies of its {n} trajectories written to {tum_dir_of(out)}/")
    return 0
