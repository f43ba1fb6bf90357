"""The correction type read back from files, and the feature set declared once."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.correction import CLASS_COLUMNS, Correction, read_correction
from calib.errors import InputError
from calib.features import DERIVED, FEATURES, MEASURED, RowBuilder, feature, feature_columns
from calib.measurement import UwbTable
from calib.protocol import parse_line, with_checksum


def _table(**extra) -> UwbTable:
    return UwbTable.from_arrays(anchor=["A1", "A2", "A1"], range_m=[3.0, 4.0, 5.0], rss_dbm=[-80.0, -82.0, np.nan],
                                fppl_dbm=[-84.0, -90.0, -85.0], extra=extra, source="run/uwb.csv")


def test_read_correction_takes_the_named_columns_and_defaults():
    t = _table(range_corrected_m=["2.9", "3.8", ""], sigma_corrected_m=["0.1", "0.2", "0.3"],
               p_los=["0.9", "0.2", "0.5"])
    c = read_correction(t)
    np.testing.assert_allclose(c.range_m, [2.9, 3.8, np.nan])
    np.testing.assert_array_equal(c.usable(), [True, True, False])
    raw = read_correction(t, range_column=None, sigma_column=None, p_los_column=None, default_sigma_m=0.25)
    np.testing.assert_array_equal(raw.range_m, t.range_m)
    assert (raw.sigma_m == 0.25).all() and np.isnan(raw.p_los).all()


def test_a_bad_cell_names_file_line_and_column():
    t = _table(range_corrected_m=["2.9", "x", "3"], sigma_corrected_m=["0.1"] * 3, p_los=["1"] * 3)
    with pytest.raises(InputError, match=r"run/uwb.csv:3 column 'range_corrected_m': 'x' is not a number"):
        read_correction(t)
    with pytest.raises(InputError, match="no column 'range_los_m'"):
        read_correction(_table(range_corrected_m=["1"] * 3, sigma_corrected_m=["1"] * 3, p_los=["1"] * 3),
                        classes=True)


def test_class_columns_recombine_by_the_rule():
    cells = {"p_los": ["1", "0", "0.5"], "range_los_m": ["5"] * 3, "sigma_los_m": ["0.1"] * 3,
             "range_nlos_m": ["4"] * 3, "sigma_nlos_m": ["0.3"] * 3}
    assert tuple(cells) == CLASS_COLUMNS
    c = read_correction(_table(**cells), range_column=None, sigma_column=None, classes=True)
    np.testing.assert_allclose(c.combined("class").range_m, [5.0, 4.0, 5.0])
    np.testing.assert_allclose(c.combined("mixture").range_m, [5.0, 4.0, 4.5])


def test_uncorrected_is_los_with_one_sigma():
    c = Correction.uncorrected(np.array([1.0, 2.0]), sigma_m=0.1)
    assert c.p_los.tolist() == [1.0, 1.0] and c.sigma_m.tolist() == [0.1, 0.1] and c.classes is None


def test_each_feature_is_declared_consistently():
    assert [f.name for f in FEATURES][: len(MEASURED)] == list(MEASURED)
    rng = np.random.default_rng(0)
    values = {m: rng.uniform(-90, 10, 5) for m in MEASURED}
    for f in FEATURES:
        assert set(f.inputs) <= set(MEASURED) and f.unit
        # the C expression is plain arithmetic over the inputs' names: evaluated here it must agree with Python
        c_value = eval(f.c_expr, {}, {m: values[m] for m in f.inputs})  # noqa: S307
        np.testing.assert_allclose(f.of(values), c_value)
    assert DERIVED == ("pm_db",)


def test_tables_readings_and_the_one_row_builder_compute_features_alike():
    t = _table()
    np.testing.assert_allclose(t.get("pm_db"), [4.0, 8.0, np.nan])
    assert t.has("pm_db") and not UwbTable.from_arrays(anchor=["A1"], range_m=[1.0]).has("pm_db")
    names = ("range_m", "pm_db")
    x = feature_columns(names, {m: t.get(m) for m in MEASURED})
    np.testing.assert_array_equal(x, t.feature_matrix(names))
    build = RowBuilder(names)
    assert build((3.0, -80.0, -84.0)) == (3.0, 4.0)
    r = parse_line(with_checksum("R,100,A1,3.5,-80.0,-84.5").encode())
    assert r.measured() == {"range_m": 3.5, "rss_dbm": -80.0, "fppl_dbm": -84.5}
    assert r.feature("pm_db") == pytest.approx(4.5) == r.pm_db
    assert math.isnan(feature("pm_db").of({"rss_dbm": -80.0, "fppl_dbm": math.nan}))
    with pytest.raises(KeyError, match="unknown feature 'snr_db'"):
        feature("snr_db")
