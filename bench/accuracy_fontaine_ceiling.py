"""Fontaine IIoT19, grouped 5-fold CV by link (the folds of ``oluc train --cv 5``, seed 0): how far the features
and p(LoS) can carry the classifier and the guard, measured rather than assumed.

1. Classifier ceiling: other classifiers (scikit-learn: logistic regression, gradient boosting) on the same folds,
   on the four canonical features (range, RSS, FPPL, PM) and on every CIR-level column the published file holds
   (fp_ampl1..3, std_noise, CIRpower, RXPACC, fpindex, and those normalised by RXPACC), against LaNANN's accuracy.
2. The decision threshold: LaNANN's p(LoS) at 0.5, at the threshold that is best on each fold's validation part,
   and at the best threshold chosen on the held-out rows themselves (an oracle, an upper bound).
3. The guard: the default fit (:func:`models.calibration.fit_guard`), the default fit on NBCANN shrunk toward the
   NLoS class offset by the share best on validation, a fit that minimises the NLoS error subject
   to the LoS bound on validation (Lagrangian, the same margin), and that fit made on the held-out rows themselves
   with 21 knots (an oracle: no guard on p(LoS) alone can do better on these folds).

    python bench/accuracy_fontaine_ceiling.py [--data DIR] [--parts classifiers models] [--json]

The cascade is trained per fold as :func:`models.training.cv.cross_validate` trains it (its inner validation split,
default TrainConfig, calibrated p(LoS)), so part 2 and 3 start from the same p(LoS) as ``oluc train --cv 5``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

from models.calibration import LOS_MARGIN, fit_guard
from models.guard import KNOTS_P, MixtureGuard

K, SEED, INNER_VAL = 5, 0, 0.2
CIR_COLUMNS = ("fp_ampl1", "fp_ampl2", "fp_ampl3", "std_noise", "CIRpower", "RXPACC", "fpindex", "RX_power",
               "FP_power", "Pd", "estimated_range")


def _data(data: Path):  # type: ignore[no-untyped-def]
    from calib.importers.fontaine import load_subset
    from models.splits import kfold
    from models.training.data import Labelled

    lab = Labelled.of(load_subset(data / "fontaine-idlab", "iiot19"), None)
    return lab, kfold(lab.table, K, kind="grouped", seed=SEED)


def _cir_features(data: Path, n_rows: int) -> NDArray[np.float64]:
    """The published file's CIR-level columns, row for row with the imported table, and those normalised by the
    preamble count as the DW1000 power formulas use them."""
    raw = np.genfromtxt(data / "fontaine-idlab" / "features_IIoT_19.csv", delimiter=",", names=True)
    if len(raw) != n_rows:
        raise SystemExit(f"features_IIoT_19.csv has {len(raw)} rows, the imported table {n_rows}")
    n = raw["RXPACC"]
    norm = [raw["fp_ampl1"] / n, raw["fp_ampl2"] / n, raw["fp_ampl3"] / n, raw["std_noise"] / n,
            raw["CIRpower"] / n**2, np.mod(raw["fpindex"], 64)]
    return np.column_stack([raw[c] for c in CIR_COLUMNS] + norm).astype(np.float64)


def classifier_ceiling(data: Path) -> dict:
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    lab, folds = _data(data)
    y = lab.nlos.astype(int)
    makers = {
        "logistic": lambda: make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000)),
        "gradient_boosting": lambda: HistGradientBoostingClassifier(
            max_iter=200, learning_rate=0.05, max_depth=3, min_samples_leaf=200, l2_regularization=1.0,
            random_state=0),
    }
    out: dict = {"majority_share": float(max(y.mean(), 1 - y.mean()))}
    for fname, x in (("canonical4", lab.x), ("cir_level", _cir_features(data, len(y)))):
        for mname, make in makers.items():
            t0, right = time.perf_counter(), np.zeros(len(y), bool)
            for f in range(K):
                m = make().fit(x[folds != f], y[folds != f])
                right[folds == f] = m.predict(x[folds == f]) == y[folds == f]
            out[f"{mname}/{fname}"] = {"accuracy": float(right.mean()),
                                       "folds": [float(right[folds == f].mean()) for f in range(K)],
                                       "seconds": round(time.perf_counter() - t0, 1)}
    return out


def _fold_outputs(data: Path) -> list[dict]:
    """Per fold: the calibrated cascade's p(LoS) and class biases (before its guard) on its validation part and on
    the held-out fold, with the truth."""
    from models.splits import assign_parts
    from models.training.assemble import assemble, make_jobs, prepare
    from models.training.config import TrainConfig
    from models.training.grid import best_results
    from models.training.pool import run_jobs

    lab, folds = _data(data)
    config = replace(TrainConfig(), guard=False)
    preps, jobs = [], []
    for f in range(K):
        outer = folds != f
        inner = assign_parts(lab.table.select(outer), [1 - INNER_VAL, INNER_VAL], kind="grouped", seed=SEED + 1 + f)
        idx = np.flatnonzero(outer)
        tr, va = np.zeros(len(folds), bool), np.zeros(len(folds), bool)
        tr[idx[inner == 0]] = True
        va[idx[inner == 1]] = True
        preps.append(prepare(lab, tr, va, config.target))
        jobs += make_jobs(preps[-1], config, seed=SEED, key=f)
    results = run_jobs(jobs, workers=1, scheme=config.scheme)
    out = []
    for f in range(K):
        model = assemble(preps[f], best_results(r for r in results if r.key == f), config,
                         baseline_rows=lab.select(folds != f), info={})
        parts = {}
        for name, rows in (("val", preps[f].val), ("test", lab.select(folds == f))):
            o = model.predict(rows.x, exact=True)
            parts[name] = {"p": o.p_los, "bl": rows.range_m - o.range_los_m, "bn": rows.range_m - o.range_nlos_m,
                           "y": rows.bias_m, "c": rows.nlos}
        out.append(parts)
    return out


def _combined(d: dict, g: MixtureGuard | None) -> NDArray[np.float64]:
    p = d["p"] if g is None else g.mixture_p(d["p"])
    return p * d["bl"] + (1 - p) * d["bn"]


def fit_guard_lagrangian(d: dict, *, margin: float = LOS_MARGIN, knots: tuple[float, ...] = KNOTS_P) -> MixtureGuard:
    """The guard of least NLoS error whose LoS error is ``margin`` below raw's on ``d`` (bisection on the LoS rows'
    weight); w = 0 where no weight meets it."""
    p, bl, bn, y, c = d["p"], d["bl"], d["bn"], d["y"], d["c"]
    los = c == 0
    shift = (1 - p) * (bn - bl)
    hats = np.column_stack([np.interp(p, knots, np.eye(len(knots))[k]) for k in range(len(knots))])
    bound = float(np.mean(y[los] ** 2)) * (1 - margin) ** 2

    def solve(log_lam: float) -> tuple[NDArray[np.float64], float]:
        sw = np.sqrt(np.where(los, np.exp(log_lam) / los.sum(), 1.0 / (~los).sum()))
        w = lsq_linear(hats * (shift * sw)[:, None], (y - bl) * sw, bounds=(0.0, 1.0)).x
        e = y[los] - bl[los] - (hats[los] @ w) * shift[los]
        return w, float(np.mean(e * e))

    lo, hi = -6.0, 6.0
    w, mse = solve(lo)
    if mse > bound:
        w, mse = solve(hi)
        if mse > bound:
            return MixtureGuard(knots, (0.0,) * len(knots))
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            wm, mm = solve(mid)
            lo, hi, w = (lo, mid, wm) if mm <= bound else (mid, hi, w)
    return MixtureGuard(knots, tuple(float(np.clip(a, 0.0, 1.0)) for a in w))


def shrunk_to_offset(fold: dict) -> NDArray[np.float64]:
    """The default guard on NBCANN shrunk toward the NLoS class offset (the validation part's mean NLoS bias): by
    the share in 0, 0.05 .. 1 that is best on the validation part's NLoS rows (0: the offset, 1: NBCANN)."""
    v, t = fold["val"], fold["test"]
    nl = v["c"] == 1
    off = float(np.mean(v["y"][nl]))
    shares = np.linspace(0.0, 1.0, 21)
    a = shares[int(np.argmin([np.mean((v["y"][nl] - off - s * (v["bn"][nl] - off)) ** 2) for s in shares]))]
    vb, tb = off + a * (v["bn"] - off), off + a * (t["bn"] - off)
    g = fit_guard(v["p"], v["bl"], vb, v["y"], v["c"])
    return _combined({**t, "bn": tb}, g)


def _rmse_by_class(folds: list[dict], estimate) -> dict:  # type: ignore[no-untyped-def]
    err = {0: [], 1: []}
    for fold in folds:
        t = fold["test"]
        e = t["y"] - estimate(fold)
        for c in (0, 1):
            err[c].append(e[t["c"] == c])
    return {name: float(np.sqrt(np.mean(np.concatenate(err[c]) ** 2))) for c, name in ((0, "los_m"), (1, "nlos_m"))}


def _accuracy(folds: list[dict], threshold) -> float:  # type: ignore[no-untyped-def]
    right = [(f["test"]["p"] < threshold(f)) == (f["test"]["c"] == 1) for f in folds]
    return float(np.mean(np.concatenate(right)))


def _best_threshold(d: dict) -> float:
    grid = np.linspace(0.02, 0.98, 97)
    return float(grid[int(np.argmax([np.mean((d["p"] < t) == (d["c"] == 1)) for t in grid]))])


def model_bounds(data: Path) -> dict:
    folds = _fold_outputs(data)
    pooled = {k: np.concatenate([f["test"][k] for f in folds]) for k in ("p", "c")}
    k21 = tuple(float(x) for x in np.linspace(0.0, 1.0, 21))
    guards = {
        "raw": lambda f: np.zeros_like(f["test"]["y"]),
        "plain_mixture": lambda f: _combined(f["test"], None),
        "default_guard": lambda f: _combined(f["test"], fit_guard(*(f["val"][k] for k in ("p", "bl", "bn", "y", "c")))),
        "default_guard_nbcann_shrunk_to_offset": shrunk_to_offset,
        "lagrangian_guard_on_validation": lambda f: _combined(f["test"], fit_guard_lagrangian(f["val"])),
        "oracle_guard_on_test_21_knots": lambda f: _combined(f["test"], fit_guard_lagrangian(f["test"], margin=0.0,
                                                                                             knots=k21)),
    }
    return {
        "accuracy_at_0_5": _accuracy(folds, lambda f: 0.5),
        "accuracy_at_validation_threshold": _accuracy(folds, lambda f: _best_threshold(f["val"])),
        "accuracy_at_oracle_threshold": _accuracy([{"test": pooled}], lambda f: _best_threshold(pooled)),
        "guards": {name: _rmse_by_class(folds, est) for name, est in guards.items()},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("OLUC_DATA", "data")))
    ap.add_argument("--parts", nargs="+", choices=("classifiers", "models"), default=["classifiers", "models"])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res: dict = {"k": K, "seed": SEED, "split": "grouped", "load_avg_1min": os.getloadavg()[0]}
    if "models" in args.parts:
        res["models"] = model_bounds(args.data)
    if "classifiers" in args.parts:
        res["classifiers"] = classifier_ceiling(args.data)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"Fontaine IIoT19, grouped {K}-fold CV by link, seed {SEED} (load {res['load_avg_1min']:.1f})")
    if "models" in res:
        m = res["models"]
        print(f"LaNANN accuracy: at 0.5 {m['accuracy_at_0_5']:.4f}; at each fold's validation-best threshold "
              f"{m['accuracy_at_validation_threshold']:.4f}; at the best threshold on the held-out rows (oracle) "
              f"{m['accuracy_at_oracle_threshold']:.4f}")
        for name, r in m["guards"].items():
            print(f"  {name:38s} LoS {r['los_m']:.4f} m  NLoS {r['nlos_m']:.4f} m")
    if "classifiers" in res:
        c = res["classifiers"]
        print(f"other classifiers, held-out links (majority share {c['majority_share']:.3f}):")
        for name, r in c.items():
            if isinstance(r, dict):
                print(f"  {name:38s} accuracy {r['accuracy']:.4f}  [{r['seconds']} s]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
