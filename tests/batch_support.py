"""Simulated walks for the ``oluc batch`` tests, and what ``oluc localize`` + ``oluc score`` give on them."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Sequence

from app.cli import main
from calib.sim.run import simulate

SCORE_KEYS = ("n", "rmse_2d_m", "rmse_3d_m", "mean_2d_m", "p95_2d_m", "loop_closure_m")


def make_walks(root: Path, names: Sequence[str], *, minutes: float, seed: int = 0) -> list[Path]:
    """One run directory per scenario name under ``root`` (a name may repeat: the seed then differs)."""
    out = []
    for k, name in enumerate(names):
        d = root / f"{name}-s{seed + k}"
        simulate(name, d, seed=seed + k, minutes=minutes)
        out.append(d)
    return out


def _oluc(argv: Sequence[str]) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main([str(a) for a in argv])
    if rc != 0:
        raise AssertionError(f"oluc {' '.join(map(str, argv))} exited {rc}")
    return buf.getvalue()


def command_figures(run: Path, method: str, traj: Path, *, model: Path | None = None,
                    tag: str | None = None) -> dict:
    """``oluc localize RUN --site RUN/site.toml [--model M] --method E --out TRAJ`` then ``oluc score TRAJ
    --truth RUN/truth.csv --site RUN/site.toml --json`` (``--loop`` without truth): the score keys."""
    correction, estimator = method.split("+", 1)
    argv = ["localize", run, "--site", run / "site.toml", "--method", estimator, "--out", traj]
    if correction == "oluc":
        argv += ["--model", model]
    _oluc(argv)
    if (run / "truth.csv").exists():
        score = ["score", traj, "--truth", run / "truth.csv", "--site", run / "site.toml", "--json"]
    else:
        score = ["score", traj, "--loop", "--json"]
    if tag is not None:
        score += ["--tag", tag]
    return json.loads(_oluc(score))


def assert_figures_equal(row: dict, expected: dict, *, tol: float = 1e-9) -> None:
    for k in SCORE_KEYS:
        a, b = row[k], expected[k]
        if a is None or b is None:
            assert a is None and b is None, (k, row, expected)
        else:
            assert abs(a - b) <= tol, (k, a, b, row["run"], row["method"])
