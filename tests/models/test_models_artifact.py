"""The model file: exact round trip, loading without torch, clear errors for corrupt or foreign files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calib.errors import ModelError
from models.artifact import FORMAT_VERSION, load_model, save_model
from models.synthetic import random_cascade

REPO = Path(__file__).resolve().parents[2]


def _x() -> np.ndarray:
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(1, 20, 500), rng.uniform(-100, -75, 500), rng.uniform(-110, -80, 500)])
    return np.column_stack([x, x[:, 1] - x[:, 2]])


def test_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    model = random_cascade(combine="mixture", seed=5)
    path = tmp_path / "m.json"
    save_model(model, path)
    back = load_model(path)
    a, b = model.predict(_x()), back.predict(_x())
    for name, col in a.columns().items():
        np.testing.assert_array_equal(col, b.columns()[name])
    assert back.combine == "mixture" and back.features == model.features
    assert back.info["data_sha256"] == "0" * 64


def test_loads_and_predicts_without_torch(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    save_model(random_cascade(seed=1), path)
    code = (
        "import sys; sys.modules['torch'] = None\n"  # any import of torch now fails
        "from models.artifact import load_model\n"
        f"m = load_model({str(path)!r})\n"
        "r = m.predict_one(5.0, -85.0, -90.0)\n"
        "assert 'torch' not in [k for k, v in sys.modules.items() if v is not None]\n"
        "print(round(r.range_m, 9))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    expected = random_cascade(seed=1).predict_one(5.0, -85.0, -90.0).range_m
    assert float(proc.stdout) == pytest.approx(expected, abs=1e-9)


def test_truncated_file_is_a_model_error(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    save_model(random_cascade(), path)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(ModelError, match="truncated or corrupt"):
        load_model(path)


def test_edited_weight_fails_the_checksum(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    save_model(random_cascade(), path)
    doc = json.loads(path.read_text())
    doc["model"]["lanann"][0]["biases"][0][0] += 1e-9
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="checksum mismatch"):
        load_model(path)


def test_foreign_and_future_files_are_rejected(tmp_path: Path) -> None:
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": "keras", "weights": []}))
    with pytest.raises(ModelError, match="not an OLUC model file"):
        load_model(other)
    path = tmp_path / "m.json"
    save_model(random_cascade(), path)
    doc = json.loads(path.read_text())
    doc["format_version"] = FORMAT_VERSION + 1
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="format version"):
        load_model(path)
    with pytest.raises(ModelError, match="not found"):
        load_model(tmp_path / "missing.json")


def test_inconsistent_model_with_valid_checksum_is_rejected(tmp_path: Path) -> None:
    import hashlib

    from models.artifact import _canonical

    path = tmp_path / "m.json"
    save_model(random_cascade(), path)
    doc = json.loads(path.read_text())
    doc["model"]["features"] = ["range_m", "rss_dbm"]  # the networks take four inputs
    doc["sha256"] = hashlib.sha256(_canonical(doc["model"]).encode()).hexdigest()
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="inconsistent"):
        load_model(path)


def test_cli_reports_a_corrupt_model_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_bytes(b"\x00\x01 not json")
    data = tmp_path / "d.uwb.csv"
    data.write_text("anchor,range_m,rss_dbm,fppl_dbm\nA,3.0,-80,-82\n")
    proc = subprocess.run([sys.executable, "-m", "app.cli", "evaluate", "--model", str(bad), str(data)],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "not an OLUC model file" in proc.stderr
    assert "Traceback" not in proc.stderr
