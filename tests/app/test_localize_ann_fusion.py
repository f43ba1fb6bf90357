"""``oluc localize --ann-fusion NET`` / ``--ann-fusion-from RUN...``: the ANN-fusion baseline (a net from the
estimator's positions to the truth) on a simulated walk and a real one, scored by ``oluc score``, and through
``oluc batch`` as the ann-fusion+ methods."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.batch.plan import discover_runs, plan_tasks
from app.cli import main, run_captured
from calib.errors import InputError
from calib.importers import hanyang
from calib.io.trajectory import read_trajectory
from models.ann_fusion import AnnFusion


def _score(traj: Path, run: Path) -> dict:
    return json.loads(run_captured(["score", str(traj), "--truth", str(run / "truth.csv"), "--site",
                                    str(run / "site.toml"), "--json"]))


def _localize(run: Path, out: Path, *extra: str) -> dict:
    return json.loads(run_captured(["localize", str(run), "--site", str(run / "site.toml"), "--out", str(out),
                                    "--json", *extra]))


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two simulated venue walks; the net trained on the first, applied to the second, saved."""
    d = tmp_path_factory.mktemp("af-sim")
    for name, seed in (("train", 1), ("walk", 2)):
        run_captured(["simulate", "venue-line", "--minutes", "0.5", "--seed", str(seed), "--out", str(d / name)])
    _localize(d / "walk", d / "raw.csv")
    info = _localize(d / "walk", d / "af.csv", "--ann-fusion-from", str(d / "train"), "--ann-fusion-save",
                     str(d / "net.npz"))
    assert info["ann_fusion"] == {"trained_on": [str(d / "train")], "saved": str(d / "net.npz")}
    return {"dir": d, "train": d / "train", "walk": d / "walk", "raw": d / "raw.csv", "af": d / "af.csv",
            "net": d / "net.npz"}


def test_trained_net_corrects_the_estimates_and_is_scored(sim: dict[str, Path]) -> None:
    raw, af = read_trajectory(sim["raw"]), read_trajectory(sim["af"])
    np.testing.assert_array_equal(af.t_s, raw.t_s)
    net = AnnFusion.load(sim["net"])
    np.testing.assert_allclose(af.p_site, net.predict(raw.p_site), atol=1e-9)
    assert af.cov_site is None and raw.cov_site is not None  # the estimator's covariances do not carry over
    assert np.abs(af.p_site[:, :2] - raw.p_site[:, :2]).max() > 1e-3
    np.testing.assert_array_equal(af.p_site[:, 2], raw.p_site[:, 2])
    s = _score(sim["af"], sim["walk"])
    assert s["n"] > 100 and np.isfinite(s["rmse_2d_m"])


def test_saved_net_applied_again_gives_the_same_file(sim: dict[str, Path], tmp_path: Path) -> None:
    info = _localize(sim["walk"], tmp_path / "again.csv", "--ann-fusion", str(sim["net"]))
    assert info["ann_fusion"] == {"net": str(sim["net"])}
    assert (tmp_path / "again.csv").read_bytes() == sim["af"].read_bytes()


def test_training_runs_are_localized_with_the_walks_method(sim: dict[str, Path], tmp_path: Path) -> None:
    """The net learns to correct what it is applied to: with --method gtsam the training runs go through gtsam."""
    _localize(sim["walk"], tmp_path / "g.csv", "--method", "gtsam", "--no-covariance", "--ann-fusion-from",
              str(sim["train"]), "--ann-fusion-save", str(tmp_path / "g.npz"))
    rls_net, gtsam_net = AnnFusion.load(sim["net"]), AnnFusion.load(tmp_path / "g.npz")
    assert not np.allclose(rls_net.x_mean_m, gtsam_net.x_mean_m)


def test_bad_ann_fusion_options_are_one_line_exit_2(sim: dict[str, Path], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    base = ["localize", str(sim["walk"]), "--site", str(sim["walk"] / "site.toml"), "--out", str(tmp_path / "o.csv")]
    no_truth = tmp_path / "no-truth"
    no_truth.mkdir()
    (no_truth / "site.toml").write_bytes((sim["train"] / "site.toml").read_bytes())
    cases = [(["--ann-fusion-save", str(tmp_path / "n.npz")], "give --ann-fusion-from"),
             (["--ann-fusion-from", str(no_truth)], "needs truth.csv"),
             (["--ann-fusion-from", str(sim["raw"])], "takes run directories"),
             (["--ann-fusion", str(sim["raw"])], "cannot read an ANN fusion model")]
    for extra, message in cases:
        capsys.readouterr()
        assert main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (extra, err)
    with pytest.raises(SystemExit) as exc:  # argparse's own error: the two are exclusive
        main([*base, "--ann-fusion", str(sim["net"]), "--ann-fusion-from", str(sim["train"])])
    assert exc.value.code == 2
    assert not (tmp_path / "o.csv").exists()


def test_batch_ann_fusion_methods_equal_localize(sim: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "b"
    assert main(["batch", str(sim["walk"]), "--out", str(out), "--ann-fusion", str(sim["net"]), "--method",
                 "ann-fusion+rls", "--workers", "1"]) == 0
    assert (out / "walk" / "ann-fusion+rls.csv").read_bytes() == sim["af"].read_bytes()
    rec = json.loads((out / "walk" / "ann-fusion+rls.json").read_text())
    (row,) = rec["rows"]
    s = _score(sim["af"], sim["walk"])
    assert row["n"] == s["n"] and abs(row["rmse_2d_m"] - s["rmse_2d_m"]) < 1e-9


def test_batch_key_follows_the_net_and_needs_one(sim: dict[str, Path], tmp_path: Path) -> None:
    runs = discover_runs([str(sim["walk"])])
    net = tmp_path / "net.npz"
    net.write_bytes(sim["net"].read_bytes())

    def keys() -> dict[str, str]:
        return {t.method: t.key for t in plan_tasks(runs, ["ann-fusion+rls", "raw+rls"], tmp_path, ann_fusion=net)}

    k0 = keys()
    with open(net, "ab") as f:
        f.write(b"\0")
    k1 = keys()
    assert k1["raw+rls"] == k0["raw+rls"] and k1["ann-fusion+rls"] != k0["ann-fusion+rls"]
    with pytest.raises(InputError, match="need a trained net"):
        plan_tasks(runs, ["ann-fusion+rls"], tmp_path)


@pytest.mark.data
def test_on_a_hanyang_walk_trained_on_another(hanyang_dir: Path, tmp_path: Path) -> None:
    """Real data: trained on one Trajectory_A walk, applied to the other; the net learns the walk's systematic
    error (poor anchor geometry), so it beats raw+RLS there, and ``oluc score`` scores it."""
    src = hanyang_dir / "Dynamic_measurements" / "LOS" / "Trajectory_A"
    for case in ("Case_1", "Case_2"):
        hanyang.write_dynamic_run(hanyang.read_hanyang_dynamic_run(src / case), tmp_path / case)
    walk = tmp_path / "Case_2"
    _localize(walk, tmp_path / "raw.csv")
    _localize(walk, tmp_path / "af.csv", "--ann-fusion-from", str(tmp_path / "Case_1"))
    raw, af = _score(tmp_path / "raw.csv", walk), _score(tmp_path / "af.csv", walk)
    assert af["n"] == raw["n"] > 1000
    assert af["rmse_2d_m"] < raw["rmse_2d_m"]
