"""``oluc import {fontaine,hanyang,miluv,rcv} SRC --out DIR``, ``oluc import rosbag BAG --out DIR [--topic T ...]``"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from app.argtools import add_json_option, examples
from app.commands import import_rosbag
from app.commands._common import print_json
from calib.errors import InputError
from calib.importers import NAMES
from calib.io.atomic import check_output_dir


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="canonical files from a public data set's own layout, or a ROS bag / MCAP",
                       epilog=examples("oluc import hanyang ~/data/hanyang --out data/hanyang",
                                       "oluc import rosbag walk.bag --out runs/walk1 --topic /uwb/range"))
    p.add_argument("dataset", choices=(*NAMES, "rosbag"), help="which data set SRC is (rosbag: a ROS 1/2 bag or MCAP)")
    p.add_argument("src", metavar="SRC", help="the data set's folder as published (rosbag: the bag)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder to write the canonical files to (one run directory per session)")
    add_json_option(p)
    import_rosbag.add_options(p)
    p.set_defaults(func=run)


def _rosbag_options_given(args: argparse.Namespace) -> bool:
    given = (args.topic, args.field, args.mapping, args.site, args.range_scale, args.tag)
    return any(v not in (None, []) for v in given)


def run(args: argparse.Namespace) -> int:
    src = Path(args.src)
    if args.dataset == "rosbag":
        report = import_rosbag.import_bag(args)
    else:
        if _rosbag_options_given(args):
            raise InputError("--topic, --field, --range-scale, --tag, --mapping and --site are for `import rosbag`")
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
