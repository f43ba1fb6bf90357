"""Running jobs: in this process, or side by side in spawned worker processes (one torch thread each)."""

from __future__ import annotations

import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Callable, Sequence

from tqdm import tqdm

from models.training.config import SCHEMES
from models.training.jobs import Job, JobResult
from models.training.loop import run_job
from models.training.stack import run_stack


def stack_key(j: Job) -> tuple:
    """Jobs with one key train as one stack: one network on one partition, settings that differ only in width,
    learning rate and weight decay (the grid's units and lr_factor axes, and an ensemble's members)."""
    c = j.cfg
    return (j.name, repr(j.key), j.seeds, j.cols, j.sigma_cfg, c.layers, c.activation, c.batch_size, c.input_noise,
            c.max_epochs, c.patience, c.patience_rows)


def _stacks(jobs: Sequence[Job]) -> list[list[int]]:
    groups: dict[tuple, list[int]] = {}
    for i, j in enumerate(jobs):
        groups.setdefault(stack_key(j), []).append(i)
    return list(groups.values())


def run_jobs(jobs: Sequence[Job], *, workers: int = 1, progress: bool = False, desc: str = "training",
             scheme: str = "stacked") -> list[JobResult]:
    """Results in job order. ``scheme`` "stacked" trains the jobs of one :func:`stack_key` as one stacked network
    (models.stacked); "legacy" trains each network alone. ``workers > 1`` trains them in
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
