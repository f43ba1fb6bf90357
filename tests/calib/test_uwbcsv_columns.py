"""The columnar UWB CSV reader: the same rows, values and errors as the row-by-row rules; value limits; a cut
last row; blocks."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.errors import InputError
from calib.io import csvblocks, uwbcsv
from calib.io.uwbcsv import read_uwb_csv

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
HEADER = "t,tag,anchor,range_m,rss_dbm,fppl_dbm,nlos,group,note"


def _exact(monkeypatch, *args, **kw):
    """Read with the columnar path switched off: every block by the row-by-row rules."""
    with monkeypatch.context() as m:
        m.setattr(uwbcsv, "split_fields", lambda *a: None)
        return read_uwb_csv(*args, **kw)


def _outcome(fn):
    try:
        return fn()
    except InputError as err:
        return str(err)


def _same(a, b) -> None:
    if isinstance(a, str) or isinstance(b, str):
        assert a == b
        return
    assert list(a.columns) == list(b.columns) and list(a.extra) == list(b.extra)
    for name in a.columns:
        x, y = a.columns[name], b.columns[name]
        assert x.dtype == y.dtype, name
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert x.tolist() == y.tolist(), name
    for name in a.extra:
        assert a.extra[name].tolist() == b.extra[name].tolist()


CELLS = {
    "t": ["0", "0.5", "1", "2.25", "", "1e1", "-3", "nan", " 4", "x"],
    "tag": ["T1", "T2", "", " T1 ", "ü"],
    "anchor": ["A1", "A2", " A3", "", "anchor-with-a-long-name"],
    "range_m": ["1.5", "0", "-0.5", "999.99", "1000", "1000.01", "-1001", "1e300", "", "nan", "4.", "abc"],
    "rss_dbm": ["-80.5", "", "-150", "0", "0.5", "-151", "inf"],
    "fppl_dbm": ["-82.25", "", "-99"],
    "nlos": ["0", "1", "", "2", " 1"],
    "group": ["g1", "", "walk-3"],
    "note": ["a", "", " b ", "c d"],
}


@FUZZ
@given(st.lists(st.fixed_dictionaries({k: st.sampled_from(v) for k, v in CELLS.items()}), max_size=12),
       st.booleans(), st.sampled_from(["\n", "\r\n"]), st.booleans())
def test_columnar_and_row_rules_agree(rows, final_newline, eol, drop):
    lines = [HEADER] + [",".join(r[k] for k in CELLS) for r in rows]
    text = eol.join(lines) + (eol if final_newline else "")
    from _pytest.monkeypatch import MonkeyPatch

    mp = MonkeyPatch()
    try:
        fast = _outcome(lambda: read_uwb_csv("f.csv", text=text, drop_bad_rows=drop))
        exact = _outcome(lambda: _exact(mp, "f.csv", text=text, drop_bad_rows=drop))
    finally:
        mp.undo()
    _same(fast, exact)


@pytest.mark.parametrize(
    ("cell", "words"),
    [(c, "out of [-1000, 1000] m") for c in ("1e300", "-1000.5", "1000.001")]
    + [(c, "finite") for c in ("nan", "inf")],
)
def test_ranges_no_dw1000_reports_are_errors_with_line_and_column(cell, words):
    text = f"t,anchor,range_m\n0,A,1\n0.1,A,{cell}\n0.2,A,2\n"
    with pytest.raises(InputError) as exc:
        read_uwb_csv("x.csv", text=text)
    assert (exc.value.line, exc.value.column) == (3, "range_m")
    assert words in str(exc.value) and str(exc.value).startswith("x.csv:3 column 'range_m'")


@pytest.mark.parametrize(("header", "cell", "column"),
                         [("rss_dbm", "3", "rss_dbm"), ("fppl_dbm", "-150.5", "fppl_dbm"), ("rss_dbm", "1e300", "rss_dbm")])
def test_powers_out_of_minus_150_to_0_dbm_are_errors(header, cell, column):
    with pytest.raises(InputError, match=r"out of \[-150, 0\] dBm") as exc:
        read_uwb_csv("x.csv", text=f"anchor,range_m,{header}\nA,1,-80\nA,1,{cell}\n")
    assert (exc.value.line, exc.value.column) == (3, column)


def test_rxpacc_zero_is_an_error_not_nan_powers():
    text = "anchor,range_m,fp_ampl1,fp_ampl2,fp_ampl3,cir_pwr,rxpacc,prf_mhz\nA,1,8000,9000,7000,6000,0,64\n"
    with pytest.raises(InputError, match=">= 1") as exc:
        read_uwb_csv("x.csv", text=text)
    assert (exc.value.line, exc.value.column) == (2, "rxpacc")


def test_limits_are_inclusive():
    t = read_uwb_csv("x.csv", text="anchor,range_m,rss_dbm,fppl_dbm\nA,-1000,-150,0\nA,1000,0,-150\n")
    assert t.range_m.tolist() == [-1000.0, 1000.0]


@pytest.mark.parametrize(
    ("tail", "why"),
    [("2,A1,4.", "start of a number"), ("2,A1,-", "start of a number"), ("2,A1,1e", "start of a number"),
     ("2,A1", "2 of 3 fields"), ("2,A", "2 of 3 fields"), ("2,A1,", "empty cell"), ("2,A1,4.2x", "fails its checks"),
     ("0.5,A1,4.25", "fails its checks")],  # time going backwards: "10.5" cut to "0.5"... or a bad row
)
def test_a_cut_last_row_is_dropped_with_a_warning(tail, why, caplog, tmp_path):
    path = tmp_path / "cut.uwb.csv"
    path.write_text("t,anchor,range_m\n1,A1,1.25\n" + tail, encoding="utf-8")
    with caplog.at_level(logging.WARNING, logger="calib.io.csvblocks"):
        t = read_uwb_csv(path)
    assert t.range_m.tolist() == [1.25]
    assert f"{path}:3: last row has no line end and" in caplog.text and why in caplog.text


def test_a_complete_last_row_without_line_end_is_kept(caplog):
    with caplog.at_level(logging.WARNING):
        t = read_uwb_csv("x.csv", text="t,anchor,range_m,nlos\n1,A1,1.25,0\n2,A1,4.5,1")
    assert t.range_m.tolist() == [1.25, 4.5] and t.nlos.tolist() == [0, 1]
    assert caplog.text == ""


def test_the_same_rule_holds_for_quoted_files(caplog):
    with caplog.at_level(logging.WARNING, logger="calib.io.csvblocks"):
        t = read_uwb_csv("x.csv", text='anchor,range_m,note\nA1,1.25,"a,b"\nA1,4.')
    assert t.range_m.tolist() == [1.25] and "x.csv:3: last row" in caplog.text
    # Inside a quoted file a complete last row is kept too.
    assert len(read_uwb_csv("x.csv", text='anchor,range_m,note\nA1,1.25,"a\nb"\nA1,4.5,c')) == 2


def test_blocks_keep_every_row_line_numbers_and_per_tag_time(tmp_path, monkeypatch):
    monkeypatch.setattr(csvblocks, "BLOCK_BYTES", 64)
    path = tmp_path / "big.uwb.csv"
    rows = [f"{i * 0.1:.1f},T{i % 2},A{i % 3},{1 + i % 5}.5,-80.5,-82.25,{i % 2}" for i in range(300)]
    path.write_text("t,tag,anchor,range_m,rss_dbm,fppl_dbm,nlos\n" + "\n".join(rows) + "\n", encoding="utf-8")
    t = read_uwb_csv(path)
    assert len(t) == 300 and t.tag.tolist()[:3] == ["T0", "T1", "T0"]
    np.testing.assert_allclose(t.t_s, np.arange(300) * 0.1)
    rows[250] = "1.0,T1,A1,1.5,-80.5,-82.25,1"  # T1 went back from 24.9 s (line 251)
    path.write_text("t,tag,anchor,range_m,rss_dbm,fppl_dbm,nlos\n" + "\n".join(rows) + "\n", encoding="utf-8")
    with pytest.raises(InputError, match=r"time goes backwards \(1.0 s after 24.9 s on line 251\)") as exc:
        read_uwb_csv(path)
    assert exc.value.line == 252
    rows[250] = "25.0,T1,A1,1e300,-80.5,-82.25,1"
    path.write_text("t,tag,anchor,range_m,rss_dbm,fppl_dbm,nlos\n" + "\n".join(rows) + "\n", encoding="utf-8")
    with pytest.raises(InputError) as exc:
        read_uwb_csv(path)
    assert (exc.value.line, exc.value.column) == (252, "range_m")


def test_a_quote_in_a_later_block_reads_the_rest_exactly(tmp_path, monkeypatch):
    monkeypatch.setattr(csvblocks, "BLOCK_BYTES", 40)
    monkeypatch.setattr(uwbcsv, "_ROWS_PER_PART", 7)  # the exact reader's rows go to arrays in parts
    path = tmp_path / "q.uwb.csv"
    rows = [f"A{i % 3},{i}.5,n{i}" for i in range(60)] + ['A1,7.5,"multi\nline"', "A2,8.5,x", "A2,abc,y"]
    path.write_text("anchor,range_m,note\n" + "\n".join(rows) + "\n", encoding="utf-8")
    with pytest.raises(InputError) as exc:
        read_uwb_csv(path)
    assert (exc.value.line, exc.value.column) == (65, "range_m")
    t = read_uwb_csv(path, drop_bad_rows=True)
    assert len(t) == 62 and t.extra["note"].tolist()[60] == "multi\nline"


def test_utf8_and_nul_errors_name_their_line_in_any_block(tmp_path, monkeypatch):
    monkeypatch.setattr(csvblocks, "BLOCK_BYTES", 32)
    path = tmp_path / "b.uwb.csv"
    body = b"".join(b"A,%d\n" % i for i in range(40))
    path.write_bytes(b"\xef\xbb\xbfanchor,range_m\n" + body + b"A,\xff1\n")
    with pytest.raises(InputError, match="not UTF-8") as exc:
        read_uwb_csv(path)
    assert exc.value.line == 42
    path.write_bytes(b"anchor,range_m\n" + body + b"A,1\x00\n")
    with pytest.raises(InputError, match="NUL") as exc:
        read_uwb_csv(path)
    assert exc.value.line == 42
    path.write_bytes(b"\xef\xbb\xbfanchor,range_m\n" + body)
    assert len(read_uwb_csv(path)) == 40
    assert math.isclose(read_uwb_csv(path).range_m[-1], 39.0)
