"""YAML configuration files (PyYAML) with one-line errors naming the file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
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


def test_miluv_timeshift_and_vectors(tmp_path: Path) -> None:
    path = tmp_path / "timeshift.yaml"
    path.write_text("timeshift_ns: 577362060\ntimeshift_s: 1706818860\n")
    assert miluv._read_timeshift(path) == (1706818860, 577362060)
    path.write_text("timeshift_ns: 5.5\ntimeshift_s: 1706818860\n")
    with pytest.raises(InputError, match="timeshift_s: <int>") as info:
        miluv._read_timeshift(path)
    assert info.value.line == 1
    path.write_text("timeshift_s: 1706818860\n")
    with pytest.raises(InputError, match="key is missing") as info:
        miluv._read_timeshift(path)
    assert info.value.column == "timeshift_ns"

    tags = tmp_path / "tags.yaml"
    tags.write_text('ifo001:\n  "10": "[0.1, 0.2, 0.3]"\n  "11": [0.4, 0.5, 0.6]\n  "12": "[1, 2]"\n')
    with pytest.raises(InputError, match="not 3 finite numbers") as info:
        miluv._read_vector_map(tags)
    assert info.value.line == 4
    tags.write_text('ifo001:\n  "10": "[0.1, 0.2, 0.3]"\n  "11": [0.4, 0.5, 0.6]\n')
    got = miluv._read_vector_map(tags)
    np.testing.assert_array_equal(got["ifo001"]["11"], [0.4, 0.5, 0.6])


def test_rcv_anchor_yaml_layout_errors_name_the_line(tmp_path: Path) -> None:
    path = tmp_path / "anchor.yaml"
    path.write_text("anchor1:\n  - position:\n      data: [1, 2, 3]\n  - orientation: [0, 0, 0, 1]\n")
    with pytest.raises(InputError, match="expected 'anchor<k>:'") as info:
        rcv._read_anchor_yaml(path)
    assert info.value.line == 4
    path.write_text("anchor1:\n  - orientation:\n      data: [0, 0, 0, 1]\n")
    with pytest.raises(InputError, match="anchor has no position"):
        rcv._read_anchor_yaml(path)
    path.write_text("")
    with pytest.raises(InputError, match="no anchors"):
        rcv._read_anchor_yaml(path)
