"""Grid search: every grid point of each network's settings, and the best of the results on validation."""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import Any, Iterable, Mapping, Sequence

from calib.errors import ConfigError
from models.training.config import DEFAULT_GRID, NetConfig, TrainConfig
from models.training.jobs import ROLES, JobResult


def grid_configs(config: TrainConfig, grid: Mapping[str, Sequence[Any]] = DEFAULT_GRID) -> dict[str, list[NetConfig]]:
    """Every grid point for each network; keys: layers, units, activation, lr_factor and/or batch_size."""
    allowed = {"layers", "units", "activation", "lr_factor", "batch_size"}
    unknown = set(grid) - allowed
    if unknown:
        raise ConfigError(f"unknown grid key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    out: dict[str, list[NetConfig]] = {}
    for name in ROLES:
        base = config.net(name)
        axes = {k: list(grid.get(k, [None])) for k in ("layers", "units", "activation", "lr_factor", "batch_size")}
        cfgs = []
        for combo in itertools.product(*axes.values()):
            kw = dict(zip(axes, combo))
            cfgs.append(replace(
                base,
                layers=kw["layers"] or base.layers,
                units=kw["units"] or base.units,
                activation=kw["activation"] or base.activation,
                lr=base.lr * (kw["lr_factor"] or 1.0),
                batch_size=kw["batch_size"] or base.batch_size,
            ))
        out[name] = list(dict.fromkeys(cfgs))
    return out



def best_results(results: Iterable[JobResult]) -> dict[str, JobResult]:
    """The result of lowest validation loss per network."""
    best: dict[str, JobResult] = {}
    for r in results:
        if r.name not in best or r.val_loss < best[r.name].val_loss:
            best[r.name] = r
    return best
