"""Simulated walks for the ``oluc batch`` tests, and what ``oluc localize`` + ``oluc score`` give on them (the
benchmark's own helper, so that the test and bench/bench_batch.py check the same thing)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from bench_support import load_bench

from calib.sim.run import simulate

command_figures = load_bench("bench_batch").command_figures
max_difference = load_bench("bench_batch").max_difference


def make_walks(root: Path, names: Sequence[str], *, minutes: float, seed: int = 0) -> list[Path]:
    """One run directory per scenario name under ``root`` (a name may repeat: the seed then differs)."""
    out = []
    for k, name in enumerate(names):
        d = root / f"{name}-s{seed + k}"
        simulate(name, d, seed=seed + k, minutes=minutes)
        out.append(d)
    return out


def assert_figures_equal(row: dict, expected: dict, *, tol: float = 1e-9) -> None:
    assert max_difference(row, expected) <= tol, (row, expected)
