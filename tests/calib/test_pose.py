from __future__ import annotations

import math

import numpy as np
import pytest
from refusal_support import refusal

from calib.errors import InputError
from calib.records.pose import POSE_COLUMNS, PoseTrack, read_pose_csv, write_pose_csv


def _random_track(n: int, seed: int = 0) -> PoseTrack:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return PoseTrack(np.cumsum(rng.uniform(0.0, 0.02, n)), rng.normal(size=(n, 3)), q)


def _quat_z(angle_rad: float) -> list[float]:
    return [0.0, 0.0, math.sin(angle_rad / 2), math.cos(angle_rad / 2)]


def test_round_trip_gives_the_same_numbers(tmp_path):
    track = _random_track(50)
    path = tmp_path / "mocap" / "body.pose.csv"
    write_pose_csv(track, path)
    assert path.read_text().splitlines()[0] == ",".join(POSE_COLUMNS)
    back = read_pose_csv(path)
    assert len(back) == 50
    np.testing.assert_array_equal(back.t_s, track.t_s)
    np.testing.assert_array_equal(back.p_site, track.p_site)
    np.testing.assert_array_equal(back.q_xyzw, track.q_xyzw)


def test_columns_may_come_in_any_order_with_extras(tmp_path):
    path = tmp_path / "p.pose.csv"
    path.write_text("qw,qx,qy,qz,note,x,y,z,t\n1,0,0,0,a,1.5,2.5,3.5,0.25\n")
    back = read_pose_csv(path)
    np.testing.assert_array_equal(back.t_s, [0.25])
    np.testing.assert_array_equal(back.p_site, [[1.5, 2.5, 3.5]])
    np.testing.assert_array_equal(back.q_xyzw, [[0.0, 0.0, 0.0, 1.0]])


def test_interpolation_is_linear_in_position_and_slerp_in_orientation():
    track = PoseTrack(
        np.array([0.0, 2.0]),
        np.array([[0.0, 0.0, 0.0], [2.0, -4.0, 6.0]]),
        np.array([_quat_z(0.0), _quat_z(math.pi / 2)]),
    )
    mid = track.interpolate(np.array([0.5, 1.0]))
    np.testing.assert_allclose(mid.p_site, [[0.5, -1.0, 1.5], [1.0, -2.0, 3.0]])
    np.testing.assert_allclose(mid.q_xyzw, [_quat_z(math.pi / 8), _quat_z(math.pi / 4)], atol=1e-12)
    # The ends are reproduced exactly.
    ends = track.interpolate(np.array([0.0, 2.0]))
    np.testing.assert_allclose(ends.q_xyzw, track.q_xyzw, atol=1e-15)


def test_slerp_takes_the_short_way_between_q_and_minus_q():
    q1 = np.array(_quat_z(math.pi / 2))
    track = PoseTrack(np.array([0.0, 1.0]), np.zeros((2, 3)), np.array([_quat_z(0.0), -q1]))
    mid = track.interpolate(np.array([0.5]))
    # -q1 is the same rotation as q1: halfway is +45 deg about z, not the long way round.
    lever = mid.points_site(np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(lever, [[math.sqrt(0.5), math.sqrt(0.5), 0.0]], atol=1e-12)


def test_points_site_rotates_the_lever_arm_into_the_site_frame():
    track = PoseTrack(np.array([0.0]), np.array([[1.0, 2.0, 3.0]]), np.array([_quat_z(math.pi / 2)]))
    np.testing.assert_allclose(track.points_site(np.array([0.1, 0.0, 0.05])), [[1.0, 2.1, 3.05]], atol=1e-12)


def test_interpolation_refuses_to_extrapolate():
    track = _random_track(10)
    with pytest.raises(ValueError, match="span"):
        track.interpolate(np.array([track.t_s[-1] + 0.1]))


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="q_xyzw"):
        PoseTrack(np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="non-decreasing"):
        PoseTrack(np.array([1.0, 0.0]), np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))


GOOD = "t,x,y,z,qx,qy,qz,qw\n0.0,1,2,3,0,0,0,1\n0.1,1,2,3,0,0,0,1\n"
# The next row, good as it stands: each case spoils one of its cells.
NEXT = {"t": "0.2", "x": "1", "y": "2", "z": "3", "qx": "0", "qy": "0", "qz": "0", "qw": "1"}


def _refused_at(path, text: str, match: str) -> tuple:
    path.write_text(text)
    return refusal(read_pose_csv, path, match=match)


# The cell spoiled, by column: the value written there and the reason the reader gives.
SPOILED = {
    "y": ("abc", "not a number"),
    "z": ("nan", "finite"),
    "qz": ("", "empty"),
    "t": ("0.05", "backwards"),
    "qw": ("2", "norm"),
}


@pytest.mark.parametrize("column", SPOILED)
def test_a_bad_cell_names_file_line_and_column(tmp_path, column):
    path = tmp_path / "bad.pose.csv"
    value, reason = SPOILED[column]
    row = ",".join(value if c == column else v for c, v in NEXT.items())
    assert _refused_at(path, GOOD + row + "\n", reason) == (str(path), 4, column)


def test_a_missing_column_a_short_row_and_a_blank_line_name_file_and_line(tmp_path):
    path = tmp_path / "bad.pose.csv"
    assert _refused_at(path, "t,x,y,z,qx,qy,qz\n0,1,2,3,0,0,0\n", "missing") == (str(path), 1, "qw")
    assert _refused_at(path, GOOD + "0.2,1,2,3,0,0,0\n", "fields") == (str(path), 4, None)
    assert _refused_at(path, GOOD + "\n0.2,1,2,3,0,0,0,1\n", "blank") == (str(path), 4, None)


def test_a_corrupted_copy_of_a_written_track_is_refused_at_its_line(tmp_path):
    path = tmp_path / "body.pose.csv"
    write_pose_csv(_random_track(20, seed=3), path)
    lines = path.read_text().splitlines()
    cells = lines[12].split(",")
    cells[2] = "1.2.3"
    lines[12] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as info:
        read_pose_csv(path)
    assert (info.value.path, info.value.line, info.value.column) == (str(path), 13, "y")
    assert f"{path}:13 column 'y'" in str(info.value)


def test_missing_and_empty_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_pose_csv(tmp_path / "nope.csv")
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(InputError, match="empty file") as info:
        read_pose_csv(empty)
    assert info.value.line == 1
