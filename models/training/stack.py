"""Training the jobs of one stack key at once, as one stacked network (:mod:`models.stacked`): a step of one
small network is Python and autograd overhead, so the networks of one depth and activation on one partition (a grid's
widths and learning rates, an ensemble's members, then their sigma heads) share it."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from models.networks import output_layer
from models.stacked import StackedMlp, StackSettings, fit_stacked, seeded_nets
from models.training.config import SIGMA_DEFAULT, NetConfig
from models.training.jobs import FitReport, Job, JobResult, clamped, scale_output, shrinkage, widen
from models.training.loop import bce


def run_stack(jobs: Sequence[Job]) -> list[JobResult]:
    """Train jobs of one :func:`models.training.pool.stack_key` at once (single-threaded torch: the caller runs stacks side by side)."""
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
    seeds = [j.seeds.members[m] for j in jobs for m in range(j.cfg.members)]
    specs = [(x.shape[1], c.layers, c.units, c.activation) for c in cfgs]
    stack = StackedMlp(seeded_nets(specs, seeds, zero_output=not classifier), j0.cfg.activation)
    rep = fit_stacked(stack, "bce" if classifier else "mse", x, y, xv, yv,
                      _settings(cfgs, len(x)), seed=j0.seeds.order)
    with torch.no_grad():
        out_t, out_v = stack.forward(x), stack.forward(xv)
    per_job = []
    for i, job in enumerate(jobs):
        ks = [k for k, o in enumerate(owner) if o == i]
        reports = tuple(FitReport(rep.epochs[k], rep.best_epoch[k], rep.best_val_loss[k], rep.seconds / len(owner))
                        for k in ks)
        nets = tuple(widen(stack.member(k), cols, n_in) for k in ks)
        per_job.append((nets, reports, out_t[ks].mean(dim=0), out_v[ks].mean(dim=0)))
    if classifier:
        return [JobResult(j.name, j.key, j.cfg, nets, None, 0.0, float(bce(ev.unsqueeze(1), yv)), reports, None, 1.0)
                for j, (nets, reports, _, ev) in zip(jobs, per_job)]
    shrink = [shrinkage(ev, yv) for (_, _, _, ev) in per_job]
    r = torch.stack([y - s * et for s, (_, _, et, _) in zip(shrink, per_job)])
    rv = torch.stack([yv - s * ev for s, (_, _, _, ev) in zip(shrink, per_job)])
    sc = j0.sigma_cfg or SIGMA_DEFAULT
    snets = seeded_nets([(x.shape[1], sc.layers, sc.units, sc.activation)] * len(jobs), [j0.seeds.sigma] * len(jobs),
                        zero_output=True)
    with torch.no_grad():
        for net, res in zip(snets, r):
            output_layer(net).bias.fill_(math.log(max(float(res.std()), 1e-6)))
    sig = StackedMlp(snets, sc.activation)
    srep = fit_stacked(sig, "nll", x, r, xv, rv, _settings([sc] * len(jobs), len(x)), seed=j0.seeds.sigma)
    with torch.no_grad():
        sv = torch.exp(sig.forward(xv))
        scale = torch.sqrt(torch.mean((rv / sv) ** 2, dim=1))
    out = []
    for i, (job, (nets, reports, _, _)) in enumerate(zip(jobs, per_job)):
        nets = tuple(scale_output(n, shrink[i]) for n in nets)
        sigma_net = widen(sig.member(i), cols, n_in)
        if job.clamp is not None:
            nets = tuple(clamped(n, *job.clamp) for n in nets)
            sigma_net = clamped(sigma_net, *job.clamp)
        sr = FitReport(srep.epochs[i], srep.best_epoch[i], srep.best_val_loss[i], srep.seconds / len(jobs))
        out.append(JobResult(job.name, job.key, job.cfg, nets, sigma_net, math.log(float(scale[i])),
                             float(torch.mean(rv[i] * rv[i])), reports, sr, shrink[i]))
    return out
