"""What a Dask worker runs for one (run, method): ``oluc localize`` and ``oluc score`` on one run.

The localize options come from ``oluc localize``'s own parser (its defaults, whatever they become) and go through
the same function it calls, :func:`app.commands.localize.compute_trajectory`; the score is computed the way
``oluc score TRAJ --truth truth.csv --site site.toml [--tag T]`` computes it (or ``--loop`` where the run has no
truth), on the trajectory read back from the CSV written, so the figures are the commands' to the last bit.

The model is loaded once per worker process (a cache keyed by path and content hash), not once per task. Every
output is written to a temporary file and renamed into place, and the record (which marks the task done) last.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import socket
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from app.batch.plan import RECORD_FORMAT, TaskSpec, file_sha256, split_method
from app.commands._common import json_safe
from calib.errors import ModelError, OlucError
from calib.io.atomic import write_text_atomic
from calib.io.site import read_site
from calib.io.trajectory import Trajectory, read_trajectory, write_trajectory, write_tum

if TYPE_CHECKING:
    from models.cascade import CascadeModel

SCORE_KEYS = ("n", "rmse_2d_m", "rmse_3d_m", "mean_2d_m", "p95_2d_m", "loop_closure_m")
# Per-estimate errors are kept for the report's distributions only; 0.1 mm is far below any figure it shows.
_ERR_DECIMALS = 4


@functools.lru_cache(maxsize=4)
def cached_model(path: str, sha256: str) -> CascadeModel:
    """The cascade at ``path``, loaded once per process for each content hash."""
    from models.artifact import load_model

    actual = file_sha256(Path(path))
    if actual != sha256:
        raise ModelError(f"{path}: the model file changed while the batch ran (hash {actual[:12]}, "
                         f"expected {sha256[:12]})")
    return load_model(path)


def localize_args(task: TaskSpec, out_csv: Path) -> argparse.Namespace:
    """The arguments ``oluc localize RUN --site S [--model M | --ann-fusion NET] --method E --out OUT`` parses
    to."""
    from app.commands import localize

    parser = argparse.ArgumentParser(prog="oluc")
    localize.register(parser.add_subparsers(dest="command"))
    correction, estimator = split_method(task.method)
    argv = ["localize", str(task.run.uwb), "--site", str(task.run.site), "--method", estimator, "--out", str(out_csv)]
    if correction == "oluc":
        argv += ["--model", str(task.model)]
    if task.ann_fusion is not None:
        argv += ["--ann-fusion", str(task.ann_fusion)]
    return parser.parse_args(argv)


def score_tags(est: Trajectory, task: TaskSpec, tags: list[str]) -> tuple[list[dict], dict[str, list[float]]]:
    """One score row per tag, and each tag's per-estimate 2-D errors (empty without truth)."""
    from fusion.metrics import position_errors, score

    truth = read_trajectory(task.run.truth) if task.run.truth is not None else None
    window = read_site(task.run.site).eval_window_s if truth is not None else None
    rows, errors = [], {}
    for tag in tags:
        e = est.for_tag(tag)
        # `oluc score` of a one-tag estimate takes the whole truth file, as `--tag` does not filter the truth.
        tr = truth.for_tag(tag) if truth is not None and est.tag is not None else truth
        s = score(e, tr, window_s=window, loop=tr is None)
        rows.append({"run": task.run.name, "method": task.method, "tag": tag, **s.as_dict()})
        err = position_errors(e, tr, window_s=window)[1] if tr is not None else np.zeros(0)
        errors[tag] = np.round(err, _ERR_DECIMALS).tolist()
    return rows, errors


class TaskError(OlucError):
    """A task's own error (bad input, a model that does not fit), carried back to the client as its message."""


def run_task(task: TaskSpec) -> dict:
    """Localize and score one (run, method); write its CSV, TUM and record; return the record.

    OLUC's errors come back as :class:`TaskError` raised afresh, without their ``__context__``: Dask pickles an
    exception with its chain (tblib), and a chain that refers back to itself (an error re-raised from the wrapper
    that held it) cannot be pickled, which would leave only the exception's repr."""
    try:
        return _run_task(task)
    except OlucError as exc:
        message = str(exc)
    raise TaskError(message)


def _run_task(task: TaskSpec) -> dict:
    from app.commands.localize import compute_trajectory

    t0, cpu0 = time.perf_counter(), time.process_time()
    task.out_dir.mkdir(parents=True, exist_ok=True)
    args = localize_args(task, task.csv_path)
    model = cached_model(str(task.model), task.model_sha256) if task.model is not None else None
    traj, info = compute_trajectory(args, model=model)
    write_trajectory(traj, task.csv_path)  # both atomic: the old file or the whole new one
    write_tum(traj, task.tum_path)
    rows, errors = score_tags(read_trajectory(task.csv_path), task, list(info["tags"]))
    record = json_safe({
        "format": RECORD_FORMAT, "key": task.key, "run": task.run.name, "method": task.method,
        "inputs": {"uwb": str(task.run.uwb), "site": str(task.run.site),
                   "truth": None if task.run.truth is None else str(task.run.truth),
                   "model": None if task.model is None else str(task.model),
                   **({"ann_fusion": str(task.ann_fusion)} if task.ann_fusion is not None else {})},
        "rows": rows, "err_2d_m": errors, "localize": info["tags"],
        "elapsed_s": time.perf_counter() - t0, "cpu_s": time.process_time() - cpu0, "host": socket.gethostname(), "pid": os.getpid(),
    })
    text = json.dumps(record, allow_nan=False)
    write_text_atomic(task.record_path, text + "\n")
    return record
