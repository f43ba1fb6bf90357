"""K-fold cross-validation of the whole training (early stopping, shrinkage, calibration inside every fold)."""

from __future__ import annotations

import logging
from typing import Any, Mapping, Sequence

import numpy as np

from calib.measurement import UwbTable
from models.evaluate import Predictions, concat_predictions, metrics
from models.splits import SplitKind, assign_parts, kfold, resolve_split
from models.training.assemble import Prepared, assemble, make_jobs, predict_rows, prepare
from models.training.config import TrainConfig
from models.training.data import Labelled
from models.training.grid import best_results, grid_configs
from models.training.health import part_warnings
from models.training.jobs import Job
from models.training.pool import run_jobs
from models.training.provenance import fit_report

log = logging.getLogger(__name__)


def cross_validate(
    table: UwbTable,
    *,
    k: int = 5,
    config: TrainConfig = TrainConfig(),
    split: SplitKind = "auto",
    seed: int = 0,
    inner_val_frac: float = 0.2,
    workers: int = 1,
    grid: Mapping[str, Sequence[Any]] | None = None,
    progress: bool = False,
) -> dict:
    """K-fold cross-validation: each fold's model is trained (early stopping on a validation part split off its
    training folds the same way) and predicts the held-out fold; the figures pool all held-out rows.

    Returns evaluate's keys for the pooled held-out predictions, plus ``folds`` (per-fold figures) and the setup.
    """
    data = Labelled.of(table, config.features)
    choice = resolve_split(data.table, [1.0 / k] * k, split)
    split = choice.kind
    folds = kfold(data.table, k, kind=split, seed=seed)
    preps: list[Prepared] = []
    jobs: list[Job] = []
    nets = grid_configs(config, grid) if grid is not None else None
    for f in range(k):
        outer = folds != f
        inner = assign_parts(data.table.select(outer), [1 - inner_val_frac, inner_val_frac], kind=split,
                             seed=seed + 1 + f)
        tr = np.zeros(len(folds), bool)
        va = np.zeros(len(folds), bool)
        idx = np.flatnonzero(outer)
        tr[idx[inner == 0]] = True
        va[idx[inner == 1]] = True
        p = prepare(data, tr, va, config.target)
        preps.append(p)
        jobs += make_jobs(p, config, seed=seed, key=f, nets=nets)
    results = run_jobs(jobs, workers=workers, progress=progress, desc=f"{k}-fold CV", scheme=config.scheme)
    per_fold: list[dict] = []
    preds: list[Predictions] = []
    fits: list[dict] = []
    for f in range(k):
        best = best_results(r for r in results if r.key == f)
        model = assemble(preps[f], best, config, baseline_rows=data.select(folds != f), info={})
        pr = predict_rows(model, data.select(folds == f))
        preds.append(pr)
        per_fold.append(metrics(pr))
        fits.append({n: fit_report(r) for n, r in best.items()})
    pooled = metrics(concat_predictions(preds))
    pooled["warnings"] = part_warnings(pooled, "held-out", classes=tuple(int(c) for c in data.classes))
    for w in pooled["warnings"]:
        log.warning("%s", w)
    pooled.update({
        "cv": {"k": k, "split": split, "split_reason": choice.reason, "seed": seed, "inner_val_frac": inner_val_frac,
               "groups": int(len(np.unique(data.table.link_ids()))), "target": config.target},
        "folds": per_fold,
        "fits": fits,
    })
    return pooled
