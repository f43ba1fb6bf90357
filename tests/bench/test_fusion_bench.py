"""The smoother benchmark runs end to end (tiny sizes: its figures are measured by running it, not here)."""

from __future__ import annotations

import json

import pytest
from bench_support import load_bench


@pytest.fixture(scope="module")
def mod():
    return load_bench("bench_smoother")


def test_bench_smoother_main_runs(mod, capsys):
    assert mod.main(["--walk-min", "0.2", "--lengths", "0.1", "0.2", "--repeats", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    b, f = out["batch"], out["fixed_lag"]
    assert b["epochs"] == 120 and f["updates"] == 120
    assert [s["minutes"] for s in out["scaling"]] == [0.1, 0.2]
    assert b["rmse_m"] < 0.15 and f["p99_ms"] > 0 and 0 < f["cpu_p99_ms"]
    # Medians over the repeats, each repeat listed; ratios to the RLS baseline timed in the same run.
    assert len(b["batch_runs_s"]) == 2 and len(b["rls_runs_s"]) == 2 and len(f["p99_runs_ms"]) == 2
    assert min(b["batch_runs_s"]) <= b["batch_s"] <= max(b["batch_runs_s"])
    assert b["batch_over_rls"] == b["batch_s"] / b["rls_init_s"]
    assert f["mean_over_rls"] == f["mean_ms"] / f["rls_per_epoch_ms"]
    assert set(out["targets"]) == {"batch_within_1s", "fixed_lag_p99_le_5ms", "fixed_lag_cpu_p99_le_5ms",
                                   "rls_le_0_1s", "rls_ge_10x_filterpy", "nlos_batch_within_1s",
                                   "nlos_batch_cpu_within_1s", "nlos_fixed_lag_p99_le_5ms",
                                   "nlos_fixed_lag_cpu_p99_le_5ms"}
    r = out["rls"]  # the scalar RLS beside filterpy's on the same walk: same estimates, its speed-up
    assert r["max_abs_diff_m"] < 1e-9 and r["same_rejections"] and len(r["filterpy_runs_s"]) == 2
    assert r["speedup_vs_filterpy"] == r["filterpy_s"] / r["rls_s"]


def test_bench_smoother_rls_only(mod, capsys):
    assert mod.main(["--walk-min", "0.2", "--repeats", "1", "--only", "rls"]) == 0
    assert "speed-up" in capsys.readouterr().out


def test_bench_smoother_prints_the_figures(mod, capsys):
    assert mod.main(["--walk-min", "0.1", "--lengths", "0.1", "--repeats", "1"]) == 0
    text = capsys.readouterr().out
    assert "batch / RLS" in text and "CPU p50" in text and "load average" in text


def test_bench_smoother_nlos_only(mod, capsys):
    assert mod.main(["--walk-min", "0.2", "--repeats", "1", "--only", "nlos", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"setting", "load_avg_1min", "nlos", "targets"} and "blocked links" in out["setting"]
    assert set(out["load_avg_1min"]) == {"start", "end"}
    r = out["nlos"]
    assert out["targets"] == {"nlos_batch_within_1s": r["batch_s"] <= 1.0,
                              "nlos_batch_cpu_within_1s": r["batch_cpu_s"] <= 1.0,
                              "nlos_fixed_lag_p99_le_5ms": r["fixed_lag_p99_ms"] <= 5.0,
                              "nlos_fixed_lag_cpu_p99_le_5ms": r["fixed_lag_cpu_p99_ms"] <= 5.0}
    assert mod.main(["--walk-min", "0.2", "--repeats", "1", "--only", "nlos"]) == 0
    text = capsys.readouterr().out
    assert "load average" in text and "class-aware batch" in text and "class-aware fixed-lag" in text


def test_bench_smoother_nlos_beside_the_plain_smoother(mod, capsys):
    """The class-aware smoother's figures, medians over the repeats, with the plain smoother's as ratios."""
    assert mod.main(["--walk-min", "0.3", "--repeats", "2", "--only", "nlos", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)["nlos"]
    assert len(r["batch_runs_s"]) == len(r["batch_cpu_runs_s"]) == 2
    assert min(r["batch_cpu_runs_s"]) <= r["batch_cpu_s"] <= max(r["batch_cpu_runs_s"])
    assert r["batch_over_plain"] == r["batch_s"] / r["plain_batch_s"]
    assert r["batch_cpu_over_plain"] == r["batch_cpu_s"] / r["plain_batch_cpu_s"]
    assert r["fixed_lag_cpu_p99_over_plain"] == r["fixed_lag_cpu_p99_ms"] / r["plain_fixed_lag_cpu_p99_ms"]
    assert r["rmse_m"] < r["plain_rmse_m"] and r["posterior_accuracy"] > r["cascade_accuracy"]
    assert mod.main(["--walk-min", "0.3", "--repeats", "1", "--only", "nlos"]) == 0
    text = capsys.readouterr().out
    assert "class-aware / plain" in text and "baseline plain fixed-lag" in text
