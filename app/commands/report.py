"""``oluc report RUN... --out report.html``"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.argtools import examples
from calib.atomic import check_output_file
from calib.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="self-contained HTML report comparing methods (runs) or drawing data sets",
                       epilog=examples("oluc report demo-out/runs/* --out report.html"))
    p.add_argument("inputs", nargs="+", metavar="RUN", help="run directories and/or labelled UWB CSVs")
    p.add_argument("--out", required=True, metavar="HTML", help="the HTML file to write")
    p.add_argument("--title", default="OLUC report", help="the report's title")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.report import build_report  # matplotlib only when a report is made

    inputs = [Path(p) for p in args.inputs]
    for p in inputs:
        if not p.exists():
            raise InputError("no such file or directory", path=p)
    out = Path(args.out)
    check_output_file(out)
    build_report(inputs, out, title=args.title)
    print(f"report written to {out}")
    return 0
