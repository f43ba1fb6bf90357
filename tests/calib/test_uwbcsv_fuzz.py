"""Property tests: the UWB reader raises InputError on malformed input, and never returns wrong rows."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.errors import InputError
from calib.io.uwbcsv import format_uwb_csv, read_uwb_csv
from calib.records.measurement import UwbTable

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e9, max_value=1e9)
# Within what a DW1000 reports (calib.records.dw1000): values beyond are errors, tested in test_uwbcsv.py.
ranges = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1000.0, max_value=1000.0)
powers = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-150.0, max_value=0.0)
ident = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs", "Cc", "Zl", "Zp")), min_size=1, max_size=6).filter(
    lambda s: s.strip() == s and s != "" and "\x00" not in s and "\ufeff" not in s
)


@st.composite
def tables(draw) -> UwbTable:
    n = draw(st.integers(0, 12))
    t = sorted(draw(st.lists(finite, min_size=n, max_size=n)))
    opt = st.one_of(st.just(math.nan), powers)
    return UwbTable.from_arrays(
        t=t,
        anchor=draw(st.lists(ident, min_size=n, max_size=n)),
        range_m=draw(st.lists(ranges, min_size=n, max_size=n)),
        rss_dbm=draw(st.lists(opt, min_size=n, max_size=n)),
        fppl_dbm=draw(st.lists(opt, min_size=n, max_size=n)),
        nlos=draw(st.lists(st.sampled_from([-1, 0, 1]), min_size=n, max_size=n)),
        extra={"free": draw(st.lists(st.text(alphabet="ab,\" x", max_size=5), min_size=n, max_size=n))},
    )


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype.kind == "f":
        return bool(np.array_equal(np.isnan(a), np.isnan(b)) and np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)]))
    return a.tolist() == b.tolist()


@FUZZ
@given(tables())
def test_valid_tables_round_trip_exactly(table):
    back = read_uwb_csv("fuzz.csv", text=format_uwb_csv(table))
    assert len(back) == len(table)
    for name, arr in table.columns.items():
        assert _same(arr, back.columns[name]), name
    assert back.extra["free"].tolist() == table.extra["free"].tolist()


BAD_NUMBERS = st.sampled_from(["nan", "NaN", "inf", "-inf", "1e999", "abc", "1,2", "--1", "0x10", "1.2.3", "one"])


@FUZZ
@given(tables().filter(lambda t: len(t) > 0), st.data())
def test_one_corrupted_number_is_reported_at_its_line_and_column(table, data):
    text = format_uwb_csv(table)
    rows = list(csv.reader(io.StringIO(text)))
    header = rows[0]
    column = data.draw(st.sampled_from(["range_m", "rss_dbm", "fppl_dbm", "t"]))
    row = data.draw(st.integers(1, len(rows) - 1))
    bad = data.draw(BAD_NUMBERS)
    rows[row][header.index(column)] = bad
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    try:
        read_uwb_csv("fuzz.csv", text=buf.getvalue())
    except InputError as err:
        assert err.line == row + 1
        assert err.column == column
    else:
        raise AssertionError(f"accepted {bad!r} in column {column}")


@FUZZ
@given(st.text(max_size=300))
def test_random_text_raises_only_input_error(text):
    try:
        table = read_uwb_csv("fuzz.csv", text=text)
    except InputError as err:
        assert "\n" not in str(err).rstrip()
        return
    # Accepted: every returned row must be a finite range with an anchor.
    assert np.all(np.isfinite(table.range_m))
    assert all(a != "" for a in table.anchor.tolist())


@FUZZ
@given(st.lists(st.sampled_from(["t", "anchor", "range_m", "rss_dbm", "nlos", "x", ""]), min_size=1, max_size=6),
       st.lists(st.lists(st.sampled_from(["", "0", "1", "2.5", "A", "-inf", " ", "nan", "1e3"]), max_size=7), max_size=6))
def test_random_grids_raise_only_input_error(header, rows):
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([header, *rows])
    try:
        table = read_uwb_csv("fuzz.csv", text=buf.getvalue())
    except InputError:
        return
    assert len(table) == len(rows)
    ri = header.index("range_m")
    assert table.range_m.tolist() == [float(r[ri]) for r in rows]
