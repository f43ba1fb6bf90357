"""``oluc export-c --model MODEL --out DIR``"""

from __future__ import annotations

import argparse

from app.argtools import examples
from calib.io.atomic import check_output_dir
from models.artifact import load_model
from models.export_c import export_c


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-c", help="the cascade as dependency-free C99 source and header (float32)",
                       epilog=examples("oluc export-c --model oluc.json --out firmware/src"))
    p.add_argument("--model", required=True, metavar="MODEL", help="model file from `oluc train`")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write NAME.c and NAME.h to")
    p.add_argument("--name", default="oluc_cascade", help="base name of the files and functions (a C identifier)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_output_dir(args.out)
    paths = export_c(load_model(args.model), args.out, name=args.name)
    print("\n".join(str(p) for p in paths))
    return 0
