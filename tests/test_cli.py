"""The command line: one JSON object with --json, one-line errors and exit 2 on bad input, never a traceback."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from app.cli import main

GOOD = "t,anchor,range_m,rss_dbm,fppl_dbm,true_range_m,nlos,group\n0,A,1.2,-80,-82,1.0,0,g\n0.1,A,2.5,-85,-95,2.0,1,g\n"


def test_info_json_is_one_object(tmp_path, capsys):
    p = tmp_path / "x.uwb.csv"
    p.write_text(GOOD)
    assert main(["info", str(p), "--json"]) == 0
    out = capsys.readouterr().out
    obj = json.loads(out)
    assert out.count("\n") == 1
    assert obj["rows"] == 2 and obj["n_los"] == 1 and obj["n_nlos"] == 1
    assert obj["raw_bias_rmse_los_m"] == pytest.approx(0.2)
    assert obj["raw_bias_rmse_nlos_m"] == pytest.approx(0.5)


def test_info_text(tmp_path, capsys):
    p = tmp_path / "x.uwb.csv"
    p.write_text(GOOD)
    assert main(["info", str(p)]) == 0
    assert "LoS 1, NLoS 1" in capsys.readouterr().out


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    p = tmp_path / "bad.uwb.csv"
    p.write_text("t,anchor,range_m\n0,A,1\n0.1,A,oops\n")
    r = subprocess.run([sys.executable, "-m", "app.cli", "info", str(p)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert f"{p}:3 column 'range_m'" in lines[0]


def test_score_json_and_missing_truth_error(tmp_path, capsys):
    traj = tmp_path / "e.csv"
    traj.write_text("t,x,y,z\n0,0,0,0\n1,1,0,0\n2,0.3,0.4,0\n")
    truth = tmp_path / "truth.csv"
    truth.write_text("t,x,y,z\n0,0,0,0\n2,2,0,0\n")
    assert main(["score", str(traj), "--truth", str(truth), "--loop", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert set(obj) == {"n", "rmse_2d_m", "rmse_3d_m", "mean_2d_m", "p95_2d_m", "loop_closure_m"}
    assert obj["n"] == 3 and obj["loop_closure_m"] == pytest.approx(0.5)
    assert main(["score", str(traj)]) == 2
    assert "--truth" in capsys.readouterr().err


def test_run_captured_returns_stdout_and_raises_with_the_command_and_its_stderr(tmp_path, capsys):
    from app.cli import CommandError, run_captured
    from calib.errors import OlucError

    p = tmp_path / "x.uwb.csv"
    p.write_text(GOOD)
    assert json.loads(run_captured(["info", p, "--json"]))["rows"] == 2
    bad = tmp_path / "bad.uwb.csv"
    bad.write_text("t,anchor,range_m\n0,A,1\n0.1,A,oops\n")
    with pytest.raises(CommandError) as err:
        run_captured(["info", bad])
    assert isinstance(err.value, OlucError) and err.value.returncode == 2
    assert f"`oluc info {bad}` exited with 2" in str(err.value) and f"{bad}:3 column 'range_m'" in str(err.value)
    assert f"{bad}:3 column 'range_m'" in capsys.readouterr().err  # stderr still reaches the terminal
    with pytest.raises(CommandError, match="exited with 2"):
        run_captured(["info", "--no-such-option"])  # argparse's exit is an error too, not SystemExit


def test_version_names_the_installed_release():
    from importlib.metadata import version

    r = subprocess.run([sys.executable, "-m", "app.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0
    assert r.stdout.strip() == f"oluc {version('oluc')}"


def _subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out += [sub, *_subclasses(sub)]
    return out


def _instance(cls: type, message: str):
    """An instance of an OlucError subclass, whatever its constructor's keywords."""
    import inspect

    params = [p for p in inspect.signature(cls.__init__).parameters.values() if p.name != "self"]
    kw = {}
    args = []
    for p in params:
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) or p.default is not p.empty:
            continue
        value = {"path": "f.csv", "returncode": 2, "argv": ["bad"], "stderr": message}.get(p.name, message)
        if p.kind == p.KEYWORD_ONLY:
            kw[p.name] = value
        else:
            args.append(value)
    if not args and not kw:
        return cls(message)
    return cls(*args, **kw)


def test_every_oluc_error_is_one_line_on_stderr_and_exit_2(monkeypatch, capsys):
    """Input, configuration, model and output errors (and every command's own) print one line, no traceback."""
    import importlib

    from app import cli
    from calib.errors import ConfigError, InputError, ModelError, OlucError

    for name in cli.COMMAND_MODULES:
        importlib.import_module(name)
    classes = _subclasses(OlucError)
    assert {InputError, ConfigError, ModelError} <= set(classes)
    for cls in classes:
        exc = _instance(cls, "bad\nthing")

        def boom(args, exc=exc):
            raise exc

        monkeypatch.setattr(importlib.import_module("app.commands.info"), "run", boom)
        assert cli.main(["info", "x"]) == 2, cls
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("oluc info: error: ") and "bad" in err[0], (cls, err)


def test_calib_labels_help_explains_the_nlos_choices(capsys):
    import pytest

    from app.cli import main

    with pytest.raises(SystemExit):
        main(["calib", "labels", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for phrase in ("0 (default): every range LoS", "1: every range NLoS", "[obstacles]",
                   "lab-nlos sessions are labelled with --nlos geometry"):
        assert phrase in text
