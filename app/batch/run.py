"""The library function behind ``oluc batch``: plan, skip what is done, run the rest on Dask, summarize."""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Sequence

from app.batch.engine import Outcome, Progress, dask_client, run_tasks
from app.batch.plan import TaskSpec, default_methods, discover_runs, finished_record, plan_tasks
from app.batch.summary import (
    batch_json,
    report_is_current,
    summary_rows,
    write_report,
    write_summary_csv,
    write_summary_json,
)
from calib.errors import InputError

if TYPE_CHECKING:
    from distributed import Client

log = logging.getLogger(__name__)


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        return os.cpu_count() or 1


@dataclass(frozen=True)
class BatchResult:
    """records: one per (run, method) that has results, in run then method order (reused and new alike)."""

    records: list[dict]
    skipped: list[tuple[str, str]]
    failed: list[dict]
    methods: tuple[str, ...]
    n_tasks: int
    elapsed_s: float

    def as_json(self) -> dict:
        return batch_json(self.records, self.skipped, self.failed)


def _execute(todo: Sequence[TaskSpec], *, client: Client | None, workers: int, scheduler: str | None,
             progress: Progress) -> Outcome:
    if client is not None:
        return run_tasks(client, todo, progress)
    with dask_client(workers=workers, scheduler=scheduler) as c:
        return run_tasks(c, todo, progress)


def write_outputs(out_dir: Path, result: BatchResult) -> None:
    write_summary_csv(summary_rows(result.records), out_dir / "summary.csv")
    write_summary_json(result.as_json(), out_dir / "summary.json")
    report = out_dir / "report.html"
    if not report_is_current(report, result.records, result.failed, result.methods):
        write_report(result.records, result.failed, result.methods, report)


def run_batch(
    patterns: Sequence[str], out_dir: Path, *, methods: Sequence[str] | None = None, model: Path | None = None,
    site: Path | None = None, workers: int | None = None, scheduler: str | None = None, force: bool = False,
    client: Client | None = None, progress_stream: IO[str] | None = None, bar: bool | None = None,
    ann_fusion: Path | None = None,
) -> BatchResult:
    """Localize and score every (run, method) not already done under ``out_dir``; write the summaries.

    client: an open Dask client to use (else a local cluster of ``workers`` processes, or ``scheduler``).
    ann_fusion: the trained ANN-fusion net the ann-fusion+ methods apply.
    """
    t0 = time.perf_counter()
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise InputError(f"must be at least 1, got {workers}", column="--workers")
    runs = discover_runs(patterns, site=site)
    chosen = tuple(dict.fromkeys(methods)) if methods else default_methods(has_model=model is not None)
    tasks = plan_tasks(runs, chosen, out_dir, model=model, ann_fusion=ann_fusion)
    done = {} if force else {t.record_path: rec for t in tasks if (rec := finished_record(t)) is not None}
    todo = [t for t in tasks if t.record_path not in done]
    log.info("%d tasks: %d done before, %d to run", len(tasks), len(done), len(todo))
    outcome = Outcome()
    if todo:
        progress = Progress(len(todo), stream=progress_stream, bar=bar)
        try:
            outcome = _execute(todo, client=client, workers=workers, scheduler=scheduler, progress=progress)
        finally:
            progress.close()
    new = {(r["run"], r["method"]): r for r in outcome.records}
    records = [rec for t in tasks if (rec := done.get(t.record_path) or new.get((t.run.name, t.method)))]
    skipped = [(t.run.name, t.method) for t in tasks if t.record_path in done]
    out_dir.mkdir(parents=True, exist_ok=True)
    result = BatchResult(records, skipped, outcome.failed, chosen, len(tasks), 0.0)
    write_outputs(out_dir, result)
    return dataclasses.replace(result, elapsed_s=time.perf_counter() - t0)
