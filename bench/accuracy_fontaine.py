"""Fontaine IIoT19, grouped 5-fold cross-validation by link: what the combined output gives on held-out links,
with and without the calibration step (temperature scaling of p(LoS) and the mixture guard).

    python bench/accuracy_fontaine.py [--data DIR] [--seed N] [--json]

The same as ``oluc train out/f/iiot19.uwb.csv --cv 5 --json`` (which runs with calibration) and, for the
comparison, with ``TrainConfig(calibrate_p=False, guard=False)``. Figures: combined LoS RMSE against raw LoS RMSE,
combined NLoS RMSE against the oracle offset's (the per-class offset with the true class), LaNANN accuracy and the
expected calibration error of p(LoS), every figure on held-out links.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path


def _summary(cv: dict) -> dict:
    off = cv["baselines"]["offset_class"]
    return {
        "combined_rmse_los_m": cv["rmse_los_m"], "raw_rmse_los_m": cv["raw_rmse_los_m"],
        "combined_rmse_nlos_m": cv["rmse_nlos_m"], "oracle_offset_rmse_nlos_m": off["rmse_nlos_m"],
        "raw_rmse_nlos_m": cv["raw_rmse_nlos_m"], "combined_rmse_all_m": cv["rmse_all_m"],
        "accuracy": cv["accuracy"], "p_los_ece": cv["p_los_ece"],
        "los_le_raw": cv["rmse_los_m"] <= cv["raw_rmse_los_m"],
        "nlos_le_oracle_offset": cv["rmse_nlos_m"] <= off["rmse_nlos_m"],
    }


def run_bench(data: Path, seed: int, workers: int, names: tuple[str, ...] = ("uncalibrated", "calibrated")) -> dict:
    from calib.importers.fontaine import load_subset
    from models.training.config import TrainConfig
    from models.training.cv import cross_validate

    table = load_subset(data / "fontaine-idlab", "iiot19")
    out = {}
    for name, cfg in (("calibrated", TrainConfig()),
                      ("uncalibrated", replace(TrainConfig(), calibrate_p=False, guard=False))):
        if name not in names:
            continue
        t0 = time.perf_counter()
        cv = cross_validate(table, k=5, config=cfg, seed=seed, workers=workers)
        out[name] = {**_summary(cv), "seconds": round(time.perf_counter() - t0, 1)}
    return {"seed": seed, "k": 5, "split": "grouped", **out}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("OLUC_DATA", "data")))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", choices=("uncalibrated", "calibrated"), help="run one of the two")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = run_bench(args.data, args.seed, args.workers, (args.only,) if args.only else ("uncalibrated", "calibrated"))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"Fontaine IIoT19, grouped 5-fold CV by link, seed {res['seed']}")
    for name in ("uncalibrated", "calibrated"):
        if name not in res:
            continue
        r = res[name]
        print(f"  {name:13s} LoS {r['combined_rmse_los_m']:.3f} m (raw {r['raw_rmse_los_m']:.3f}), NLoS "
              f"{r['combined_rmse_nlos_m']:.3f} m (oracle offset {r['oracle_offset_rmse_nlos_m']:.3f}), accuracy "
              f"{r['accuracy']:.3f}, ECE {r['p_los_ece']:.3f}  [{r['seconds']} s]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
