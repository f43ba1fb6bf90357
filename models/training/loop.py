"""The torch loop: one network at a time, mini-batch Adam with early stopping on the validation loss.

The ``legacy`` scheme trains every job with :func:`run_job`; the default trains stacks (:mod:`models.training.stack`)."""

from __future__ import annotations

import copy
import math
import sys
import time
from typing import Callable

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from models.networks import MlpShape, build_mlp, mlp_from_torch, output_layer
from models.training.config import SIGMA_DEFAULT, NetConfig
from models.training.jobs import FitReport, Job, JobResult, clamped, scale_output, shrinkage, widen


def fit_net(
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


def bce(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return nn.functional.binary_cross_entropy_with_logits(out[:, 0], y)


def mse(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return nn.functional.mse_loss(out[:, 0], y)


def gauss_nll(out: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    # out = log sigma; the NLL up to its constant
    s = out[:, 0]
    return torch.mean(s + 0.5 * r * r * torch.exp(-2.0 * s))


def run_job(job: Job, progress: bool = False) -> JobResult:
    """Train one job in this process (single-threaded torch: the caller runs jobs side by side)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        n_in = job.x.shape[1]
        cols = list(job.cols) if job.cols is not None else list(range(n_in))
        x, y = torch.from_numpy(np.ascontiguousarray(job.x[:, cols])), torch.from_numpy(job.y)
        xv, yv = torch.from_numpy(np.ascontiguousarray(job.xv[:, cols])), torch.from_numpy(job.yv)
        cfg = job.cfg
        shape = MlpShape(x.shape[1], cfg.layers, cfg.units, cfg.activation)
        classifier = job.name == "lanann"
        loss_fn = bce if classifier else mse
        members: list[nn.Sequential] = []
        reports: list[FitReport] = []
        for m in range(cfg.members):
            seed = job.seeds.members[m]
            torch.manual_seed(seed)
            net = build_mlp(shape, zero_output=not classifier)
            desc = job.name if cfg.members == 1 else f"{job.name} {m + 1}/{cfg.members}"
            reports.append(fit_net(net, loss_fn, x, y, xv, yv, cfg, seed=seed, desc=desc, progress=progress))
            members.append(net)

        def ens(inp: torch.Tensor) -> torch.Tensor:
            with torch.no_grad():
                return torch.stack([n(inp) for n in members]).mean(dim=0)

        nets = tuple(widen(mlp_from_torch(n), cols, n_in) for n in members)
        if classifier:
            val_loss = float(loss_fn(ens(xv), yv))
            return JobResult(job.name, job.key, cfg, nets, None, 0.0, val_loss, tuple(reports), None, 1.0)
        shrink = shrinkage(ens(xv)[:, 0], yv)
        nets = tuple(scale_output(n, shrink) for n in nets)
        r, rv = y - shrink * ens(x)[:, 0], yv - shrink * ens(xv)[:, 0]
        val_loss = float(torch.mean(rv * rv))
        sc = job.sigma_cfg or SIGMA_DEFAULT
        torch.manual_seed(job.seeds.sigma)
        snet = build_mlp(MlpShape(x.shape[1], sc.layers, sc.units, sc.activation), zero_output=True)
        with torch.no_grad():
            output_layer(snet).bias.fill_(math.log(max(float(r.std()), 1e-6)))
        srep = fit_net(snet, gauss_nll, x, r, xv, rv, sc, seed=job.seeds.sigma, desc=job.name + " sigma",
                    progress=progress)
        with torch.no_grad():
            sv = torch.exp(snet(xv)[:, 0])
            scale = math.sqrt(float(torch.mean((rv / sv) ** 2)))
        sigma_net = widen(mlp_from_torch(snet), cols, n_in)
        if job.clamp is not None:
            nets = tuple(clamped(n, *job.clamp) for n in nets)
            sigma_net = clamped(sigma_net, *job.clamp)
        return JobResult(job.name, job.key, cfg, nets, sigma_net, math.log(scale), val_loss, tuple(reports), srep,
                         shrink)
    finally:
        torch.set_num_threads(threads)
