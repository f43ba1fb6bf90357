"""Round trips of every rotation conversion in calib (scipy's Rotation underneath), over random rotations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from calib.errors import InputError
from calib.mocap import RigidBodyTrack, motive_from_site, read_motive_csv, site_from_motive, write_motive_csv
from calib.pose import PoseTrack, check_unit_quaternions, rotate
from calib.sim.motion import rotation_zyx

_finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def unit_quaternions(draw: st.DrawFn, n: int = 5) -> np.ndarray:
    """(n, 4) unit quaternions x, y, z, w, drawn away from the zero vector."""
    q = draw(arrays(np.float64, (n, 4), elements=_finite))
    q = q[np.linalg.norm(q, axis=1) > 0.1]
    if not len(q):
        q = np.array([[0.0, 0.0, 0.0, 1.0]])
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _same_rotation(q_a: np.ndarray, q_b: np.ndarray, atol: float = 1e-12) -> None:
    # q and -q are one rotation.
    dot = np.abs(np.sum(q_a * q_b, axis=1))
    np.testing.assert_allclose(dot, 1.0, atol=atol)


@settings(max_examples=50, deadline=None)
@given(unit_quaternions(), st.sampled_from(["y", "z"]), arrays(np.float64, 3, elements=_finite))
def test_site_and_motive_axes_are_inverse(q, up_axis, p):
    p_site = np.tile(p, (len(q), 1))
    p_m, q_m = motive_from_site(p_site, q, up_axis=up_axis)
    p_back, q_back = site_from_motive(p_m, q_m, up_axis=up_axis)
    np.testing.assert_allclose(p_back, p_site, atol=1e-12)
    _same_rotation(q_back, q)
    # One mapping: a body point lands on the same site point through either frame.
    lever = np.array([0.1, -0.2, 0.3])
    via_motive = PoseTrack(np.arange(len(q), dtype=float), p_m, q_m).points_site(lever)
    c = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) if up_axis == "y" else np.eye(3)
    np.testing.assert_allclose(via_motive @ c, PoseTrack(np.arange(len(q), dtype=float), p_site, q).points_site(lever),
                               atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(unit_quaternions(), arrays(np.float64, 3, elements=_finite))
def test_rotate_and_its_inverse_undo_each_other(q, v):
    there = rotate(q, v)
    np.testing.assert_allclose(np.linalg.norm(there, axis=1), np.linalg.norm(v), atol=1e-12)
    np.testing.assert_allclose(rotate(q, there, inverse=True), np.tile(v, (len(q), 1)), atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (3, 6), elements=st.floats(-np.pi, np.pi, allow_nan=False)))
def test_euler_angles_matrix_and_quaternion_round_trip(angles):
    r = rotation_zyx(*angles)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    q = Rotation.from_matrix(r).as_quat(canonical=True)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), r, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(unit_quaternions(n=2), st.floats(0.0, 1.0))
def test_slerp_keeps_its_ends_and_turns_uniformly(q, u):
    if len(q) < 2:
        q = np.vstack([q, [[0.0, 0.0, 0.0, 1.0]]])
    track = PoseTrack(np.array([0.0, 1.0]), np.zeros((2, 3)), q[:2])
    ends = track.interpolate(np.array([0.0, 1.0]))
    _same_rotation(ends.q_xyzw, q[:2], atol=1e-9)
    mid = Rotation.from_quat(track.interpolate(np.array([u])).q_xyzw)
    r0, r1 = Rotation.from_quat(q[0]), Rotation.from_quat(q[1])
    whole = (r0.inv() * r1).magnitude()
    np.testing.assert_allclose((r0.inv() * mid).magnitude(), u * whole, atol=1e-9)
    np.testing.assert_allclose((mid.inv() * r1).magnitude(), (1.0 - u) * whole, atol=1e-9)


@settings(max_examples=10, deadline=None)
@given(arrays(np.float64, (3, 4), elements=st.floats(-np.pi, np.pi, allow_nan=False)),
       arrays(np.float64, (4, 3), elements=st.floats(-5.0, 5.0, allow_nan=False)))
def test_a_written_motive_export_reads_back_as_the_same_poses(tmp_path_factory, angles, p_site):
    r_site = rotation_zyx(*angles)
    body = RigidBodyTrack("Tag", 1, p_site, r_site, np.ones(4, dtype=bool), np.zeros(4))
    path = tmp_path_factory.mktemp("motive") / "take.csv"
    write_motive_csv(path, [body], rate_hz=120.0, take_name="t", capture_start="2026-01-01 00.00.00.000 AM")
    back = read_motive_csv(path).bodies["Tag"]
    np.testing.assert_allclose(back.p_site, p_site, atol=1e-9)  # 10 decimals in the file
    np.testing.assert_allclose(Rotation.from_quat(back.q_xyzw).as_matrix(), r_site, atol=1e-9)


def test_a_quaternion_off_unit_is_refused_at_its_line(tmp_path: Path):
    q = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.01], [0.0, 0.0, 0.0, 2.0]])
    with pytest.raises(InputError, match="quaternion norm 1.01 is not 1") as info:
        check_unit_quaternions(q, path=tmp_path / "x.csv", lines=[2, 3, 5], column="qw")
    assert (info.value.line, info.value.column) == (3, "qw")
    np.testing.assert_allclose(check_unit_quaternions(q[:1], path="x", lines=[2], column="qw"), [1.0])
