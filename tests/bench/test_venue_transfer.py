"""The cascade trained on the simulated lab, run on a venue walk it never saw (bench/accuracy_venue.py, short
sessions): it must beat the raw ranges with both estimators, the smoother must beat RLS, and neither may beat the
per-range ceiling. The full nine-walk table is measured by running the bench."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_support import load_bench


@pytest.mark.slow
def test_lab_trained_cascade_transfers_to_a_venue_walk(tmp_path: Path) -> None:
    res = load_bench("accuracy_venue").run_bench(tmp_path, walks=["venue-lemniscate-2"], seed=0, minutes=1.5)
    r = res["walks"]["venue-lemniscate-2"]
    mean = {f"{m}+{e}": r[m][e]["mean_2d_m"] for m in ("raw", "oluc", "ceiling") for e in ("rls", "gtsam")}
    rmse = {f"{m}+{e}": r[m][e]["rmse_2d_m"] for m in ("raw", "oluc", "ceiling") for e in ("rls", "gtsam")}
    print(mean)
    # Measured: raw+RLS 0.319, OLUC+RLS 0.217, ceiling+RLS 0.156; raw+GTSAM 0.198, OLUC 0.129, ceiling 0.058 m.
    assert mean["oluc+rls"] < 0.85 * mean["raw+rls"]
    assert mean["oluc+gtsam"] < 0.85 * mean["raw+gtsam"]
    assert rmse["oluc+gtsam"] < rmse["oluc+rls"] and rmse["raw+gtsam"] < rmse["raw+rls"]
    assert mean["ceiling+rls"] < mean["oluc+rls"] and mean["ceiling+gtsam"] < mean["oluc+gtsam"]
    assert r["accuracy"] > 0.85
    rr = r["range_rmse_m"]
    assert rr["oluc"]["los"] < rr["raw"]["los"] and rr["oluc"]["nlos"] < rr["raw"]["nlos"]
