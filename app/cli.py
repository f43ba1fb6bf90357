"""``oluc`` command line: one sub-command per module in ``app.commands``, one top-level error handler."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import logging
import os
import re
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Iterator, Sequence

from app import installed_version
from app.argtools import Parser, examples
from app.configfile import DEFAULT_NAME, apply_config, find_config
from calib.errors import OlucError, OutputError

log = logging.getLogger(__name__)

# Each module defines ``register(subparsers)``, which adds its parser and sets ``func`` to a callable(args) -> int.
COMMAND_MODULES = (
    "app.commands.import_",
    "app.commands.info",
    "app.commands.score",
    "app.commands.simulate",
    "app.commands.report",
    "app.commands.calib",
    "app.commands.track",
    "app.commands.replay",
    "app.commands.localize",
    "app.commands.batch",
    "app.commands.train",
    "app.commands.adapt",
    "app.commands.evaluate",
    "app.commands.correct",
    "app.commands.export_c",
    "app.commands.export",
    "app.commands.demo",
)


_DESCRIPTION = "Learned UWB ranging bias correction (LaNANN/LBCANN/NBCANN) and pedestrian tracking."
_EPILOG = f"""config file:
  ./{DEFAULT_NAME} (or --config F) holds a table per command whose keys are its long options, for example

    [localize]
    method = "gtsam"
    robust = "cauchy"
    [calib.labels]
    up-axis = "y"
    [track]
    no-viewer = true

  The command line overrides the file. An unknown table or key, or a value of the wrong type, is an error naming
  the file, the table and the key.

{examples("oluc demo", "oluc simulate lab-los --out run/", "oluc localize run/ --site run/site.toml --out traj.csv",
          "oluc localize --help")}"""


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="oluc", description=_DESCRIPTION, epilog=_EPILOG)
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output: -v the detail of warnings, -vv debug (default: warnings only)")
    parser.add_argument("--version", action="version", version=f"oluc {installed_version()}")
    parser.add_argument("--config", metavar="F", help=f"options from this TOML file (default: ./{DEFAULT_NAME} if "
                                                      "there is one)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _config_option(argv: Sequence[str]) -> str | None:
    """``--config F`` from the options before the command, read before the command line is parsed (the file sets
    the defaults it is parsed with)."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(list(argv))
    return known.config


def parse_args(argv: Sequence[str] | None, *, read_config: bool = True) -> argparse.Namespace:
    """The parsed command line, over the defaults of the config file (``--config F`` or ``./oluc.toml``)."""
    words = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if read_config:
        path = find_config(_config_option(words))
        if path is not None:
            try:
                apply_config(path, parser, words)
            except OlucError as exc:
                print(f"oluc: error: {one_line(exc)}", file=sys.stderr)
                raise SystemExit(2) from None
    return parser.parse_args(words)


def one_line(exc: OlucError) -> str:
    """The error as one line: control characters (a newline in a file name, an escape sequence read from a file)
    are shown escaped, never written to the terminal. A failed sub-command run in-process already printed its own
    error line: only its summary is repeated."""
    text = str(exc).split("\n", 1)[0] if isinstance(exc, CommandError) else str(exc)
    return re.sub(r"[\x00-\x1f\x7f]", lambda m: f"\\x{ord(m.group()):02x}", text)


# The arguments that name files a command writes; every other string argument may name something it reads.
_OUTPUT_DESTS = ("out", "tum", "record", "mcap", "evo", "site_out")
# What a command reads from a run directory given as input (the files ``simulate`` and ``import`` write).
_RUN_DIR_INPUTS = ("uwb.log", "uwb.csv", "labels.uwb.csv", "mocap.csv", "site.toml", "clock.toml", "truth.csv")


def _input_paths(args: argparse.Namespace) -> Iterator[Path]:
    for dest, value in vars(args).items():
        if dest in _OUTPUT_DESTS or dest == "func":
            continue
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if isinstance(v, str) and v:
                p = Path(v)
                yield p
                if p.is_dir():
                    yield from (p / name for name in _RUN_DIR_INPUTS)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b) and a.is_file()
    except (OSError, ValueError):
        return False


def refuse_output_onto_input(args: argparse.Namespace) -> None:
    """An output file that is also one of the command's inputs (the same file by any name) would be replaced by
    what was computed from it: refused before any work."""
    outputs = [Path(v) for d in _OUTPUT_DESTS if isinstance(v := getattr(args, d, None), str) and v]
    if not outputs:
        return
    inputs = list(_input_paths(args))
    for out in outputs:
        for src in inputs:
            if _same_file(out, src):
                raise OutputError(f"is also an input of this command ({src}); give another path", path=out)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that the same clean-up runs (no ``DIR.partial``, no temporary)."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated


def install_termination_handler() -> Any:
    """SIGTERM raises :class:`Terminated` (on the main thread); returns the previous handler."""
    if threading.current_thread() is not threading.main_thread():
        return signal.getsignal(signal.SIGTERM)
    return signal.signal(signal.SIGTERM, _raise_terminated)


def main(argv: Sequence[str] | None = None, *, read_config: bool = True) -> int:
    """``oluc ARGV``; ``read_config`` False: the command line alone (the sub-commands a command runs in-process
    follow their own arguments, not the user's config file)."""
    args = parse_args(argv, read_config=read_config)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    previous = install_termination_handler()
    try:
        refuse_output_onto_input(args)
        rc = args.func(args)
    except OlucError as exc:
        print(f"oluc {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"oluc {args.command}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f"oluc {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)
    return int(rc or 0)


# The lines of a failed command's stderr its error message ends with (its own error line is the last).
_STDERR_TAIL_LINES = 20


class CommandError(OlucError):
    """An ``oluc`` sub-command run in-process by :func:`run_captured` that exited non-zero."""

    def __init__(self, argv: Sequence[str], returncode: int, stderr: str) -> None:
        self.argv = tuple(argv)
        self.returncode = returncode
        self.stderr = stderr
        tail = "\n".join(stderr.strip().splitlines()[-_STDERR_TAIL_LINES:])
        super().__init__(f"`oluc {' '.join(self.argv)}` exited with {returncode}" + (f":\n{tail}" if tail else ""))


class _Tee:
    """Writes go to ``stream`` and, until :meth:`detach`, also to ``buf``. A log handler set up during the call
    (``logging.basicConfig`` in :func:`main`) keeps this object as its stream: after the call it must still reach
    the real stderr, not a buffer nobody reads."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream
        self.buf: io.StringIO | None = io.StringIO()

    def write(self, text: str) -> int:
        if self.buf is not None:
            self.buf.write(text)
        return self.stream.write(text)

    def detach(self) -> str:
        out = self.buf.getvalue() if self.buf is not None else ""
        self.buf = None
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.stream, name)


def run_captured(argv: Sequence[str]) -> str:
    """Run ``oluc ARGV`` in this process and return its stdout. Its stderr still reaches the terminal; a non-zero
    exit (a usage error included) raises :class:`CommandError` naming the command and ending with its stderr."""
    args = [str(a) for a in argv]
    out, err = io.StringIO(), _Tee(sys.stderr)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(args, read_config=False)
            except SystemExit as exc:  # argparse: bad arguments (2) or --help (0)
                rc = exc.code if isinstance(exc.code, int) else 1
    finally:
        stderr = err.detach()
    if rc != 0:
        raise CommandError(args, rc, stderr)
    return out.getvalue()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
