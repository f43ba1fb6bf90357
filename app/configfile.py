"""``oluc.toml``: one table per command whose keys are that command's long options (``[localize] method =
"gtsam"``, ``[calib.labels] up-axis = "y"``). Its values become the parser's defaults, so the command line
overrides them; an unknown table or key, or a value of the wrong type, is a one-line error naming the file, the
table and the key."""

from __future__ import annotations

import argparse
import difflib
from pathlib import Path
from typing import Any, Callable

from calib.io.tomlfile import TomlDoc, load_toml

DEFAULT_NAME = "oluc.toml"


def find_config(given: str | None, cwd: Path | None = None) -> Path | None:
    """``--config F`` if given, else ``oluc.toml`` in the working directory if there is one."""
    if given is not None:
        return Path(given)
    path = (cwd or Path.cwd()) / DEFAULT_NAME
    return path if path.is_file() else None


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def command_path(parser: argparse.ArgumentParser, argv: list[str]) -> list[tuple[str, argparse.ArgumentParser]]:
    """The sub-commands named in ``argv`` (``calib labels``), each with its parser: the first word that is not an
    option (or an option's value) at each level."""
    chain: list[tuple[str, argparse.ArgumentParser]] = []
    current, i = parser, 0
    while (subs := _subparsers(current)) and i < len(argv):
        takes_value = {s for a in current._actions if a.nargs != 0 for s in a.option_strings}
        while i < len(argv) and argv[i].startswith("-"):
            i += 1 + (argv[i] in takes_value)
        if i >= len(argv) or argv[i] not in subs:
            break
        current = subs[argv[i]]
        chain.append((argv[i], current))
        i += 1
    return chain


def _long_options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s[2:]: a for a in parser._actions for s in a.option_strings
            if s.startswith("--") and not isinstance(a, (argparse._HelpAction, argparse._VersionAction))}


def _kind(value: Any) -> str:
    return type(value).__name__ if not isinstance(value, str) else f"the string {value[:40]!r}"


def _scalar(value: Any, convert: Callable[[str], Any] | None, what: str) -> Any:
    """One TOML value as the option's ``type`` would make it from the command line; raises ValueError."""
    if isinstance(value, (dict, list)) or isinstance(value, bool):
        raise ValueError(f"expected {what}, not {_kind(value)}")
    if convert is int:
        if not isinstance(value, int):
            raise ValueError(f"expected an integer, not {_kind(value)}")
        return value
    if convert is float:
        if not isinstance(value, (int, float)):
            raise ValueError(f"expected a number, not {_kind(value)}")
        return float(value)
    if convert is None:
        if not isinstance(value, str):
            raise ValueError(f"expected a string, not {_kind(value)}")
        return value
    try:
        return convert(value if isinstance(value, str) else str(value))
    except (argparse.ArgumentTypeError, TypeError, ValueError) as exc:
        raise ValueError(str(exc) or f"{value!r} not accepted") from None


def _converter(action: argparse.Action, parser: argparse.ArgumentParser) -> Callable[[str], Any] | None:
    """The option's ``type``, a name registered with ``parser.register("type", ...)`` looked up as argparse does."""
    if isinstance(action.type, str):
        return parser._registry_get("type", action.type, action.type)
    return action.type


def _checked(value: Any, action: argparse.Action, parser: argparse.ArgumentParser) -> Any:
    many = action.nargs in ("+", "*") or isinstance(action.nargs, int) or isinstance(action, argparse._AppendAction)
    what = "a number" if action.type in (int, float) else "a string"
    convert = _converter(action, parser)
    if many:
        if not isinstance(value, list):
            raise ValueError(f"expected a list, not {_kind(value)}")
        if isinstance(action.nargs, int) and len(value) != action.nargs:
            raise ValueError(f"expected a list of {action.nargs}, not of {len(value)}")
        if action.nargs == "+" and not value:
            raise ValueError("expected a list of one or more")
        out = [_scalar(v, convert, what) for v in value]
    else:
        out = [_scalar(value, convert, what)]
    if action.choices is not None:
        for v in out:
            if v not in action.choices:
                raise ValueError(f"{v!r} is not one of {', '.join(str(c) for c in action.choices)}")
    return out if many else out[0]


def _switch_value(value: bool, action: argparse.Action) -> bool:
    """``no-covariance = true`` stores False in ``covariance``: what the switch stores when given."""
    return bool(action.const) if value else bool(action.default)


def _defaults_for(doc: TomlDoc, name: str, table: dict, parser: argparse.ArgumentParser) -> dict[str, Any]:
    options, subs = _long_options(parser), _subparsers(parser)
    values: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{name}.{key}"
        if key in subs:
            continue
        action = options.get(key)
        if action is None:
            close = difflib.get_close_matches(key, list(options), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise doc.error(dotted, f"[{name}] has no option '{key}'{hint}")
        try:
            if action.nargs == 0:
                if not isinstance(value, bool):
                    raise ValueError(f"expected true or false, not {_kind(value)}")
                values[action.dest] = _switch_value(value, action)
            else:
                values[action.dest] = _checked(value, action, parser)
        except ValueError as exc:
            raise doc.error(dotted, f"[{name}] {key}: {exc}") from None
    return values


def _walk(doc: TomlDoc, names: tuple[str, ...], table: dict,
          parser: argparse.ArgumentParser) -> dict[tuple[str, ...], dict[str, Any]]:
    """The defaults of every command the file configures, by command path; every table is checked."""
    subs = _subparsers(parser)
    out: dict[tuple[str, ...], dict[str, Any]] = {}
    if names:
        out[names] = _defaults_for(doc, ".".join(names), table, parser)
    for key, value in table.items():
        if key in subs:
            name = ".".join(names + (key,))
            if not isinstance(value, dict):
                raise doc.error(name, f"must be a table [{name}] of the options of `oluc {' '.join(names + (key,))}`")
            out.update(_walk(doc, names + (key,), value, subs[key]))
        elif not names:
            close = difflib.get_close_matches(key, list(subs), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise doc.error(key, f"no command '{key}' to configure{hint}")
    return out


def apply_config(path: Path, parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """Check every table of the config file ``path``; set the defaults of the commands ``argv`` names from theirs."""
    doc = load_toml(path)
    configured = _walk(doc, (), doc.data, parser)
    names: tuple[str, ...] = ()
    for word, sub in command_path(parser, argv):
        names += (word,)
        values = configured.get(names, {})
        for action in sub._actions:
            if action.dest in values:
                action.required = False  # given by the file; the command line may still override it
        sub.set_defaults(**values)
        _forget_defaults_of_append(sub, values)


def _forget_defaults_of_append(parser: argparse.ArgumentParser, values: dict[str, Any]) -> None:
    """An ``append`` option adds to its default: a value from the file is only the default, replaced (not added
    to) by the command line's."""
    for action in parser._actions:
        if isinstance(action, argparse._AppendAction) and action.dest in values:
            action.__class__ = _ReplaceDefaultAppend


class _ReplaceDefaultAppend(argparse._AppendAction):
    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        if getattr(namespace, self.dest, None) is self.default:
            setattr(namespace, self.dest, [])
        super().__call__(parser, namespace, values, option_string)
