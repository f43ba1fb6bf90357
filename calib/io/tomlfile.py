"""The TOML configuration files (``site.toml``, ``clock.toml``): read, and checked value by value.

Every fault is a :class:`~calib.errors.ConfigError` naming the file, the line where it can be found and the key:
bytes that are not UTF-8, bad TOML, a table given as a number, a number that is not finite or not plausible.
A UTF-8 byte order mark (what some Windows editors write) is accepted.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import ConfigError
from calib.io.inputfile import read_regular

_BOM = b"\xef\xbb\xbf"
# A configuration file is a few kilobytes; a larger one is something else, and tomllib would hold all of it.
MAX_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class TomlDoc:
    """A parsed TOML file, with its text kept to say on which line a bad key stands."""

    path: str
    text: str
    data: dict[str, Any]

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(message, path=self.path, line=key_line(self.text, key), key=key)


def load_toml(path: str | Path) -> TomlDoc:
    path_s = str(path)
    try:
        raw = read_regular(path, MAX_BYTES)
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror or exc}", path=path_s) from None
    if len(raw) > MAX_BYTES:
        raise ConfigError(f"larger than {MAX_BYTES // (1024 * 1024)} MiB: not a configuration file", path=path_s)
    if raw.startswith(_BOM):
        raw = raw[len(_BOM):]
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        column = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(f"not UTF-8 text: byte 0x{raw[exc.start]:02x} at column {column}",
                          path=path_s, line=line) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        # Python 3.11's tomllib puts the position only in the message: "... (at line 3, column 6)".
        m = re.search(r"\(at line (\d+), column (\d+)\)", str(exc))
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", str(exc))
        col = f" (column {m.group(2)})" if m else ""
        raise ConfigError(f"not valid TOML: {reason}{col}", path=path_s,
                          line=int(m.group(1)) if m else None) from None
    except RecursionError:
        raise ConfigError("not valid TOML: arrays or tables nested too deeply", path=path_s) from None
    return TomlDoc(path_s, text, data)


def _key_parts(text: str) -> tuple[str, ...]:
    return tuple(p.strip().strip("\"'") for p in text.split("."))


def key_line(text: str, key: str) -> int | None:
    """The line where ``key`` (dotted: ``anchors.A1``) or the nearest table above it is written, if found."""
    want = _key_parts(key)
    table: tuple[str, ...] = ()
    best_len, best_line = 0, None
    for i, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if s.startswith("["):
            table = _key_parts(s.split("#", 1)[0].strip().strip("[]"))
            full = table
        elif "=" in s:
            full = table + _key_parts(s.split("=", 1)[0])
        else:
            continue
        if len(full) > best_len and want[: len(full)] == full:
            best_len, best_line = len(full), i
    return best_line


def table(doc: TomlDoc, key: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise doc.error(key, f"must be a table ([{key}]), not {_kind(value)}")
    return value


def string(doc: TomlDoc, key: str, value: Any) -> str:
    if not isinstance(value, str):
        raise doc.error(key, f"must be a string, not {_kind(value)}")
    return value


def number(doc: TomlDoc, key: str, value: Any, *, limit: float = math.inf, positive: bool = False) -> float:
    """A finite number with |value| <= limit (and > 0 where ``positive``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise doc.error(key, f"must be a number, not {_kind(value)}")
    v = float(value)
    if not math.isfinite(v):
        raise doc.error(key, f"{value!r} is not a finite number")
    if abs(v) > limit:
        raise doc.error(key, f"{value!r} is out of range (|value| <= {limit:g})")
    if positive and not v > 0:
        raise doc.error(key, f"{value!r} must be positive")
    return v


def vec3(doc: TomlDoc, key: str, value: Any, *, limit: float) -> NDArray[np.float64]:
    if not isinstance(value, list) or len(value) != 3:
        raise doc.error(key, "must be a list of 3 numbers [x, y, z]")
    return np.array([number(doc, key, v, limit=limit) for v in value], dtype=np.float64)


def _kind(value: Any) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return f"the string {value[:40]!r}"
    return f"{type(value).__name__} {value!r}"[:60]
