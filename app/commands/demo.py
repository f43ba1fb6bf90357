"""``oluc demo [--view]``"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.argtools import examples
from calib.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="end to end on simulated data: simulate, label, train, localize, report",
                       epilog=examples("oluc demo", "oluc demo --out /tmp/demo --minutes 1 --view"))
    p.add_argument("--out", default="demo-out", metavar="DIR", help="where everything is written (default demo-out)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulations and the training")
    p.add_argument("--minutes", type=float, default=2.0,
                   help="length of every simulated session (default 2; 0: each scenario's own length)")
    p.add_argument("--view", action="store_true", help="afterwards, replay a walk live in the viewer")
    p.add_argument("--viewer-port", type=int, default=8080, metavar="PORT", help="viewer port for --view")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.cli import run_captured
    from app.demo import run_demo

    if args.minutes < 0:
        raise InputError(f"--minutes must be >= 0, got {args.minutes}")
    res = run_demo(Path(args.out), seed=args.seed, minutes=args.minutes or None)
    total = sum(v for v in res.seconds.values())
    print(f"[demo] done in {total:.0f} s: " + ", ".join(f"{k} {v:.0f} s" for k, v in res.seconds.items()))
    print(f"report: {res.report.resolve()}")
    if args.view:
        walk = res.runs[0]
        print(f"[demo] replaying {walk.name} at http://127.0.0.1:{args.viewer_port} (Ctrl-C to stop)")
        run_captured(["replay", str(walk / "uwb.log"), "--site", str(walk / "site.toml"),
                      "--model", str(Path(args.out) / "models" / "oluc.json"), "--viewer-port", str(args.viewer_port)])
    return 0
