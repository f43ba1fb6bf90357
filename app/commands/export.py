"""``oluc export mcap TRAJ --out F.mcap [--site S]``: estimates as Foxglove / ROS 2 poses with covariance."""

from __future__ import annotations

import argparse

import numpy as np

from app.argtools import add_json_option, examples
from app.commands._common import print_json
from calib.errors import InputError
from calib.io.mcapfile import ANCHOR_TOPIC, POSE_TYPE, pose_topic, write_trajectory_mcap
from calib.io.site import read_site
from calib.io.trajectory import read_trajectory


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="estimates in the file formats of other tools (mcap: Foxglove, ROS 2)")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    m = fmt.add_parser(
        "mcap", help="a trajectory CSV as MCAP: poses with covariance and the anchors as a 3-D scene",
        description=f"One {POSE_TYPE} (ROS 2 CDR, frame 'site') per estimate on {pose_topic('')} (or "
                    f"{pose_topic('TAG')} per tag), log time = the estimate's time; with --site, the anchors as one "
                    f"foxglove.SceneUpdate (JSON) on {ANCHOR_TOPIC}. Foxglove's 3-D panel shows both.",
        epilog=examples("oluc export mcap run1/estimates/oluc.csv --site run1/site.toml --out run1.mcap"))
    m.add_argument("traj", metavar="TRAJ", help="trajectory CSV (t,x,y,z [,cov_xx,cov_yy,cov_zz] [,tag])")
    m.add_argument("--out", required=True, metavar="F.mcap", help="MCAP file to write (whole or not at all)")
    m.add_argument("--site", metavar="S", help="site.toml whose anchors make the scene (default: none, no scene)")
    add_json_option(m, "messages, poses, topics")
    m.set_defaults(func=run)


def check_topics(traj_path: str, tags: list[str]) -> None:
    """Two tags whose topics would be one (``a/b`` and ``a b``) name the trajectory's row where the second one
    first appears (one row a line after the header)."""
    first: dict[str, str] = {}
    for i, tag in enumerate(tags):
        other = first.setdefault(pose_topic(tag), tag)
        if other != tag:
            raise InputError(f"tags '{other}' and '{tag}' would share the topic {pose_topic(tag)}: rename one",
                             path=traj_path, line=i + 2, column="tag")


def run(args: argparse.Namespace) -> int:
    traj = read_trajectory(args.traj)
    if traj.tag is not None:
        check_topics(args.traj, traj.tag.tolist())
    if len(traj) and float(np.min(traj.t_s)) < 0:
        raise InputError("a negative time cannot be an MCAP log time", path=args.traj, column="t")
    anchors = read_site(args.site).anchors if args.site else None
    n = write_trajectory_mcap(args.out, traj.t_s, traj.p_site, traj.cov_site, traj.tag, anchors=anchors)
    tags = sorted(set(traj.tag.tolist())) if traj.tag is not None else [""]
    topics = [pose_topic(t) for t in tags] + ([ANCHOR_TOPIC] if anchors else [])
    if args.json:
        print_json({"messages": n, "poses": len(traj), "topics": topics})
    else:
        print(f"{len(traj)} poses on {', '.join(topics)} -> {args.out}")
    return 0
