"""What ``oluc`` prints: one training-domain warning per run (the detail with -v), the evaluate table with units
and each row once, no empty tag name, and the train options' choices and defaults those of the library."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import re
from pathlib import Path

import pytest

from app.cli import build_parser, main
from calib.io.uwbcsv import write_uwb_csv
from models.synthetic import synthetic_links


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("msg")
    data = d / "lab.uwb.csv"
    write_uwb_csv(synthetic_links(n_links=30, rows_per_link=12, seed=5), data)
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["train", str(data), "--out", str(d / "model.json"), "--workers", "1", "--json"]) == 0
    return {"data": data, "model": d / "model.json"}


def _domain_warnings(caplog: pytest.LogCaptureFixture) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.levelno == logging.WARNING and "training domain" in r.getMessage()]


def test_evaluate_warns_once_and_prints_each_row_once_with_units(model, capsys, caplog):
    with caplog.at_level(logging.WARNING):
        assert main(["evaluate", "--model", str(model["model"]), str(model["data"])]) == 0
    out = capsys.readouterr().out
    (warning,) = _domain_warnings(caplog)  # the held-out rows of the training file lie partly outside
    assert "rows (" in warning.getMessage() and "-v" in warning.getMessage()
    assert "outside the training domain" not in out and out.count("cascade (mixture)") == 1
    assert "range RMSE, m" in out
    assert not [r for r in caplog.records if r.levelno == logging.INFO and "training range" in r.getMessage()]


def test_the_detail_of_the_domain_warning_with_verbose(model, capsys, caplog):
    with caplog.at_level(logging.INFO):
        assert main(["-v", "evaluate", "--model", str(model["model"]), str(model["data"]), "--json"]) == 0
    notes = json.loads(capsys.readouterr().out)["domain_notes"]
    details = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO and "training range" in
               r.getMessage()]
    assert len(_domain_warnings(caplog)) == 1 and len(details) == len(notes) >= 1


def test_localize_of_an_untagged_walk_names_no_empty_tag(tmp_path, capsys):
    assert main(["simulate", "lab-los", "--out", str(tmp_path / "run"), "--minutes", "0.5"]) == 0
    capsys.readouterr()
    assert main(["localize", str(tmp_path / "run"), "--site", str(tmp_path / "run" / "site.toml"),
                 "--out", str(tmp_path / "t.csv")]) == 0
    out = capsys.readouterr().out
    assert "tag ''" not in out and re.match(r"\d+ estimates from \d+ ranges \(rls, 2-D\) -> ", out)


def test_train_choices_and_defaults_are_the_librarys():
    from models.train import TrainConfig

    (train,) = [a.choices["train"] for a in build_parser()._actions if getattr(a, "choices", None)
                and "train" in a.choices]
    by_dest = {a.dest: a for a in train._actions}
    for name in ("target", "combine"):
        assert by_dest[name].default == getattr(TrainConfig(), name)
    assert set(by_dest["combine"].choices) == {"routed", "mixture"}
