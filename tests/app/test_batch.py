"""``oluc batch`` without a cluster of processes: planning, content-hash skipping, the worker function against the
commands it stands for, retries and failures on an in-process Dask cluster, the summaries and the report."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
from batch_support import assert_figures_equal, command_figures, make_walks

from app.batch import engine
from app.batch.engine import Progress, one_line
from app.batch.plan import (
    TaskSpec,
    default_methods,
    discover_runs,
    finished_record,
    method_names,
    plan_tasks,
    split_method,
)
from app.batch.run import run_batch
from app.batch.summary import batch_json, write_report, write_summary_csv
from app.batch.task import cached_model, run_task
from app.cli import main
from calib.errors import InputError, ModelError
from calib.io.trajectory import read_trajectory
from fusion.estimators import METHODS


@pytest.fixture(scope="module")
def walks(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two half-minute walks: a venue walk (truth) and the office loop."""
    return make_walks(tmp_path_factory.mktemp("walks"), ["venue-line-1", "office-loop"], minutes=0.5)


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from models.artifact import save_model
    from models.synthetic import random_cascade

    p = tmp_path_factory.mktemp("model") / "m.json"
    save_model(random_cascade(seed=1), p)
    return p


def _fake_run(d: Path, *, site: bool = True, truth: bool = False, uwb: str = "uwb.csv") -> Path:
    d.mkdir(parents=True)
    (d / uwb).write_text("t,anchor,range_m\n0.0,A1,1.0\n")
    if site:
        (d / "site.toml").write_text('[anchors]\nA1 = [0.0, 0.0, 1.0]\n')
    if truth:
        (d / "truth.csv").write_text("t,x,y,z\n0,0,0,0\n1,0,0,0\n")
    return d


def test_methods_are_correction_plus_every_localize_estimator() -> None:
    assert set(method_names()) == {f"{c}+{e}" for c in ("raw", "oluc", "ann-fusion") for e in METHODS}
    assert default_methods(has_model=True) == ("oluc+rls", "oluc+gtsam", "raw+rls", "raw+gtsam")
    assert default_methods(has_model=False) == ("raw+rls", "raw+gtsam")
    assert split_method("oluc+gtsam-fixed-lag") == ("oluc", "gtsam-fixed-lag")
    with pytest.raises(ValueError):
        split_method("gtsam")


def test_discover_runs_globs_files_and_errors(tmp_path: Path) -> None:
    a = _fake_run(tmp_path / "arch" / "a", truth=True)
    _fake_run(tmp_path / "arch" / "b", uwb="uwb.log")
    (tmp_path / "arch" / "notes").mkdir()  # a glob's non-run match is skipped
    (tmp_path / "arch" / "README.md").write_text("x")
    runs = discover_runs([str(tmp_path / "arch" / "*"), str(a)])  # a named twice: once
    assert [r.name for r in runs] == ["a", "b"]
    assert runs[0].truth == a / "truth.csv" and runs[1].truth is None and runs[1].uwb.name == "uwb.log"
    rec = tmp_path / "walk7.uwb.log"
    rec.write_text("")
    with pytest.raises(InputError, match="needs --site"):
        discover_runs([str(rec)])
    (r,) = discover_runs([str(rec)], site=a / "site.toml")
    assert (r.name, r.site, r.truth) == ("walk7", a / "site.toml", None)
    with pytest.raises(InputError, match="no such file"):
        discover_runs([str(tmp_path / "missing")])
    with pytest.raises(InputError, match="matches"):
        discover_runs([str(tmp_path / "nothing*")])
    with pytest.raises(InputError, match="neither a run directory"):
        discover_runs([str(tmp_path / "arch" / "notes")])
    with pytest.raises(InputError, match="no site.toml"):
        discover_runs([str(_fake_run(tmp_path / "nosite", site=False))])
    _fake_run(tmp_path / "other" / "a")
    with pytest.raises(InputError, match="two runs are called 'a'"):
        discover_runs([str(a), str(tmp_path / "other" / "a")])


def test_task_key_follows_inputs_and_model(tmp_path: Path) -> None:
    run = _fake_run(tmp_path / "r", truth=True)
    model = tmp_path / "m.json"
    model.write_text("{}")
    methods = ("oluc+rls", "raw+rls")

    def keys() -> dict[str, str]:
        return {t.method: t.key for t in plan_tasks(discover_runs([str(run)]), methods, tmp_path / "o", model=model)}

    k0 = keys()
    assert k0 == keys() and len(set(k0.values())) == 2
    model.write_text("{ }")
    k1 = keys()
    assert k1["raw+rls"] == k0["raw+rls"] and k1["oluc+rls"] != k0["oluc+rls"]
    for name in ("uwb.csv", "site.toml", "truth.csv"):
        before = keys()
        with open(run / name, "a") as f:
            f.write("\n")
        after = keys()
        assert all(after[m] != before[m] for m in methods), name
    with pytest.raises(InputError, match="need the cascade"):
        plan_tasks(discover_runs([str(run)]), methods, tmp_path / "o")


def test_finished_record_needs_matching_key_and_outputs(tmp_path: Path) -> None:
    (task,) = plan_tasks(discover_runs([str(_fake_run(tmp_path / "r"))]), ["raw+rls"], tmp_path / "o")
    task.out_dir.mkdir(parents=True)
    assert finished_record(task) is None
    task.record_path.write_text(json.dumps({"key": task.key, "rows": []}))
    assert finished_record(task) is None  # the trajectory files are missing
    task.csv_path.write_text("t,x,y,z\n")
    task.tum_path.write_text("")
    assert finished_record(task) == {"key": task.key, "rows": []}
    task.record_path.write_text(json.dumps({"key": "0" * 64, "rows": []}))
    assert finished_record(task) is None
    task.record_path.write_text('{"key": "')  # torn by a crash: run it again
    assert finished_record(task) is None


@pytest.mark.parametrize("method", ["raw+rls", "oluc+rls"])
def test_run_task_equals_localize_then_score(walks: list[Path], model: Path, tmp_path: Path, method: str) -> None:
    tasks = plan_tasks(discover_runs([str(w) for w in walks]), [method], tmp_path / "out", model=model)
    for task in tasks:
        rec = run_task(task)
        ref = tmp_path / f"{task.run.name}.csv"
        expected = command_figures(task.run.uwb.parent, method, ref, model=model)
        (row,) = rec["rows"]
        assert_figures_equal(row, expected)
        assert task.csv_path.read_bytes() == ref.read_bytes()
        assert rec["key"] == task.key and finished_record(task) == rec
        assert read_trajectory(task.csv_path).p_site.shape[0] > 0 and task.tum_path.stat().st_size > 0


def test_cached_model_loads_once_and_refuses_a_changed_file(model: Path, tmp_path: Path) -> None:
    from app.batch.plan import file_sha256

    sha = file_sha256(model)
    cached_model.cache_clear()
    assert cached_model(str(model), sha) is cached_model(str(model), sha)
    assert cached_model.cache_info().misses == 1
    with pytest.raises(ModelError, match="changed while the batch ran"):
        cached_model(str(model), "0" * 64)


def test_multi_tag_run_scores_each_tag(walks: list[Path], tmp_path: Path) -> None:
    """Two tags with the same ranges and truth: each tag's row equals the one-tag run's figures."""
    from calib.io.uwbcsv import format_uwb_csv, read_measurements

    src = walks[0]
    rows = list(csv.reader(io.StringIO(format_uwb_csv(read_measurements(src)))))
    truth = list(csv.reader(io.StringIO((src / "truth.csv").read_text())))
    run = tmp_path / "two-tags"
    run.mkdir()
    (run / "site.toml").write_text((src / "site.toml").read_text())
    for name, table in (("uwb.csv", rows), ("truth.csv", truth)):
        with open(run / name, "w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(table[0] + ["tag"])
            for tag in ("T1", "T2"):
                w.writerows(r + [tag] for r in table[1:])
    (one,) = plan_tasks(discover_runs([str(src)]), ["raw+rls"], tmp_path / "o1")
    (two,) = plan_tasks(discover_runs([str(run)]), ["raw+rls"], tmp_path / "o2")
    (single,) = run_task(one)["rows"]
    rec = run_task(two)
    assert [r["tag"] for r in rec["rows"]] == ["T1", "T2"]
    for r in rec["rows"]:
        assert_figures_equal(r, single, tol=0.0)
    assert set(read_trajectory(two.csv_path).tag) == {"T1", "T2"}


def _progress_of_two(*, bar: bool, second_error: str) -> str:
    """What Progress writes for two tasks, the first done, the second failed with ``second_error``."""
    out = io.StringIO()
    p = Progress(2, stream=out, bar=bar)
    fake = TaskSpec(_Run(), "raw+rls", None, None, Path("o"), "k")  # type: ignore[arg-type]
    p.update(fake, None)
    p.update(fake, second_error)
    p.close()
    return out.getvalue()


def test_progress_plain_lines_show_done_failed_and_eta() -> None:
    lines = _progress_of_two(bar=False, second_error="x.csv:3 column 'range_m': 'a' is not a number").splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("oluc batch: 1/2 walk raw+rls ok; 0 failed, ETA ")
    assert lines[1].startswith("oluc batch: 2/2 walk raw+rls FAILED: x.csv:3") and "1 failed, ETA 0 s" in lines[1]


class _Run:
    name = "walk"


def test_progress_bar_counts_tasks_and_failures() -> None:
    text = _progress_of_two(bar=True, second_error="boom")
    assert "2/2" in text and "failed=1" in text and "ETA" not in text  # the bar, not the plain lines


def test_unreachable_scheduler_is_one_line_exit_2(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(engine, "_CONNECT_TIMEOUT_S", 1)
    run = _fake_run(tmp_path / "r")
    assert main(["batch", str(run), "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("oluc batch: error: cannot reach the Dask scheduler at tcp://127.0.0.1:1") and "\n" not in err


def test_one_line_errors() -> None:
    assert one_line(InputError("bad\nthing", path="f.csv", line=3)) == "f.csv:3: bad thing"
    assert one_line(KeyError("k")) == "KeyError: 'k'"


@pytest.fixture
def dask_inprocess():
    """A Dask cluster of threads in this process (no worker processes to start): enough for the engine logic."""
    from distributed import Client

    with Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None) as c:
        yield c


def test_failing_run_is_listed_once_retried_and_the_rest_finish(walks: list[Path], tmp_path: Path,
                                                              dask_inprocess, monkeypatch) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "site.toml").write_text((walks[0] / "site.toml").read_text())
    (bad / "uwb.csv").write_text("t,anchor,range_m\n0.0,A1,abc\n")
    log = tmp_path / "calls.txt"  # the task function travels pickled: it counts in a file, not in a closure
    real = engine.run_task

    def counting(task):
        with open(log, "a") as f:
            f.write(task.run.name + "\n")
        return real(task)

    monkeypatch.setattr(engine, "run_task", counting)
    res = run_batch([str(walks[0]), str(bad)], tmp_path / "out", methods=["raw+rls"], client=dask_inprocess,
                    progress_stream=io.StringIO())
    assert [r["run"] for r in res.records] == [walks[0].name]
    (f,) = res.failed
    assert f["run"] == "bad" and f["method"] == "raw+rls"
    assert "uwb.csv:2" in f["error"] and "range_m" in f["error"] and "\n" not in f["error"]
    assert sorted(log.read_text().split()) == sorted([walks[0].name, "bad", "bad"])
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["failed"] == [f] and [r["run"] for r in summary["runs"]] == [walks[0].name]
    assert "bad" in (tmp_path / "out" / "report.html").read_text()


def test_task_failing_once_is_retried(walks: list[Path], tmp_path: Path, dask_inprocess, monkeypatch) -> None:
    real = engine.run_task
    log = tmp_path / "calls.txt"

    def flaky(task):
        first = not log.exists()
        log.write_text(log.read_text() + "x" if not first else "x")
        if first:
            raise OSError("worker lost its disk for a moment")
        return real(task)

    monkeypatch.setattr(engine, "run_task", flaky)
    res = run_batch([str(walks[0])], tmp_path / "out", methods=["raw+rls"], client=dask_inprocess,
                    progress_stream=io.StringIO())
    assert res.failed == [] and len(res.records) == 1 and log.read_text() == "xx"


def test_second_batch_skips_everything_without_a_cluster(walks: list[Path], tmp_path: Path, dask_inprocess) -> None:
    out = tmp_path / "out"
    first = run_batch([str(w) for w in walks], out, methods=["raw+rls"], client=dask_inprocess,
                      progress_stream=io.StringIO())
    assert first.skipped == [] and len(first.records) == 2
    report = (out / "report.html").stat().st_mtime_ns
    # A client that is never used: the batch must not need one when nothing is left to run.
    again = run_batch([str(w) for w in walks], out, methods=["raw+rls"], client=object(),  # type: ignore[arg-type]
                      progress_stream=io.StringIO())
    assert again.as_json()["runs"] == first.as_json()["runs"]
    assert again.skipped == [(w.name, "raw+rls") for w in walks] and again.as_json()["skipped"] == sorted(
        w.name for w in walks)
    assert (out / "report.html").stat().st_mtime_ns == report
    with open(walks[1] / "site.toml", "a") as f:
        f.write("\n# moved nothing, but the file changed\n")
    third = run_batch([str(w) for w in walks], out, methods=["raw+rls"], client=dask_inprocess,
                      progress_stream=io.StringIO())
    assert third.skipped == [(walks[0].name, "raw+rls")]
    assert third.as_json()["runs"] == first.as_json()["runs"]


def test_summary_csv_and_report_are_complete_and_offline(tmp_path: Path) -> None:
    def rec(run: str, method: str, rmse: float | None, loop: float | None) -> dict:
        row = {"run": run, "method": method, "tag": "", "n": 10, "rmse_2d_m": rmse, "rmse_3d_m": rmse,
               "mean_2d_m": rmse, "p95_2d_m": rmse, "loop_closure_m": loop}
        errs = {"": list(np.linspace(0, 2 * rmse, 10))} if rmse is not None else {"": []}
        return {"key": run + method, "run": run, "method": method, "rows": [row], "err_2d_m": errs}

    methods = ["oluc+gtsam", "raw+gtsam"]
    records = [rec("good", "oluc+gtsam", 0.1, None), rec("good", "raw+gtsam", 0.2, None),
               rec("awful", "oluc+gtsam", 0.9, None), rec("awful", "raw+gtsam", 1.5, None),
               rec("loop", "oluc+gtsam", None, 0.4), rec("loop", "raw+gtsam", None, 0.7)]
    failed = [{"run": "broken", "method": "raw+gtsam", "error": "f.csv:2: <oops>"}]
    write_summary_csv([r for x in records for r in x["rows"]], tmp_path / "summary.csv")
    back = list(csv.DictReader(io.StringIO((tmp_path / "summary.csv").read_text())))
    assert len(back) == 6 and float(back[0]["rmse_2d_m"]) == 0.1 and back[4]["rmse_2d_m"] == ""
    write_report(records, failed, methods, tmp_path / "report.html")
    doc = (tmp_path / "report.html").read_text()
    assert "http://" not in doc and "https://" not in doc and "<script" not in doc and "<link" not in doc
    assert doc.count("data:image/png;base64,") == 2
    worst = doc.index("Runs, worst first")
    assert worst < doc.index(">awful<", worst) < doc.index(">good<", worst) < doc.index(">loop<", worst)
    assert "&lt;oops&gt;" in doc
    assert batch_json(records, [("good", "raw+gtsam")], failed)["skipped"] == ["good"]


def test_cli_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = _fake_run(tmp_path / "r")
    assert main(["batch", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing: no such file or directory" in err
    assert main(["batch", str(run), "--out", str(tmp_path / "o"), "--method", "oluc+rls"]) == 2
    assert "--model" in capsys.readouterr().err
    assert main(["batch", str(run), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "at least 1" in capsys.readouterr().err


def test_paths_are_absolute_for_workers_elsewhere(tmp_path: Path, monkeypatch) -> None:
    _fake_run(tmp_path / "runs" / "a")
    monkeypatch.chdir(tmp_path)
    (task,) = plan_tasks(discover_runs(["runs/a"]), ["raw+rls"], Path("out"))
    assert task.run.uwb == tmp_path / "runs" / "a" / "uwb.csv" and task.out_dir == tmp_path / "out" / "a"
    assert task.run.site.is_absolute()
