"""Several small MLPs of one depth and activation trained at once, as one stacked (batched-matmul) network.

The Table I networks are so small (10 to 18 units, 4 inputs) that one mini-batch step of one network costs the
Python and autograd overhead of a few dozen torch calls, not arithmetic. Stacking M networks into (M, in, out)
weight blocks trains all of them for about the cost of one: the grid's settings of a network on one partition,
and an ensemble's members, share a stack. Narrower members are zero-padded to the widest one; a fixed mask keeps
the padding at zero (its gradient is zero and Adam's L2 term on a zero weight is zero).

Each member keeps its own initialisation (its seed's :func:`~models.networks.build_mlp`), learning rate, weight
decay, early stopping and best state; the members share the mini-batch schedule's random stream (one generator
per stack), each drawing its own permutation of the rows.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from models.infer import Mlp

_ACT: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "sigmoid": torch.sigmoid, "relu": torch.relu, "tanh": torch.tanh}

def _dact(name: str, a: torch.Tensor) -> torch.Tensor:
    """The activation's derivative from its output."""
    if name == "sigmoid":
        return a * (1.0 - a)
    if name == "tanh":
        return 1.0 - a * a
    return (a > 0).to(a.dtype)


# d loss / d output per row (the mean's 1/B applied by the caller), for the losses below
_DLOSS: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "bce": lambda o, y: torch.sigmoid(o) - y,
    "mse": lambda o, y: 2.0 * (o - y),
    "nll": lambda o, r: 1.0 - r * r * torch.exp(-2.0 * o),
}

# Per-member loss of a stacked output (M, B) against targets (M, B): shape (M,).
StackLoss = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def bce_per_member(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return nn.functional.binary_cross_entropy_with_logits(out, y, reduction="none").mean(dim=1)


def mse_per_member(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    d = out - y
    return (d * d).mean(dim=1)


def gauss_nll_per_member(out: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    # out = log sigma; the NLL up to its constant
    return (out + 0.5 * r * r * torch.exp(-2.0 * out)).mean(dim=1)


LOSSES: dict[str, StackLoss] = {"bce": bce_per_member, "mse": mse_per_member, "nll": gauss_nll_per_member}


@dataclass(frozen=True)
class StackReport:
    epochs: tuple[int, ...]
    best_epoch: tuple[int, ...]       # 0: the untrained start was best
    best_val_loss: tuple[float, ...]
    seconds: float                    # the whole stack's wall time


class StackedMlp:
    """M networks of ``layers`` hidden layers (widths ``units[m]``) as one flat parameter block (M, K).

    The flat block makes Adam a handful of whole-block operations with a per-member learning rate."""

    def __init__(self, nets: Sequence[nn.Sequential], activation: str) -> None:
        lins = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        depth = {len(ls) for ls in lins}
        if len(depth) != 1:
            raise ValueError("stacked networks need one depth")
        self.activation = activation
        self.m = len(nets)
        self.n_in = lins[0][0].in_features
        self.n_out = lins[0][-1].out_features
        self.units = tuple(ls[0].out_features for ls in lins)
        width = max(self.units)
        n_lin = len(lins[0])
        dims = [self.n_in] + [width] * (n_lin - 1) + [self.n_out]
        self.shapes = [(dims[i], dims[i + 1]) for i in range(n_lin)]
        self.offsets: list[tuple[int, int, int]] = []   # per layer: weight start, bias start, bias end
        k = 0
        for din, dout in self.shapes:
            self.offsets.append((k, k + din * dout, k + din * dout + dout))
            k += din * dout + dout
        p = torch.zeros(self.m, k)
        mask = torch.zeros(self.m, k)
        for i, ls in enumerate(lins):
            for (w0, b0, b1), (din, dout), lin in zip(self.offsets, self.shapes, ls):
                wt = lin.weight.detach().to(torch.float32).T   # (in, out) of this member
                blk = torch.zeros(din, dout)
                blk[: wt.shape[0], : wt.shape[1]] = wt
                mblk = torch.zeros(din, dout)
                mblk[: wt.shape[0], : wt.shape[1]] = 1.0
                p[i, w0:b0] = blk.reshape(-1)
                mask[i, w0:b0] = mblk.reshape(-1)
                p[i, b0: b0 + lin.out_features] = lin.bias.detach().to(torch.float32)
                mask[i, b0: b0 + lin.out_features] = 1.0
        self.params = p.requires_grad_(True)
        self.mask = mask

    def forward(self, x: torch.Tensor, params: torch.Tensor | None = None) -> torch.Tensor:
        """(M, N) outputs (first output unit) for inputs (M, N, F), or (N, F) shared by every member."""
        p = (self.params if params is None else params) * self.mask
        act = _ACT[self.activation]
        h = x if x.dim() == 3 else x.unsqueeze(0).expand(self.m, -1, -1)
        last = len(self.shapes) - 1
        for i, ((w0, b0, b1), (din, dout)) in enumerate(zip(self.offsets, self.shapes)):
            h = torch.bmm(h, p[:, w0:b0].view(self.m, din, dout)).add_(p[:, b0:b1].unsqueeze(1))
            if i < last:
                h = act(h)
        return h[:, :, 0]

    def gradient(self, x: torch.Tensor, y: torch.Tensor, loss: str) -> torch.Tensor:
        """(M, K) gradient of each member's mean ``loss`` on its batch x (M, B, F), targets y (M, B).

        Written out rather than taken by autograd: for networks this small the autograd engine's bookkeeping was
        a third of a training step."""
        with torch.no_grad():
            p = self.params * self.mask
            act = _ACT[self.activation]
            last = len(self.shapes) - 1
            ws = [p[:, w0:b0].view(self.m, din, dout) for (w0, b0, _), (din, dout) in zip(self.offsets, self.shapes)]
            outs = [x]
            h = x
            for i, (_, b0, b1) in enumerate(self.offsets):
                # bmm then the bias: about a third cheaper than baddbmm's broadcast bias at these sizes
                h = torch.bmm(h, ws[i]).add_(p[:, b0:b1].unsqueeze(1))
                if i < last:
                    h = act(h)
                    outs.append(h)
            dz = _DLOSS[loss](h[:, :, 0], y).unsqueeze(2) / x.shape[1]
            parts: list[torch.Tensor] = []
            for i in range(last, -1, -1):
                parts += [dz.sum(dim=1), torch.bmm(outs[i].transpose(1, 2), dz).reshape(self.m, -1)]
                if i > 0:
                    dz = torch.bmm(dz, ws[i].transpose(1, 2)) * _dact(self.activation, outs[i])
            return torch.cat(parts[::-1], dim=1).mul_(self.mask)

    def member(self, i: int, params: torch.Tensor | None = None) -> Mlp:
        """Member ``i`` as a numpy Mlp (float64), unpadded."""
        p = (self.params if params is None else params).detach()[i].to(torch.float64)
        u = self.units[i]
        weights, biases = [], []
        for j, ((w0, b0, b1), (din, dout)) in enumerate(zip(self.offsets, self.shapes)):
            rows = self.n_in if j == 0 else u
            cols = self.n_out if j == len(self.shapes) - 1 else u
            w = p[w0:b0].view(din, dout)[:rows, :cols]
            weights.append(w.numpy().copy())
            biases.append(p[b0:b1][:cols].numpy().copy())
        acts = (self.activation,) * (len(self.shapes) - 1)
        return Mlp(tuple(weights), tuple(biases), acts)


@dataclass(frozen=True)
class StackSettings:
    """What the members of a stack share (the schedule) and what each has (lr, weight decay)."""

    lr: tuple[float, ...]
    weight_decay: tuple[float, ...]
    batch_size: int
    input_noise: float
    max_epochs: int
    patience: int            # epochs without a better validation loss before a member stops


def _adam_step(p: torch.Tensor, g: torch.Tensor, state: dict, lr: torch.Tensor, wd: torch.Tensor) -> None:
    """torch.optim.Adam's update (L2 weight decay on the gradient, betas 0.9/0.999, eps 1e-8) with a per-member
    learning rate and weight decay: (M, 1) each."""
    b1, b2, eps = 0.9, 0.999, 1e-8
    state["t"] += 1
    t = state["t"]
    g = g + wd * p
    state["m"].lerp_(g, 1 - b1)
    state["v"].mul_(b2).addcmul_(g, g, value=1 - b2)
    denom = (state["v"].sqrt() / math.sqrt(1 - b2 ** t)).add_(eps)
    p.sub_((lr / (1 - b1 ** t)) * state["m"] / denom)


def fit_stacked(
    net: StackedMlp, loss: str,
    x: torch.Tensor, y: torch.Tensor, xv: torch.Tensor, yv: torch.Tensor,
    s: StackSettings, *, seed: int,
) -> StackReport:
    """Mini-batch Adam with per-member early stopping on the validation loss; leaves every member at its best.

    ``loss`` is "bce", "mse" or "nll" (see :data:`LOSSES`); ``x`` (N, F) is shared; ``y`` is (N,) shared or
    (M, N) per member (likewise ``yv``)."""
    loss_fn = LOSSES[loss]
    t0 = time.perf_counter()
    m, n = net.m, x.shape[0]
    gen = torch.Generator().manual_seed(seed)
    lr = torch.tensor(s.lr, dtype=torch.float32).unsqueeze(1)
    wd = torch.tensor(s.weight_decay, dtype=torch.float32).unsqueeze(1)
    p = net.params
    state = {"t": 0, "m": torch.zeros_like(p), "v": torch.zeros_like(p)}
    yv_m = yv if yv.dim() == 2 else yv.unsqueeze(0).expand(m, -1)
    y_m = y if y.dim() == 2 else y.unsqueeze(0).expand(m, -1)

    def val_loss() -> torch.Tensor:
        with torch.no_grad():
            return loss_fn(net.forward(xv), yv_m)

    best = val_loss().clone()
    best_p = p.detach().clone()
    best_epoch = torch.zeros(m, dtype=torch.long)
    stopped_at = torch.zeros(m, dtype=torch.long)    # 0: still running
    epoch = 0
    step_lr = lr.clone()
    for epoch in range(1, s.max_epochs + 1):
        # one permutation per member (randperm is several times cheaper than an argsort of (M, N) uniforms)
        perm = torch.stack([torch.randperm(n, generator=gen) for _ in range(m)])
        for a in range(0, n, s.batch_size):
            idx = perm[:, a: a + s.batch_size]
            xb = x[idx]
            if s.input_noise:
                xb = xb + s.input_noise * torch.randn(xb.shape, generator=gen)
            g = net.gradient(xb, torch.gather(y_m, 1, idx), loss)
            with torch.no_grad():
                _adam_step(p, g, state, step_lr, wd)
        v = val_loss()
        running = stopped_at == 0
        better = running & torch.isfinite(v) & (v < best - 1e-7 * torch.clamp(best.abs(), min=1.0))
        if bool(better.any()):
            best = torch.where(better, v, best)
            best_epoch = torch.where(better, torch.tensor(epoch), best_epoch)
            with torch.no_grad():
                best_p[better] = p.detach()[better]
        done = running & (~torch.isfinite(v) | (~better & (epoch - best_epoch >= s.patience)))
        stopped_at = torch.where(done, torch.tensor(epoch), stopped_at)
        # a stopped member is frozen: what the others still do cannot move it (nor blow it up)
        step_lr = torch.where((stopped_at == 0).unsqueeze(1), lr, torch.zeros_like(lr))
        if bool((stopped_at > 0).all()):
            break
    stopped_at = torch.where(stopped_at == 0, torch.tensor(epoch), stopped_at)
    with torch.no_grad():
        p.copy_(best_p)
    return StackReport(tuple(int(e) for e in stopped_at), tuple(int(e) for e in best_epoch),
                       tuple(float(b) for b in best), time.perf_counter() - t0)


def seeded_nets(shapes: Sequence[tuple[int, int, int, str]], seeds: Sequence[int], *, zero_output: bool
                ) -> list[nn.Sequential]:
    """build_mlp networks, each initialised from its own seed (what a network trained alone would start from)."""
    from models.networks import MlpShape, build_mlp

    out = []
    for (n_in, layers, units, act), seed in zip(shapes, seeds):
        torch.manual_seed(seed)
        out.append(build_mlp(MlpShape(n_in, layers, units, act), zero_output=zero_output))
    return out


def as_numpy(a: torch.Tensor) -> np.ndarray:
    return a.detach().to(torch.float64).numpy()
