"""``oluc info FILE...``"""

from __future__ import annotations

import argparse

from app.argtools import add_json_option, examples
from app.commands._common import print_json
from calib.info import format_summary, summarize
from calib.io.uwbcsv import scan_measurements


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="rows, anchors, groups, time span, LoS/NLoS counts, raw bias stats",
                       epilog=examples("oluc info run/", "oluc info labels.uwb.csv --json"))
    p.add_argument("files", nargs="+", metavar="FILE", help="UWB CSV, recording (.log) or run directory")
    add_json_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    summaries = []
    for f in args.files:
        table, bad = scan_measurements(f)
        summaries.append(summarize(table, bad_lines=bad))
        del table  # one file's columns in memory at a time
    if args.json:
        print_json(summaries[0] if len(summaries) == 1 else {"files": summaries})
    else:
        print("\n\n".join(format_summary(s) for s in summaries))
    return 0
