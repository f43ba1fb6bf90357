"""``oluc adapt`` end to end: few-shot from a labelled file, self-supervised from a walk without truth, and the
errors a user can make."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from calib.io.uwbcsv import write_uwb_csv
from calib.sim.run import simulate
from models.artifact import load_model, save_model
from models.evaluate import metrics, predictions
from models.synthetic import synthetic_links
from models.train import train_cascade


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("adapt")
    save_model(train_cascade(synthetic_links(n_links=40, rows_per_link=12, seed=5), seed=0, test_frac=0.0).model,
               d / "model.json")
    site = synthetic_links(n_links=30, rows_per_link=20, seed=21)
    site = site.with_columns(range_m=site.range_m + 0.25)  # another site's antenna delay
    few = np.zeros(len(site), dtype=bool)
    few[np.random.default_rng(0).choice(len(site), 40, replace=False)] = True
    write_uwb_csv(site.select(few), d / "few.uwb.csv")
    write_uwb_csv(site.select(~few), d / "held.uwb.csv")
    return {"dir": d, "model": d / "model.json", "few": d / "few.uwb.csv", "held": d / "held.uwb.csv"}


def _json(capsys: pytest.CaptureFixture) -> dict:
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    return json.loads(out)


def test_few_shot_writes_a_better_model(files: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    out = files["dir"] / "adapted.json"
    assert main(["adapt", "--model", str(files["model"]), "--labels", str(files["few"]), "--out", str(out),
                 "--seed", "1", "--json"]) == 0
    s = _json(capsys)
    assert s["n_labels"] == 40 and s["n_pseudo_labels"] == 0 and s["changed"] is True
    assert set(s["networks"]) == {"lanann", "lbcann", "nbcann"}
    from calib.io.uwbcsv import read_uwb_csv

    held = read_uwb_csv(files["held"])
    before = metrics(predictions(load_model(files["model"]), held, warn=False))["rmse_all_m"]
    after = metrics(predictions(load_model(out), held, warn=False))["rmse_all_m"]
    assert after < 0.6 * before


def _one_line_error(capsys: pytest.CaptureFixture) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_bad_label_file_is_one_line_naming_file_line_and_column(files: dict[str, Path],
                                                                capsys: pytest.CaptureFixture) -> None:
    bad = files["dir"] / "bad.uwb.csv"
    lines = files["few"].read_text().splitlines()
    head = lines[0].split(",")
    row = lines[3].split(",")
    row[head.index("range_m")] = "three"
    bad.write_text("\n".join([lines[0], lines[1], lines[2], ",".join(row)]) + "\n")
    rc = main(["adapt", "--model", str(files["model"]), "--labels", str(bad), "--out", str(files["dir"] / "x.json")])
    err = _one_line_error(capsys)
    assert rc == 2 and "bad.uwb.csv" in err and "4" in err and "range_m" in err
    assert not (files["dir"] / "x.json").exists()


def test_labels_without_truth_and_wrong_modes_are_one_line_errors(files: dict[str, Path],
                                                                  capsys: pytest.CaptureFixture) -> None:
    nolab = files["dir"] / "nolab.uwb.csv"
    nolab.write_text("anchor,range_m,rss_dbm,fppl_dbm\nA1,3.0,-80,-82\n")
    out = str(files["dir"] / "y.json")
    assert main(["adapt", "--model", str(files["model"]), "--labels", str(nolab), "--out", out]) == 2
    assert "no labelled rows" in _one_line_error(capsys)
    assert main(["adapt", "--model", str(files["model"]), "--out", out]) == 2  # neither mode
    assert "either --labels" in _one_line_error(capsys)
    assert main(["adapt", "--model", str(files["model"]), str(files["few"]), "--out", out]) == 2  # no --site
    assert "--site" in _one_line_error(capsys)


@pytest.mark.slow
def test_self_supervised_from_a_walk_without_truth(files: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    run = files["dir"] / "walk"
    simulate("venue-line-1", run, seed=7, minutes=0.5)
    out = files["dir"] / "walk.json"
    assert main(["adapt", "--model", str(files["model"]), str(run / "uwb.log"), "--site", str(run / "site.toml"),
                 "--out", str(out), "--json"]) == 0
    s = _json(capsys)
    assert s["n_labels"] == 0 and s["n_pseudo_labels"] > 100 and s["walks"] == 1
    assert s["pseudo_agreement_m"]["unadapted"] > 0
    info = load_model(out).info
    assert "sigma" in s["networks"] and "rejected" not in s  # the re-smoothing check runs only with --check
    if s["changed"]:
        assert info["adaptations"][-1]["n_labels"] == s["n_pseudo_labels"]
        assert info["adaptations"][-1]["networks"]["sigma"]["chosen"] == s["networks"]["sigma"]["chosen"]
    again = files["dir"] / "walk2.json"
    assert main(["adapt", "--model", str(files["model"]), str(run / "uwb.log"), "--site", str(run / "site.toml"),
                 "--out", str(again), "--json"]) == 0
    _json(capsys)
    assert again.read_bytes() == out.read_bytes()  # reproducible: the same walks give the same model file
    checked = files["dir"] / "walk3.json"
    assert main(["adapt", "--model", str(files["model"]), str(run / "uwb.log"), "--site", str(run / "site.toml"),
                 "--out", str(checked), "--check", "--json"]) == 0
    c = _json(capsys)
    if c["networks"] != {k: v for k, v in c["networks"].items() if v["chosen"] == "none"}:
        assert "adapted" in c["pseudo_agreement_m"]  # a change was judged on the walks smoothed again
        assert c["changed"] is not c.get("rejected", False)
