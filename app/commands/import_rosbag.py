"""``oluc import rosbag BAG --out DIR``: the UWB ranges of a ROS 1 bag, a ROS 2 bag or an MCAP file as a run
directory (``uwb.csv``, and ``site.toml`` where ``--site`` gives one)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from calib.errors import InputError
from calib.importers import ImportReport
from calib.io.atomic import atomic_dir, check_output_dir
from calib.io.rosbag import COLUMNS, GENERIC_FIELDS, FieldMap, read_bag_ranges, read_mapping_file, with_overrides
from calib.io.site import read_site, write_site
from calib.io.uwbcsv import write_uwb_csv

OPTIONS_HELP = (
    "rosbag: BAG is a ROS 1 *.bag, a ROS 2 bag folder (sqlite3 or MCAP storage) or an *.mcap file (ROS 2 CDR, "
    "ROS 1 or JSON channels). Built-in message shapes: sensor_msgs/Range with the anchor id in header.frame_id and "
    "the range in metres in `range`; any other type: the first top-level field present of "
    + "; ".join(f"{col}: {'|'.join(names)}" for col, names in GENERIC_FIELDS.items())
    + ". t is header.stamp where the message has a header, else the bag's log time. "
    "Example: oluc import rosbag walk.bag --out run1 --topic /uwb/range --field anchor=header.frame_id"
)


def add_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("rosbag options", OPTIONS_HELP)
    g.add_argument("--topic", action="append", default=[], metavar="TOPIC",
                   help="a topic with UWB range messages (repeatable; default: every topic whose messages fit the "
                        "mapping)")
    g.add_argument("--field", action="append", default=[], metavar="COLUMN=PATH",
                   help=f"message field (dotted path) for a column, one of {', '.join(COLUMNS)}; t=log_time takes "
                        "the bag's own time (repeatable; default: the built-in shapes above)")
    g.add_argument("--range-scale", type=float, metavar="X",
                   help="range_m = field * X, e.g. 0.001 for millimetres (default 1: metres)")
    g.add_argument("--tag", metavar="TAG", help="tag id where no field gives one (default: none, one tag)")
    g.add_argument("--mapping", metavar="FILE",
                   help="TOML mapping file: topics = [..], range_scale, tag and a [fields] table column = \"path\"; "
                        "the options above override it (default: none)")
    g.add_argument("--site", metavar="S", help="site.toml to write beside uwb.csv (default: none; a bag carries no "
                                               "anchor positions)")


def _fields(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        col, sep, path = item.partition("=")
        if not sep or not path or col not in COLUMNS:
            raise InputError(f"--field {item!r}: expected COLUMN=PATH with COLUMN one of {', '.join(COLUMNS)}")
        out[col] = path
    return out


def mapping_from_args(args: argparse.Namespace) -> FieldMap:
    base = read_mapping_file(args.mapping) if args.mapping else FieldMap()
    if args.range_scale is not None and not (math.isfinite(args.range_scale) and args.range_scale > 0):
        raise InputError(f"--range-scale must be positive, got {args.range_scale}")
    return with_overrides(base, topics=tuple(args.topic), fields=_fields(args.field), range_scale=args.range_scale,
                          tag=args.tag)


def import_bag(args: argparse.Namespace) -> ImportReport:
    mapping = mapping_from_args(args)
    site = read_site(args.site) if args.site else None
    out = Path(args.out)
    check_output_dir(out)
    table = read_bag_ranges(args.src, mapping)
    report = ImportReport("rosbag")
    # Whole or not at all, and an earlier import replaced as a whole: no site.toml of another bag left beside it.
    with atomic_dir(out, may_replace=_is_bag_import) as d:
        write_uwb_csv(table, d / "uwb.csv")
        if site is not None:
            write_site(site, d / "site.toml")
    report.written.append(out / "uwb.csv")
    report.rows["uwb.csv"] = len(table)
    if site is not None:
        report.written.append(out / "site.toml")
    return report


def _is_bag_import(path: Path) -> bool:
    """A directory holding only what :func:`import_bag` writes."""
    return all(p.name in _WRITTEN and p.is_file() for p in path.iterdir())


_WRITTEN = ("uwb.csv", "site.toml")
