"""Reading a YAML file (PyYAML ``safe_load``) with the project's one-line errors: file, line and key.

PyYAML's values carry no positions, so the file is composed once more into nodes to know the line of every entry.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from calib.csvtext import read_text
from calib.errors import InputError

Key = tuple[str, ...]  # the path to an entry: mapping keys as text, sequence indices as str(i)


@dataclass(frozen=True, eq=False)
class YamlDoc:
    """A YAML file's value (``data``) and the file line of each entry (a mapping key's line, a sequence item's)."""

    path: str
    data: Any
    lines: dict[Key, int]

    def line(self, *key: object) -> int | None:
        return self.lines.get(tuple(str(k) for k in key))

    def error(self, message: str, *key: object, column: str | None = None) -> InputError:
        """An InputError at the line of the entry ``key`` (the whole file for no key)."""
        return InputError(message, path=self.path, line=self.line(*key) if key else None, column=column)


def _entry_lines(node: yaml.Node, prefix: Key, out: dict[Key, int]) -> None:
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = (*prefix, str(key_node.value))
            out[key] = key_node.start_mark.line + 1
            _entry_lines(value_node, key, out)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            key = (*prefix, str(i))
            out[key] = item.start_mark.line + 1
            _entry_lines(item, key, out)


def load_yaml(path: str | Path) -> YamlDoc:
    """The file's value by ``yaml.safe_load``; text that is not YAML is an InputError at the line PyYAML names."""
    path_s = str(path)
    text = read_text(path, kind="YAML")
    try:
        data = yaml.safe_load(text)
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(f"not valid YAML: {problem}", path=path_s,
                         line=None if mark is None else mark.line + 1) from None
    lines: dict[Key, int] = {}
    if node is not None:
        _entry_lines(node, (), lines)
    return YamlDoc(path_s, data, lines)
