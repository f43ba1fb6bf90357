"""``oluc batch`` on Dask (issue 17).

speed-up: N simulated walks (venue walks and the office loop, 1 minute each by default), every default method with
a model, on a local cluster of 1 and of 2 worker processes in one run; wall clock from the call to the summaries
written (cluster start included), median over the repeats. Target: 2 workers >= 1.7 x faster than 1. Also the
scheduler's overhead per task: the wall time of no-op tasks on the same kind of cluster, and the batch's wall time
not spent inside tasks, per task.

resume: N walks (2 minutes), `oluc batch --workers 2` twice as commands: each (run, method)'s figures against
`oluc localize` + `oluc score` (to 1e-9), and the second invocation's time against the first (target < 10 %).

    python bench/bench_batch.py [--mode speedup|resume] [--walks 48] [--minutes 1] [--repeats 1] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

from app.batch.engine import dask_client
from app.batch.run import run_batch
from app.cli import main as oluc_main
from calib.sim.run import simulate
from calib.sim.scenarios import scenario_names

SPEEDUP_TARGET = 1.7
RESUME_TARGET = 0.10
SCORE_KEYS = ("n", "rmse_2d_m", "rmse_3d_m", "mean_2d_m", "p95_2d_m", "loop_closure_m")
NOOP_TASKS = 200


def walk_names(n: int) -> list[str]:
    """``n`` scenarios cycling over the venue walks (3 walks x 3 repeats) and the office loop."""
    pool = [s for s in scenario_names() if s.startswith("venue-") and s[-1].isdigit()] + ["office-loop"]
    return [pool[k % len(pool)] for k in range(n)]


def make_walks(root: Path, n: int, *, minutes: float) -> list[Path]:
    out = []
    for k, name in enumerate(walk_names(n)):
        d = root / f"{k:02d}-{name}"
        simulate(name, d, seed=k, minutes=minutes)
        out.append(d)
    return out


def make_model(path: Path) -> Path:
    from models.artifact import save_model
    from models.synthetic import random_cascade

    save_model(random_cascade(seed=1), path)
    return path


def _oluc(argv: Sequence[object]) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = oluc_main([str(a) for a in argv])
    if rc != 0:
        raise RuntimeError(f"oluc {' '.join(map(str, argv))} exited {rc}")
    return buf.getvalue()


def command_figures(run: Path, method: str, traj: Path, *, model: Path | None = None) -> dict:
    """``oluc localize RUN --site RUN/site.toml [--model M] --method E --out TRAJ`` then ``oluc score TRAJ
    --truth RUN/truth.csv --site RUN/site.toml --json`` (``--loop`` where the run has no truth)."""
    correction, estimator = method.split("+", 1)
    argv: list[object] = ["localize", run, "--site", run / "site.toml", "--method", estimator, "--out", traj]
    if correction == "oluc":
        argv += ["--model", model]
    _oluc(argv)
    if (run / "truth.csv").exists():
        return json.loads(_oluc(["score", traj, "--truth", run / "truth.csv", "--site", run / "site.toml", "--json"]))
    return json.loads(_oluc(["score", traj, "--loop", "--json"]))


def max_difference(row: dict, expected: dict) -> float:
    """The largest |batch - command| over the score keys; inf where one is null and the other is not."""
    worst = 0.0
    for k in SCORE_KEYS:
        a, b = row[k], expected[k]
        if (a is None) != (b is None):
            return float("inf")
        if a is not None:
            worst = max(worst, abs(a - b))
    return worst


def scheduler_overhead_s(workers: int) -> dict:
    """Per task: the throughput cost of no-op tasks (``abs``, known to every worker) submitted at once, and one
    task's round trip."""
    with dask_client(workers=workers) as client:
        client.gather(client.map(abs, range(10), pure=False))  # warm-up: workers connected, function known
        t0 = time.perf_counter()
        client.gather(client.map(abs, range(NOOP_TASKS), pure=False))
        throughput = (time.perf_counter() - t0) / NOOP_TASKS
        trips = []
        for k in range(20):
            t1 = time.perf_counter()
            client.submit(abs, k, pure=False).result()
            trips.append(time.perf_counter() - t1)
    return {"per_task_s": throughput, "round_trip_median_s": statistics.median(trips)}


def time_batch(walks: list[Path], out: Path, *, model: Path, workers: int) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = run_batch([str(w) for w in walks], out, model=model, workers=workers, force=True,
                    progress_stream=io.StringIO())
    wall = time.perf_counter() - t0
    if res.failed:
        raise RuntimeError(f"tasks failed: {res.failed[:3]}")
    busy = sum(r["elapsed_s"] for r in res.records)
    return {"workers": workers, "wall_s": wall, "tasks": len(res.records), "task_s_sum": busy,
            "task_cpu_s_sum": sum(r["cpu_s"] for r in res.records),
            "outside_tasks_per_task_s": (wall * workers - busy) / len(res.records), "load_1min_before": load,
            "load_1min_after": os.getloadavg()[0]}


def speedup(args: argparse.Namespace, root: Path) -> dict:
    walks = make_walks(root / "walks", args.walks, minutes=args.minutes)
    model = make_model(root / "model.json")
    runs: dict[int, list[dict]] = {1: [], 2: []}
    for r in range(args.repeats):
        for n in (1, 2):
            runs[n].append(time_batch(walks, root / f"out-{n}-{r}", model=model, workers=n))
    med = {n: statistics.median(x["wall_s"] for x in v) for n, v in runs.items()}
    return {"mode": "speedup", "walks": args.walks, "minutes": args.minutes, "repeats": args.repeats,
            "cpus": os.cpu_count(), "runs": runs, "median_wall_s": med, "speedup": med[1] / med[2],
            "target": SPEEDUP_TARGET, "scheduler_overhead": scheduler_overhead_s(2)}


def _cli_batch(walks: list[Path], out: Path, model: Path) -> tuple[dict, float]:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "app.cli", "batch", *map(str, walks), "--out", str(out), "--model",
                        str(model), "--workers", "2", "--json"], env=env, capture_output=True, text=True, check=True)
    return json.loads(p.stdout), time.perf_counter() - t0


def resume(args: argparse.Namespace, root: Path) -> dict:
    walks = make_walks(root / "walks", args.walks, minutes=args.minutes)
    model = make_model(root / "model.json")
    first, t_first = _cli_batch(walks, root / "out", model)
    second, t_second = _cli_batch(walks, root / "out", model)
    by_name = {w.name: w for w in walks}
    diffs = [max_difference(row, command_figures(by_name[row["run"]], row["method"], root / "ref.csv", model=model))
             for row in first["runs"]]
    return {"mode": "resume", "walks": args.walks, "minutes": args.minutes, "tasks": len(first["runs"]),
            "failed": len(first["failed"]), "first_s": t_first, "second_s": t_second, "ratio": t_second / t_first,
            "second_skipped_tasks": len(second["skipped_tasks"]), "identical_runs": second["runs"] == first["runs"],
            "max_abs_difference": max(diffs), "target": RESUME_TARGET, "load_1min": os.getloadavg()[0]}


def _print(res: dict) -> None:
    if res["mode"] == "speedup":
        print(f"oluc batch, {res['walks']} walks of {res['minutes']:g} min, default methods with a model, "
              f"{res['cpus']} CPUs, median of {res['repeats']}")
        for n, v in res["runs"].items():
            x = v[len(v) // 2]
            print(f"  {n} worker{'s' if n > 1 else ' '}: {res['median_wall_s'][n]:7.1f} s wall, {x['tasks']} tasks, "
                  f"{x['task_s_sum']:.1f} s inside tasks ({x['task_cpu_s_sum']:.1f} s CPU), {x['outside_tasks_per_task_s'] * 1e3:.0f} ms per task "
                  f"outside them; load {x['load_1min_before']:.1f} -> {x['load_1min_after']:.1f}")
        so = res["scheduler_overhead"]
        print(f"  speed-up 2 vs 1: {res['speedup']:.2f} x (target >= {res['target']:g} x)")
        print(f"  scheduler overhead: {so['per_task_s'] * 1e3:.2f} ms per no-op task ({NOOP_TASKS} at once), "
              f"{so['round_trip_median_s'] * 1e3:.2f} ms one task's round trip")
    else:
        print(f"oluc batch --workers 2, {res['walks']} walks of {res['minutes']:g} min, {res['tasks']} tasks "
              f"({res['failed']} failed), load {res['load_1min']:.1f}")
        print(f"  first {res['first_s']:.1f} s, second {res['second_s']:.2f} s ({res['second_skipped_tasks']} skipped): "
              f"{100 * res['ratio']:.1f} % (target < {100 * res['target']:g} %)")
        print(f"  max |batch - localize+score| = {res['max_abs_difference']:.3g}; second summary identical: "
              f"{res['identical_runs']}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=("speedup", "resume"), default="speedup")
    p.add_argument("--walks", type=int, help="number of walks (default 48 for speedup, 12 for resume)")
    p.add_argument("--minutes", type=float, help="walk length (default 1 for speedup, 2 for resume)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = p.parse_args(argv)
    args.walks = args.walks or (48 if args.mode == "speedup" else 12)
    args.minutes = args.minutes or (1.0 if args.mode == "speedup" else 2.0)
    with tempfile.TemporaryDirectory(prefix="oluc-bench-batch-") as tmp:
        res = (speedup if args.mode == "speedup" else resume)(args, Path(tmp))
    if args.json:
        print(json.dumps(res))
    else:
        _print(res)
    if res["mode"] == "speedup":
        return 0 if res["speedup"] >= SPEEDUP_TARGET else 1
    ok = res["ratio"] < RESUME_TARGET and res["max_abs_difference"] <= 1e-9 and res["identical_runs"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
