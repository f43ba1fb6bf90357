"""The batch's tasks on Dask: a local cluster (processes, one thread each, on 127.0.0.1, no dashboard) or an
existing scheduler, and the progress shown while they run.

A task whose worker dies is rescheduled by the scheduler on another worker (``distributed.scheduler.
allowed-failures``); a task that raises is retried once (``retries=1``); one that fails both times is reported with
its one-line error and the rest go on.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from dataclasses import dataclass, field
from typing import IO, TYPE_CHECKING, Iterator, Sequence

from app.batch.plan import TaskSpec
from app.batch.task import run_task
from calib.errors import OlucError

if TYPE_CHECKING:
    from distributed import Client

log = logging.getLogger(__name__)

TASK_RETRIES = 1
_CONNECT_TIMEOUT_S = 20


class SchedulerError(OlucError):
    """The Dask scheduler named by ``--scheduler`` cannot be reached."""


@contextlib.contextmanager
def dask_client(*, workers: int, scheduler: str | None = None) -> Iterator[Client]:
    """A client of ``scheduler`` (``tcp://HOST:PORT``), or of a local cluster of ``workers`` processes."""
    from distributed import Client, LocalCluster

    # distributed sets its loggers to INFO on import: keep them as quiet as the rest unless -v asked for more.
    logging.getLogger("distributed").setLevel(logging.getLogger().getEffectiveLevel())
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=_CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        with client:
            yield client
        return
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def one_line(exc: BaseException) -> str:
    """An exception as one line: OLUC's own errors by their message, others with their type."""
    text = " ".join(str(exc).split())
    if isinstance(exc, OlucError):
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class Progress:
    """Tasks done / total, failures and ETA: a tqdm bar on a terminal, otherwise one plain line per task."""

    def __init__(self, total: int, *, stream: IO[str] | None = None, bar: bool | None = None) -> None:
        self.total, self.done, self.failed = total, 0, 0
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.perf_counter()
        use_bar = self.stream.isatty() if bar is None else bar
        self._bar = None
        if use_bar:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit="task", desc="oluc batch", file=self.stream, dynamic_ncols=True)

    def eta_s(self) -> float | None:
        if self.done == 0:
            return None
        return (time.perf_counter() - self.t0) / self.done * (self.total - self.done)

    def update(self, task: TaskSpec, error: str | None) -> None:
        self.done += 1
        self.failed += error is not None
        if self._bar is not None:
            self._bar.set_postfix(failed=self.failed, refresh=False)
            self._bar.update(1)
            return
        eta = self.eta_s()
        status = "ok" if error is None else f"FAILED: {error}"
        self.stream.write(f"oluc batch: {self.done}/{self.total} {task.run.name} {task.method} {status}; "
                          f"{self.failed} failed, ETA {'-' if eta is None else f'{eta:.0f} s'}\n")
        self.stream.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


@dataclass
class Outcome:
    records: list[dict] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)


def run_tasks(client: Client, tasks: Sequence[TaskSpec], progress: Progress) -> Outcome:
    """Run every task on the cluster; return the records of those that finished and the failures."""
    from distributed import as_completed

    by_future = {
        client.submit(run_task, t, key=f"oluc-batch-{t.run.name}-{t.method}-{t.key[:12]}", pure=False,
                      retries=TASK_RETRIES): t
        for t in tasks
    }
    out = Outcome()
    for fut in as_completed(list(by_future)):
        task = by_future[fut]
        error = None
        if fut.status == "finished":
            out.records.append(fut.result())
        else:
            try:
                exc = fut.exception()
            except Exception as cancelled:  # noqa: BLE001 - a cancelled future raises instead of returning
                exc = cancelled
            error = one_line(exc)
            log.warning("%s %s failed: %s", task.run.name, task.method, error)
            out.failed.append({"run": task.run.name, "method": task.method, "error": error})
        progress.update(task, error)
        fut.release()
    return out
