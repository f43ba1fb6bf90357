"""A corrupted copy of a real data set is refused, the InputError naming the file, line and column at fault."""

from __future__ import annotations

import pytest
from refusal_support import refusal, set_cell

from calib.importers import miluv, rcv

IMPORTERS = {"miluv": miluv.import_dataset, "rcv": rcv.import_dataset}


@pytest.mark.parametrize(
    ("source", "name", "line", "column", "value", "reason"),
    [
        ("miluv", "uwb_range.csv", 17, "range_raw", "4.3x", "not a number"),
        ("miluv", "uwb_range.csv", 9, "gt_range", "inf", "finite"),
        ("miluv", "uwb_range.csv", 23, "timestamp", "0.1", "backwards"),
        ("miluv", "uwb_range.csv", 5, "to_id", "7", "neither a tag"),
        ("miluv", "mocap.csv", 120, "timestamp", "abc", "not a number"),
        ("miluv", "mocap.csv", 250, "pose.position.y", "", "empty"),
        ("miluv", "mocap.csv", 300, "pose.orientation.w", "0.5", "norm"),
        ("rcv", "anchor_2.csv", 40, "Range", "1.2m", "not a number"),
        ("rcv", "anchor_3.csv", 7, "Rxpower", "-inf", "finite"),
        ("rcv", "anchor_1.csv", 12, "Position Y", "", "empty"),
        ("rcv", "anchor_4.csv", 30, "Time", "2024-01-01 00:00:00.000000", "backwards"),
        ("rcv", "gt.csv", 500, "Time", "yesterday", "not a date"),
        ("rcv", "gt.csv", 42, "Orientation W", "3.0", "norm"),
        ("rcv", "gt.csv", 100, "Position X", "nan", "finite"),
    ],
)
def test_a_corrupted_copy_is_refused_naming_file_line_and_column(
    request, tmp_path, source, name, line, column, value, reason
):
    folder = request.getfixturevalue(f"{source}_copy")  # the copy lies in tmp_path / "src"
    set_cell(folder / name, line, column, value)
    where = refusal(IMPORTERS[source], tmp_path / "src", tmp_path / "out", match=reason)
    assert where == (str(folder / name), line, column)
