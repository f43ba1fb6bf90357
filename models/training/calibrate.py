"""The last training step, on the validation part: temperature scaling of p(LoS), folded into LaNANN's output
layer (every inference path, the C export included, then runs it unchanged), and the mixture guard."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from models.calibration import fit_guard, fit_temperature
from models.cascade import CascadeModel
from models.training.data import Labelled
from models.training.jobs import scale_output


def nlos_logit(model: CascadeModel, x: np.ndarray) -> np.ndarray:
    """(N,) LaNANN's mean NLoS logit (float64) on raw features."""
    z = model.standardizer.transform(x)
    return np.mean([net.forward(z)[:, 0] for net in model.lanann], axis=0)


def calibrate(model: CascadeModel, val: Labelled, *, temperature: bool, guard: bool) -> CascadeModel:
    """``model`` with p(LoS) temperature-scaled and the guard fitted on ``val``; what was fitted goes to
    ``info["calibration"]``."""
    record: dict = {}
    if temperature:
        t = fit_temperature(nlos_logit(model, val.x), val.nlos)
        record["temperature"] = t
        if t != 1.0:
            model = replace(model, lanann=tuple(scale_output(n, 1.0 / t) for n in model.lanann))
    if guard and model.combine == "mixture":
        out = model.predict(val.x, exact=True)
        g = fit_guard(out.p_los, val.range_m - out.range_los_m, val.range_m - out.range_nlos_m, val.bias_m, val.nlos)
        record["guard"] = g.as_dict()
        model = replace(model, guard=g)
    return replace(model, info={**model.info, "calibration": record})
