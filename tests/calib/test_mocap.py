"""Motive CSV export and pose CSV readers (calib.io.mocap)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from calib.errors import InputError
from calib.io.mocap import motive_from_site, read_mocap, read_motive_csv, site_from_motive
from calib.records.pose import PoseTrack, write_pose_csv


def motive_text(
    t: np.ndarray,
    bodies: dict[str, tuple[np.ndarray, np.ndarray]],
    *,
    units: str = "Meters",
    rotation_type: str = "Quaternion",
    markers: bool = True,
    extra_info: str = "",
) -> str:
    """A Motive 1.23 export of rigid bodies: {name: (p (N, 3) in the file's units and axes, q (N, 4) xyzw)}.

    NaN rows are lost frames (empty cells). With ``markers`` each body also gets a Rigid Body Marker and there is a
    free Marker, as Motive writes them, so the reader must skip those columns.
    """
    types, names, ids, props, axes = [], [], [], [], []
    for k, name in enumerate(bodies):
        for prop, axs in (("Rotation", "XYZW"), ("Position", "XYZ")):
            for ax in axs:
                types.append("Rigid Body"), names.append(name), ids.append(str(k + 1))
                props.append(prop), axes.append(ax)
        types.append("Rigid Body"), names.append(name), ids.append(str(k + 1))
        props.append("Mean Marker Error"), axes.append("")
        if markers:
            for ax in "XYZ":
                types.append("Rigid Body Marker"), names.append(f"{name}:Marker1"), ids.append(f"{k + 1}:1")
                props.append("Position"), axes.append(ax)
            types.append("Rigid Body Marker"), names.append(f"{name}:Marker1"), ids.append(f"{k + 1}:1")
            props.append("Marker Quality"), axes.append("")
    if markers:
        for ax in "XYZ":
            types.append("Marker"), names.append("Unlabeled 1000"), ids.append("1000")
            props.append("Position"), axes.append(ax)
    lines = [
        "Format Version,1.23,Take Name,Take 2024-01-01,Take Notes,,Capture Frame Rate,120.000000,"
        "Export Frame Rate,120.000000,Capture Start Time,2024-01-01 10.00.00.000 AM,Capture Start Frame,0,"
        f"Total Frames in Take,{len(t)},Total Exported Frames,{len(t)},Rotation Type,{rotation_type},"
        f"Length Units,{units},Coordinate Space,Global{extra_info}",
        "",
        ",Type," + ",".join(types),
        ",Name," + ",".join(names),
        ",ID," + ",".join(ids),
        ",," + ",".join(props),
        "Frame,Time (Seconds)," + ",".join(axes),
    ]
    cols = [np.arange(len(t)).astype(str), np.char.mod("%.6f", t)]
    for p, q in bodies.values():
        lost = ~np.all(np.isfinite(p), axis=1)
        for v in np.column_stack([q, p]).T:
            cols.append(np.where(np.isfinite(v), np.char.mod("%.6f", np.nan_to_num(v)), ""))
        cols.append(np.where(lost, "", "0.000120"))
        if markers:
            for v in (p + 0.01).T:
                cols.append(np.where(lost, "", np.char.mod("%.6f", np.nan_to_num(v))))
            cols.append(np.where(lost, "", "1.0"))
    if markers:
        cols += [np.full(len(t), "0.5")] * 3
    lines += [",".join(row) for row in zip(*(c.tolist() for c in cols))]
    return "\n".join(lines) + "\n"


def _quat_about(axis: str, angle_rad: np.ndarray) -> np.ndarray:
    q = np.zeros((len(angle_rad), 4))
    q[:, "xyz".index(axis)] = np.sin(angle_rad / 2)
    q[:, 3] = np.cos(angle_rad / 2)
    return q


def test_y_up_export_in_mm_with_lost_frames(tmp_path: Path) -> None:
    n = 12
    t = np.arange(n) / 120.0
    # Motive Y-up: the body stands 2 m up (Motive Y), 1 m along Motive X, 3 m along Motive Z, and moves along X.
    p = np.column_stack([1.0 + 0.1 * np.arange(n), np.full(n, 2.0), np.full(n, 3.0)]) * 1000.0  # mm
    # Turned 90 degrees about Motive's up axis (Y).
    q = _quat_about("y", np.full(n, math.pi / 2))
    p[[3, 4, 9]] = np.nan  # lost frames: every cell of the body empty
    q[[3, 4, 9]] = np.nan
    # A second body tracked throughout.
    p2 = np.tile([0.0, 1500.0, 0.0], (n, 1))
    q2 = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    path = tmp_path / "take.csv"
    path.write_text(motive_text(t, {"Tag": (p, q), "Anchor 1": (p2, q2)}, units="Millimeters"))

    take = read_motive_csv(path)
    tag = take.bodies["Tag"]
    assert take.lost_frames == {"Tag": 3, "Anchor 1": 0}
    assert take.frame_rate_hz == pytest.approx(120.0)
    keep = np.setdiff1d(np.arange(n), [3, 4, 9])
    np.testing.assert_allclose(tag.t_s, t[keep], atol=1e-6)
    # x = X, y = -Z, z = Y (metres).
    np.testing.assert_allclose(tag.p_site[:, 0], 1.0 + 0.1 * keep, atol=1e-9)
    np.testing.assert_allclose(tag.p_site[:, 1], -3.0, atol=1e-9)
    np.testing.assert_allclose(tag.p_site[:, 2], 2.0, atol=1e-9)
    # A turn about Motive's up axis is a turn about the site's z axis, same sense (both frames right-handed).
    rot_x_body = rotate(tag.q_xyzw[0], np.array([1.0, 0.0, 0.0]))
    # Body x: Motive X turned +90 about Y -> Motive -Z -> site +y.
    np.testing.assert_allclose(rot_x_body, [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(take.bodies["Anchor 1"].p_site, np.tile([0.0, 0.0, 1.5], (n, 1)), atol=1e-9)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return PoseTrack(np.zeros(1), np.zeros((1, 3)), q.reshape(1, 4)).points_site(v)[0]


def test_z_up_export_is_identity(tmp_path: Path) -> None:
    t = np.arange(3) / 100.0
    p = np.array([[1.0, 2.0, 3.0]] * 3)
    q = _quat_about("z", np.full(3, 0.3))
    path = tmp_path / "z.csv"
    path.write_text(motive_text(t, {"Tag": (p, q)}, markers=False))
    take = read_motive_csv(path, up_axis="z")
    np.testing.assert_allclose(take.bodies["Tag"].p_site, p, atol=1e-9)
    np.testing.assert_allclose(take.bodies["Tag"].q_xyzw, q, atol=1e-6)
    # The same file read as Y-up differs: the caller's up axis is honoured.
    y = read_motive_csv(path, up_axis="y").bodies["Tag"].p_site
    np.testing.assert_allclose(y[0], [1.0, -3.0, 2.0], atol=1e-9)


def test_up_axis_key_on_line_one(tmp_path: Path) -> None:
    t = np.arange(3) / 100.0
    p = np.array([[1.0, 2.0, 3.0]] * 3)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    path = tmp_path / "z.csv"
    path.write_text(motive_text(t, {"Tag": (p, q)}, extra_info=",Up Axis,Z"))
    np.testing.assert_allclose(read_motive_csv(path).bodies["Tag"].p_site, p, atol=1e-9)


def test_axis_mapping_round_trip() -> None:
    rng = np.random.default_rng(3)
    p = rng.normal(size=(50, 3))
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for up in ("y", "z"):
        pm, qm = motive_from_site(p, q, up_axis=up)
        p2, q2 = site_from_motive(pm, qm, up_axis=up)
        np.testing.assert_allclose(p2, p, atol=1e-12)
        np.testing.assert_allclose(q2, q, atol=1e-12)
    # A lever arm in the body frame lands at the same site point whichever frame carried the pose.
    pm, qm = motive_from_site(p, q, up_axis="y")
    lever = np.array([0.1, -0.2, 0.3])
    site_pts = PoseTrack(np.arange(50.0), p, q).points_site(lever)
    motive_pts = PoseTrack(np.arange(50.0), pm, qm).points_site(lever)
    r = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(motive_pts @ r.T, site_pts, atol=1e-12)


def test_short_rows_and_partial_cells_are_lost_frames(tmp_path: Path) -> None:
    t = np.arange(4) / 120.0
    p = np.tile([0.0, 1.0, 0.0], (4, 1))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
    text = motive_text(t, {"Tag": (p, q)}, markers=False).splitlines()
    cells = text[-2].split(",")
    cells[4] = ""  # one rotation cell missing: no usable pose in that frame
    text[-2] = ",".join(cells)
    text[-1] = "3,0.025000"  # Motive may cut a row after the time when nothing was tracked
    path = tmp_path / "short.csv"
    path.write_text("\n".join(text) + "\n")
    take = read_motive_csv(path)
    assert len(take.bodies["Tag"]) == 2
    assert take.lost_frames["Tag"] == 2


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    return path


def test_errors_name_file_line_and_column(tmp_path: Path) -> None:
    t = np.arange(3) / 120.0
    p = np.tile([0.0, 1.0, 0.0], (3, 1))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    good = motive_text(t, {"Tag": (p, q)}, markers=False)

    lines = good.splitlines()
    cells = lines[8].split(",")  # the second data row
    cells[2 + 4 + 1] = "abc"  # after Frame, Time and the four rotation cells: Position Y
    lines[8] = ",".join(cells)
    with pytest.raises(InputError) as exc:
        read_motive_csv(_write(tmp_path, "\n".join(lines)))
    assert exc.value.line == 9 and exc.value.column == "Tag Position Y" and "abc" in str(exc.value)

    lines = good.splitlines()
    lines[9] = lines[9].replace("0.016667", "0.001000")
    with pytest.raises(InputError, match="backwards") as exc:
        read_motive_csv(_write(tmp_path, "\n".join(lines)))
    assert exc.value.line == 10

    with pytest.raises(InputError, match="Quaternion"):
        read_motive_csv(_write(tmp_path, motive_text(t, {"Tag": (p, q)}, rotation_type="XYZ")))
    with pytest.raises(InputError, match="units"):
        read_motive_csv(_write(tmp_path, motive_text(t, {"Tag": (p, q)}, units="Furlongs")))
    with pytest.raises(InputError, match="Format Version"):
        read_motive_csv(_write(tmp_path, "t,x,y,z\n"))
    lines = good.splitlines()
    lines[6] = lines[6].replace(",W,", ",Q,")
    with pytest.raises(InputError, match="Rotation W"):
        read_motive_csv(_write(tmp_path, "\n".join(lines)))
    bad_q = np.tile([0.0, 0.0, 0.0, 0.5], (3, 1))
    with pytest.raises(InputError, match="norm"):
        read_motive_csv(_write(tmp_path, motive_text(t, {"Tag": (p, bad_q)})))
    with pytest.raises(InputError, match="cannot read"):
        read_motive_csv(tmp_path / "missing.csv")


def test_read_mocap_dispatches_on_layout(tmp_path: Path) -> None:
    track = PoseTrack(np.array([0.0, 0.1]), np.array([[0.0, 0, 1], [1, 0, 1]]), np.tile([0.0, 0, 0, 1], (2, 1)))
    write_pose_csv(track, tmp_path / "run" / "mocap" / "Tag.pose.csv")
    write_pose_csv(track, tmp_path / "run" / "mocap" / "Anchor1.pose.csv")
    take = read_mocap(tmp_path / "run")
    assert sorted(take.bodies) == ["Anchor1", "Tag"]
    np.testing.assert_allclose(take.bodies["Tag"].p_site, track.p_site)
    one = read_mocap(tmp_path / "run" / "mocap" / "Tag.pose.csv")
    assert list(one.bodies) == ["Tag"]
    t = np.arange(3) / 120.0
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "mocap.csv").write_text(
        motive_text(t, {"Tag": (np.tile([0.0, 1.0, 0.0], (3, 1)), np.tile([0.0, 0, 0, 1], (3, 1)))})
    )
    assert list(read_mocap(tmp_path / "m").bodies) == ["Tag"]
    with pytest.raises(InputError):
        read_mocap(tmp_path / "empty_dir_missing")
