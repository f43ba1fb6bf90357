"""``oluc train`` with default options on the demo's two lab sessions, as a new user runs it, scored on a venue
walk's labelled ranges.

    python bench/accuracy_lab_train.py [--work DIR] [--minutes 2] [--lab-seed 0] [--venue venue-line-1]
        [--venue-seed 100] [--json]

Steps (the CLI in-process): ``oluc simulate lab-los`` and ``lab-nlos`` (seeds S and S+1, as ``oluc demo`` does),
``oluc calib labels`` (``--nlos 0`` and ``--nlos geometry``), ``oluc train`` on both label files with no other
option, ``oluc simulate VENUE``, and ``oluc evaluate --model M VENUE/labels.uwb.csv``. Reported: the split the
training chose, its test part's size and classes, its warnings, and LaNANN's accuracy on the venue walk.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from app.cli import run_captured

LAB = {"lab-los": "0", "lab-nlos": "geometry"}


def lab_labels(work: Path, minutes: float, seed: int) -> list[Path]:
    """The two lab sessions simulated (seeds ``seed`` and ``seed + 1``) and labelled from mocap, as ``oluc demo``
    does: the label files, under ``work/<scenario>``."""
    labels = []
    for k, (sc, nlos) in enumerate(LAB.items()):
        run = work / sc
        run_captured(["simulate", sc, "--out", run, "--seed", seed + k, "--minutes", minutes])
        f = run / "labels.mocap.uwb.csv"
        run_captured(["calib", "labels", "--mocap", run / "mocap.csv", "--uwb", run / "uwb.log", "--site",
                      run / "site.toml", "--out", f, "--nlos", nlos])
        labels.append(f)
    return labels


def run_bench(work: Path, minutes: float, lab_seed: int, venue: str, venue_seed: int) -> dict:
    labels = lab_labels(work, minutes, lab_seed)
    model = work / "oluc.json"
    train = json.loads(run_captured(["train", *labels, "--out", model, "--json"]))
    walk = work / venue
    run_captured(["simulate", venue, "--out", walk, "--seed", venue_seed, "--minutes", minutes])
    ev = json.loads(run_captured(["evaluate", "--model", model, walk / "labels.uwb.csv", "--json"]))
    test = train["test"] or {}
    return {
        "split": train["split"], "warnings": train["warnings"],
        "test": {"n": test.get("n", 0), "n_los": test.get("n_los", 0), "n_nlos": test.get("n_nlos", 0),
                 "accuracy": test.get("accuracy")},
        "venue": {"name": venue, "seed": venue_seed, "n": ev["n"], "n_los": ev["n_los"], "n_nlos": ev["n_nlos"],
                  "accuracy": ev["accuracy"], "p_los_ece": ev.get("p_los_ece"),
                  "rmse_los_m": ev["rmse_los_m"], "raw_rmse_los_m": ev["raw_rmse_los_m"],
                  "rmse_nlos_m": ev["rmse_nlos_m"], "raw_rmse_nlos_m": ev["raw_rmse_nlos_m"]},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path)
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--lab-seed", type=int, default=0)
    ap.add_argument("--venue", default="venue-line-1")
    ap.add_argument("--venue-seed", type=int, default=100)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        res = run_bench(args.work or Path(tmp), args.minutes, args.lab_seed, args.venue, args.venue_seed)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    t, v = res["test"], res["venue"]
    print(f"split {res['split']['kind']} ({res['split'].get('reason', '')})")
    print(f"test part: {t['n']} rows ({t['n_los']} LoS, {t['n_nlos']} NLoS), accuracy {t['accuracy']}")
    print(f"{v['name']} (seed {v['seed']}): accuracy {v['accuracy']:.3f} on {v['n']} rows "
          f"({v['n_nlos'] / max(v['n'], 1):.0%} NLoS)")
    for w in res["warnings"]:
        print(f"WARNING: {w}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
