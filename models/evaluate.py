"""Figures for ``oluc evaluate --json`` and ``oluc train --cv K --json`` (BRIEF sec. 3 and 4).

Everything is computed from per-row predictions (:class:`Predictions`), so cross-validation pools the held-out
rows of every fold and computes the figures once. Classes are the true labels; a figure that cannot be computed
(a class absent from the data) is ``None``.

Keys: ``n``, ``accuracy``, ``rmse_los_m``, ``rmse_nlos_m``, ``rmse_all_m`` (the cascade's corrected range under the
model's combine setting), ``raw_rmse_*``; beside them the routed (eq. 8) and mixture figures, each regressor on its
own true class (the paper's Table II: ``lbcann_rmse_los_m``, ``nbcann_rmse_nlos_m``), sigma calibration, and the
baselines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from calib.errors import ModelError
from calib.labelling.baselines import ConstantOffset, PmThreshold
from calib.records.measurement import UwbTable
from models.calibration import expected_calibration_error
from models.cascade import CascadeModel, CascadeOutput
from models.classes import LOS, NLOS


def rmse(err: NDArray[np.float64]) -> float | None:
    e = err[np.isfinite(err)]
    return float(math.sqrt(np.mean(e * e))) if len(e) else None


def _share(mask: NDArray[np.bool_]) -> float | None:
    return float(np.mean(mask)) if len(mask) else None


def sigma_calibration(err_m: NDArray[np.float64], sigma_m: NDArray[np.float64]) -> dict[str, float | int | None]:
    """Share of errors within 1 and 2 sigma (a Gaussian gives 0.683 and 0.954) and the mean Gaussian NLL."""
    ok = np.isfinite(err_m) & np.isfinite(sigma_m) & (sigma_m > 0)
    e, s = err_m[ok], sigma_m[ok]
    if not len(e):
        return {"n": 0, "within_1sigma": None, "within_2sigma": None, "nll": None, "mean_sigma_m": None}
    z = np.abs(e) / s
    nll = 0.5 * np.log(2.0 * np.pi * s * s) + 0.5 * z * z
    return {
        "n": int(len(e)),
        "within_1sigma": float(np.mean(z <= 1.0)),
        "within_2sigma": float(np.mean(z <= 2.0)),
        "nll": float(np.mean(nll)),
        "mean_sigma_m": float(np.mean(s)),
    }


@dataclass(frozen=True)
class Predictions:
    """Per-row inputs to the figures; every array (N,).

    nlos: true label (0/1, -1 unknown). offsets: baseline name -> predicted bias (m) to subtract from the raw range.
    pm_nlos: PM rule name -> predicted NLoS. pm_threshold_db: PM rule name -> its threshold (per fold in CV: the
    mean over folds).
    """

    range_m: NDArray[np.float64]
    true_range_m: NDArray[np.float64]
    nlos: NDArray[np.int8]
    out: CascadeOutput
    offsets: Mapping[str, NDArray[np.float64]]
    pm_nlos: Mapping[str, NDArray[np.bool_]]
    pm_threshold_db: Mapping[str, float]
    pm_db: NDArray[np.float64]


OFFSET_BASELINES = ("offset_class", "offset_class_anchor", "offset_anchor", "offset_class_lanann")


def baseline_predictions(
    *, offset: ConstantOffset, pm_tuned: PmThreshold, anchor: NDArray, nlos: NDArray, pm_db: NDArray,
    lanann_los: NDArray[np.bool_],
) -> tuple[dict[str, NDArray], dict[str, NDArray], dict[str, float]]:
    """Per-row baseline outputs. The class-wise offsets use the true label (an oracle) except
    ``offset_class_lanann``, which uses the cascade's own LoS/NLoS decision."""
    labelled = nlos >= 0
    true_cls = np.where(labelled, nlos, 0)
    offsets = {
        "offset_class": np.where(labelled, offset.offset_m(anchor, true_cls, per_anchor=False), np.nan),
        "offset_class_anchor": np.where(labelled, offset.offset_m(anchor, true_cls, per_anchor=True), np.nan),
        "offset_anchor": offset.offset_m(anchor, None, per_anchor=True),
        "offset_class_lanann": offset.offset_m(anchor, np.where(lanann_los, 0, 1), per_anchor=False),
    }
    fixed = PmThreshold.fixed()
    pm_nlos = {"pm_fixed": fixed.predict_nlos(pm_db), "pm_tuned": pm_tuned.predict_nlos(pm_db)}
    thr = {"pm_fixed": fixed.threshold_db, "pm_tuned": pm_tuned.threshold_db}
    return offsets, pm_nlos, thr


def predictions(model: CascadeModel, table: UwbTable, *, warn: bool = True) -> Predictions:
    """Run the model and its stored baselines on a labelled table (warning where it leaves the training domain)."""
    return predictions_from_output(model, model.predict_table(table, warn=warn), table)


def missing_baselines(model: CascadeModel) -> list[str]:
    """The stored baselines :func:`predictions_from_output` needs that the model lacks (a hand-made model file)."""
    return [k for k in ("constant_offset", "pm_tuned_threshold_db") if k not in model.baselines]


def predictions_from_output(model: CascadeModel, out: CascadeOutput, table: UwbTable) -> Predictions:
    """Per-row figures' inputs from the model's outputs on ``table`` and the baselines stored in the model."""
    missing = missing_baselines(model)
    if missing:
        raise ModelError(f"the model holds no baseline(s) {', '.join(missing)} to evaluate beside it "
                         f"(a model from `oluc train` has them)")
    offset = ConstantOffset.from_dict(model.baselines["constant_offset"])
    pm_tuned = PmThreshold(float(model.baselines["pm_tuned_threshold_db"]))
    offsets, pm_nlos, thr = baseline_predictions(
        offset=offset, pm_tuned=pm_tuned, anchor=table.anchor, nlos=table.nlos, pm_db=table.pm_db,
        lanann_los=out.is_los,
    )
    return Predictions(
        range_m=table.range_m, true_range_m=table.true_range_m, nlos=table.nlos, out=out,
        offsets=offsets, pm_nlos=pm_nlos, pm_threshold_db=thr, pm_db=table.pm_db,
    )


def concat_outputs(outs: Sequence[CascadeOutput]) -> CascadeOutput:
    names = [f for f in CascadeOutput.__dataclass_fields__ if f not in ("combine", "p_threshold")]
    return CascadeOutput(
        **{n: np.concatenate([getattr(o, n) for o in outs]) for n in names},
        combine=outs[0].combine, p_threshold=outs[0].p_threshold,
    )


def concat_predictions(preds: Sequence[Predictions]) -> Predictions:
    return Predictions(
        range_m=np.concatenate([p.range_m for p in preds]),
        true_range_m=np.concatenate([p.true_range_m for p in preds]),
        nlos=np.concatenate([p.nlos for p in preds]),
        out=concat_outputs([p.out for p in preds]),
        offsets={k: np.concatenate([p.offsets[k] for p in preds]) for k in preds[0].offsets},
        pm_nlos={k: np.concatenate([p.pm_nlos[k] for p in preds]) for k in preds[0].pm_nlos},
        pm_threshold_db={k: float(np.mean([p.pm_threshold_db[k] for p in preds])) for k in preds[0].pm_threshold_db},
        pm_db=np.concatenate([p.pm_db for p in preds]),
    )


def _class_rmse(err: NDArray, nlos: NDArray, prefix: str = "") -> dict[str, float | None]:
    return {
        f"{prefix}rmse_los_m": rmse(err[nlos == LOS]),
        f"{prefix}rmse_nlos_m": rmse(err[nlos == NLOS]),
        f"{prefix}rmse_all_m": rmse(err),
    }


def metrics(p: Predictions) -> dict:
    """The figures (see the module docstring) for the rows that have truth and every model feature."""
    o = p.out
    keep = np.isfinite(p.true_range_m) & np.isfinite(o.p_los)
    nlos = p.nlos[keep]
    truth = p.true_range_m[keep]
    raw = p.range_m[keep]
    labelled = nlos >= 0
    is_los, is_nlos = nlos == LOS, nlos == NLOS
    pred_los = o.is_los[keep]

    def err(r: NDArray) -> NDArray:
        return r[keep] - truth

    res: dict = {"n": int(keep.sum())}
    res["accuracy"] = _share((pred_los == is_los)[labelled])
    # expected calibration error of p(LoS) over ten bins (0: the share of LoS rows matches p in every bin)
    res["p_los_ece"] = expected_calibration_error(o.p_los[keep][labelled], is_los[labelled])
    res.update(_class_rmse(err(o.range_m), nlos))
    res.update(_class_rmse(raw - truth, nlos, "raw_"))
    res["combine"] = o.combine
    res["n_los"] = int(np.sum(is_los))
    res["n_nlos"] = int(np.sum(is_nlos))
    res["confusion"] = {
        "los_as_los": int(np.sum(is_los & pred_los)),
        "los_as_nlos": int(np.sum(is_los & ~pred_los)),
        "nlos_as_los": int(np.sum(is_nlos & pred_los)),
        "nlos_as_nlos": int(np.sum(is_nlos & ~pred_los)),
    }
    e_l = err(o.range_los_m)
    e_n = err(o.range_nlos_m)
    res["lbcann_rmse_los_m"] = rmse(e_l[is_los])
    res["nbcann_rmse_nlos_m"] = rmse(e_n[is_nlos])
    res["routed"] = _class_rmse(err(o.range_routed_m), nlos)
    res["mixture"] = _class_rmse(err(o.range_mix_m), nlos)
    res["sigma"] = {
        "corrected": sigma_calibration(err(o.range_m), o.sigma_m[keep]),
        "routed": sigma_calibration(err(o.range_routed_m), o.sigma_routed_m[keep]),
        "mixture": sigma_calibration(err(o.range_mix_m), o.sigma_mix_m[keep]),
        "lbcann_los": sigma_calibration(e_l[is_los], o.sigma_los_m[keep][is_los]),
        "nbcann_nlos": sigma_calibration(e_n[is_nlos], o.sigma_nlos_m[keep][is_nlos]),
    }
    base: dict = {}
    for name in OFFSET_BASELINES:
        base[name] = _class_rmse(err(p.range_m - p.offsets[name]), nlos)
    has_pm = np.isfinite(p.pm_db[keep])
    e_raw = raw - truth
    for name, called_nlos in p.pm_nlos.items():
        if not has_pm.any():
            base[name] = None
            continue
        c = called_nlos[keep][has_pm]
        y, e = nlos[has_pm], e_raw[has_pm]
        kept = ~c
        base[name] = {
            "threshold_db": p.pm_threshold_db[name],
            "n": int(has_pm.sum()),
            "accuracy": _share((c == (y == 1))[y >= 0]),
            "kept_share": _share(kept),
            "kept_rmse_los_m": rmse(e[kept & (y == 0)]),
            "kept_rmse_nlos_m": rmse(e[kept & (y == 1)]),
            "kept_rmse_all_m": rmse(e[kept]),
        }
    res["baselines"] = base
    return res
