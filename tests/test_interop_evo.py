"""``oluc score --evo DIR``: the real ``evo_ape`` CLI on the files it writes gives ``score --json``'s rmse_3d_m."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from app.cli import main, run_captured
from calib.importers import hanyang
from calib.trajectory import Trajectory, write_trajectory

REPO = Path(__file__).resolve().parents[1]


def _evo_ape() -> list[str]:
    """The ``evo_ape`` entry point of this interpreter's environment (the ``test`` extra installs evo)."""
    exe = Path(sys.executable).with_name("evo_ape")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("evo_ape")
    if found is None:
        pytest.fail("evo_ape not found: install the test extra (pip install -e .[test])")
    return [found]


def evo_ape_rmse_m(evo_dir: Path, home: Path, *extra: str) -> float:
    """RMSE of ``evo_ape tum reference.tum estimate.tum [extra]``, read from its saved results (full precision)."""
    res = evo_dir / f"ape{len(extra)}.zip"
    env = {**os.environ, "HOME": str(home), "MPLBACKEND": "Agg"}  # evo keeps its settings in ~/.evo
    subprocess.run([*_evo_ape(), "tum", str(evo_dir / "reference.tum"), str(evo_dir / "estimate.tum"), *extra,
                    "--save_results", str(res), "--no_warnings"], check=True, env=env, capture_output=True)
    with zipfile.ZipFile(res) as z:
        return float(json.loads(z.read("stats.json"))["rmse"])


def _score(traj: Path, truth: Path, site: Path, evo_dir: Path) -> dict:
    return json.loads(run_captured(["score", str(traj), "--truth", str(truth), "--site", str(site), "--json",
                                    "--evo", str(evo_dir)]))


@pytest.fixture(scope="module")
def sim_walk(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A simulated walk and its RLS track: (run directory, trajectory CSV)."""
    root = tmp_path_factory.mktemp("evo-sim")
    run = root / "walk"
    run_captured(["simulate", "venue-line", "--minutes", "0.5", "--seed", "3", "--out", str(run)])
    traj = root / "rls.csv"
    run_captured(["localize", str(run), "--site", str(run / "site.toml"), "--method", "rls", "--out", str(traj)])
    return run, traj


def test_evo_ape_reproduces_rmse_3d_on_a_simulated_walk(sim_walk: tuple[Path, Path], tmp_path: Path) -> None:
    run, traj = sim_walk
    s = _score(traj, run / "truth.csv", run / "site.toml", tmp_path / "evo")
    est = np.loadtxt(tmp_path / "evo" / "estimate.tum")
    ref = np.loadtxt(tmp_path / "evo" / "reference.tum")
    assert est.shape == ref.shape == (s["n"], 8)
    np.testing.assert_array_equal(est[:, 0], ref[:, 0])
    rmse = evo_ape_rmse_m(tmp_path / "evo", tmp_path)
    assert abs(rmse - s["rmse_3d_m"]) < 1e-3


def test_no_alignment_is_what_rmse_3d_means(tmp_path: Path) -> None:
    """An estimate 1 m east of the truth: rmse_3d_m and plain evo_ape say 1 m; evo's alignment (-a) would hide it."""
    t = np.linspace(0.0, 20.0, 201)
    p_true = np.column_stack([np.cos(t / 3), np.sin(t / 2), 0.1 * t])
    write_trajectory(Trajectory(t, p_true), tmp_path / "truth.csv")
    write_trajectory(Trajectory(t[5:-5], p_true[5:-5] + [1.0, 0.0, 0.0]), tmp_path / "est.csv")
    s = json.loads(run_captured(["score", str(tmp_path / "est.csv"), "--truth", str(tmp_path / "truth.csv"),
                                 "--json", "--evo", str(tmp_path / "evo")]))
    assert s["n"] == 191 and abs(s["rmse_3d_m"] - 1.0) < 1e-9
    assert abs(evo_ape_rmse_m(tmp_path / "evo", tmp_path) - 1.0) < 1e-5
    assert evo_ape_rmse_m(tmp_path / "evo", tmp_path, "-a") < 1e-5


def test_evo_reference_is_the_truth_inside_the_window(sim_walk: tuple[Path, Path], tmp_path: Path) -> None:
    run, traj = sim_walk
    s = json.loads(run_captured(["score", str(traj), "--truth", str(run / "truth.csv"), "--window", "5", "15",
                                 "--json", "--evo", str(tmp_path / "evo")]))
    ref = np.loadtxt(tmp_path / "evo" / "reference.tum")
    assert len(ref) == s["n"] and ref[0, 0] >= 5 and ref[-1, 0] <= 15
    assert abs(evo_ape_rmse_m(tmp_path / "evo", tmp_path) - s["rmse_3d_m"]) < 1e-3


@pytest.mark.data
def test_evo_ape_reproduces_rmse_3d_on_a_hanyang_walk(hanyang_dir: Path, tmp_path: Path) -> None:
    src = hanyang_dir / "Dynamic_measurements" / "NLOS" / "Trajectory_A" / "Case_1"
    run = tmp_path / "nlos_A_case1"
    hanyang.write_dynamic_run(hanyang.read_hanyang_dynamic_run(src), run)
    for baseline in ("LS", "ESKF"):
        evo_dir = tmp_path / f"evo-{baseline}"
        s = _score(run / "baselines" / f"{baseline}.csv", run / "truth.csv", run / "site.toml", evo_dir)
        assert s["n"] > 1000
        assert abs(evo_ape_rmse_m(evo_dir, tmp_path) - s["rmse_3d_m"]) < 1e-3


def test_evo_needs_truth_and_distinct_stamps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = np.array([0.0, 1.0, 1.0, 2.0])
    p = np.zeros((4, 3))
    write_trajectory(Trajectory(t, p), tmp_path / "est.csv")
    write_trajectory(Trajectory(np.array([0.0, 3.0]), np.zeros((2, 3))), tmp_path / "truth.csv")
    assert main(["score", str(tmp_path / "est.csv"), "--loop", "--evo", str(tmp_path / "evo")]) == 2
    assert "--evo needs --truth" in capsys.readouterr().err
    assert main(["score", str(tmp_path / "est.csv"), "--truth", str(tmp_path / "truth.csv"),
                 "--evo", str(tmp_path / "evo")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "est.csv column 't'" in err and "1.000000" in err
    assert not (tmp_path / "evo" / "estimate.tum").exists()
