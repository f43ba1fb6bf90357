"""What one network's training takes and gives (a job and its result), its seeds, and the edits to a trained
network that fold training decisions into its weights (input columns, the clamp box, the shrinkage factor)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from models.infer import Mlp
from models.training.config import NetConfig

# the cascade's networks, in the order their seeds are drawn
ROLES = ("lanann", "lbcann", "nbcann")


@dataclass(frozen=True)
class FitReport:
    epochs: int
    best_epoch: int          # 0: the untrained start was best
    best_val_loss: float
    seconds: float


@dataclass(frozen=True)
class NetSeeds:
    """The seeds of one network's training: the batch order, each ensemble member's start, the sigma head."""

    order: int
    members: tuple[int, ...]
    sigma: int


def network_seeds(seed: int, role: str, members: int) -> NetSeeds:
    """Independent seeds for ``role`` (one of :data:`ROLES`) under the run's ``seed``: one child of
    ``SeedSequence(seed)`` per role, split again into batch order, sigma head and members, so that no two
    networks (nor a network and another's sigma head) share a seed."""
    child = np.random.SeedSequence(seed).spawn(len(ROLES))[ROLES.index(role)]
    order, sigma, *mem = child.spawn(2 + members)
    return NetSeeds(_int(order), tuple(_int(m) for m in mem), _int(sigma))


def _int(ss: np.random.SeedSequence) -> int:
    # 31 bits: torch.manual_seed and numpy take it alike
    return int(ss.generate_state(1, np.uint32)[0] >> 1)


@dataclass(frozen=True)
class Job:
    """One network to train (a regressor job also trains its sigma head). Inputs are standardised."""

    name: str                 # one of ROLES
    key: Any                  # the caller's tag (fold, grid point)
    cfg: NetConfig
    sigma_cfg: NetConfig | None
    x: NDArray[np.float32]
    y: NDArray[np.float32]
    xv: NDArray[np.float32]
    yv: NDArray[np.float32]
    seeds: NetSeeds
    cols: tuple[int, ...] | None = None   # input columns the network reads (None: all)
    # regressors: the box (standardised units, (F,) each) the inputs were clamped to in training; the trained nets
    # get the same clamp as a first layer (None: no clamp)
    clamp: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None


@dataclass(frozen=True)
class JobResult:
    name: str
    key: Any
    cfg: NetConfig
    nets: tuple[Mlp, ...]     # the ensemble
    sigma_net: Mlp | None
    log_sigma_scale: float    # log of the validation calibration factor of the sigma head
    val_loss: float           # of the ensemble
    reports: tuple[FitReport, ...]
    sigma_report: FitReport | None
    shrinkage: float          # regressors: factor on the learned correction (1: kept as trained)


def shrinkage(pred: torch.Tensor, target: torch.Tensor) -> float:
    """The factor in [0, 1] on a regressor's output (its correction relative to the class offset, which is 0 in
    standardised units) that fits the validation rows best: least squares, clipped."""
    dd = float(torch.dot(pred, pred))
    if dd < 1e-12 * len(pred):
        return 1.0  # the output is the offset itself: nothing to shrink
    return min(1.0, max(0.0, float(torch.dot(pred, target)) / dd))


def widen(net: Mlp, cols: Sequence[int], n_in: int) -> Mlp:
    """The network on all ``n_in`` inputs, with zero weights from the ones it does not read."""
    if list(cols) == list(range(n_in)):
        return net
    w0 = np.zeros((n_in, net.weights[0].shape[1]))
    w0[list(cols)] = net.weights[0]
    return Mlp((w0,) + net.weights[1:], net.biases, net.activations)


def clamped(net: Mlp, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> Mlp:
    """``net`` on its inputs clamped to [lo, hi], as an Mlp: clip(z, lo, hi) = lo + relu(z - lo) - relu(z - hi) is
    a ReLU layer of two units per input whose linear read-out folds into the net's first layer. Every inference path (numpy,
    fused, C) then runs it unchanged."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    # only the inputs the net reads get clamp units: one it does not read keeps zero weights all the way
    used = np.flatnonzero(np.any(net.weights[0] != 0.0, axis=1))
    pick = np.eye(net.n_in)[:, used]
    w0 = np.hstack([pick, pick])
    b0 = np.concatenate([-lo[used], -hi[used]])
    w1 = np.vstack([net.weights[0][used], -net.weights[0][used]])
    b1 = net.biases[0] + lo @ net.weights[0]
    return Mlp((w0, w1) + net.weights[1:], (b0, b1) + net.biases[1:], ("relu",) + net.activations)


def scale_output(net: Mlp, factor: float) -> Mlp:
    if factor == 1.0:
        return net
    return Mlp(net.weights[:-1] + (net.weights[-1] * factor,), net.biases[:-1] + (net.biases[-1] * factor,),
               net.activations)
