"""Training the cascade with torch: seeded, early-stopped on validation, optionally in two worker processes.

Design choices (measured on Fontaine IIoT19 with whole links held out):

- The regressors predict the range *bias* (raw - true), standardised by the training class's mean and std, and
  return ``raw - bias``: the paper's interface (a bias-free range out) with the parameterisation that generalises.
  ``target="range"`` (the paper's direct prediction of the range) is kept for comparison.
- A regressor's output layer starts at zero, so before training it predicts the class's mean bias: the constant
  offset. Early stopping on validation keeps that start unless training improves on held-out links.
- LaNANN is trained with Gaussian noise on its standardised inputs: rows of one static link are near-duplicates,
  so the effective sample is the number of links, and the noise keeps the boundary smooth across them.
- NBCANN is the mean of two networks trained from different seeds: with about 170 NLoS links the held-out error
  of one network varies with its seed by about as much as it gains over the constant offset. LBCANN's gain is
  larger than its seed-to-seed spread, so it stays one network. Inference cost grows with every member: a third
  one (and the input clamp below) put the single-measurement cascade over its 20 us budget.
- A regressor's learned correction is then scaled by the factor in [0, 1] that fits the validation links best
  (least squares): where the networks learned something that does not carry to unseen links, the output moves back
  towards the constant offset instead of past it.
- A regressor's inputs are clamped to the central 98 % (per feature) of its own class's training rows, in training
  and, folded into the network as a first ReLU layer, after: trained on one class only, a ReLU network extrapolates
  linearly on the other class's inputs, and the mixture (or a misrouted range) would take metres of its error.
- Isolated faults (a bias more than 0.75 m off the running median of its link's neighbours: one exchange locked
  onto a late path) are left out of the regressors' rows; LaNANN keeps them (their class label is sound).
- Each regressor has a small sigma head trained with the Gaussian NLL on the regressor's training residuals, then
  scaled so that its validation residuals have unit variance in sigma units (calibration on validation residuals).
- Speed: a training step of one Table I network is Python and autograd overhead, not arithmetic. The networks of
  one depth and activation on one partition train as one stacked network (:mod:`models.training.stack`);
  ``TrainConfig(scheme="legacy")`` (``oluc train --scheme legacy``) keeps the one-network loop.

The parts live in :mod:`models.training`: settings (``config``), rows (``data``), jobs and their seeds (``jobs``),
the torch loop (``loop``, ``stack``), the process pool (``pool``), grid search (``grid``), the cascade built from
trained jobs (``assemble``), provenance and cross-validation (``cv``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Any, Mapping, Sequence

import numpy as np

from calib.errors import ConfigError
from calib.records.measurement import UwbTable
from models.cascade import CascadeModel
from models.classes import CLASSES
from models.evaluate import metrics
from models.splits import SplitKind, assign_parts, resolve_split
from models.training.assemble import assemble, make_jobs, predict_rows, prepare
from models.training.config import TrainConfig
from models.training.data import Labelled
from models.training.grid import best_results, grid_configs
from models.training.health import part_warnings
from models.training.pool import run_jobs
from models.training.provenance import fit_report, versions

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainResult:
    model: CascadeModel
    figures: dict            # "train", "validation", "test" (test: None without a test part) -> metrics
    warnings: list[str]      # what makes the held-out figures or the classifier untrustworthy (models.training.health)


def train_cascade(
    table: UwbTable,
    *,
    config: TrainConfig = TrainConfig(),
    split: SplitKind = "auto",
    seed: int = 0,
    val_frac: float = 0.15,
    test_frac: float = 0.15,
    workers: int = 1,
    grid: Mapping[str, Sequence[Any]] | None = None,
    progress: bool = False,
    sources: Sequence[str] = (),
) -> TrainResult:
    """Train on a train/validation(/test) split of ``table`` (the paper's 70/15/15 by default).

    The test part (``test_frac`` > 0) is never seen in training and gives the held-out figures stored in the model.
    The baselines are fitted on the training and validation rows. ``grid`` selects each network's setting on the
    validation loss.
    """
    data = Labelled.of(table, config.features)
    if not 0 < val_frac < 1 or not 0 <= test_frac < 1 or val_frac + test_frac >= 1:
        raise ConfigError(f"invalid split fractions: validation {val_frac}, test {test_frac}")
    fr = [1.0 - val_frac - test_frac, val_frac] + ([test_frac] if test_frac > 0 else [])
    choice = resolve_split(data.table, fr, split)
    parts = assign_parts(data.table, fr, kind=choice.kind, seed=seed)
    p = prepare(data, parts == 0, parts == 1, config.target)
    nets = grid_configs(config, grid) if grid is not None else None
    jobs = make_jobs(p, config, seed=seed, nets=nets)
    results = best_results(run_jobs(jobs, workers=workers, progress=progress, desc="grid" if grid else "training",
                                 scheme=config.scheme))
    fit_rows = data.select(parts < 2)
    info = {
        "data_sha256": data.sha256(),
        "sources": [str(s) for s in sources] or ([table.source] if table.source else []),
        "rows": {"used": len(data.x), "dropped": data.n_dropped,
                 **{c.key: int(np.sum(data.nlos == c)) for c in CLASSES},
                 "groups": int(len(np.unique(data.table.link_ids()))),
                 "isolated_faults": int(data.fault.sum())},
        "split": {"kind": choice.kind, "asked": split, "reason": choice.reason, "seed": seed, "fractions": fr},
        "config": config.as_dict(),
        "grid": None if grid is None else {k: list(v) for k, v in grid.items()},
        "networks": {k: fit_report(v) for k, v in results.items()},
        "versions": versions(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    model = assemble(p, results, config, baseline_rows=fit_rows, info=info)
    figures = {
        "train": metrics(predict_rows(model, p.train)),
        "validation": metrics(predict_rows(model, p.val)),
        "test": metrics(predict_rows(model, data.select(parts == 2))) if test_frac > 0 else None,
    }
    held_out = "test" if test_frac > 0 else "validation"
    warnings = part_warnings(figures[held_out], held_out, classes=tuple(int(c) for c in data.classes))
    for w in warnings:
        log.warning("%s", w)
    model = replace(model, info={**model.info, "metrics": figures, "warnings": warnings})
    return TrainResult(model=model, figures=figures, warnings=warnings)


