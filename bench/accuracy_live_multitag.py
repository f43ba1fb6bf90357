"""Many tags live against offline: ``oluc replay --via-pty`` of a ``hall-8 --tags N`` walk, each tag's RMSE beside
``oluc localize`` on that tag's ranges alone (issue 16's acceptance: within 10 %), with the same estimator (the
fixed-lag smoother) and with the batch one.

Steps (the CLI in-process): unless ``--model`` is given, the lab sessions' model as ``bench/accuracy_lab_train.py``
makes it (``oluc simulate lab-los`` / ``lab-nlos``, ``oluc calib labels``, ``oluc train``); ``oluc simulate hall-8
--tags N --minutes M``; ``oluc replay RUN --via-pty --speed X --model MODEL --out live.csv`` (smoother on: the file
holds the fixed-lag smoother's estimates); ``oluc localize RUN --model MODEL --method gtsam`` and ``--method rls``
(every tag on its own ranges); ``oluc score ... --json`` per tag for each. Reported per tag: the live RMSE (2-D),
the offline ones, and the live / offline-smoother ratio.

    python bench/accuracy_live_multitag.py [--tags 20] [--minutes 5] [--speed 1] [--model M] [--seed 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from accuracy_lab_train import lab_labels

from app.cli import run_captured


def lab_model(work: Path, minutes: float, seed: int) -> Path:
    labels = lab_labels(work, minutes, seed)
    model = work / "oluc.json"
    run_captured(["train", *labels, "--out", model, "--json"])
    return model


def _per_tag(work: Path, traj: Path, run: Path) -> dict[str, float]:
    doc = json.loads(run_captured(["score", traj, "--truth", run / "truth.csv", "--site", run / "site.toml",
                                   "--json"]))
    return {t: s["rmse_2d_m"] for t, s in doc["tags"].items()}


def _f(x: float | None, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def run_bench(work: Path, *, tags: int, minutes: float, speed: float, model: Path | None, seed: int) -> dict:
    model = model or lab_model(work, 2.0, 0)
    run = work / "hall"
    run_captured(["simulate", "hall-8", "--out", run, "--seed", seed, "--minutes", minutes, "--tags", tags])
    live = work / "live.csv"
    replay = json.loads(run_captured(["replay", run, "--site", run / "site.toml", "--model", model, "--via-pty",
                                      "--speed", speed, "--no-viewer", "--out", live, "--json"]))
    offline = {}
    for method in ("gtsam-fixed-lag", "gtsam", "rls"):
        out = work / f"{method}.csv"
        run_captured(["localize", run, "--site", run / "site.toml", "--model", model, "--method", method,
                      "--out", out])
        offline[method] = _per_tag(work, out, run)
    rmse_live = _per_tag(work, live, run)
    # The live smoother is the fixed-lag one: its offline twin on the tag's ranges alone is the like-for-like
    # reference; the batch smoother, which sees every range after each epoch too, is given beside it.
    ratio = {t: rmse_live[t] / offline["gtsam-fixed-lag"][t]
             if t in rmse_live and offline["gtsam-fixed-lag"].get(t) else None for t in offline["gtsam-fixed-lag"]}
    ratio_batch = {t: rmse_live[t] / offline["gtsam"][t] if t in rmse_live and offline["gtsam"].get(t) else None
                   for t in offline["gtsam"]}
    return {"tags": tags, "minutes": minutes, "speed": speed, "seed": seed,
            "replay": {k: replay[k] for k in ("lines", "bad_lines", "dropped_lines")},
            "tags_tracked": sorted(replay["tags"]), "rmse_live_m": rmse_live, "rmse_localize_gtsam_m": offline["gtsam"],
            "rmse_localize_rls_m": offline["rls"], "rmse_localize_fixed_lag_m": offline["gtsam-fixed-lag"],
            "live_over_fixed_lag": ratio, "live_over_gtsam": ratio_batch,
            "within_10pct": all(r is not None and r <= 1.10 for r in ratio.values()),
            "load_avg_1min": os.getloadavg()[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tags", type=int, default=20)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--model", type=Path)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        r = run_bench(work, tags=args.tags, minutes=args.minutes, speed=args.speed, model=args.model,
                      seed=args.seed)
    if args.json:
        print(json.dumps(r))
        return 0
    for t in sorted(r["rmse_localize_gtsam_m"]):
        live, off, rls = r["rmse_live_m"].get(t), r["rmse_localize_gtsam_m"][t], r["rmse_localize_rls_m"].get(t)
        fl, ratio, ratio_b = r["rmse_localize_fixed_lag_m"].get(t), r["live_over_fixed_lag"].get(t), r["live_over_gtsam"][t]
        print(f"{t}: live {_f(live)} m, localize gtsam-fixed-lag {_f(fl)} m, gtsam {off:.3f} m, rls {_f(rls)} m; "
              f"live / fixed-lag {_f(ratio, 2)}, live / gtsam {_f(ratio_b, 2)}")
    print(f"{args.tags} tags, {args.minutes:g} min, replay --via-pty at {args.speed:g}x: replay {r['replay']}; every "
          f"tag within 10 % of localize's fixed-lag smoother: {'yes' if r['within_10pct'] else 'NO'}; load {r['load_avg_1min']:.1f} on "
          f"{os.cpu_count()} CPUs", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
