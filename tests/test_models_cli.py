"""``oluc train``, ``evaluate``, ``correct`` and ``export-c`` end to end on a small synthetic data set."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from calib.uwbcsv import read_uwb_csv, write_uwb_csv
from models.synthetic import synthetic_links

REPO = Path(__file__).resolve().parents[1]
KEYS = ("n", "accuracy", "rmse_los_m", "rmse_nlos_m", "rmse_all_m", "raw_rmse_los_m", "raw_rmse_nlos_m",
        "raw_rmse_all_m")


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("cli")
    data = d / "lab.uwb.csv"
    write_uwb_csv(synthetic_links(n_links=30, rows_per_link=12, seed=5), data)
    return {"dir": d, "data": data, "model": d / "model.json"}


@pytest.fixture(scope="module")
def trained(files: dict[str, Path]) -> dict:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["train", str(files["data"]), "--out", str(files["model"]), "--workers", "1", "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())


def test_train_json_has_evaluate_keys_and_table_ii_parts(trained: dict, files: dict[str, Path]) -> None:
    for k in KEYS:
        assert k in trained
    assert set(trained["split"]) == {"kind", "asked", "reason", "seed", "fractions"}
    assert trained["split"]["asked"] == "auto" and trained["warnings"] == []
    for part in ("train", "validation", "test"):
        assert trained[part]["n"] > 0 and "lbcann_rmse_los_m" in trained[part]
    assert files["model"].exists() and trained["model"] == str(files["model"])


def test_evaluate_json(trained: dict, files: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    assert main(["evaluate", "--model", str(files["model"]), str(files["data"]), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in KEYS:
        assert k in out
    assert out["n"] == 360
    # the domain covers the training and validation rows: some held-out test rows lie outside it
    assert all("outside the training range" in n for n in out["domain_notes"])


def test_correct_adds_columns_and_keeps_raw_ranges(trained: dict, files: dict[str, Path]) -> None:
    out = files["dir"] / "corrected.uwb.csv"
    assert main(["correct", "--model", str(files["model"]), str(files["data"]), "--out", str(out)]) == 0
    src, got = read_uwb_csv(files["data"]), read_uwb_csv(out)
    assert len(got) == len(src)
    np.testing.assert_array_equal(got.range_m, src.range_m)
    corrected = np.array([float(v) for v in got.extra["range_corrected_m"]])
    sigma = np.array([float(v) for v in got.extra["sigma_corrected_m"]])
    p = np.array([float(v) for v in got.extra["p_los"]])
    assert np.all((p >= 0) & (p <= 1)) and np.all(sigma > 0)
    err_raw = src.range_m - src.true_range_m
    err = corrected - src.true_range_m
    assert np.sqrt(np.mean(err**2)) < np.sqrt(np.mean(err_raw**2))


def test_correct_and_evaluate_do_not_load_the_training_code(trained: dict, files: dict[str, Path]) -> None:
    # (blocking torch outright is tested on the model file; scipy, which other commands load, probes for torch)
    out = files["dir"] / "no_torch.uwb.csv"
    code = (
        "import sys\n"
        "from app.cli import main\n"
        f"assert main(['correct', '--model', {str(files['model'])!r}, {str(files['data'])!r}, '--out', {str(out)!r}]) == 0\n"
        f"rc = main(['evaluate', '--model', {str(files['model'])!r}, {str(files['data'])!r}, '--json'])\n"
        "assert not {'models.train', 'models.training', 'models.networks'} & set(sys.modules), 'training code was imported'\n"
        "sys.exit(rc)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["n"] == 360 and out.exists()


def test_export_c_writes_source_and_header(trained: dict, files: dict[str, Path],
                                           capsys: pytest.CaptureFixture) -> None:
    out = files["dir"] / "c"
    assert main(["export-c", "--model", str(files["model"]), "--out", str(out)]) == 0
    assert (out / "oluc_cascade.c").exists() and (out / "oluc_cascade.h").exists()
    assert "oluc_cascade.h" in capsys.readouterr().out


def test_missing_feature_is_one_line_exit_2(trained: dict, files: dict[str, Path],
                                            capsys: pytest.CaptureFixture) -> None:
    bad = files["dir"] / "nofppl.uwb.csv"
    bad.write_text("anchor,range_m,rss_dbm,true_range_m,nlos\nA,3.0,-80,2.9,0\n")
    assert main(["evaluate", "--model", str(files["model"]), str(bad)]) == 2
    err = capsys.readouterr().err
    assert "fppl_dbm" in err and err.count("\n") == 1


@pytest.mark.slow
def test_train_cv_json(files: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    model = files["dir"] / "cv.json"
    assert main(["train", str(files["data"]), "--cv", "3", "--out", str(model), "--workers", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in KEYS:
        assert k in out
    assert out["cv"]["k"] == 3 and len(out["folds"]) == 3 and out["n"] == 360
    assert json.loads(model.read_text())["model"]["info"]["cv"]["n"] == 360


def test_train_says_its_split_and_warns_loudly_when_lanann_learned_nothing(tmp_path: Path, capsys) -> None:
    """Labels shuffled across rows: no feature predicts them, LaNANN collapses, and the table and --json say so."""
    t = synthetic_links(n_links=30, rows_per_link=12, seed=5)
    t = t.with_columns(nlos=np.random.default_rng(0).permutation(t.nlos))
    data = tmp_path / "noise.uwb.csv"
    write_uwb_csv(t, data)
    assert main(["train", str(data), "--out", str(tmp_path / "m.json"), "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "split: random (auto: " in out
    assert "WARNING: LaNANN collapsed on the test part" in out
    assert main(["train", str(data), "--out", str(tmp_path / "m.json"), "--workers", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert any("collapsed" in w for w in doc["warnings"])
