"""The ``oluc`` argument parser: help that states every default, examples kept as written, "did you mean" on a
mistyped choice, and options whose default and choices come from the config dataclass they fill."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import textwrap
import types
import typing
from typing import Any, Sequence

# Defaults that say nothing worth printing: an option that is off unless given.
_UNSTATED = (None, False, argparse.SUPPRESS)


def states_default(action: argparse.Action) -> bool:
    """Whether ``action`` has a default worth stating in its help."""
    d = action.default
    if isinstance(d, (list, tuple)) and not d:
        return False
    return not any(d is u for u in _UNSTATED) and not (isinstance(d, bool) and not d)


def _default_text(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(str(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


class HelpFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to an option's help unless it already says its default; keeps indented paragraphs of
    a description or epilog (the examples) as written and fills the others."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if states_default(action) and "default" not in text:
            text += f" (default: {_default_text(action.default).replace('%', '%%')})"
        return text

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for para in textwrap.dedent(text).strip("\n").split("\n\n"):
            if any(line.startswith("  ") for line in para.splitlines()):
                out.append("\n".join(indent + line for line in para.splitlines()))
            else:
                out.append(super()._fill_text(para, width, indent))
        return "\n\n".join(out)


class Parser(argparse.ArgumentParser):
    """``oluc``'s parser class, inherited by every sub-command's parser."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def _check_value(self, action: argparse.Action, value: Any) -> None:
        if action.choices is not None and value not in action.choices:
            choices = [str(c) for c in action.choices]
            close = difflib.get_close_matches(str(value), choices, n=1, cutoff=0.6)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise argparse.ArgumentError(
                action, f"invalid choice: {str(value)!r} ({hint}choose from {', '.join(choices)})")


def add_json_option(p: argparse.ArgumentParser | argparse._ArgumentGroup, what: str = "") -> None:
    """``--json``: the command's result as one JSON object on stdout; ``what`` says what the object holds."""
    p.add_argument("--json", action="store_true", help="one JSON object on stdout" + (f": {what}" if what else ""))


def examples(*lines: str) -> str:
    """An epilog of example command lines."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


# -- options that fill a config dataclass (defaults and choices taken from its fields) -------------------------------


def _field(cls: type, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise ValueError(f"{cls.__name__} has no field {name!r}")


def field_default(cls: type, name: str) -> Any:
    f = _field(cls, name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise ValueError(f"{cls.__name__}.{name} has no default")


def _hint(cls: type, name: str) -> Any:
    hint = typing.get_type_hints(cls)[name]
    # ``X | None``: the option's value is X; None stays the default (the option not given).
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        return args[0]
    return hint


def literal_choices(cls: type, name: str) -> tuple[Any, ...] | None:
    """The values of a ``Literal[...]`` field (None for any other type)."""
    hint = _hint(cls, name)
    return typing.get_args(hint) if typing.get_origin(hint) is typing.Literal else None


def add_field_option(group: Any, flag: str, cls: type, name: str, *, help: str,
                     default: Any = dataclasses.MISSING, **kwargs: Any) -> argparse.Action:
    """``flag`` for the field ``cls.name``: its dest is the field's name, its default the field's (or ``default``),
    its choices a Literal field's values and its type the field's (int, float or str)."""
    choices = literal_choices(cls, name)
    if choices is not None:
        kwargs.setdefault("choices", choices)
    else:
        hint = _hint(cls, name)
        if hint in (int, float) and kwargs.get("action") is None:
            kwargs.setdefault("type", hint)
    value = field_default(cls, name) if default is dataclasses.MISSING else default
    return group.add_argument(flag, dest=name, default=value, help=help, **kwargs)


def config_from_args(cls: type, args: argparse.Namespace, names: Sequence[str], **values: Any) -> Any:
    """``cls`` with ``names`` taken from the parsed options of the same dest, and ``values`` as given."""
    return cls(**{n: getattr(args, n) for n in names}, **values)
