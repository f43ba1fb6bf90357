"""YAML configuration files (PyYAML) with one-line errors naming the file and line."""

from __future__ import annotations

from pathlib import Path

import pytest

from calib.errors import InputError
from calib.importers import miluv, rcv
from calib.yamlfile import load_yaml


def test_every_entry_knows_its_line(tmp_path: Path) -> None:
    path = tmp_path / "a.yaml"
    path.write_text('# comment\n"0":\n  "1": "[1, 2, 3]"\n\nlist:\n  - position:\n      data: [1, 2]\n')
    doc = load_yaml(path)
    assert doc.data == {"0": {"1": "[1, 2, 3]"}, "list": [{"position": {"data": [1, 2]}}]}
    assert (doc.line("0"), doc.line("0", "1"), doc.line("list", 0), doc.line("list", 0, "position", "data")) == (
        2, 3, 6, 7)
    err = doc.error("bad", "0", "1", column="x")
    assert (err.path, err.line, err.column) == (str(path), 3, "x")


def test_text_that_is_not_yaml_is_refused_at_its_line(tmp_path: Path) -> None:
    path = tmp_path / "anchor.yaml"
    path.write_text("anchor1:\n  - position:\n      data: [1, 2\n")
    with pytest.raises(InputError, match="not valid YAML") as info:
        load_yaml(path)
    assert info.value.path == str(path) and info.value.line is not None


_TIMESHIFT = "timeshift_ns: 577362060\ntimeshift_s: 1706818860\n"
_TAGS = 'ifo001:\n  "10": "[0.1, 0.2, 0.3]"\n  "11": [0.4, 0.5, 0.6]\n'
_ANCHOR = "anchor1:\n  - position:\n      data: [1, 2, 3]\n  - orientation:\n      data: [0, 0, 0, 1]\n"


@pytest.mark.parametrize(("reader", "text", "want"), [
    (miluv._read_timeshift, _TIMESHIFT, (1706818860, 577362060)),
    (lambda p: miluv._read_vector_map(p)["ifo001"]["11"].tolist(), _TAGS, [0.4, 0.5, 0.6]),
    (lambda p: rcv._read_anchor_yaml(p)["anchor1"]["orientation"].tolist(), _ANCHOR, [0.0, 0.0, 0.0, 1.0]),
])
def test_the_published_layouts_are_read(tmp_path: Path, reader, text: str, want) -> None:
    path = tmp_path / "x.yaml"
    path.write_text(text)
    assert reader(path) == want


@pytest.mark.parametrize(("reader", "text", "match", "line", "column"), [
    (miluv._read_timeshift, "timeshift_ns: 5.5\ntimeshift_s: 1706818860\n", "timeshift_s: <int>", 1, None),
    (miluv._read_timeshift, "timeshift_s: 1706818860\n", "key is missing", None, "timeshift_ns"),
    (miluv._read_vector_map, _TAGS + '  "12": "[1, 2]"\n', "not 3 finite numbers", 4, None),
    (miluv._read_vector_map, "- a\n- b\n", "top-level keys", None, None),
    (rcv._read_anchor_yaml, _ANCHOR.replace("orientation:\n      data:", "orientation:"), "expected 'anchor<k>:'", 4,
     None),
    (rcv._read_anchor_yaml, _ANCHOR.replace("data: [1, 2, 3]", "data: [1, x, 3]"), "not a list of numbers", 3, None),
    (rcv._read_anchor_yaml, "anchor1:\n  - orientation:\n      data: [0, 0, 0, 1]\n", "anchor has no position", None,
     "anchor1"),
    (rcv._read_anchor_yaml, "", "no anchors", None, None),
])
def test_a_bad_file_is_one_error_naming_its_line(tmp_path: Path, reader, text, match, line, column) -> None:
    path = tmp_path / "x.yaml"
    path.write_text(text)
    with pytest.raises(InputError, match=match) as info:
        reader(path)
    assert (info.value.path, info.value.line, info.value.column) == (str(path), line, column)
