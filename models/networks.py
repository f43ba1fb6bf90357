"""Torch modules of the cascade and their conversion to and from the numpy :class:`~models.infer.Mlp`.

Only training, the benchmarks and the tests import this module; inference never needs torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import nn

from models.classes import CLASS_KEYS
from models.infer import ACTIVATIONS, Mlp

_TORCH_ACT = {"sigmoid": nn.Sigmoid, "relu": nn.ReLU, "tanh": nn.Tanh}


@dataclass(frozen=True)
class MlpShape:
    """Architecture of one network: ``layers`` hidden layers of ``units`` units with ``activation``."""

    n_in: int
    layers: int
    units: int
    activation: str
    n_out: int = 1

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation '{self.activation}', expected one of {ACTIVATIONS}")
        if self.layers < 1 or self.units < 1 or self.n_in < 1 or self.n_out < 1:
            raise ValueError(f"an MLP needs >= 1 input, hidden layer, unit and output: {self}")


def build_mlp(shape: MlpShape, *, zero_output: bool = False, dtype: torch.dtype = torch.float32) -> nn.Sequential:
    """Linear/activation stack; ``zero_output`` starts the output layer at zero (the network predicts 0)."""
    mods: list[nn.Module] = []
    d = shape.n_in
    for _ in range(shape.layers):
        mods += [nn.Linear(d, shape.units), _TORCH_ACT[shape.activation]()]
        d = shape.units
    out = nn.Linear(d, shape.n_out)
    if zero_output:
        nn.init.zeros_(out.weight)
        nn.init.zeros_(out.bias)
    mods.append(out)
    return nn.Sequential(*mods).to(dtype)


def output_layer(seq: nn.Sequential) -> nn.Linear:
    """The last Linear of a stack built by :func:`build_mlp`."""
    last = seq[-1]
    if not isinstance(last, nn.Linear):
        raise TypeError(f"a network built by build_mlp ends in a Linear, this one in {last!r}")
    return last


def mlp_from_torch(seq: nn.Sequential) -> Mlp:
    """Numpy copy (float64) of a Linear/activation stack built by :func:`build_mlp`."""
    weights: list[np.ndarray] = []
    biases: list[np.ndarray] = []
    acts: list[str] = []
    for m in seq:
        if isinstance(m, nn.Linear):
            weights.append(m.weight.detach().to(torch.float64).numpy().T.copy())
            biases.append(m.bias.detach().to(torch.float64).numpy().copy())
        else:
            name = next((k for k, v in _TORCH_ACT.items() if isinstance(m, v)), None)
            if name is None:
                raise ValueError(f"cannot convert module {m!r}")
            acts.append(name)
    return Mlp(weights=tuple(weights), biases=tuple(biases), activations=tuple(acts))


def torch_from_mlp(mlp: Mlp, *, dtype: torch.dtype = torch.float64) -> nn.Sequential:
    """Torch module computing the same function as ``mlp`` (for reference checks and benchmarks)."""
    mods: list[nn.Module] = []
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases)):
        lin = nn.Linear(w.shape[0], w.shape[1], dtype=dtype)
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(np.ascontiguousarray(w.T)))
            lin.bias.copy_(torch.from_numpy(b))
        mods.append(lin)
        if i < len(mlp.activations):
            mods.append(_TORCH_ACT[mlp.activations[i]]())
    return nn.Sequential(*mods).eval()


class Ensemble(nn.Module):
    """The mean output of several networks."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.members[0](x)
        for m in self.members[1:]:
            out = out + m(x)
        return out / len(self.members)


class TorchCascade(nn.Module):
    """The whole cascade in torch, eager: the reference the numpy path is checked and timed against.

    forward(x) takes (N, F) raw features and returns (N, 5): p(LoS), bias-free range of the LoS and the NLoS
    regressor, and their sigmas, all in metres.
    """

    def __init__(self, model, *, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        self.mean = nn.Parameter(torch.tensor(model.standardizer.mean, dtype=dtype), requires_grad=False)
        self.std = nn.Parameter(torch.tensor(model.standardizer.std, dtype=dtype), requires_grad=False)
        self.lanann = Ensemble([torch_from_mlp(m, dtype=dtype) for m in model.lanann])
        los, nlos = (model.regressors[c] for c in CLASS_KEYS)
        self.lbcann = Ensemble([torch_from_mlp(m, dtype=dtype) for m in los.nets])
        self.nbcann = Ensemble([torch_from_mlp(m, dtype=dtype) for m in nlos.nets])
        self.lsig = torch_from_mlp(los.sigma_net, dtype=dtype)
        self.nsig = torch_from_mlp(nlos.sigma_net, dtype=dtype)
        self.range_index = model.features.index("range_m")
        self.affine: Sequence[tuple[float, float, float, bool]] = [
            (r.out_std, r.out_mean, r.log_sigma_offset, r.target == "bias") for r in (los, nlos)
        ]

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.mean) / self.std
        p_los = torch.sigmoid(-self.lanann(z)[:, 0])
        raw = x[:, self.range_index]
        cols = [p_los]
        sig = []
        for net, snet, (scale, offset, log_off, is_bias) in (
            (self.lbcann, self.lsig, self.affine[0]), (self.nbcann, self.nsig, self.affine[1])
        ):
            y = net(z)[:, 0] * scale + offset
            cols.append(raw - y if is_bias else y)
            sig.append(torch.exp(snet(z)[:, 0] + log_off))
        return torch.stack(cols + sig, dim=1)
