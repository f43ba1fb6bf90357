"""What a model file records about its training: library versions and each network's fit."""

from __future__ import annotations

import importlib.metadata
import math
import platform
from dataclasses import asdict

import numpy as np
import torch

from models.training.jobs import JobResult


def versions() -> dict[str, str]:
    def ver(pkg: str) -> str:
        try:
            return importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            return "unknown"

    return {"oluc": ver("oluc"), "numpy": np.__version__, "torch": torch.__version__,
            "python": platform.python_version()}


def fit_report(r: JobResult) -> dict:
    d = {"config": asdict(r.cfg), "epochs": [f.epochs for f in r.reports],
         "best_epoch": [f.best_epoch for f in r.reports], "val_loss": r.val_loss,
         "seconds": round(sum(f.seconds for f in r.reports), 3)}
    if r.sigma_report is not None:
        d["shrinkage"] = r.shrinkage
        d["sigma_epochs"] = r.sigma_report.epochs
        d["sigma_best_epoch"] = r.sigma_report.best_epoch
        d["sigma_calibration_factor"] = math.exp(r.log_sigma_scale)
    return d
