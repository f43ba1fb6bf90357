"""``oluc.toml`` / ``--config F``: a table per command, its keys the long options; the command line overrides."""

from __future__ import annotations

import argparse
import json

import pytest

from app.cli import main, parse_args, run_captured
from app.configfile import apply_config


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


LOCALIZE = ["localize", "u.csv", "--site", "s.toml", "--out", "o.csv"]


def test_oluc_toml_in_the_working_directory_sets_defaults_and_the_command_line_overrides(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path / "oluc.toml", '[localize]\nmethod = "gtsam"\nrobust = "cauchy"\nlag-s = 5\n'
                                   'no-covariance = true\nstart-near = [1, 2, 0.5]\n')
    args = parse_args(LOCALIZE)
    assert (args.method, args.robust, args.lag_s, args.covariance) == ("gtsam", "cauchy", 5.0, False)
    assert args.start_near == [1.0, 2.0, 0.5]
    args = parse_args([*LOCALIZE, "--method", "rls", "--lag-s", "2"])
    assert (args.method, args.lag_s, args.robust) == ("rls", 2.0, "cauchy")
    # Another command's defaults are untouched.
    assert parse_args(["score", "t.csv", "--loop"]).loop_edge_s == 0.0


def test_config_option_names_the_file_and_required_options_may_come_from_it(tmp_path):
    cfg = _write(tmp_path / "deploy.toml", '[localize]\nsite = "site.toml"\nout = "traj.csv"\n')
    args = parse_args(["--config", str(cfg), "localize", "walk.csv"])
    assert (args.site, args.out) == ("site.toml", "traj.csv")


def test_nested_commands_and_append_options(tmp_path):
    cfg = _write(tmp_path / "c.toml", '[calib.labels]\nup-axis = "y"\nnlos = "geometry"\n'
                                      '[track]\nport = ["/dev/ttyA"]\nno-viewer = true\n')
    labels = parse_args(["--config", str(cfg), "calib", "labels", "--mocap", "m", "--uwb", "u", "--site", "s",
                         "--out", "o"])
    assert (labels.up_axis, labels.nlos) == ("y", "geometry")  # through the option's own type
    track = ["--config", str(cfg), "track", "--site", "s", "--model", "raw"]
    assert parse_args(track).port == ["/dev/ttyA"] and parse_args(track).no_viewer is True
    # The command line's ports replace the file's, not add to them.
    assert parse_args([*track, "--port", "/dev/ttyB", "--port", "/dev/ttyC"]).port == ["/dev/ttyB", "/dev/ttyC"]


def test_an_option_typed_by_a_registered_name_is_converted_as_on_the_command_line(tmp_path):
    parser = argparse.ArgumentParser()
    walk = parser.add_subparsers(dest="command").add_parser("walk")
    walk.register("type", "metres", float)
    walk.add_argument("--step-m", type="metres")
    apply_config(_write(tmp_path / "c.toml", '[walk]\nstep-m = 0.5\n'), parser, ["walk"])
    assert parser.parse_args(["walk"]).step_m == parser.parse_args(["walk", "--step-m", "0.5"]).step_m == 0.5


@pytest.mark.parametrize("text,line,key,why", [
    ('[localize]\nmethd = "gtsam"\n', 2, "localize.methd", "did you mean 'method'?"),
    ('[localize]\nmethod = "kalman"\n', 2, "localize.method", "'kalman' is not one of rls"),
    ('[localize]\nlag-s = "long"\n', 2, "localize.lag-s", "expected a number, not the string 'long'"),
    ('[localize]\nsmooth-window = 2.5\n', 2, "localize.smooth-window", "expected an integer, not float"),
    ('[localize]\nno-covariance = 1\n', 2, "localize.no-covariance", "expected true or false"),
    ('[localize]\nstart-near = [1, 2]\n', 2, "localize.start-near", "expected a list of 3, not of 2"),
    ('[localise]\nmethod = "gtsam"\n', 1, "localise", "did you mean 'localize'?"),
    ('[train]\nepochs = 3\n', 2, "train.epochs", "[train] has no option 'epochs'"),  # checked though not run
    ('[calib.labels]\nup-axis = "x"\n', 2, "calib.labels.up-axis", "'x' is not one of y, z"),
    ('localize = 3\n', 1, "localize", "must be a table [localize]"),
    ('[localize\n', 1, None, "not valid TOML"),
])
def test_a_bad_config_is_one_line_naming_file_table_and_key(tmp_path, capsys, text, line, key, why):
    where = f"c.toml:{line}" + (f" key '{key}'" if key is not None else "")
    cfg = _write(tmp_path / "c.toml", text)
    with pytest.raises(SystemExit) as exc:
        main(["--config", str(cfg), *LOCALIZE])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert where in err and why in err, err


def test_a_missing_config_file_is_an_error(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--config", str(tmp_path / "none.toml"), *LOCALIZE])
    assert "none.toml: cannot read" in capsys.readouterr().err


def test_localize_runs_from_the_config_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "lab-los", "--out", "run", "--minutes", "0.5"]) == 0
    _write(tmp_path / "oluc.toml", '[localize]\nsite = "run/site.toml"\nout = "traj.csv"\nmethod = "gtsam"\n'
                                   'json = true\n')
    capsys.readouterr()
    assert main(["localize", "run"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["method"] == "gtsam" and (tmp_path / "traj.csv").is_file()
    # Sub-commands run in-process (the demo's steps) follow their own arguments, not the user's file.
    out = run_captured(["localize", "run", "--site", "run/site.toml", "--out", "t2.csv"])
    assert "(rls, 2-D)" in out
