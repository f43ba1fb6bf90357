"""ANN fusion baseline (the paper's ref. [41]): a network that maps the UWB-RLS position to the mocap position.

It learns a position correction for one venue and its walks, from estimates paired with mocap truth; the paper
shows it does well on the walks it was trained on and worse than raw ranges on an unseen walk. Trained with torch;
the trained network is kept as numpy arrays so applying it needs no torch.

Horizontal only: the input and output are (x, y); z passes through (2-D tracking at a known height is the case
the paper evaluates, and with three anchors z is barely observable).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError, ModelError
from calib.io.atomic import atomic_file

log = logging.getLogger(__name__)

_FORMAT = "oluc-ann-fusion-1"


@dataclass(frozen=True)
class AnnFusionConfig:
    """hidden: sizes of the tanh hidden layers. The net predicts a correction added to its input (residual), so an
    untrained or unsure net stays near the RLS position."""

    hidden: tuple[int, ...] = (64, 64)
    epochs: int = 1000
    learning_rate: float = 5e-3
    weight_decay: float = 1e-5
    max_pairs: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise InputError("hidden layer sizes must be positive")
        if self.epochs < 1 or not self.learning_rate > 0 or self.weight_decay < 0 or self.max_pairs < 10:
            raise InputError("epochs >= 1, learning_rate > 0, weight_decay >= 0 and max_pairs >= 10 are required")


@dataclass(frozen=True, eq=False)
class AnnFusion:
    """A trained position-correction network. weights[i]: (in, out) float64; biases[i]: (out,). Inputs are
    standardised with x_mean_m / x_scale_m (2,); outputs are a correction in units of y_scale_m."""

    weights: tuple[NDArray[np.float64], ...]
    biases: tuple[NDArray[np.float64], ...]
    x_mean_m: NDArray[np.float64]
    x_scale_m: NDArray[np.float64]
    y_scale_m: float

    def correction_m(self, p_site: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 2) horizontal correction for positions (N, 3)."""
        h = (np.asarray(p_site, dtype=np.float64)[:, :2] - self.x_mean_m) / self.x_scale_m
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w + b
            if i < len(self.weights) - 1:
                h = np.tanh(h)
        return h * self.y_scale_m

    def predict(self, p_site: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) corrected positions, site frame; z unchanged."""
        p = np.array(p_site, dtype=np.float64, copy=True).reshape(-1, 3)
        p[:, :2] += self.correction_m(p)
        return p

    def save(self, path: str | Path) -> None:
        arrays = {f"w{i}": w for i, w in enumerate(self.weights)} | {f"b{i}": b for i, b in enumerate(self.biases)}
        p = Path(path)
        if p.suffix != ".npz":  # what np.savez does with a file name
            p = p.with_name(p.name + ".npz")
        with atomic_file(p, "wb") as fh:
            # float arrays only (no pickle); naming allow_pickle also keeps ``**arrays`` off that keyword
            np.savez(fh, allow_pickle=False, format=np.array(_FORMAT), n_layers=np.array(len(self.weights)),
                     x_mean_m=self.x_mean_m, x_scale_m=self.x_scale_m, y_scale_m=np.array(self.y_scale_m), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "AnnFusion":
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["format"]) != _FORMAT:
                    raise ModelError(f"{path}: not an ANN fusion model ({z['format']})")
                n = int(z["n_layers"])
                return cls(tuple(z[f"w{i}"] for i in range(n)), tuple(z[f"b{i}"] for i in range(n)),
                           z["x_mean_m"], z["x_scale_m"], float(z["y_scale_m"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ModelError(f"{path}: cannot read an ANN fusion model: {exc}") from None


def pair_with_truth(
    t_est_s: NDArray[np.float64], p_est_site: NDArray[np.float64], t_truth_s: NDArray[np.float64],
    p_truth_site: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Training pairs: estimates inside the truth span and the truth interpolated at their times."""
    inside = (t_est_s >= t_truth_s[0]) & (t_est_s <= t_truth_s[-1])
    truth = np.column_stack([np.interp(t_est_s[inside], t_truth_s, p_truth_site[:, k]) for k in range(3)])
    return np.asarray(p_est_site)[inside], truth


def train_ann_fusion(
    p_est_site: NDArray[np.float64], p_true_site: NDArray[np.float64], *, config: AnnFusionConfig = AnnFusionConfig()
) -> AnnFusion:
    """Fit the network on (estimate, truth) pairs, (N, 3) each, by full-batch Adam on the mean squared error
    (float32 in training; the kept weights are float64)."""
    import torch  # training only: applying a trained net needs numpy alone

    x = np.asarray(p_est_site, dtype=np.float64).reshape(-1, 3)[:, :2]
    y = np.asarray(p_true_site, dtype=np.float64).reshape(-1, 3)[:, :2]
    if len(x) != len(y) or len(x) < 10:
        raise InputError(f"ANN fusion needs at least 10 matched pairs, got {len(x)} and {len(y)}")
    if len(x) > config.max_pairs:
        # Positions at 10 Hz are near-duplicates of their neighbours: an even subsample loses little.
        keep = np.linspace(0, len(x) - 1, config.max_pairs).round().astype(np.int64)
        x, y = x[keep], y[keep]
    x_mean = x.mean(axis=0)
    x_scale = np.maximum(x.std(axis=0), 1e-3)
    d = y - x
    y_scale = float(max(np.sqrt(np.mean(d**2)), 1e-3))
    n_threads = torch.get_num_threads()
    # A net this small runs several times slower on two threads than on one (thread hand-offs dominate).
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            layers: list[torch.nn.Module] = []
            n_in = 2
            for h in config.hidden:
                layers += [torch.nn.Linear(n_in, h), torch.nn.Tanh()]
                n_in = h
            layers.append(torch.nn.Linear(n_in, 2))
            net = torch.nn.Sequential(*layers)
            xt = torch.from_numpy(((x - x_mean) / x_scale).astype(np.float32))
            yt = torch.from_numpy((d / y_scale).astype(np.float32))
            opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
            for _ in range(config.epochs):
                opt.zero_grad()
                loss = torch.mean((net(xt) - yt) ** 2)
                loss.backward()
                opt.step()
            lin = [m for m in net if isinstance(m, torch.nn.Linear)]
            weights = tuple(m.weight.detach().numpy().T.astype(np.float64) for m in lin)
            biases = tuple(m.bias.detach().numpy().astype(np.float64) for m in lin)
            final_loss = float(loss.detach())
    finally:
        torch.set_num_threads(n_threads)
    log.info("ANN fusion: %d pairs, final loss %.4f (scale %.3f m)", len(x), final_loss, y_scale)
    return AnnFusion(weights, biases, x_mean, x_scale, y_scale)
