"""Adapting a trained cascade to a new site (``oluc adapt``): the three acceptance figures of the adaptation work.

    python bench/accuracy_adapt.py [--parts a b c] [--work DIR] [--minutes M] [--seed S] [--json]

a) Fontaine IIoT19 -> IIoT20: the cascade trained on all of IIoT19 (``train_cascade``, seed 0, no test part),
   adapted with 50 labelled IIoT20 rows (five draws, seeds 0-4); RMSE on the other 3,875 rows against raw, the
   unadapted model, and a per-anchor constant offset fitted on the same 50 rows.
b) IIoT19 leave-a-region-out: links whose tag lies at x above the median tag x (the hall's one half) held out; the
   cascade trained on the other half, adapted with 50 labelled rows of the held-out half (seeds 0-4) and scored on
   that half's other rows: accuracy and NLoS RMSE, adapted against unadapted. The split along y is reported too.
c) The demo's chain (lab sessions -> calib labels -> train, as bench/accuracy_venue.py), then ``oluc adapt`` from
   the nine simulated venue walks without truth (self-supervised), and each walk localized with OLUC+GTSAM by the
   lab model and by the adapted one; truth only to score (``oluc score``, rmse_2d_m).

Measured (seed 0, scenarios' own 5-minute walks for c): a) adapted RMSE 0.083-0.092 m in all five draws against
raw 0.140, unadapted 0.131 and the 50-row per-anchor offset 0.127-0.132 (LaNANN unchanged in every draw);
b) x-split: accuracy 0.834 -> 0.868-0.893 and NLoS RMSE 0.429 -> 0.352-0.399 in 5 of 5 draws (LaNANN's output
layer with its scale: the lab temperature 0.05 leaves logits of +-150 there); y-split: NLoS RMSE unchanged (the
model's guard takes LBCANN alone), accuracy 0.857 -> 0.859-0.893 in 3 draws, unchanged in 2; c) from 68,294
pseudo-labels only the sigmas moved (LoS x1.13, NLoS x2.64): OLUC+GTSAM rmse_2d better on 5 of 9 walks (line-1
0.145 -> 0.153, line-2 0.381 -> 0.449, rectangle-2 0.1716 -> 0.1730, lemniscate-2 0.1521 -> 0.1524 worse;
rectangle-3 0.120 -> 0.111, lemniscate-3 0.116 -> 0.097); ``--seed 1`` (62,546 pseudo-labels, LoS x1.35, NLoS
x1.50): 8 of 9 (line-1 0.283 -> 0.289 worse). The count follows the lab model's draw: on the same seed-0
sessions and walks, with the adaptation code unchanged, the lab cascade of the training before seeds by
SeedSequence, p(LoS) temperature and the mixture guard gave 7 of 9, and ``oluc train --seed 1/2/3`` on their
labels 8/6/7 of 9 (line-2 worse with all but seed 1). The adapted model file is the same byte for byte when adapt runs twice
("reproducible"). adapt_s is wall time and follows the machine's load ("load_average_1min"): 96 s at a load of 7,
404 s at a load of 19 on two cores.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from app.cli import run_captured  # noqa: E402
from app.demo import VENUES  # noqa: E402
from calib.importers.fontaine import load_subset, read_iiot19_site  # noqa: E402
from calib.labelling.baselines import ConstantOffset  # noqa: E402
from calib.records.measurement import UwbTable  # noqa: E402
from models.adapt import AdaptConfig, Labels, adapt_cascade  # noqa: E402
from models.cascade import CascadeModel  # noqa: E402
from models.evaluate import metrics, predictions  # noqa: E402
from models.train import train_cascade  # noqa: E402

N_LABELS = 50
SEEDS = (0, 1, 2, 3, 4)


def _fontaine() -> Path:
    return Path(os.environ.get("OLUC_DATA", ROOT.parent / "shared" / "data")) / "fontaine-idlab"


def _draw(n: int, seed: int) -> np.ndarray:
    few = np.zeros(n, dtype=bool)
    few[np.random.default_rng(seed).choice(n, N_LABELS, replace=False)] = True
    return few


def _adapt_draw(model: CascadeModel, table: UwbTable, seed: int) -> dict:
    """One draw: adapt on 50 rows of ``table``, figures on the rest."""
    few = _draw(len(table), seed)
    lab, held = table.select(few), table.select(~few)
    res = adapt_cascade(model, Labels.of(model, lab), config=AdaptConfig(seed=seed))
    a, u = metrics(predictions(res.model, held, warn=False)), metrics(predictions(model, held, warn=False))
    off = ConstantOffset.fit(lab.bias_m, lab.nlos, lab.anchor)
    e_off = held.range_m - off.offset_m(held.anchor, None, per_anchor=True) - held.true_range_m
    return {"seed": seed, "adapted": a, "unadapted": u, "offset_anchor_rmse_all_m": float(np.sqrt(np.mean(e_off ** 2))),
            "chosen": {c.network: c.chosen.label for c in res.choices}}


def part_a() -> dict:
    src = _fontaine()
    model = train_cascade(load_subset(src, "iiot19"), seed=0, test_frac=0.0, workers=2).model
    t20 = load_subset(src, "iiot20")
    draws = [_adapt_draw(model, t20, s) for s in SEEDS]
    rows = [{"seed": d["seed"], "raw": d["adapted"]["raw_rmse_all_m"], "unadapted": d["unadapted"]["rmse_all_m"],
             "offset_anchor": d["offset_anchor_rmse_all_m"], "adapted": d["adapted"]["rmse_all_m"],
             "chosen": d["chosen"]} for d in draws]
    wins = [r["adapted"] < min(r["raw"], r["offset_anchor"]) for r in rows]
    med = sorted(rows, key=lambda r: r["adapted"])[len(rows) // 2]
    return {"draws": rows, "wins": int(sum(wins)), "median_draw_wins": bool(med["adapted"] < min(med["raw"],
                                                                                                  med["offset_anchor"]))}


def part_b() -> dict:
    src = _fontaine()
    t19 = load_subset(src, "iiot19")
    site = read_iiot19_site(src / "meta_IIoT_19.csv")
    xy = np.array([site.points[loc][:2] for loc in np.asarray(t19.extra["location"])])
    out = {}
    for axis, name in ((0, "x"), (1, "y")):
        cut = float(np.median([p[axis] for p in site.points.values()]))
        held = xy[:, axis] > cut
        model = train_cascade(t19.select(~held), seed=0, test_frac=0.0, workers=2).model
        draws = [_adapt_draw(model, t19.select(held), s) for s in SEEDS]
        rows = [{"seed": d["seed"], "accuracy": [d["unadapted"]["accuracy"], d["adapted"]["accuracy"]],
                 "rmse_nlos_m": [d["unadapted"]["rmse_nlos_m"], d["adapted"]["rmse_nlos_m"]],
                 "rmse_los_m": [d["unadapted"]["rmse_los_m"], d["adapted"]["rmse_los_m"]],
                 "chosen": d["chosen"]} for d in draws]
        wins = sum(r["accuracy"][1] > r["accuracy"][0] and r["rmse_nlos_m"][1] < r["rmse_nlos_m"][0] for r in rows)
        out[f"held_{name}_above_{cut:.2f}"] = {"draws": rows, "wins_accuracy_and_nlos": int(wins),
                                               "held_links": int(len(np.unique(t19.link_ids()[held])))}
    return out


def _score(run: Path, model: Path, traj: Path) -> float:
    run_captured(["localize", run / "uwb.log", "--site", run / "site.toml", "--model", model, "--method", "gtsam",
                  "--out", traj])
    s = json.loads(run_captured(["score", traj, "--truth", run / "truth.csv", "--site", run / "site.toml", "--json"]))
    return float(s["rmse_2d_m"])


def part_c(work: Path, *, seed: int = 0, minutes: float | None = None) -> dict:
    sys.path.insert(0, str(ROOT / "bench"))
    from accuracy_venue import train_on_lab  # the demo's chain, as the venue benchmark runs it

    dur = () if minutes is None else ("--minutes", str(minutes))
    lab_model = train_on_lab(work, seed=seed, minutes=minutes)
    runs = []
    for k, walk in enumerate(VENUES):
        run = work / "sim" / walk
        run_captured(["simulate", walk, "--out", run, "--seed", seed + 100 + k, *dur])
        runs.append(run)
    adapted, again = work / "adapted.json", work / "adapted-again.json"
    argv = ["adapt", "--model", lab_model, *[r / "uwb.log" for r in runs], "--site", runs[0] / "site.toml",
            "--seed", seed, "--json"]
    t0 = time.perf_counter()
    summary = json.loads(run_captured([*argv, "--out", adapted]))
    adapt_s = time.perf_counter() - t0
    load = os.getloadavg()[0]
    run_captured([*argv, "--out", again])
    walks = {}
    for run in runs:
        walks[run.name] = {"lab": _score(run, lab_model, run / "lab+gtsam.csv"),
                           "adapted": _score(run, adapted, run / "adapted+gtsam.csv")}
    better = sum(w["adapted"] < w["lab"] for w in walks.values())
    return {"adapt": summary, "adapt_s": adapt_s, "load_average_1min": load, "walks_rmse_2d_m": walks,
            "better": int(better), "of": len(walks), "reproducible": adapted.read_bytes() == again.read_bytes()}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", nargs="+", default=["a", "b", "c"], choices=("a", "b", "c"))
    ap.add_argument("--work", type=Path, help="where part c's runs go (default: a temporary directory)")
    ap.add_argument("--minutes", type=float, help="part c: every session's length (default: the scenarios' own)")
    ap.add_argument("--seed", type=int, default=0, help="part c: seed of the lab sessions and walks (default 0)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("models").setLevel(logging.ERROR)
    res: dict = {}
    with contextlib.redirect_stdout(sys.stderr):
        if "a" in args.parts:
            res["a_iiot20"] = part_a()
        if "b" in args.parts:
            res["b_region_out"] = part_b()
        if "c" in args.parts:
            with tempfile.TemporaryDirectory(prefix="oluc-adapt-") as tmp:
                res["c_venue_self_supervised"] = part_c(args.work or Path(tmp), seed=args.seed,
                                                             minutes=args.minutes)
    print(json.dumps(res, indent=1 if not args.json else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
