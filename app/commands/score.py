"""``oluc score TRAJ (--truth TRUTH [--site S | --window T0 T1] | --loop) [--json]``"""

from __future__ import annotations

import argparse

import numpy as np

from app.argtools import add_json_option, examples
from app.commands._common import print_json
from calib.errors import InputError
from calib.io.site import read_site
from calib.io.trajectory import Trajectory, read_trajectory, read_truth, write_evo_pair
from fusion.metrics import Score, score, score_tags, scored_pairs


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("score", help="position metrics against truth, or loop closure",
                       epilog=examples("oluc score traj.csv --truth run/truth.csv --site run/site.toml", "oluc score traj.csv --loop --json"))
    p.add_argument("traj", metavar="TRAJ", help="trajectory CSV (t,x,y,z)")
    p.add_argument("--truth", help="reference trajectory CSV")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--site", help="site.toml whose [eval] window_s sets the evaluation window")
    g.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="evaluation window, s, host clock")
    p.add_argument("--loop", action="store_true", help="loop-closure error (start = end walks)")
    p.add_argument("--loop-edge-s", type=float, default=0.0, help="average the first/last S seconds for the loop")
    p.add_argument("--tag", help="score only this tag's estimates (against its truth where the truth has a tag "
                                 "column); without it, a truth with a tag column scores every tag")
    add_json_option(p)
    p.add_argument("--evo", metavar="DIR",
                   help="also write DIR/estimate.tum and DIR/reference.tum (the scored estimates and the truth "
                        "interpolated at their times, inside the window) for `evo_ape tum DIR/reference.tum "
                        "DIR/estimate.tum`, whose RMSE (no alignment, evo's default) is rmse_3d_m; default: none")
    p.set_defaults(func=run)


def _tag_ids(traj: Trajectory) -> list[str]:
    return [] if traj.tag is None else sorted({t for t in traj.tag.tolist() if t})


def _check_tags(args: argparse.Namespace, est: Trajectory, truth: Trajectory) -> None:
    """What several tags cannot be scored as: against one untagged truth (one walker's), a truth tag of under two
    rows, or pooled into one evo pair (evo pairs one trajectory with one reference)."""
    est_tags, truth_tags = _tag_ids(est), _tag_ids(truth)
    if truth.tag is None and len(est_tags) > 1:
        raise InputError(f"holds {len(est_tags)} tags and the truth no tag column: score one with --tag",
                         path=args.traj, column="tag")
    for tag in truth_tags:
        if (n := int(np.sum(truth.tag == tag))) < 2:
            raise InputError(f"tag '{tag}' has {n} row: truth needs at least two rows to interpolate",
                             path=args.truth, column="tag")
    if args.evo is not None and len(truth_tags) > 1:
        raise InputError(f"the truth has {len(truth_tags)} tags; evo compares one trajectory: give --tag with "
                         "--evo", path=args.truth, column="tag")


def run(args: argparse.Namespace) -> int:
    if args.truth is None and not args.loop:
        raise InputError("give --truth TRUTH or --loop")
    est = read_trajectory(args.traj)
    truth = read_truth(args.truth) if args.truth else None
    if args.tag is not None:
        est = est.for_tag(args.tag)
        if truth is not None and truth.tag is not None:
            truth = truth.for_tag(args.tag)
            if len(truth) == 0:
                raise InputError(f"the truth has no tag '{args.tag}'", path=args.truth, column="tag")
    if truth is not None and args.tag is None:
        _check_tags(args, est, truth)
    window = tuple(args.window) if args.window else None
    if args.site:
        window = read_site(args.site).eval_window_s
    kw = {"window_s": window, "loop": args.loop, "loop_edge_s": args.loop_edge_s}
    per: dict[str, Score] | None = None
    try:
        if truth is not None and truth.tag is not None and args.tag is None:
            s, per = score_tags(est, truth, **kw)
        else:
            s = score(est, truth, **kw)
    except InputError as exc:
        if exc.path is not None:
            raise
        raise InputError(exc.reason, path=args.traj) from None
    if args.evo is not None:
        if truth is None:
            raise InputError("--evo needs --truth: evo compares against a reference trajectory")
        write_evo_pair(args.evo, *scored_pairs(est, truth, window_s=window), source=args.traj)
    if args.json:
        out: dict[str, object] = dict(s.as_dict())
        if per is not None:
            out["tags"] = {t: v.as_dict() for t, v in per.items()}
        print_json(out)
    else:
        print(_line(s))
        for t, v in (per or {}).items():
            print(f"  tag '{t}': {_line(v)}")
    return 0


def _line(s: Score) -> str:
    def f(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.4f} m"

    return (f"n {s.n}  RMSE 2-D {f(s.rmse_2d_m)}  3-D {f(s.rmse_3d_m)}  mean 2-D {f(s.mean_2d_m)}  "
            f"p95 2-D {f(s.p95_2d_m)}  loop closure {f(s.loop_closure_m)}")
