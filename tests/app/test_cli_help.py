"""Every option of every ``oluc`` command says what it does and its default, and every command shows an example."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Literal

import pytest

from app.argtools import HelpFormatter, states_default
from app.cli import build_parser, main
from fusion.estimators import METHODS


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, path + (name,))


def _leaf(parser: argparse.ArgumentParser) -> bool:
    return not any(isinstance(a, argparse._SubParsersAction) for a in parser._actions)


def _faults(parser: argparse.ArgumentParser) -> list[str]:
    formatter = HelpFormatter(prog="oluc")
    faults = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)):
            continue
        name = "/".join(action.option_strings) or action.dest
        if not action.help or action.help is argparse.SUPPRESS:
            faults.append(f"{name}: no help")
            continue
        text = formatter._expand_help(action)
        if states_default(action) and "default" not in text:
            faults.append(f"{name}: default {action.default!r} not stated")
    return faults


COMMANDS = list(_commands(build_parser()))


def test_every_command_is_walked():
    names = {" ".join(p) for p, _ in COMMANDS}
    assert {"localize", "calib labels", "calib site", "track", "replay", "evaluate", "demo"} <= names


@pytest.mark.parametrize("path,parser", COMMANDS, ids=[" ".join(p) or "oluc" for p, _ in COMMANDS])
def test_every_option_has_help_and_its_default(path, parser):
    assert _faults(parser) == []


@pytest.mark.parametrize("path,parser", [c for c in COMMANDS if c[0] and _leaf(c[1])],
                         ids=[" ".join(p) for p, s in COMMANDS if p and _leaf(s)])
def test_every_command_has_an_example(path, parser):
    assert parser.epilog and f"oluc {' '.join(path)}" in parser.epilog
    assert f"  oluc {' '.join(path)}" in parser.format_help()  # kept as written, one example a line


def test_the_walk_catches_a_missing_help_and_an_unstated_default():
    p = argparse.ArgumentParser()
    p.add_argument("--quiet-default", type=int, default=3, help="a count")
    p.add_argument("--nothing")
    # The oluc formatter states the default; a plain parser's help would not, and the walk says so.
    assert _faults(p) == ["--nothing: no help"]
    assert "(default: 3)" in HelpFormatter(prog="x")._expand_help(p._actions[1])
    p._actions[1].help = "a count"
    formatter = argparse.HelpFormatter(prog="x")
    assert "default" not in formatter._expand_help(p._actions[1])


def test_method_help_names_the_choices_and_the_default(capsys):
    with pytest.raises(SystemExit):
        main(["localize", "--help"])
    out = capsys.readouterr().out
    assert "{" + ",".join(METHODS) + "}" in out and "(default: rls)" in out
    assert "(default: huber)" in out and "(default: 4)" in out  # the smoother's and the RLS's tuning


def test_a_mistyped_command_names_the_likely_one(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["trakc", "--port", "x"])
    assert exc.value.code == 2
    assert "did you mean 'track'?" in capsys.readouterr().err


def test_a_mistyped_choice_names_the_likely_one(capsys):
    with pytest.raises(SystemExit):
        main(["localize", "u.csv", "--site", "s", "--out", "o", "--method", "gtsm"])
    assert "did you mean 'gtsam'?" in capsys.readouterr().err


def test_localize_options_take_defaults_and_choices_from_the_config_classes():
    import typing

    from calib.records.correction import NoiseRule
    from fusion.conditioning import ConditioningConfig
    from fusion.localize import RangeSource
    from fusion.rls import RlsConfig
    from fusion.smoother import MotionModel, RobustKernel, SmootherConfig

    args = build_parser().parse_args(["localize", "u.csv", "--site", "s", "--out", "o"])
    for cls, names in ((RangeSource, ("default_sigma_m", "pm_threshold_db", "noise_rule")),
                       (ConditioningConfig, ("smoothing_window", "max_rate_mps", "max_range_m", "min_range_m")),
                       (RlsConfig, ("process_psd_m2_s", "gate_sigma")),
                       (SmootherConfig, ("epoch_s", "motion", "robust", "robust_k", "lag_s", "accel_psd_m2_s3",
                                         "covariance"))):
        for name in names:
            assert getattr(args, name) == getattr(cls(), name), name
    (localize,) = [c for p, c in COMMANDS if p == ("localize",)]
    choices = {a.dest: a.choices for a in localize._actions}
    assert tuple(choices["motion"]) == typing.get_args(MotionModel)
    assert tuple(choices["robust"]) == typing.get_args(RobustKernel)
    assert tuple(choices["noise_rule"]) == typing.get_args(NoiseRule)


@dataclasses.dataclass(frozen=True)
class Cfg:
    mode: Literal["a", "b"] = "b"
    rate_hz: float | None = None
    count: int = 3


def test_add_field_option_reads_the_dataclass():
    from app.argtools import add_field_option, config_from_args

    p = argparse.ArgumentParser()
    add_field_option(p, "--mode", Cfg, "mode", help="m")
    add_field_option(p, "--rate", Cfg, "rate_hz", help="r")
    add_field_option(p, "--count", Cfg, "count", help="c")
    args = p.parse_args(["--rate", "2.5"])
    assert config_from_args(Cfg, args, ("mode", "rate_hz", "count")) == Cfg(rate_hz=2.5)
    assert p.parse_args(["--count", "7"]).count == 7
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "c"])
