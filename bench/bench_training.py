"""Training time of the cascade at the paper's scale (Table I networks; 300 k samples for LaNANN, 150 k each for
LBCANN and NBCANN), on two cores, beside a plain torch eager training loop measured in the same run; and the
grid search (``oluc train --grid``: DEFAULT_GRID, 16 settings per network) on Fontaine IIoT19.

    python bench/bench_training.py [--rows 300000] [--workers 2] [--repeats 1] [--grid] [--cv-grid]
                                   [--no-legacy] [--json]

Each timing is taken for the stacked scheme (the default: a network's settings and members on one partition train
as one batched network) and, unless --no-legacy, for the legacy one-network-at-a-time loop in the same run
(``legacy_*`` keys). ``--grid`` times one grid search on IIoT19 (grouped 70/15/15), ``--cv-grid`` the grid inside a
grouped 5-fold cross-validation plus the final model (``oluc train --cv 5 --grid``: six grid searches); the legacy
grid timings take tens of minutes, so --no-legacy skips them. Wall and CPU seconds (this process and its workers)
are both given: on a shared machine the wall time is inflated by the load.

The samples are Fontaine IIoT19 rows resampled with small jitter where the data is found (OLUC_DATA, default
../shared/data), else synthetic links. The split is the paper's random 70/15/15. The reference loop is the usual
DataLoader(TensorDataset, shuffle=True) over the same standardised LaNANN rows, one thread; its epoch time is
compared with an epoch of the project's loop. The machine may be shared: the load average is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _table(rows: int, seed: int):
    from calib.measurement import UwbTable
    from models.synthetic import synthetic_links

    data = Path(os.environ.get("OLUC_DATA", REPO.parent / "shared" / "data")) / "fontaine-idlab"
    rng = np.random.default_rng(seed)
    if data.exists():
        from calib.importers.fontaine import load_subset

        src, name = load_subset(data, "iiot19"), "Fontaine IIoT19, resampled with jitter"
    else:
        src, name = synthetic_links(n_links=400, rows_per_link=50, seed=seed), "synthetic links"
    half = rows // 2
    idx = np.concatenate([rng.choice(np.flatnonzero(src.nlos == c), half) for c in (0, 1)])
    t = src.select(idx)
    n = len(t)
    jitter = {"range_m": 0.01, "rss_dbm": 0.3, "fppl_dbm": 0.3}
    cols = {k: t.get(k) + rng.normal(0.0, s, n) for k, s in jitter.items()}
    table = UwbTable.from_arrays(
        anchor=t.anchor, range_m=cols["range_m"], rss_dbm=cols["rss_dbm"], fppl_dbm=cols["fppl_dbm"],
        true_range_m=t.true_range_m, nlos=t.nlos, group=t.group, source="bench",
    )
    return table, name


def _reference_epoch_s(model_rows, repeats: int) -> float:
    """Median seconds of one epoch of a plain DataLoader loop training LaNANN (Table I, one thread)."""
    import torch
    from torch.utils.data import DataLoader, TensorDataset

    from models.networks import MlpShape, build_mlp
    from models.training.config import LANANN_DEFAULT as cfg

    torch.set_num_threads(1)
    x, y = model_rows
    torch.manual_seed(0)
    net = build_mlp(MlpShape(x.shape[1], cfg.layers, cfg.units, cfg.activation))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    loader = DataLoader(TensorDataset(torch.from_numpy(x), torch.from_numpy(y)), batch_size=cfg.batch_size,
                        shuffle=True)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for xb, yb in loader:
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xb)[:, 0], yb)
            loss.backward()
            opt.step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _timed(fn):
    """(result, wall s, CPU s of this process and of the worker processes it reaped)."""
    def cpu() -> float:
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    c0, t0 = cpu(), time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0, cpu() - c0


def _iiot19():
    from calib.importers.fontaine import load_subset

    data = Path(os.environ.get("OLUC_DATA", REPO.parent / "shared" / "data")) / "fontaine-idlab"
    if not data.exists():
        raise SystemExit(f"--grid needs Fontaine IIoT19 under {data} (set OLUC_DATA)")
    return load_subset(data, "iiot19")


def _grid_figures(schemes, workers: int, cv: bool) -> dict:
    from dataclasses import replace

    from models.train import train_cascade
    from models.training.config import DEFAULT_GRID, TrainConfig
    from models.training.cv import cross_validate

    table = _iiot19()
    out: dict = {}
    for scheme in schemes:
        cfg = replace(TrainConfig(), scheme=scheme)
        pre = "" if scheme == "stacked" else "legacy_"
        if cv:
            def run():
                f = cross_validate(table, k=5, config=cfg, seed=0, workers=workers, grid=DEFAULT_GRID)
                train_cascade(table, config=cfg, seed=0, test_frac=0.0, workers=workers, grid=DEFAULT_GRID)
                return f
            f, wall, cpu = _timed(run)
            out.update({f"{pre}cv_grid_wall_s": wall, f"{pre}cv_grid_cpu_s": cpu,
                        f"{pre}cv_grid_load_average": os.getloadavg()[0], f"{pre}cv_grid_accuracy": f["accuracy"],
                        f"{pre}cv_grid_lbcann_rmse_los_m": f["lbcann_rmse_los_m"],
                        f"{pre}cv_grid_nbcann_rmse_nlos_m": f["nbcann_rmse_nlos_m"]})
        else:
            res, wall, cpu = _timed(lambda: train_cascade(table, config=cfg, seed=0, workers=workers,
                                                          grid=DEFAULT_GRID))
            test = res.figures["test"]
            out.update({f"{pre}grid_wall_s": wall, f"{pre}grid_cpu_s": cpu,
                        f"{pre}grid_load_average": os.getloadavg()[0], f"{pre}grid_test_accuracy": test["accuracy"],
                        f"{pre}grid_test_lbcann_rmse_los_m": test["lbcann_rmse_los_m"],
                        f"{pre}grid_test_nbcann_rmse_nlos_m": test["nbcann_rmse_nlos_m"]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=300_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1, help="full trainings (each takes minutes)")
    ap.add_argument("--grid", action="store_true", help="also time the default grid search on IIoT19")
    ap.add_argument("--cv-grid", action="store_true", help="also time the grid inside 5-fold CV on IIoT19")
    ap.add_argument("--no-legacy", action="store_true", help="skip the legacy scheme's timings")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from dataclasses import replace

    from models.features import Standardizer
    from models.train import train_cascade
    from models.training.config import TrainConfig

    table, source = _table(args.rows, seed=0)
    schemes = ("stacked",) if args.no_legacy else ("stacked", "legacy")
    walls: dict[str, list[float]] = {s: [] for s in schemes}
    cpus: dict[str, list[float]] = {s: [] for s in schemes}
    firsts = {}
    for scheme in schemes:
        cfg = replace(TrainConfig(), scheme=scheme)
        for r in range(args.repeats):
            res, wall, cpu = _timed(lambda: train_cascade(table, config=cfg, split="random", seed=r,
                                                          workers=args.workers, progress=sys.stderr.isatty()))
            firsts.setdefault(scheme, res)
            walls[scheme].append(wall)
            cpus[scheme].append(cpu)
    res = firsts["stacked"]
    nets = res.model.info["networks"]
    lan = nets["lanann"]
    ours_epoch = lan["seconds"] / sum(lan["epochs"])
    x = res.model.table_features(table).astype(np.float32)
    n_train = int(round(0.7 * len(x)))
    z = Standardizer.fit(x[:n_train].astype(np.float64)).transform(x[:n_train]).astype(np.float32)
    ref_epoch = _reference_epoch_s((z, table.nlos[:n_train].astype(np.float32)), repeats=3)
    out = {
        "source": source,
        "rows": len(table),
        "workers": args.workers,
        "repeats": args.repeats,
        "load_average": os.getloadavg()[0],
        "scheme": "stacked",
        "wall_s_median": statistics.median(walls["stacked"]),
        "cpu_s_median": statistics.median(cpus["stacked"]),
        "net_seconds": {k: v["seconds"] for k, v in nets.items()},
        "net_epochs": {k: v["epochs"] for k, v in nets.items()},
        "lanann_epoch_s": ours_epoch,
        "torch_dataloader_epoch_s": ref_epoch,
        "ratio_dataloader_to_ours_epoch": ref_epoch / ours_epoch,
        "test_accuracy": res.figures["test"]["accuracy"],
        "test_lbcann_rmse_los_m": res.figures["test"]["lbcann_rmse_los_m"],
        "test_nbcann_rmse_nlos_m": res.figures["test"]["nbcann_rmse_nlos_m"],
    }
    if "legacy" in firsts:
        old = firsts["legacy"]
        out.update({
            "legacy_wall_s_median": statistics.median(walls["legacy"]),
            "legacy_cpu_s_median": statistics.median(cpus["legacy"]),
            "ratio_legacy_to_stacked_wall": statistics.median(walls["legacy"]) / out["wall_s_median"],
            "ratio_legacy_to_stacked_cpu": statistics.median(cpus["legacy"]) / out["cpu_s_median"],
            "legacy_test_accuracy": old.figures["test"]["accuracy"],
            "legacy_test_lbcann_rmse_los_m": old.figures["test"]["lbcann_rmse_los_m"],
            "legacy_test_nbcann_rmse_nlos_m": old.figures["test"]["nbcann_rmse_nlos_m"],
            "legacy_net_seconds": {k: v["seconds"] for k, v in old.model.info["networks"].items()},
        })
    if args.grid:
        out.update(_grid_figures(schemes, args.workers, cv=False))
    if args.cv_grid:
        out.update(_grid_figures(schemes, args.workers, cv=True))
    if args.json:
        print(json.dumps(out))
        return
    print(f"{source}: {out['rows']} rows (LaNANN all, LBCANN/NBCANN half each), random 70/15/15, "
          f"{args.workers} workers, load average {out['load_average']:.2f}")
    print(f"  training, stacked scheme, median of {args.repeats}: wall {out['wall_s_median']:.1f} s, CPU "
          f"{out['cpu_s_median']:.1f} s (budget 30 s)")
    if "legacy_wall_s_median" in out:
        print(f"  training, legacy scheme: wall {out['legacy_wall_s_median']:.1f} s, CPU {out['legacy_cpu_s_median']:.1f} s"
              f" ({out['ratio_legacy_to_stacked_wall']:.2f} x wall, {out['ratio_legacy_to_stacked_cpu']:.2f} x CPU); "
              f"test accuracy {out['legacy_test_accuracy']:.4f}, LBCANN {out['legacy_test_lbcann_rmse_los_m']:.4f} m, "
              f"NBCANN {out['legacy_test_nbcann_rmse_nlos_m']:.4f} m")
    for k in ("lanann", "lbcann", "nbcann"):
        print(f"  {k}: {out['net_seconds'][k]:.1f} s, epochs {out['net_epochs'][k]}")
    print(f"  LaNANN epoch: ours {ours_epoch:.3f} s, plain DataLoader loop {ref_epoch:.3f} s "
          f"({out['ratio_dataloader_to_ours_epoch']:.2f} x)")
    print(f"  test: accuracy {out['test_accuracy']:.4f}, LBCANN {out['test_lbcann_rmse_los_m']:.4f} m, "
          f"NBCANN {out['test_nbcann_rmse_nlos_m']:.4f} m")
    for pre, name in (("", "stacked"), ("legacy_", "legacy")):
        for kind, title in (("grid", "grid search on IIoT19 (grouped 70/15/15)"),
                            ("cv_grid", "grid in 5-fold CV + final model on IIoT19")):
            k = f"{pre}{kind}"
            if f"{k}_wall_s" not in out:
                continue
            acc = out.get(f"{k}_test_accuracy", out.get(f"{k}_accuracy"))
            los = out.get(f"{k}_test_lbcann_rmse_los_m", out.get(f"{k}_lbcann_rmse_los_m"))
            nlos = out.get(f"{k}_test_nbcann_rmse_nlos_m", out.get(f"{k}_nbcann_rmse_nlos_m"))
            print(f"  {title}, {name}: wall {out[k + '_wall_s']:.1f} s, CPU {out[k + '_cpu_s']:.1f} s (load "
                  f"{out[k + '_load_average']:.2f}); accuracy {acc:.4f}, LBCANN {los:.4f} m, NBCANN {nlos:.4f} m")


if __name__ == "__main__":
    main()
