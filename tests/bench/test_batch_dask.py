"""``oluc batch`` end to end on real Dask processes: a local cluster (``--workers 2``) and a scheduler with two
workers started by ``dask scheduler`` / ``dask worker`` on 127.0.0.1, one of which is killed mid-batch."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import pytest
from batch_support import assert_figures_equal, command_figures, make_walks
from live_support import stopped

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
DASK = Path(sys.executable).parent / "dask"
WALKS = ("venue-line-1", "venue-rectangle-2", "venue-lemniscate-3", "office-loop")


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def _batch(*args: object, timeout_s: float = 300) -> tuple[dict, float]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "app.cli", "batch", *map(str, args), "--json"], env=_env(), check=False,
                       capture_output=True, text=True, timeout=timeout_s)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout), time.perf_counter() - t0


@pytest.fixture(scope="module")
def walks(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return make_walks(tmp_path_factory.mktemp("walks"), WALKS, minutes=0.5)


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from models.artifact import save_model
    from models.synthetic import random_cascade

    p = tmp_path_factory.mktemp("model") / "m.json"
    save_model(random_cascade(seed=1), p)
    return p


@pytest.fixture(scope="module")
def local_batch(walks: list[Path], model: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("local") / "out"
    res, _ = _batch(*walks, "--out", out, "--model", model, "--workers", "2")
    return res, out


def test_local_cluster_equals_localize_and_score_then_skips_all(local_batch: tuple[dict, Path], walks: list[Path],
                                                                model: Path, tmp_path: Path) -> None:
    res, out = local_batch
    methods = ("oluc+rls", "oluc+gtsam", "raw+rls", "raw+gtsam")
    assert [(r["run"], r["method"]) for r in res["runs"]] == [(w.name, m) for w in walks for m in methods]
    assert res["failed"] == [] and res["skipped"] == []
    for row in res["runs"]:
        run = next(w for w in walks if w.name == row["run"])
        ref = tmp_path / f"{row['run']}-{row['method']}.csv"
        assert_figures_equal(row, command_figures(run, row["method"], ref, model=model))
        assert (out / row["run"] / f"{row['method']}.csv").read_bytes() == ref.read_bytes()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == res["runs"]
    again, _ = _batch(*walks, "--out", out, "--model", model, "--workers", "2")
    assert again["runs"] == res["runs"] and again["failed"] == []
    assert again["skipped_tasks"] == [{"run": w.name, "method": m} for w in walks for m in methods]


def test_local_cluster_listens_on_loopback_only_one_thread_per_process() -> None:
    import psutil

    from app.batch.engine import dask_client

    with dask_client(workers=2) as client:
        info = client.scheduler_info()
        procs = [psutil.Process(), *psutil.Process().children(recursive=True)]
        listening = [c.laddr for p in procs for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
    assert sorted(w["nthreads"] for w in info["workers"].values()) == [1, 1]
    assert len(procs) >= 3 and listening
    assert {a.ip for a in listening} == {"127.0.0.1"}, listening


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """``dask scheduler`` and two ``dask worker`` processes (no nanny: a killed worker stays dead) on 127.0.0.1."""
    from distributed import Client

    sched_file = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        p = subprocess.Popen([str(DASK), *args], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        procs.append(p)
        return p

    try:
        start("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file))
        for name in ("wA", "wB"):
            start("worker", "--scheduler-file", str(sched_file), "--host", "127.0.0.1", "--nthreads", "1",
                  "--no-nanny", "--no-dashboard", "--name", name)
        deadline = time.monotonic() + 60
        while not sched_file.exists():
            assert time.monotonic() < deadline, "dask scheduler did not start"
            time.sleep(0.1)
        with Client(scheduler_file=str(sched_file), timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
            address = c.scheduler.address
        yield address, procs[1:]
    finally:
        for p in reversed(procs):  # workers first: a scheduler gone first leaves them retrying to connect
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_scheduler_and_workers_give_the_same_summary_when_a_worker_dies(
        dask_cluster: tuple[str, list[subprocess.Popen]], local_batch: tuple[dict, Path], walks: list[Path],
        model: Path, tmp_path: Path) -> None:
    from distributed import Client

    from app.batch.task import cached_model

    address, (victim, survivor) = dask_cluster
    assert address.startswith("tcp://127.0.0.1:")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "app.cli", "batch", *map(str, walks), "--out", str(out), "--model", str(model),
           "--scheduler", address, "--json"]
    batch = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Kill worker A as soon as it has finished a task: it has taken the next one by then.
        deadline = time.monotonic() + 120
        while not any(json.loads(p.read_text())["pid"] == victim.pid for p in out.glob("*/*.json")):
            assert batch.poll() is None and time.monotonic() < deadline, "no task finished on worker A"
            time.sleep(0.05)
        os.killpg(victim.pid, signal.SIGKILL)
        stdout, stderr = batch.communicate(timeout=300)
    finally:
        if batch.poll() is None:
            batch.kill()
    assert batch.returncode == 0, stderr[-3000:]
    res = json.loads(stdout)
    assert res["failed"] == [] and res["runs"] == local_batch[0]["runs"]
    assert victim.poll() is not None and survivor.poll() is None
    # A result held only by the dead worker is computed again: every record may now be the survivor's.
    assert {json.loads(p.read_text())["pid"] for p in out.glob("*/*.json")} <= {victim.pid, survivor.pid}
    with Client(address, timeout=30) as c:
        loads = c.run(lambda: cached_model.cache_info().misses)
    assert list(loads.values()) == [1]  # the survivor loaded the model once for all its oluc+ tasks


def test_bench_runs_both_modes_on_a_small_case(capsys: pytest.CaptureFixture) -> None:
    from bench_support import load_bench

    bench = load_bench("bench_batch")
    bench.main(["--mode", "speedup", "--walks", "1", "--minutes", "0.5", "--json"])
    res = json.loads(capsys.readouterr().out)
    assert res["runs"]["1"][0]["tasks"] == 4 and res["speedup"] > 0
    assert 0 < res["scheduler_overhead"]["per_task_s"] < 1.0
    bench.main(["--mode", "resume", "--walks", "2", "--minutes", "0.5", "--json"])
    res = json.loads(capsys.readouterr().out)
    assert res["max_abs_difference"] <= 1e-9 and res["identical_runs"] and res["second_skipped_tasks"] == 8


def test_interrupted_batch_resumes_where_it_stopped(local_batch: tuple[dict, Path], walks: list[Path], model: Path,
                                                    tmp_path: Path) -> None:
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "app.cli", "batch", *map(str, walks), "--out", str(out), "--model", str(model),
           "--workers", "1"]
    batch = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    with stopped(batch):
        deadline = time.monotonic() + 120
        while len(list(out.glob("*/*.json"))) < 3:
            assert batch.poll() is None and time.monotonic() < deadline, "the batch did not get going"
            time.sleep(0.05)
        batch.send_signal(signal.SIGINT)
        _, stderr = batch.communicate(timeout=60)
    assert batch.returncode == 130, stderr[-2000:]
    assert not (out / "summary.json").exists()
    done = len(list(out.glob("*/*.json")))
    res, _ = _batch(*walks, "--out", out, "--model", model, "--workers", "2")
    assert len(res["skipped_tasks"]) == done >= 3 and res["runs"] == local_batch[0]["runs"]
