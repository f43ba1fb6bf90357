"""Training settings: one network's hyperparameters (the paper's Table I names), the cascade's, the default grid."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

from models.cascade import Combine, Target
from models.features import ALL_FEATURES
from models.networks import MlpShape


@dataclass(frozen=True)
class NetConfig:
    """Hyperparameters of one network (the paper's Table I names, plus the regularisation used here)."""

    layers: int
    units: int
    activation: str
    lr: float
    batch_size: int
    weight_decay: float = 0.0
    input_noise: float = 0.0   # std of Gaussian noise added to the standardised inputs while training
    max_epochs: int = 300
    patience: int = 30         # epochs without a better validation loss before stopping ...
    patience_rows: int = 600_000  # ... but at most this many training rows' worth of epochs (at least 5 epochs)
    members: int = 1           # ensemble size: networks from different seeds whose outputs are averaged
    inputs: tuple[str, ...] | None = None  # features this network reads (None: all the model's features)

    def patience_epochs(self, n_train: int) -> int:
        """Patience for ``n_train`` rows: on large data one epoch holds many updates, so fewer epochs suffice."""
        return max(min(5, self.patience), min(self.patience, math.ceil(self.patience_rows / max(n_train, 1))))

    def __post_init__(self) -> None:
        MlpShape(1, self.layers, self.units, self.activation)  # validates the architecture
        if (self.lr <= 0 or self.batch_size < 1 or self.max_epochs < 1 or self.patience < 1 or self.members < 1
                or self.patience_rows < 1):
            raise ValueError(f"invalid training settings: {self}")
        if self.weight_decay < 0 or self.input_noise < 0:
            raise ValueError("weight_decay and input_noise must be >= 0")
        if self.inputs is not None and (not self.inputs or set(self.inputs) - set(ALL_FEATURES)):
            raise ValueError(f"inputs must be a non-empty subset of {ALL_FEATURES}, got {self.inputs}")


# Table I of the paper, with the regularisation that carries it across unseen links.
LANANN_DEFAULT = NetConfig(layers=2, units=10, activation="sigmoid", lr=0.05, batch_size=256, input_noise=0.2)
LBCANN_DEFAULT = NetConfig(layers=3, units=11, activation="relu", lr=0.025, batch_size=512, weight_decay=1e-3,
                           input_noise=0.2)
NBCANN_DEFAULT = NetConfig(layers=3, units=18, activation="relu", lr=0.025, batch_size=512, weight_decay=1e-3,
                           input_noise=0.2, members=2)
SIGMA_DEFAULT = NetConfig(layers=1, units=8, activation="tanh", lr=0.01, batch_size=1024, patience=20)


@dataclass(frozen=True)
class TrainConfig:
    lanann: NetConfig = LANANN_DEFAULT
    lbcann: NetConfig = LBCANN_DEFAULT
    nbcann: NetConfig = NBCANN_DEFAULT
    sigma: NetConfig = SIGMA_DEFAULT
    target: Target = "bias"
    # The mixture, not eq. (8)'s hard routing: a LoS range that LaNANN routes to NBCANN gets the whole NLoS
    # correction (on IIoT19's held-out links 18 % of LoS rows, at -0.3 m each), the mixture only its p-weighted share.
    combine: Combine = "mixture"
    features: tuple[str, ...] | None = None  # None: every default feature the data holds
    # "stacked": networks of one depth and activation on one partition train as one batched network;
    # "legacy": one network at a time, the loop before it
    scheme: str = "stacked"
    # temperature scaling of p(LoS) on the validation part (models.calibration)
    calibrate_p: bool = True
    # the mixture guard fitted on the validation part (models.guard): the combined output takes the NLoS share
    # only where it helped there, and not so much that LoS rows got worse than raw
    guard: bool = True

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"unknown training scheme {self.scheme!r}, expected one of {SCHEMES}")

    def net(self, name: str) -> NetConfig:
        return {"lanann": self.lanann, "lbcann": self.lbcann, "nbcann": self.nbcann}[name]

    def as_dict(self) -> dict:
        return asdict(self)


SCHEMES = ("stacked", "legacy")


# The default --grid: small on purpose (16 settings per network), around Table I.
DEFAULT_GRID: Mapping[str, Sequence[Any]] = {
    "layers": (2, 3),
    "units": (10, 18),
    "activation": ("sigmoid", "relu"),
    "lr_factor": (1.0, 0.2),   # times the network's Table I learning rate
}


