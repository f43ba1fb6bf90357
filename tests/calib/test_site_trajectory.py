from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InputError
from calib.io.site import read_site, write_site
from calib.io.trajectory import Trajectory, TrajectoryWriter, read_trajectory, write_trajectory, write_tum

SITE_TOML = """
frame = "ENU"
[anchors]
A1 = [0.0, 0.0, 2.1]
A2 = [5, 0, 2.0]
[lever_arms_m]
Tag = [0.0, 0.0, 0.03]
[tags.T1]
height_m = 1.1
[points]
P1 = [3.1, 4.2, 1.5]
[eval]
window_s = [10.0, 20.5]
[obstacles.board1]
material = "wood"
"""


def test_site_reads_every_table_and_round_trips(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text(SITE_TOML)
    s = read_site(p)
    np.testing.assert_array_equal(s.p_anchors_site(), [[0, 0, 2.1], [5, 0, 2.0]])
    assert s.tag_height_m("T1") == 1.1 and s.tag_height_m() == 1.1
    assert s.eval_window_s == (10.0, 20.5)
    np.testing.assert_array_equal(s.lever_arms_m["Tag"], [0, 0, 0.03])
    assert s.obstacles["board1"]["material"] == "wood"
    write_site(s, tmp_path / "b.toml")
    s2 = read_site(tmp_path / "b.toml")
    assert s2.anchor_ids() == ["A1", "A2"] and s2.eval_window_s == s.eval_window_s
    np.testing.assert_array_equal(s2.points["P1"], [3.1, 4.2, 1.5])


@pytest.mark.parametrize(
    ("text", "column"),
    [
        ("[anchors]\nA1 = [0, 0]\n", "anchors.A1"),
        ("[anchors]\nA1 = [0, 'x', 1]\n", "anchors.A1"),
        ("frame = 'ENU'\n", "anchors"),
        ("[anchors]\nA1 = [0, 0, 1]\n[eval]\nwindow_s = [5, 1]\n", "eval.window_s"),
        ("[anchors]\nA1 = [0, 0, 1]\n[tags.T]\nheight_m = 'high'\n", "tags.T.height_m"),
    ],
)
def test_bad_site_names_the_key(tmp_path, text, column):
    p = tmp_path / "site.toml"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        read_site(p)
    assert exc.value.column == column and str(p) in str(exc.value)


def test_invalid_toml_names_the_line(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text("[anchors]\nA1 = [0, 0, 1]\nA2 = = 3\n")
    with pytest.raises(InputError) as exc:
        read_site(p)
    assert exc.value.line == 3


def test_trajectory_round_trip_with_cov_and_tag_and_tum(tmp_path):
    t = Trajectory(
        np.array([0.0, 0.1, 0.2]), np.arange(9.0).reshape(3, 3), np.full((3, 3), 0.01), np.array(["T", "T", "T"], dtype=object)
    )
    write_trajectory(t, tmp_path / "t.csv")
    b = read_trajectory(tmp_path / "t.csv")
    np.testing.assert_array_equal(b.p_site, t.p_site)
    np.testing.assert_array_equal(b.cov_site, t.cov_site)
    assert b.tag.tolist() == ["T"] * 3
    write_tum(t, tmp_path / "t.tum")
    first = (tmp_path / "t.tum").read_text().splitlines()[0].split()
    assert len(first) == 8 and first[-1] == "1" and float(first[1]) == 0.0


def test_trajectory_writer_appends_and_flushes_each_estimate(tmp_path):
    p = tmp_path / "live.csv"
    w = TrajectoryWriter(p)
    w.write(1.0, np.array([1.0, 2.0, 3.0]), None, "T1")
    # Readable before close: each estimate is flushed as it is made.
    b = read_trajectory(p)
    assert len(b) == 1 and np.isnan(b.cov_site).all()
    w.write(1.1, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.1, 0.2]), "T1")
    w.close()
    w2 = TrajectoryWriter(p)
    w2.write(1.2, np.zeros(3), None, "T1")
    w2.close()
    b = read_trajectory(p)
    assert b.t_s.tolist() == [1.0, 1.1, 1.2]


@pytest.mark.parametrize(
    ("text", "line", "column"),
    [("t,x,y\n", 1, "z"), ("t,x,y,z\n0,1,2,abc\n", 2, "z"), ("t,x,y,z\n1,0,0,0\n0,0,0,0\n", 3, "t"), ("t,x,y,z\n0,nan,0,0\n", 2, "x")],
)
def test_bad_trajectory_names_line_and_column(tmp_path, text, line, column):
    p = tmp_path / "t.csv"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        read_trajectory(p)
    assert (exc.value.line, exc.value.column) == (line, column)


@pytest.mark.parametrize(
    ("tail", "why"),
    [("2.0,1.0,2.0,0.", "start of a number"), ("2.0,1.0,2", "3 of 4 fields"), ("2.0,1.0,2.0,", "empty cell"),
     ("0.5,1.0,2.0,1.5", "fails its checks")],
)
def test_score_reads_a_trajectory_whose_last_row_is_cut(tmp_path, tail, why, caplog):
    p = tmp_path / "traj.csv"
    p.write_text("t,x,y,z\n1.0,0.5,0.5,1.5\n" + tail, encoding="utf-8")
    with caplog.at_level("WARNING"):
        tr = read_trajectory(p)
    assert tr.t_s.tolist() == [1.0]
    assert f"{p}:3: last row has no line end" in caplog.text and why in caplog.text


def test_a_cut_tracker_row_with_cov_and_tag_drops_only_that_row(tmp_path, caplog):
    p = tmp_path / "track.csv"
    p.write_text("t,x,y,z,cov_xx,cov_yy,cov_zz,tag\n1.0,0,0,1,0.1,0.1,0.1,T1\n2.0,0,0,1,,,,", encoding="utf-8")
    with caplog.at_level("WARNING"):
        tr = read_trajectory(p)
    assert len(tr) == 1 and "empty cell" in caplog.text
    # A complete last row without a line end is kept.
    p.write_text("t,x,y,z\n1.0,0,0,1\n2.0,0,0,1.25", encoding="utf-8")
    assert read_trajectory(p).p_site[-1].tolist() == [0.0, 0.0, 1.25]
