from __future__ import annotations

import math

import numpy as np
import pytest

from calib.errors import InputError
from calib.io.uwbcsv import format_uwb_csv, read_measurements, read_uwb_csv, write_uwb_csv
from calib.records import dw1000
from calib.records.measurement import UwbTable, concat

HEADER = "t,tag,anchor,range_m,rss_dbm,fppl_dbm,true_range_m,nlos,group,note"


def _table() -> UwbTable:
    return UwbTable.from_arrays(
        t=[0.0, 0.1, 0.2],
        tag=["T1", "T1", "T2"],
        anchor=["A1", "A2", "A1"],
        range_m=[1.25, 3.5, 2.0],
        rss_dbm=[-80.5, -85.25, np.nan],
        fppl_dbm=[-82.0, -95.0, np.nan],
        true_range_m=[1.2, 3.1, np.nan],
        nlos=[0, 1, -1],
        group=["g1", "g2", ""],
        extra={"note": ["a", "", "c,d"]},
    )


def test_round_trip_keeps_values_missing_cells_and_unknown_columns(tmp_path):
    path = tmp_path / "x.uwb.csv"
    write_uwb_csv(_table(), path)
    back = read_uwb_csv(path)
    ref = _table()
    assert len(back) == 3
    for name in ref.columns:
        a, b = ref.columns[name], back.columns[name]
        if a.dtype.kind == "f":
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
            np.testing.assert_array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
        else:
            assert a.tolist() == b.tolist()
    assert back.extra["note"].tolist() == ["a", "", "c,d"]
    np.testing.assert_allclose(back.pm_db[:2], [1.5, 9.75])
    assert math.isnan(back.pm_db[2])
    # A second round trip is byte-identical.
    assert format_uwb_csv(back) == path.read_text()


def test_pm_column_in_a_file_is_recomputed_not_trusted():
    t = read_uwb_csv("f.csv", text="anchor,range_m,rss_dbm,fppl_dbm,pm_db\nA,1,-80,-90,99\n")
    assert t.pm_db[0] == pytest.approx(10.0)


@pytest.mark.parametrize(
    ("text", "line", "column", "words"),
    [
        ("t,range_m\n0,1\n", 1, "anchor", "missing"),
        ("t,anchor\n0,A\n", 1, "range_m", "missing"),
        (HEADER + "\n0,T,A,abc,,,,,,\n", 2, "range_m", "not a number"),
        (HEADER + "\n0,T,A,1,,,,,,\n0.1,T,A,nan,,,,,,\n", 3, "range_m", "finite"),
        (HEADER + "\n0,T,A,1,-inf,,,,,\n", 2, "rss_dbm", "finite"),
        (HEADER + "\n0,T,A,,,,,,,\n", 2, "range_m", "empty"),
        (HEADER + "\n0,T,,1,,,,,,\n", 2, "anchor", "empty"),
        (HEADER + "\n0,T,A,1,,,,2,,\n", 2, "nlos", "0 or 1"),
        (HEADER + "\n1,T,A,1,,,,,,\n0.5,T,A,1,,,,,,\n", 3, "t", "backwards"),
        (HEADER + "\n0,T,A,1,,,,\n", 2, None, "fields"),
        (HEADER + "\n0,T,A,1,,,,,,\n\n1,T,A,1,,,,,,\n", 3, None, "blank"),
        ("t,anchor,anchor,range_m\n", 1, "anchor", "duplicate"),
        ("", 1, None, "empty file"),
        (HEADER + "\n0,T,A,1\x00,,,,,,\n", 2, None, "NUL"),
    ],
)
def test_bad_input_names_file_line_and_column(text, line, column, words):
    with pytest.raises(InputError) as exc:
        read_uwb_csv("bad.uwb.csv", text=text)
    err = exc.value
    assert err.path == "bad.uwb.csv"
    assert err.line == line
    assert err.column == column
    assert words in str(err)
    assert "\n" not in str(err)
    assert str(err).startswith(f"bad.uwb.csv:{line}")


def test_time_may_go_backwards_across_tags_but_not_within_one():
    text = "t,tag,anchor,range_m\n1,T1,A,1\n0.5,T2,A,1\n1.5,T1,A,1\n"
    assert len(read_uwb_csv("f.csv", text=text)) == 3


def test_drop_bad_rows_on_request_says_how_many(caplog):
    text = "t,anchor,range_m\n0,A,1\n0.1,A,x\n0.2,A,2\n\n0.3,A,3\n"
    with caplog.at_level("WARNING"):
        t = read_uwb_csv("f.csv", text=text, drop_bad_rows=True)
    assert t.range_m.tolist() == [1.0, 2.0, 3.0]
    assert "dropped 2" in caplog.text


def test_static_set_without_clock_has_empty_t():
    t = read_uwb_csv("f.csv", text="t,anchor,range_m,group\n,A,1,L1\n,A,2,L1\n")
    assert np.all(np.isnan(t.t_s))
    assert t.link_ids().tolist() == ["L1", "L1"]


def test_link_ids_fall_back_to_tag_and_anchor():
    t = UwbTable.from_arrays(anchor=["A", "B"], range_m=[1, 2], tag=["T", "T"])
    assert t.link_ids().tolist() == ["T|A", "T|B"]


def test_registers_alone_give_rss_and_fppl_for_both_prfs():
    text = (
        "anchor,range_m,fp_ampl1,fp_ampl2,fp_ampl3,cir_pwr,rxpacc,prf_mhz\n"
        "A,1,8000,9000,7000,6000,1000,64\n"
        "A,1,8000,9000,7000,6000,1000,16\n"
    )
    t = read_uwb_csv("f.csv", text=text)
    np.testing.assert_allclose(t.rss_dbm, dw1000.rss_dbm(6000, 1000, [64, 16]))
    np.testing.assert_allclose(t.fppl_dbm, dw1000.fppl_dbm(8000, 9000, 7000, 1000, [64, 16]))
    assert np.all(t.pm_db > 0)


def test_given_powers_win_over_registers():
    text = "anchor,range_m,rss_dbm,fppl_dbm,fp_ampl1,fp_ampl2,fp_ampl3,cir_pwr,rxpacc,prf_mhz\nA,1,-70,-71,1,1,1,1,1,64\n"
    t = read_uwb_csv("f.csv", text=text)
    assert (t.rss_dbm[0], t.fppl_dbm[0]) == (-70.0, -71.0)


def test_writer_refuses_non_finite_range(tmp_path):
    t = UwbTable.from_arrays(anchor=["A"], range_m=[np.nan])
    with pytest.raises(InputError, match="range_m"):
        write_uwb_csv(t, tmp_path / "x.csv")


def test_concat_fills_missing_columns():
    a = UwbTable.from_arrays(anchor=["A"], range_m=[1.0], rss_dbm=[-80.0])
    b = UwbTable.from_arrays(anchor=["B"], range_m=[2.0], nlos=[1], extra={"k": ["v"]})
    c = concat([a, b])
    assert c.anchor.tolist() == ["A", "B"]
    assert math.isnan(c.rss_dbm[1])
    assert c.nlos.tolist() == [-1, 1]
    assert c.extra["k"].tolist() == ["", "v"]


def test_read_measurements_reads_run_directory(tmp_path):
    write_uwb_csv(_table(), tmp_path / "uwb.csv")
    assert len(read_measurements(tmp_path)) == 3
    empty = tmp_path / "empty-run"
    empty.mkdir()
    with pytest.raises(InputError, match="neither"):
        read_measurements(empty)


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_uwb_csv(tmp_path / "absent.csv")


def test_non_utf8_is_input_error(tmp_path):
    p = tmp_path / "x.csv"
    p.write_bytes(b"anchor,range_m\n\xff,1\n")
    with pytest.raises(InputError) as exc:
        read_uwb_csv(p)
    assert exc.value.line == 2


def test_a_row_error_has_no_exception_chain_back_to_itself(tmp_path):
    """Dask and multiprocessing pickle an error with its context chain; a cycle there never ends."""
    p = tmp_path / "bad.csv"
    p.write_text("t,anchor,range_m\n1,A1,abc\n")
    with pytest.raises(InputError) as info:
        read_measurements(p)
    seen, todo = set(), [info.value]
    while todo:  # the chain and every exception an exception holds, as a pickler walks them
        e = todo.pop()
        assert id(e) not in seen, "the error's chain loops back"
        seen.add(id(e))
        todo += [x for x in (e.__context__, e.__cause__, *vars(e).values()) if isinstance(x, BaseException)]
