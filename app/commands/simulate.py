"""``oluc simulate SCENARIO --out DIR [--seed N] [--minutes M] [--tags N] [--ceiling]``"""

from __future__ import annotations

import argparse
import logging
import time

from app.argtools import examples
from calib.errors import InputError
from calib.sim.ceiling import CEILING_FILE, write_ceiling
from calib.sim.run import simulate
from calib.sim.scenarios import get_scenario, scenario_names

log = logging.getLogger(__name__)

# A day of session; the generator holds a run in memory, and ``inf`` would never end.
MAX_MINUTES = 24 * 60.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a simulated run directory (mocap, serial log, site, labels, truth)",
        epilog=examples("oluc simulate lab-los --out run/", "oluc simulate office-loop --out run2/ --seed 3 --minutes 5"),
        description="Simulate a session of the OptiTrack + DWM1000 rig with the frozen default radio profile. "
        f"Scenarios: {', '.join(scenario_names())}.",
    )
    p.add_argument("scenario", metavar="SCENARIO", help="e.g. lab-los, venue-line-2, office-loop")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="run directory to write, whole or not at all; an existing one is replaced only if it is "
                        "empty or an earlier simulated run (whatever was added to it since goes too)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0); a seed fixes every byte written")
    p.add_argument("--minutes", type=float, default=None, metavar="M", help="duration (default: the scenario's)")
    p.add_argument("--tags", type=int, default=1, metavar="N",
                   help="people carrying a tag at once (hall-8; default 1): with more than one, a gateway forwards "
                        "every tag's ranges as T lines in one uwb.log, and truth.csv has a tag column")
    p.add_argument("--ceiling", action="store_true",
                   help=f"also write {CEILING_FILE}: the ranges a perfect per-range corrector would output "
                        "(t, tag, anchor, range_m, sigma_m), for oluc localize; simulates the run six more times")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        sc = get_scenario(args.scenario)
    except ValueError as exc:
        raise InputError(str(exc), column="SCENARIO") from None
    if args.seed < 0:
        raise InputError(f"must be 0 or more, got {args.seed}", column="--seed")
    if args.minutes is not None and args.minutes > MAX_MINUTES:
        raise InputError(f"at most {MAX_MINUTES:g} minutes (a day) can be simulated, got {args.minutes:g}",
                         column="--minutes")
    if args.minutes is not None and not args.minutes >= sc.min_minutes:
        why = ""
        if sc.walk == "stationary":
            dwell_s = sc.min_minutes * 60.0 / sc.stationary_points
            why = f" ({sc.stationary_points} tripod placements of {dwell_s:g} s each, setting up included)"
        raise InputError(f"{sc.name} needs at least {sc.min_minutes:g} minutes{why}, got {args.minutes:g}",
                         column="--minutes")
    if not 1 <= args.tags <= sc.max_tags:
        only = f"{sc.name} has one tag" if sc.max_tags == 1 else f"{sc.name} takes 1 to {sc.max_tags} tags"
        raise InputError(f"{only}, got {args.tags}", column="--tags")
    t0 = time.perf_counter()
    s = simulate(args.scenario, args.out, seed=args.seed, minutes=args.minutes, tags=args.tags)
    files = list(s.files)
    if args.ceiling:
        write_ceiling(args.scenario, args.out, seed=args.seed, minutes=args.minutes, tags=args.tags)
        files.append(CEILING_FILE)
    tags = f", {s.n_tags} tags" if s.n_tags > 1 else ""
    print(
        f"{s.scenario}: {s.duration_s / 60.0:g} min{tags}, {s.n_lines} ranges written of {s.n_ranges} attempted, "
        f"{s.n_labelled} labelled, NLoS {100.0 * s.nlos_fraction:.1f} % -> {s.out_dir} "
        f"({', '.join(files)}) in {time.perf_counter() - t0:.2f} s"
    )
    return 0
