"""From labelled rows to a cascade: one partition standardised, its jobs, and the numpy cascade built from the
trained jobs with its baselines."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from calib.baselines import ConstantOffset, PmThreshold
from calib.errors import InputError
from models.cascade import CascadeModel, Regressor, Target
from models.classes import CLASSES, LOS, REGRESSOR_OF, RangeClass
from models.evaluate import Predictions, predictions_from_output
from models.features import Domain, Standardizer
from models.infer import Mlp
from models.training.calibrate import calibrate
from models.training.config import NetConfig, TrainConfig
from models.training.data import Labelled
from models.training.jobs import ROLES, Job, JobResult, network_seeds

log = logging.getLogger(__name__)

CLAMP_QUANTILE = 0.01  # a regressor's inputs are clamped to its class's [1 %, 99 %] training quantiles
# LaNANN's NLoS logit when the data has one class: p(LoS) = sigmoid(-logit) is 1 (or 0) to double precision.
ONE_CLASS_LOGIT = 40.0


@dataclass(frozen=True)
class Prepared:
    """One train/validation partition, standardised, ready to become jobs."""

    std: Standardizer
    train: Labelled
    val: Labelled
    target_stats: Mapping[RangeClass, tuple[float, float]]   # class -> (mean, std) of the target on training rows

    @property
    def classes(self) -> tuple[RangeClass, ...]:
        return tuple(c for c in CLASSES if c in self.target_stats)


def prepare(data: Labelled, train_mask: NDArray, val_mask: NDArray, target: Target) -> Prepared:
    """Standardise on the training part. ``classes``: the classes the data holds (both, or one for one-class
    data: then only that class's regressor is trained)."""
    tr, va = data.select(train_mask), data.select(val_mask)
    classes = data.classes
    for part, name in ((tr, "training"), (va, "validation")):
        for c in classes:
            if not np.any(part.nlos == c):
                raise InputError(f"the {name} part has no {c.label} rows: too few links of that class to split")
    stats = {}
    for c in classes:
        t = _target(tr, target)[(tr.nlos == c) & ~tr.fault]
        stats[c] = (float(t.mean()), float(max(t.std(), 1e-6)))
    return Prepared(Standardizer.fit(tr.x), tr, va, stats)


def _target(d: Labelled, target: Target) -> NDArray[np.float64]:
    return d.bias_m if target == "bias" else d.true_range_m


def make_jobs(p: Prepared, config: TrainConfig, *, seed: int, key: Any = None,
              nets: Mapping[str, Sequence[NetConfig]] | None = None) -> list[Job]:
    """Jobs for the three networks (several settings each when ``nets`` gives a grid)."""
    f32 = np.float32
    z, zv = p.std.transform(p.train.x).astype(f32), p.std.transform(p.val.x).astype(f32)
    jobs: list[Job] = []
    nets = nets or {n: [config.net(n)] for n in ROLES}
    for cfg in nets["lanann"] if len(p.classes) == 2 else ():
        jobs.append(Job("lanann", key, cfg, None, z, p.train.nlos.astype(f32), zv, p.val.nlos.astype(f32),
                        network_seeds(seed, "lanann", cfg.members), _columns(cfg, p.train.features)))
    fault, fault_v = p.train.fault, p.val.fault
    for c in p.classes:
        name = REGRESSOR_OF[c]
        m, mv = (p.train.nlos == c) & ~fault, (p.val.nlos == c) & ~fault_v
        # A regressor sees only its class; on the other class's inputs (a misrouted range, or the mixture's share)
        # a ReLU net extrapolates linearly, metres off (NBCANN on the venue walks' LoS rows). Its inputs are
        # clamped to the central 98 % of its training rows, in training and after.
        lo, hi = np.quantile(z[m], CLAMP_QUANTILE, axis=0), np.quantile(z[m], 1.0 - CLAMP_QUANTILE, axis=0)
        zc, zvc = np.clip(z[m], lo, hi).astype(f32), np.clip(zv[mv], lo, hi).astype(f32)
        mean, sd = p.target_stats[c]
        y = ((_target(p.train, config.target)[m] - mean) / sd).astype(f32)
        yv = ((_target(p.val, config.target)[mv] - mean) / sd).astype(f32)
        for cfg in nets[name]:
            jobs.append(Job(name, key, cfg, config.sigma, zc, y, zvc, yv, network_seeds(seed, name, cfg.members),
                            _columns(cfg, p.train.features), (lo.astype(np.float64), hi.astype(np.float64))))
    return jobs


def _columns(cfg: NetConfig, features: Sequence[str]) -> tuple[int, ...] | None:
    """Indices of the features a network reads; all of them when its ``inputs`` are absent from the model."""
    if cfg.inputs is None:
        return None
    cols = tuple(i for i, f in enumerate(features) if f in cfg.inputs)
    if not cols:
        log.warning("none of the inputs %s is among the features %s: the network reads all features",
                    list(cfg.inputs), list(features))
        return None
    return cols


def assemble(p: Prepared, results: Mapping[str, JobResult], config: TrainConfig, *,
             baseline_rows: Labelled, info: Mapping[str, Any]) -> CascadeModel:
    """A numpy cascade from trained jobs; the class sigmas are the regressors' validation RMSE.

    One-class data: LaNANN is a constant network that calls every range that class, and the absent class's slot
    holds the trained regressor too (the cascade has both; with p fixed the absent one never contributes)."""
    regs = {}
    for c in CLASSES:
        name = REGRESSOR_OF[c]
        if name not in results:
            continue
        res = results[name]
        mean, sd = p.target_stats[c]
        val_rmse_std = math.sqrt(max(res.val_loss, 1e-12))
        if res.sigma_net is None:
            raise RuntimeError(f"{name} was trained without its sigma head")
        regs[c.key] = Regressor(
            nets=res.nets, sigma_net=res.sigma_net, target=config.target, out_mean=mean, out_std=sd,
            log_sigma_offset=math.log(sd) + res.log_sigma_scale, sigma_m=val_rmse_std * sd,
        )
    offset = ConstantOffset.fit(baseline_rows.bias_m, baseline_rows.nlos, baseline_rows.table.anchor)
    pm_rows = np.isfinite(baseline_rows.table.pm_db)
    pm_tuned = (PmThreshold.tune(baseline_rows.table.pm_db[pm_rows], baseline_rows.nlos[pm_rows])
                if pm_rows.any() else PmThreshold.fixed())
    nf = len(p.train.features)
    if "lanann" in results:
        lanann = results["lanann"].nets
    else:
        (only,) = regs
        cls = RangeClass[only.upper()]
        regs = {c.key: regs[only] for c in CLASSES}
        logit = -ONE_CLASS_LOGIT if cls == LOS else ONE_CLASS_LOGIT
        lanann = (Mlp((np.zeros((nf, 1)), np.zeros((1, 1))), (np.zeros(1), np.array([logit])), ("sigmoid",)),)
        info = {**info, "one_class": f"trained on {cls.label} rows only: every range is called {cls.label}"}
    model = CascadeModel(
        features=p.train.features,
        standardizer=p.std,
        lanann=lanann,
        regressors=regs,
        combine=config.combine,
        domain=Domain.of(baseline_rows.table, baseline_rows.x, baseline_rows.features),
        baselines={"constant_offset": offset.as_dict(), "pm_tuned_threshold_db": pm_tuned.threshold_db},
        info=dict(info),
    )
    if "lanann" not in results:
        return model  # one class: p(LoS) is fixed, there is nothing to calibrate
    return calibrate(model, p.val, temperature=config.calibrate_p, guard=config.guard)


def predict_rows(model: CascadeModel, rows: Labelled) -> Predictions:
    """Per-row predictions of a model (and its stored baselines) on labelled rows."""
    return predictions_from_output(model, model.predict(rows.x), rows.table)
