"""``oluc train DATA... --out MODEL [--split auto|grouped|blocked|random] [--cv K] [--grid] [--seed N]
[--scheme stacked|legacy] [--json]``"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import typing
from dataclasses import replace

from app.argtools import add_json_option, examples
from app.commands._common import print_json
from calib.errors import ConfigError
from calib.io.atomic import check_output_file
from calib.io.inputfile import read_regular
from calib.io.uwbcsv import read_measurements
from calib.records.measurement import UwbTable, concat
from models.artifact import save_model
from models.cascade import Combine, Target
from models.features import parse_feature_list
from models.infer import ACTIVATIONS
from models.splits import SPLITS

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the LaNANN/LBCANN/NBCANN cascade on labelled measurements",
                       epilog=examples("oluc train run*/labels.uwb.csv --out oluc.json", "oluc train labels/*.uwb.csv --out oluc.json --cv 5 --json"))
    p.add_argument("data", nargs="+", metavar="DATA", help="labelled UWB CSV(s), recordings or run directories")
    p.add_argument("--out", required=True, metavar="MODEL", help="model file to write (JSON)")
    p.add_argument("--split", choices=SPLITS, default="auto",
                   help="auto (default): grouped where each class has enough links, else blocked, said in the "
                        "output; grouped: whole links held out (static data); blocked: contiguous time blocks of "
                        "every link (walks); random: rows (the paper's; flatters, rows of one link on both sides)")
    p.add_argument("--cv", type=int, metavar="K", help="K-fold cross-validated figures (the model is then trained "
                   "on all rows, with a validation part for early stopping)")
    p.add_argument("--grid", action="store_true", help="grid search of layers, units, activation and learning "
                   "rate on the validation part (with --cv: inside every fold)")
    p.add_argument("--grid-file", metavar="JSON", help="grid to search instead of the default, e.g. "
                   '\'{"layers": [2, 3], "units": [10, 18], "activation": ["relu"], "lr_factor": [1, 0.2], '
                   '"batch_size": [256, 512]}\' in a file')
    p.add_argument("--seed", type=int, default=0, help="random seed of the split, the initial weights and the batches")
    p.add_argument("--features", metavar="LIST", help="comma-separated inputs (default: every one of range_m, "
                   "rss_dbm, fppl_dbm, pm_db the data holds)")
    p.add_argument("--target", choices=typing.get_args(Target), default="bias",
                   help="what the regressors predict: the range bias (default) or the range itself (the paper)")
    p.add_argument("--combine", choices=typing.get_args(Combine), default="mixture",
                   help="corrected range: the p-weighted mixture (default) or the paper's eq. (8) routing at p = 0.5")
    p.add_argument("--workers", type=int, default=2, help="training processes (default 2)")
    p.add_argument("--scheme", choices=("stacked", "legacy"), default="stacked",
                   help="stacked: a network's grid settings and ensemble members train as one batched network "
                        "(default); legacy: one network at a time")
    p.add_argument("--val-frac", type=float, default=0.15, help="validation share (default 0.15)")
    p.add_argument("--test-frac", type=float, default=0.15, help="held-out test share without --cv (default 0.15)")
    add_json_option(p)
    p.set_defaults(func=run)


def _read(paths: list[str]) -> UwbTable:
    tables = [read_measurements(p) for p in paths]
    return tables[0] if len(tables) == 1 else concat(tables)


# What each --grid-file key may hold: (type, least, most). The bounds keep a typo (units 100000) from trying to
# allocate networks no UWB corrector needs.
_GRID_VALUES: dict[str, tuple[type, float, float]] = {
    "layers": (int, 1, 16), "units": (int, 1, 1024), "batch_size": (int, 1, 1 << 20), "lr_factor": (float, 1e-6, 1e3),
}


def _grid_value(key: str, v: object, path: str) -> object:
    if key == "activation":
        if v not in ACTIVATIONS:
            raise ConfigError(f"{str(v)[:40]!r} is not one of {', '.join(ACTIVATIONS)}", path=path, key=key)
        return v
    if key not in _GRID_VALUES:
        raise ConfigError(f"unknown grid key; allowed: activation, {', '.join(_GRID_VALUES)}", path=path, key=key)
    kind, lo, hi = _GRID_VALUES[key]
    ok_type = isinstance(v, int) if kind is int else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok_type or not (lo <= v <= hi):  # type: ignore[operator]
        what = "an integer" if kind is int else "a number"
        raise ConfigError(f"{str(v)[:40]} must be {what} in [{lo:g}, {hi:g}]", path=path, key=key)
    return v


# A grid is a few lines; a larger file is something else (and /dev/zero never ends).
_MAX_GRID_BYTES = 1_000_000


def _grid(args: argparse.Namespace, default: dict) -> dict | None:
    if not args.grid_file:
        return dict(default) if args.grid else None
    path = args.grid_file
    try:
        text = read_regular(path, _MAX_GRID_BYTES).decode("utf-8-sig")  # a BOM is accepted
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror or exc}", path=path) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte {exc.start})", path=path) from None
    if len(text) > _MAX_GRID_BYTES or max(text.count("["), text.count("{")) > 10_000:
        raise ConfigError("too large or too deeply nested for a grid", path=path)
    try:
        grid = json.loads(text, parse_constant=lambda c: c)  # NaN/Infinity stay strings: refused as values
    except json.JSONDecodeError as exc:
        raise ConfigError(f"invalid JSON: {exc.msg}", path=path, line=exc.lineno) from None
    except RecursionError:
        raise ConfigError("too deeply nested for a grid", path=path) from None
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ConfigError("a grid is a JSON object of non-empty lists", path=path)
    return {k: [_grid_value(k, v, path) for v in vals] for k, vals in grid.items()}


def _fmt(v: float | None, unit: str = " m") -> str:
    return "n/a" if v is None else f"{v:.4f}{unit}"


def format_figures(fig: dict, title: str) -> str:
    b = fig["baselines"]
    lines = [
        f"{title}: n {fig['n']}, LaNANN accuracy {_fmt(fig['accuracy'], '')}, "
        f"p(LoS) calibration error (ECE) {_fmt(fig.get('p_los_ece'), '')}",
        f"  {'range RMSE, m':28s}{'LoS':>10s}{'NLoS':>10s}{'all':>10s}",
    ]

    def row(name: str, d: dict, prefix: str = "") -> str:
        return (f"  {name:28s}{_fmt(d.get(prefix + 'rmse_los_m'), ''):>10s}{_fmt(d.get(prefix + 'rmse_nlos_m'), ''):>10s}"
                f"{_fmt(d.get(prefix + 'rmse_all_m'), ''):>10s}")

    lines.append(row("raw", fig, "raw_"))
    lines.append(row(f"cascade ({fig['combine']})", fig))
    if fig["combine"] != "mixture":  # the model's own rule is the row above
        lines.append(row("cascade (mixture)", fig["mixture"]))
    lines.append(f"  {'LBCANN / NBCANN, true class':28s}{_fmt(fig['lbcann_rmse_los_m'], ''):>10s}"
                 f"{_fmt(fig['nbcann_rmse_nlos_m'], ''):>10s}")
    for name in ("offset_class", "offset_class_anchor", "offset_anchor", "offset_class_lanann"):
        lines.append(row(name, b[name]))
    for name in ("pm_fixed", "pm_tuned"):
        d = b.get(name)
        if d:
            lines.append(f"  {name} ({d['threshold_db']:.2f} dB): accuracy {_fmt(d['accuracy'], '')}, keeps "
                         f"{_fmt(d['kept_share'], '')} of rows, kept RMSE LoS {_fmt(d['kept_rmse_los_m'])} "
                         f"NLoS {_fmt(d['kept_rmse_nlos_m'])}")
    s = fig["sigma"]["corrected"]
    if s["n"]:
        lines.append(f"  sigma: {s['within_1sigma']:.3f} within 1 sigma, {s['within_2sigma']:.3f} within 2 "
                     f"(Gaussian 0.683 / 0.954), NLL {s['nll']:.3f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    # torch loads here, not when the CLI starts: the other commands never need it
    from models.train import train_cascade
    from models.training.config import DEFAULT_GRID, TrainConfig
    from models.training.cv import cross_validate

    check_output_file(args.out)  # before minutes of training, not after
    table = _read(args.data)
    features = parse_feature_list(args.features) if args.features else None
    config = replace(TrainConfig(), target=args.target, combine=args.combine, features=features,
                     scheme=args.scheme)
    grid = _grid(args, dict(DEFAULT_GRID))
    progress = sys.stderr.isatty()
    if args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    out: dict = {}
    if args.cv is not None:
        cv = cross_validate(table, k=args.cv, config=config, split=args.split, seed=args.seed,
                            workers=args.workers, grid=grid, progress=progress)
        res = train_cascade(table, config=config, split=args.split, seed=args.seed, val_frac=args.val_frac,
                            test_frac=0.0, workers=args.workers, grid=grid, progress=progress, sources=args.data)
        summary = {k: v for k, v in cv.items() if k not in ("folds", "fits")}
        model = replace(res.model, info={**res.model.info, "cv": summary})
        out = dict(cv)
        split = {"kind": cv["cv"]["split"], "reason": cv["cv"]["split_reason"]}
        warnings = list(cv["warnings"])
    else:
        res = train_cascade(table, config=config, split=args.split, seed=args.seed, val_frac=args.val_frac,
                            test_frac=args.test_frac, workers=args.workers, grid=grid, progress=progress,
                            sources=args.data)
        model = res.model
        out = dict(res.figures["test"] or res.figures["validation"])
        out.update({"train": res.figures["train"], "validation": res.figures["validation"],
                    "test": res.figures["test"], "split": model.info["split"]})
        split = model.info["split"]
        warnings = list(res.warnings)
    save_model(model, args.out)
    out["model"] = str(args.out)
    out["networks"] = model.info["networks"]
    out["warnings"] = warnings
    if args.json:
        print_json(out)
        return 0
    print(f"split: {split['kind']} ({'asked for' if args.split != 'auto' else 'auto: ' + split['reason']})")
    if args.cv is not None:
        print(format_figures(out, f"{args.cv}-fold {split['kind']} cross-validation, held-out rows"))
    else:
        for part in ("train", "validation", "test"):
            if res.figures[part] is not None:
                print(format_figures(res.figures[part], f"{part} ({split['kind']} split)"))
    for w in warnings:
        print(f"WARNING: {w}")
    print(f"model written to {args.out}")
    return 0
