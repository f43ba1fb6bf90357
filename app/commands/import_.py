"""``oluc import {fontaine,hanyang,miluv,rcv} SRC --out DIR``"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from app.argtools import examples
from app.commands._common import print_json
from calib.atomic import check_output_dir
from calib.errors import InputError
from calib.importers import NAMES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="canonical files from a public data set's own layout",
                       epilog=examples("oluc import hanyang ~/data/hanyang --out data/hanyang"))
    p.add_argument("dataset", choices=NAMES, help="which data set SRC is")
    p.add_argument("src", metavar="SRC", help="the data set's folder as published")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder to write the canonical files to (one run directory per session)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    src = Path(args.src)
    if not src.is_dir():
        raise InputError("not a folder", path=src)
    check_output_dir(args.out)
    mod = importlib.import_module(f"calib.importers.{args.dataset}")
    report = mod.import_dataset(src, Path(args.out))
    if args.json:
        print_json(report.as_dict())
    else:
        print(report.format())
    return 0
