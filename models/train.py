"""Training the cascade with torch: seeded, early-stopped on validation, optionally in two worker processes.

Design choices (measured on Fontaine IIoT19 with whole links held out; see the report of issue 5):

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
- Speed (issue 19): a training step of one Table I network is Python and autograd overhead, not arithmetic. The
  networks of one depth and activation on one partition (a grid's widths and learning rates, an ensemble's members,
  and then their sigma heads) train as one stacked network (models.stacked); stacks, not networks, go to the
  worker processes. ``TrainConfig(scheme="legacy")`` (``oluc train --scheme legacy``) keeps the one-network loop.
"""

from __future__ import annotations

import copy
import hashlib
import importlib.metadata
import itertools
import logging
import math
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from multiprocessing import get_context
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from tqdm import tqdm

from calib.errors import InputError
from calib.measurement import UwbTable
from models.baselines import ConstantOffset, PmThreshold
from models.cascade import CascadeModel, Combine, Regressor, Target
from models.evaluate import Predictions, concat_predictions, metrics, predictions_from_output
from models.features import ALL_FEATURES, Domain, Standardizer, choose_features, feature_matrix, usable_rows
from models.infer import Mlp
from models.networks import MlpShape, build_mlp, mlp_from_torch
from models.splits import SplitKind, assign_parts, kfold
from models.stacked import StackedMlp, StackSettings, fit_stacked, seeded_nets

log = logging.getLogger(__name__)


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
    # "stacked": networks of one depth and activation on one partition train as one batched network (issue 19);
    # "legacy": one network at a time, the loop before it
    scheme: str = "stacked"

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


# --- data ---------------------------------------------------------------------------------------------------------


FAULT_WINDOW = 9       # rows of one link the running median of the bias is taken over
FAULT_THRESHOLD_M = 0.75


def isolated_faults(
    bias_m: NDArray[np.float64], group: NDArray, t_s: NDArray[np.float64] | None, *,
    window: int = FAULT_WINDOW, threshold_m: float = FAULT_THRESHOLD_M,
) -> NDArray[np.bool_]:
    """(N,) True where a range's bias is more than ``threshold_m`` off the running median of its link's
    ``window`` neighbours (in time order where ``t_s`` is given, else in row order).

    A DW1000 that locks onto a late path for one exchange (the gross outliers of walks, up to metres) gives a bias
    that no feature predicts; a squared loss fits it anyway, in whatever corner of the feature space it fell, and
    a few dozen of them made NBCANN predict metres of bias on LoS-looking inputs. A sustained NLoS stretch moves
    the running median with it and is kept.
    """
    b = np.asarray(bias_m, dtype=np.float64)
    _, code = np.unique(np.asarray(group).astype(str), return_inverse=True)
    out = np.zeros(len(b), dtype=bool)
    h = window // 2
    # one sort by (link, time or row) instead of a pass over all rows per link: links become contiguous runs
    order = np.lexsort((np.asarray(t_s), code) if t_s is not None else (np.arange(len(b)), code))
    starts = np.flatnonzero(np.r_[True, np.diff(code[order]) != 0, True])
    for a, e in zip(starts[:-1], starts[1:]):
        idx = order[a:e]
        if len(idx) < 3:
            continue
        padded = np.pad(b[idx], h, mode="edge")
        med = np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * h + 1), axis=1)
        out[idx] = np.abs(b[idx] - med) > threshold_m
    return out


MIN_CLASS_ROWS = 10
CLAMP_QUANTILE = 0.01  # a regressor's inputs are clamped to its class's [1 %, 99 %] training quantiles
# LaNANN's NLoS logit when the data has one class: p(LoS) = sigmoid(-logit) is 1 (or 0) to double precision.
ONE_CLASS_LOGIT = 40.0


@dataclass(frozen=True)
class Labelled:
    """Rows usable for training: every feature, the label and the truth present. Arrays (N,) or (N, F)."""

    table: UwbTable
    features: tuple[str, ...]
    x: NDArray[np.float64]
    nlos: NDArray[np.int8]
    bias_m: NDArray[np.float64]
    range_m: NDArray[np.float64]
    true_range_m: NDArray[np.float64]
    n_dropped: int

    @cached_property
    def fault(self) -> NDArray[np.bool_]:
        """(N,) True on an isolated fault (see :func:`isolated_faults`): left out of the regressors' rows."""
        return isolated_faults(self.bias_m, self.table.link_ids(), self.table.t_s if self.table.has("t") else None)

    @classmethod
    def of(cls, table: UwbTable, features: Sequence[str] | None = None) -> "Labelled":
        if len(table) == 0:
            raise InputError("no measurements to train on", path=table.source)
        feats = choose_features(table, features)
        x = feature_matrix(table, feats)
        ok = usable_rows(x) & (table.nlos >= 0) & np.isfinite(table.true_range_m)
        n_drop = int((~ok).sum())
        if n_drop:
            log.warning("%s: %d of %d row(s) lack a label, the truth or a feature: not used for training",
                        table.source or "data", n_drop, len(table))
        t = table.select(ok)
        lab = cls(t, feats, x[ok], t.nlos, t.bias_m, t.range_m, t.true_range_m, n_drop)
        counts = {name: int(np.sum(lab.nlos == c)) for c, name in ((0, "LoS"), (1, "NLoS"))}
        if all(n < MIN_CLASS_ROWS for n in counts.values()):
            raise InputError(f"training the cascade needs at least {MIN_CLASS_ROWS} labelled rows of a class; the "
                             f"data has {counts['LoS']} LoS and {counts['NLoS']} NLoS", path=table.source)
        if len(lab.classes) == 1:
            absent = "NLoS" if lab.classes == (0,) else "LoS"
            log.warning("%s: only %d %s row(s): no LaNANN is trained, the model calls every range %s",
                        table.source or "data", counts[absent], absent, "LoS" if absent == "NLoS" else "NLoS")
        return lab

    @property
    def classes(self) -> tuple[int, ...]:
        """The classes (0 LoS, 1 NLoS) with enough rows to train a regressor on."""
        return tuple(c for c in (0, 1) if int(np.sum(self.nlos == c)) >= MIN_CLASS_ROWS)

    def select(self, mask: NDArray) -> "Labelled":
        return Labelled(self.table.select(mask), self.features, self.x[mask], self.nlos[mask], self.bias_m[mask],
                        self.range_m[mask], self.true_range_m[mask], 0)

    def sha256(self) -> str:
        """Hash of what training saw: feature names and values, labels, truth and groups."""
        h = hashlib.sha256()
        h.update(",".join(self.features).encode())
        h.update(np.ascontiguousarray(self.x, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.nlos, dtype="i1").tobytes())
        h.update(np.ascontiguousarray(self.true_range_m, dtype="<f8").tobytes())
        h.update("\x1f".join(self.table.link_ids().astype(str).tolist()).encode())
        return h.hexdigest()


# --- one network --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FitReport:
    epochs: int
    best_epoch: int          # 0: the untrained start was best
    best_val_loss: float
    seconds: float


def _fit(
    net: nn.Module,
    loss_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x: torch.Tensor, y: torch.Tensor, xv: torch.Tensor, yv: torch.Tensor,
    cfg: NetConfig, *, seed: int, desc: str, progress: bool,
) -> FitReport:
    """Mini-batch Adam with early stopping; leaves ``net`` at its best validation loss."""
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    # the fused update is about a quarter cheaper per step than the default loop over parameters
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)

    def val_loss() -> float:
        net.eval()
        with torch.no_grad():
            return float(loss_fn(net(xv), yv))

    best = val_loss()
    best_state = copy.deepcopy(net.state_dict())
    best_epoch = 0
    n = x.shape[0]
    bs = cfg.batch_size
    patience = cfg.patience_epochs(n)
    epoch = 0
    bar = tqdm(range(1, cfg.max_epochs + 1), desc=desc, disable=not progress, leave=False, file=sys.stderr,
               unit="epoch")
    for epoch in bar:
        net.train()
        perm = torch.randperm(n, generator=gen)
        for s in range(0, n, bs):
            idx = perm[s: s + bs]
            xb = x[idx]
            if cfg.input_noise:
                xb = xb + cfg.input_noise * torch.randn(xb.shape, generator=gen)
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net(xb), y[idx])
            loss.backward()
            opt.step()
        v = val_loss()
        if not math.isfinite(v):
            break
        if v < best - 1e-7 * max(1.0, abs(best)):
            best, best_epoch = v, epoch
            best_state = copy.deepcopy(net.state_dict())
        elif epoch - best_epoch >= patience:
            break
        bar.set_postfix(val=f"{v:.4g}", best=best_epoch)
    bar.close()
    net.load_state_dict(best_state)
    net.eval()
    return FitReport(epochs=epoch, best_epoch=best_epoch, best_val_loss=best, seconds=time.perf_counter() - t0)


def _bce(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return nn.functional.binary_cross_entropy_with_logits(out[:, 0], y)


def _mse(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return nn.functional.mse_loss(out[:, 0], y)


def _gauss_nll(out: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    # out = log sigma; the NLL up to its constant
    s = out[:, 0]
    return torch.mean(s + 0.5 * r * r * torch.exp(-2.0 * s))


@dataclass(frozen=True)
class Job:
    """One network to train (a regressor job also trains its sigma head). Inputs are standardised."""

    name: str                 # "lanann", "lbcann", "nbcann"
    key: Any                  # the caller's tag (fold, grid point)
    cfg: NetConfig
    sigma_cfg: NetConfig | None
    x: NDArray[np.float32]
    y: NDArray[np.float32]
    xv: NDArray[np.float32]
    yv: NDArray[np.float32]
    seed: int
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


def _shrinkage(pred: torch.Tensor, target: torch.Tensor) -> float:
    """The factor in [0, 1] on a regressor's output (its correction relative to the class offset, which is 0 in
    standardised units) that fits the validation rows best: least squares, clipped."""
    dd = float(torch.dot(pred, pred))
    if dd < 1e-12 * len(pred):
        return 1.0  # the output is the offset itself: nothing to shrink
    return min(1.0, max(0.0, float(torch.dot(pred, target)) / dd))


def _widen(net: Mlp, cols: Sequence[int], n_in: int) -> Mlp:
    """The network on all ``n_in`` inputs, with zero weights from the ones it does not read."""
    if list(cols) == list(range(n_in)):
        return net
    w0 = np.zeros((n_in, net.weights[0].shape[1]))
    w0[list(cols)] = net.weights[0]
    return Mlp((w0,) + net.weights[1:], net.biases, net.activations)


def _clamped(net: Mlp, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> Mlp:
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


def _scale_output(net: Mlp, factor: float) -> Mlp:
    if factor == 1.0:
        return net
    return Mlp(net.weights[:-1] + (net.weights[-1] * factor,), net.biases[:-1] + (net.biases[-1] * factor,),
               net.activations)


def run_job(job: Job, progress: bool = False) -> JobResult:
    """Train one job in this process (single-threaded torch: the caller runs jobs side by side)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(job.seed)
        n_in = job.x.shape[1]
        cols = list(job.cols) if job.cols is not None else list(range(n_in))
        x, y = torch.from_numpy(np.ascontiguousarray(job.x[:, cols])), torch.from_numpy(job.y)
        xv, yv = torch.from_numpy(np.ascontiguousarray(job.xv[:, cols])), torch.from_numpy(job.yv)
        cfg = job.cfg
        shape = MlpShape(x.shape[1], cfg.layers, cfg.units, cfg.activation)
        classifier = job.name == "lanann"
        loss_fn = _bce if classifier else _mse
        members: list[nn.Module] = []
        reports: list[FitReport] = []
        for m in range(cfg.members):
            seed = job.seed + 1000 * m
            torch.manual_seed(seed)
            net = build_mlp(shape, zero_output=not classifier)
            desc = job.name if cfg.members == 1 else f"{job.name} {m + 1}/{cfg.members}"
            reports.append(_fit(net, loss_fn, x, y, xv, yv, cfg, seed=seed, desc=desc, progress=progress))
            members.append(net)

        def ens(inp: torch.Tensor) -> torch.Tensor:
            with torch.no_grad():
                return torch.stack([n(inp) for n in members]).mean(dim=0)

        nets = tuple(_widen(mlp_from_torch(n), cols, n_in) for n in members)
        if classifier:
            val_loss = float(loss_fn(ens(xv), yv))
            return JobResult(job.name, job.key, cfg, nets, None, 0.0, val_loss, tuple(reports), None, 1.0)
        shrink = _shrinkage(ens(xv)[:, 0], yv)
        nets = tuple(_scale_output(n, shrink) for n in nets)
        r, rv = y - shrink * ens(x)[:, 0], yv - shrink * ens(xv)[:, 0]
        val_loss = float(torch.mean(rv * rv))
        sc = job.sigma_cfg or SIGMA_DEFAULT
        torch.manual_seed(job.seed + 1)
        snet = build_mlp(MlpShape(x.shape[1], sc.layers, sc.units, sc.activation), zero_output=True)
        with torch.no_grad():
            snet[-1].bias.fill_(math.log(max(float(r.std()), 1e-6)))
        srep = _fit(snet, _gauss_nll, x, r, xv, rv, sc, seed=job.seed + 1, desc=job.name + " sigma",
                    progress=progress)
        with torch.no_grad():
            sv = torch.exp(snet(xv)[:, 0])
            scale = math.sqrt(float(torch.mean((rv / sv) ** 2)))
        sigma_net = _widen(mlp_from_torch(snet), cols, n_in)
        if job.clamp is not None:
            nets = tuple(_clamped(n, *job.clamp) for n in nets)
            sigma_net = _clamped(sigma_net, *job.clamp)
        return JobResult(job.name, job.key, cfg, nets, sigma_net, math.log(scale), val_loss, tuple(reports), srep,
                         shrink)
    finally:
        torch.set_num_threads(threads)


def _stack_key(j: Job) -> tuple:
    """Jobs with one key train as one stack: one network on one partition, settings that differ only in width,
    learning rate and weight decay (the grid's units and lr_factor axes, and an ensemble's members)."""
    c = j.cfg
    return (j.name, repr(j.key), j.seed, j.cols, j.sigma_cfg, c.layers, c.activation, c.batch_size, c.input_noise,
            c.max_epochs, c.patience, c.patience_rows)


def _stacks(jobs: Sequence[Job]) -> list[list[int]]:
    groups: dict[tuple, list[int]] = {}
    for i, j in enumerate(jobs):
        groups.setdefault(_stack_key(j), []).append(i)
    return list(groups.values())


def run_stack(jobs: Sequence[Job]) -> list[JobResult]:
    """Train jobs of one :func:`_stack_key` at once (single-threaded torch: the caller runs stacks side by side)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run_stack(jobs)
    finally:
        torch.set_num_threads(threads)


def _settings(cfgs: Sequence[NetConfig], n_train: int) -> StackSettings:
    c = cfgs[0]
    return StackSettings(tuple(k.lr for k in cfgs), tuple(k.weight_decay for k in cfgs), c.batch_size,
                         c.input_noise, c.max_epochs, c.patience_epochs(n_train))


def _run_stack(jobs: Sequence[Job]) -> list[JobResult]:
    j0 = jobs[0]
    n_in = j0.x.shape[1]
    cols = list(j0.cols) if j0.cols is not None else list(range(n_in))
    x, y = torch.from_numpy(np.ascontiguousarray(j0.x[:, cols])), torch.from_numpy(j0.y)
    xv, yv = torch.from_numpy(np.ascontiguousarray(j0.xv[:, cols])), torch.from_numpy(j0.yv)
    classifier = j0.name == "lanann"
    owner = [i for i, j in enumerate(jobs) for _ in range(j.cfg.members)]
    cfgs = [j.cfg for j in jobs for _ in range(j.cfg.members)]
    seeds = [j.seed + 1000 * m for j in jobs for m in range(j.cfg.members)]
    specs = [(x.shape[1], c.layers, c.units, c.activation) for c in cfgs]
    stack = StackedMlp(seeded_nets(specs, seeds, zero_output=not classifier), j0.cfg.activation)
    rep = fit_stacked(stack, "bce" if classifier else "mse", x, y, xv, yv,
                      _settings(cfgs, len(x)), seed=j0.seed)
    with torch.no_grad():
        out_t, out_v = stack.forward(x), stack.forward(xv)
    per_job = []
    for i, job in enumerate(jobs):
        ks = [k for k, o in enumerate(owner) if o == i]
        reports = tuple(FitReport(rep.epochs[k], rep.best_epoch[k], rep.best_val_loss[k], rep.seconds / len(owner))
                        for k in ks)
        nets = tuple(_widen(stack.member(k), cols, n_in) for k in ks)
        per_job.append((nets, reports, out_t[ks].mean(dim=0), out_v[ks].mean(dim=0)))
    if classifier:
        return [JobResult(j.name, j.key, j.cfg, nets, None, 0.0, float(_bce(ev.unsqueeze(1), yv)), reports, None, 1.0)
                for j, (nets, reports, _, ev) in zip(jobs, per_job)]
    shrink = [_shrinkage(ev, yv) for (_, _, _, ev) in per_job]
    r = torch.stack([y - s * et for s, (_, _, et, _) in zip(shrink, per_job)])
    rv = torch.stack([yv - s * ev for s, (_, _, _, ev) in zip(shrink, per_job)])
    sc = j0.sigma_cfg or SIGMA_DEFAULT
    snets = seeded_nets([(x.shape[1], sc.layers, sc.units, sc.activation)] * len(jobs), [j0.seed + 1] * len(jobs),
                        zero_output=True)
    with torch.no_grad():
        for net, res in zip(snets, r):
            net[-1].bias.fill_(math.log(max(float(res.std()), 1e-6)))
    sig = StackedMlp(snets, sc.activation)
    srep = fit_stacked(sig, "nll", x, r, xv, rv, _settings([sc] * len(jobs), len(x)), seed=j0.seed + 1)
    with torch.no_grad():
        sv = torch.exp(sig.forward(xv))
        scale = torch.sqrt(torch.mean((rv / sv) ** 2, dim=1))
    out = []
    for i, (job, (nets, reports, _, _)) in enumerate(zip(jobs, per_job)):
        nets = tuple(_scale_output(n, shrink[i]) for n in nets)
        sigma_net = _widen(sig.member(i), cols, n_in)
        if job.clamp is not None:
            nets = tuple(_clamped(n, *job.clamp) for n in nets)
            sigma_net = _clamped(sigma_net, *job.clamp)
        sr = FitReport(srep.epochs[i], srep.best_epoch[i], srep.best_val_loss[i], srep.seconds / len(jobs))
        out.append(JobResult(job.name, job.key, job.cfg, nets, sigma_net, math.log(float(scale[i])),
                             float(torch.mean(rv[i] * rv[i])), reports, sr, shrink[i]))
    return out


def run_jobs(jobs: Sequence[Job], *, workers: int = 1, progress: bool = False, desc: str = "training",
             scheme: str = "stacked") -> list[JobResult]:
    """Results in job order. ``scheme`` "stacked" trains the jobs of one :func:`_stack_key` as one stacked network
    (models.stacked); "legacy" trains each network alone (the loop before issue 19). ``workers > 1`` trains them in
    that many spawned processes (one torch thread each)."""
    if scheme not in SCHEMES:
        raise ValueError(f"unknown training scheme {scheme!r}, expected one of {SCHEMES}")
    if scheme == "legacy":
        units: list[list[int]] = [[i] for i in range(len(jobs))]
        fn: Callable[[list[Job]], list[JobResult]] = _run_alone
    else:
        units, fn = _stacks(jobs), run_stack
    results: list[JobResult | None] = [None] * len(jobs)
    if workers <= 1 or len(units) <= 1:
        for u in units:
            for i, r in zip(u, fn([jobs[i] for i in u])):
                results[i] = r
        return [r for r in results if r is not None]
    with ProcessPoolExecutor(max_workers=min(workers, len(units)), mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(fn, [jobs[i] for i in u]): u for u in units}
        bar = tqdm(total=len(jobs), desc=desc, disable=not progress, file=sys.stderr, unit="net")
        for fut in as_completed(futures):
            u = futures[fut]
            for i, r in zip(u, fut.result()):
                results[i] = r
            bar.update(len(u))
        bar.close()
    return [r for r in results if r is not None]


def _run_alone(jobs: list[Job]) -> list[JobResult]:
    return [run_job(j) for j in jobs]


# --- the cascade --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Prepared:
    """One train/validation partition, standardised, ready to become jobs."""

    std: Standardizer
    train: Labelled
    val: Labelled
    target_stats: Mapping[str, tuple[float, float]]   # class -> (mean, std) of the target on training rows

    @property
    def classes(self) -> tuple[int, ...]:
        return tuple(c for c, name in ((0, "los"), (1, "nlos")) if name in self.target_stats)


def prepare(data: Labelled, train_mask: NDArray, val_mask: NDArray, target: Target) -> Prepared:
    """Standardise on the training part. ``classes``: the classes the data holds (both, or one for one-class
    data: then only that class's regressor is trained)."""
    tr, va = data.select(train_mask), data.select(val_mask)
    classes = data.classes
    for part, name in ((tr, "training"), (va, "validation")):
        for c, cname in ((0, "LoS"), (1, "NLoS")):
            if c in classes and not np.any(part.nlos == c):
                raise InputError(f"the {name} part has no {cname} rows: too few links of that class to split")
    stats = {}
    for c, name in ((0, "los"), (1, "nlos")):
        if c not in classes:
            continue
        t = _target(tr, target)[(tr.nlos == c) & ~tr.fault]
        stats[name] = (float(t.mean()), float(max(t.std(), 1e-6)))
    return Prepared(Standardizer.fit(tr.x), tr, va, stats)


def _target(d: Labelled, target: Target) -> NDArray[np.float64]:
    return d.bias_m if target == "bias" else d.true_range_m


def make_jobs(p: Prepared, config: TrainConfig, *, seed: int, key: Any = None,
              nets: Mapping[str, Sequence[NetConfig]] | None = None) -> list[Job]:
    """Jobs for the three networks (several settings each when ``nets`` gives a grid)."""
    f32 = np.float32
    z, zv = p.std.transform(p.train.x).astype(f32), p.std.transform(p.val.x).astype(f32)
    jobs: list[Job] = []
    nets = nets or {n: [config.net(n)] for n in ("lanann", "lbcann", "nbcann")}
    for cfg in nets["lanann"] if len(p.classes) == 2 else ():
        jobs.append(Job("lanann", key, cfg, None, z, p.train.nlos.astype(f32), zv, p.val.nlos.astype(f32), seed,
                        _columns(cfg, p.train.features)))
    fault, fault_v = p.train.fault, p.val.fault
    for name, c, cls in (("lbcann", 0, "los"), ("nbcann", 1, "nlos")):
        if c not in p.classes:
            continue
        m, mv = (p.train.nlos == c) & ~fault, (p.val.nlos == c) & ~fault_v
        # A regressor sees only its class; on the other class's inputs (a misrouted range, or the mixture's share)
        # a ReLU net extrapolates linearly, metres off (NBCANN on the venue walks' LoS rows). Its inputs are
        # clamped to the central 98 % of its training rows, in training and after.
        lo, hi = np.quantile(z[m], CLAMP_QUANTILE, axis=0), np.quantile(z[m], 1.0 - CLAMP_QUANTILE, axis=0)
        zc, zvc = np.clip(z[m], lo, hi).astype(f32), np.clip(zv[mv], lo, hi).astype(f32)
        mean, sd = p.target_stats[cls]
        y = ((_target(p.train, config.target)[m] - mean) / sd).astype(f32)
        yv = ((_target(p.val, config.target)[mv] - mean) / sd).astype(f32)
        for cfg in nets[name]:
            jobs.append(Job(name, key, cfg, config.sigma, zc, y, zvc, yv, seed + (1 if c == 0 else 2),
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
    for name, cls, c in (("lbcann", "los", 0), ("nbcann", "nlos", 1)):
        if name not in results:
            continue
        res = results[name]
        mean, sd = p.target_stats[cls]
        val_rmse_std = math.sqrt(max(res.val_loss, 1e-12))
        if res.sigma_net is None:
            raise RuntimeError(f"{name} was trained without its sigma head")
        regs[cls] = Regressor(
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
        regs = {"los": regs[only], "nlos": regs[only]}
        logit = -ONE_CLASS_LOGIT if only == "los" else ONE_CLASS_LOGIT
        lanann = (Mlp((np.zeros((nf, 1)), np.zeros((1, 1))), (np.zeros(1), np.array([logit])), ("sigmoid",)),)
        info = {**info, "one_class": f"trained on {'LoS' if only == 'los' else 'NLoS'} rows only: every range is "
                                     f"called {'LoS' if only == 'los' else 'NLoS'}"}
    return CascadeModel(
        features=p.train.features,
        standardizer=p.std,
        lanann=lanann,
        regressors=regs,
        combine=config.combine,
        domain=Domain.of(baseline_rows.table, baseline_rows.x, baseline_rows.features),
        baselines={"constant_offset": offset.as_dict(), "pm_tuned_threshold_db": pm_tuned.threshold_db},
        info=dict(info),
    )


def _best(results: Iterable[JobResult]) -> dict[str, JobResult]:
    best: dict[str, JobResult] = {}
    for r in results:
        if r.name not in best or r.val_loss < best[r.name].val_loss:
            best[r.name] = r
    return best


def grid_configs(config: TrainConfig, grid: Mapping[str, Sequence[Any]] = DEFAULT_GRID) -> dict[str, list[NetConfig]]:
    """Every grid point for each network; keys: layers, units, activation, lr_factor and/or batch_size."""
    allowed = {"layers", "units", "activation", "lr_factor", "batch_size"}
    unknown = set(grid) - allowed
    if unknown:
        raise InputError(f"unknown grid key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    out: dict[str, list[NetConfig]] = {}
    for name in ("lanann", "lbcann", "nbcann"):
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


def versions() -> dict[str, str]:
    def ver(pkg: str) -> str:
        try:
            return importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            return "unknown"

    return {"oluc": ver("oluc"), "numpy": np.__version__, "torch": torch.__version__,
            "python": platform.python_version()}


def _fit_report(r: JobResult) -> dict:
    d = {"config": asdict(r.cfg), "epochs": [f.epochs for f in r.reports],
         "best_epoch": [f.best_epoch for f in r.reports], "val_loss": r.val_loss,
         "seconds": round(sum(f.seconds for f in r.reports), 3)}
    if r.sigma_report is not None:
        d["shrinkage"] = r.shrinkage
        d["sigma_epochs"] = r.sigma_report.epochs
        d["sigma_best_epoch"] = r.sigma_report.best_epoch
        d["sigma_calibration_factor"] = math.exp(r.log_sigma_scale)
    return d


def predict_rows(model: CascadeModel, rows: Labelled) -> Predictions:
    """Per-row predictions of a model (and its stored baselines) on labelled rows."""
    return predictions_from_output(model, model.predict(rows.x), rows.table)


@dataclass(frozen=True)
class TrainResult:
    model: CascadeModel
    figures: dict            # "train", "validation", "test" (test: None without a test part) -> metrics


def train_cascade(
    table: UwbTable,
    *,
    config: TrainConfig = TrainConfig(),
    split: SplitKind = "grouped",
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
        raise InputError(f"invalid split fractions: validation {val_frac}, test {test_frac}")
    fr = [1.0 - val_frac - test_frac, val_frac] + ([test_frac] if test_frac > 0 else [])
    parts = assign_parts(data.table, fr, kind=split, seed=seed)
    p = prepare(data, parts == 0, parts == 1, config.target)
    nets = grid_configs(config, grid) if grid is not None else None
    jobs = make_jobs(p, config, seed=seed, nets=nets)
    results = _best(run_jobs(jobs, workers=workers, progress=progress, desc="grid" if grid else "training",
                                 scheme=config.scheme))
    fit_rows = data.select(parts < 2)
    info = {
        "data_sha256": data.sha256(),
        "sources": [str(s) for s in sources] or ([table.source] if table.source else []),
        "rows": {"used": len(data.x), "dropped": data.n_dropped, "los": int(np.sum(data.nlos == 0)),
                 "nlos": int(np.sum(data.nlos == 1)), "groups": int(len(np.unique(data.table.link_ids()))),
                 "isolated_faults": int(data.fault.sum())},
        "split": {"kind": split, "seed": seed, "fractions": fr},
        "config": config.as_dict(),
        "grid": None if grid is None else {k: list(v) for k, v in grid.items()},
        "networks": {k: _fit_report(v) for k, v in results.items()},
        "versions": versions(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    model = assemble(p, results, config, baseline_rows=fit_rows, info=info)
    figures = {
        "train": metrics(predict_rows(model, p.train)),
        "validation": metrics(predict_rows(model, p.val)),
        "test": metrics(predict_rows(model, data.select(parts == 2))) if test_frac > 0 else None,
    }
    model = replace(model, info={**model.info, "metrics": figures})
    return TrainResult(model=model, figures=figures)


def cross_validate(
    table: UwbTable,
    *,
    k: int = 5,
    config: TrainConfig = TrainConfig(),
    split: SplitKind = "grouped",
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
        best = _best(r for r in results if r.key == f)
        model = assemble(preps[f], best, config, baseline_rows=data.select(folds != f), info={})
        pr = predict_rows(model, data.select(folds == f))
        preds.append(pr)
        per_fold.append(metrics(pr))
        fits.append({n: _fit_report(r) for n, r in best.items()})
    pooled = metrics(concat_predictions(preds))
    pooled.update({
        "cv": {"k": k, "split": split, "seed": seed, "inner_val_frac": inner_val_frac,
               "groups": int(len(np.unique(data.table.link_ids()))), "target": config.target},
        "folds": per_fold,
        "fits": fits,
    })
    return pooled


