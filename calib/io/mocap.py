"""Mocap files: the OptiTrack Motive CSV export (format 1.2x, read and written) and the plain pose CSV (BRIEF sec. 2).

Every reader returns one :class:`~calib.records.pose.PoseTrack` per rigid body, in the site frame (ENU: x east, y north,
z up, metres), on the mocap clock, with lost frames left out (the gaps are then visible in ``t_s``).

Axis mapping (Motive axes X, Y, Z -> site x, y, z):

- Y-up (Motive's default): Motive is right-handed with Y up, so ``x = X, y = -Z, z = Y``. That is a rotation of
  +90 degrees about X (``R = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]``, det +1), so an orientation maps as
  ``q_site = q_R * q_motive`` with ``q_R = (sin 45°, 0, 0, cos 45°)`` (x, y, z, w).
- Z-up: ``x = X, y = Y, z = Z`` (identity).

The rigid body's own frame is the one Motive defined for it (its pivot and local axes); it is not re-expressed, so a
lever arm in ``[lever_arms_m]`` is in the body frame exactly as Motive's quaternion reports it. The export does not say
which axis is up: the caller says (``up_axis``); a key ``Up Axis,Y|Z`` on line 1, which a writer may add, is honoured.
The mapping is one matrix, :data:`SITE_TO_MOTIVE`: :func:`site_from_motive`, :func:`motive_from_site` and the
writer :func:`write_motive_csv` (the simulator's) all derive from it, so writer and reader cannot disagree.

Motive layout: line 1 key/value pairs (``Format Version,1.23,...,Rotation Type,Quaternion,Length Units,Meters,...``),
a blank line, header rows whose first cell is empty (``,Type,...``, ``,Name,...``, ``,ID,...``, then the row with two
empty cells naming ``Rotation``/``Position``/...), then ``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,...`` and the data.
A lost frame is a row whose cells for that body are empty. ``Marker`` and ``Rigid Body Marker`` columns are ignored.
"""

from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from calib.errors import InputError
from calib.io.atomic import write_text_atomic
from calib.io.csvtext import read_text
from calib.io.inputfile import open_regular
from calib.records.pose import PoseTrack, check_unit_quaternions, read_pose_csv

log = logging.getLogger(__name__)

UpAxis = Literal["y", "z"]

_LENGTH_SCALE_M = {"meters": 1.0, "meter": 1.0, "m": 1.0, "centimeters": 0.01, "cm": 0.01,
                   "millimeters": 0.001, "millimeter": 0.001, "mm": 0.001}
# Site (ENU) into Motive's Y-up axes: (X, Y, Z) = (x, z, -y), a rotation of -90 deg about x. Reader and writer
# both derive from this one matrix.
SITE_TO_MOTIVE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
MOTIVE_FORMAT_VERSION = "1.23"  # what write_motive_csv writes
# The same mapping as a rotation (+90 deg about x, w > 0): composing with it keeps a track's quaternion signs.
_MOTIVE_TO_SITE_Y_UP = Rotation.from_matrix(SITE_TO_MOTIVE.T)


@dataclass(frozen=True, eq=False)
class MocapTake:
    """Rigid-body tracks of one take.

    bodies: name -> PoseTrack (site frame, metres, mocap clock, lost frames left out).
    frame_rate_hz: the export frame rate, where the file says it (else None).
    lost_frames: name -> number of frames in which the body was not tracked.
    info: line-1 key/value pairs of a Motive export (empty for pose CSVs).
    """

    bodies: Mapping[str, PoseTrack]
    frame_rate_hz: float | None = None
    lost_frames: Mapping[str, int] = field(default_factory=dict)
    info: Mapping[str, str] = field(default_factory=dict)
    source: str | None = None

    def span_s(self) -> tuple[float, float]:
        """First and last tracked time over all bodies (mocap clock)."""
        starts = [b.t_s[0] for b in self.bodies.values() if len(b)]
        ends = [b.t_s[-1] for b in self.bodies.values() if len(b)]
        if not starts:
            return (math.nan, math.nan)
        return (float(min(starts)), float(max(ends)))


def motive_axes(up_axis: UpAxis) -> NDArray[np.float64]:
    """The matrix C with p_motive = C p_site (and R_motive = C R_site for a body's orientation)."""
    if up_axis == "y":
        return SITE_TO_MOTIVE
    if up_axis == "z":
        return np.eye(3)
    raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")


def _mapped(
    p: NDArray[np.float64], q_xyzw: NDArray[np.float64], up_axis: UpAxis, *, to_site: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    c = motive_axes(up_axis)
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)
    if up_axis == "z":
        return p.copy(), q.copy()
    r = _MOTIVE_TO_SITE_Y_UP if to_site else _MOTIVE_TO_SITE_Y_UP.inv()
    return (p @ c if to_site else p @ c.T), (r * Rotation.from_quat(q)).as_quat()


def site_from_motive(
    p_motive: NDArray[np.float64], q_motive_xyzw: NDArray[np.float64], *, up_axis: UpAxis,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions (N, 3) in metres and body-to-Motive quaternions (N, 4) -> site (ENU) positions and quaternions."""
    return _mapped(p_motive, q_motive_xyzw, up_axis, to_site=True)


def motive_from_site(
    p_site: NDArray[np.float64], q_site_xyzw: NDArray[np.float64], *, up_axis: UpAxis,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The inverse of :func:`site_from_motive`: what a Motive export holds for poses given in the site frame."""
    return _mapped(p_site, q_site_xyzw, up_axis, to_site=False)


def is_motive_csv(path: str | Path) -> bool:
    """True when the file starts like a Motive export (``Format Version,...``)."""
    try:
        with open_regular(path) as fh:
            head = fh.read(64)
    except OSError:
        return False
    return head.lstrip(b"\xef\xbb\xbf").startswith(b"Format Version")


@dataclass(frozen=True)
class _BodyColumns:
    name: str
    rot: tuple[int, int, int, int]  # column indices of Rotation X, Y, Z, W
    pos: tuple[int, int, int]  # Position X, Y, Z


def _float_columns(rows: list[list[str]], col: int, *, path: str, lines: NDArray, column: str) -> NDArray[np.float64]:
    """One column as float64, NaN for an empty cell; text or nan/inf in a cell is an InputError."""
    cells = [r[col].strip() if col < len(r) else "" for r in rows]
    try:
        arr = np.asarray([c if c else "nan" for c in cells], dtype=np.float64)
    except ValueError:
        for i, c in enumerate(cells):
            try:
                float(c or "nan")
            except ValueError:
                raise InputError(f"'{c}' is not a number", path=path, line=int(lines[i]), column=column) from None
        raise
    bad = ~np.isfinite(arr) & np.asarray([c != "" for c in cells])
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"'{cells[i]}' is not a finite number", path=path, line=int(lines[i]), column=column)
    return arr


@dataclass(frozen=True)
class _ExportInfo:
    """What line 1 of a Motive export says: its key/value pairs, the length scale to metres, the up axis and the
    frame rate (None where it does not say)."""

    info: dict[str, str]
    scale_m: float
    up_axis: UpAxis
    rate_hz: float | None


def _export_info(first_row: list[str], *, path: str, up_axis: UpAxis | None) -> _ExportInfo:
    first = [c.strip() for c in first_row]
    info = {first[i]: first[i + 1] for i in range(0, len(first) - 1, 2) if first[i]}
    version = info.get("Format Version", "")
    if not version.startswith("1."):
        raise InputError(f"format version {version!r} is not supported (1.2x expected)", path=path, line=1,
                         column="Format Version")
    if not version.startswith("1.2"):
        log.warning("%s: Motive format version %s; this reader follows 1.2x", path, version)
    rot_type = info.get("Rotation Type", "Quaternion")
    if rot_type.lower() != "quaternion":
        raise InputError(f"rotation type {rot_type!r}: export with Rotation Type Quaternion", path=path, line=1,
                         column="Rotation Type")
    units = info.get("Length Units", "Meters")
    if units.lower() not in _LENGTH_SCALE_M:
        raise InputError(f"unknown length units {units!r}", path=path, line=1, column="Length Units")
    space = info.get("Coordinate Space", "Global")
    if space.lower() != "global":
        log.warning("%s: coordinate space %s; rigid-body poses are read as global", path, space)
    if up_axis is None:
        up = info.get("Up Axis", "Y").strip().lower()
        if up not in ("y", "z"):
            raise InputError(f"up axis {up!r} must be Y or Z", path=path, line=1, column="Up Axis")
        up_axis = "y" if up == "y" else "z"
    rate = None
    for key in ("Export Frame Rate", "Capture Frame Rate"):
        try:
            value = float(info[key])
        except (KeyError, ValueError):
            continue
        if math.isfinite(value) and value > 0:
            rate = value
            break
    return _ExportInfo(info, _LENGTH_SCALE_M[units.lower()], up_axis, rate)


def _header_rows(all_rows: list[list[str]], *, path: str) -> tuple[dict[str, list[str]], int]:
    """The header rows between line 1 and the ``Frame,Time (Seconds),...`` row, by their second cell (the one with
    two empty cells as ``Property``), and that row's index."""
    header: dict[str, list[str]] = {}
    for i in range(1, len(all_rows)):
        cells = [c.strip() for c in all_rows[i]]
        if not cells or all(c == "" for c in cells):
            continue
        if cells[0] == "Frame":
            break
        if cells[0] != "":
            raise InputError(f"unexpected header row starting with {cells[0]!r}", path=path, line=i + 1)
        header["Property" if cells[1] == "" else cells[1]] = cells
    else:
        raise InputError("no 'Frame,Time (Seconds),...' header row", path=path)
    axes = [c.strip() for c in all_rows[i]]
    if len(axes) < 2 or not axes[1].startswith("Time"):
        raise InputError("second column must be 'Time (Seconds)'", path=path, line=i + 1, column="Time")
    for needed in ("Type", "Name", "Property"):
        if needed not in header:
            what = "the row with two empty cells (Rotation/Position)" if needed == "Property" else f"',{needed},...'"
            raise InputError(f"header row {what} is missing", path=path, line=i + 1)
    return header, i


def _body_columns(header: dict[str, list[str]], axes: list[str], *, path: str, line: int) -> list[_BodyColumns]:
    """The seven pose columns of every rigid body, in the order the export names them (``line``: the Frame row)."""

    def cell(row: str, j: int) -> str:
        cells = header[row]
        return cells[j] if j < len(cells) else ""

    bodies: dict[str, dict[str, int]] = {}
    for j in range(2, len(axes)):
        if cell("Type", j) != "Rigid Body":
            continue
        name = cell("Name", j)
        prop, axis = cell("Property", j), axes[j]
        if prop not in ("Rotation", "Position"):
            continue  # Mean Marker Error, Marker Quality: not poses
        key = f"{prop[0]}{axis}"
        cols = bodies.setdefault(name, {})
        if key in cols:
            raise InputError(f"rigid body {name!r} has two {prop} {axis} columns", path=path, line=line)
        cols[key] = j
    specs: list[_BodyColumns] = []
    for name, cols in bodies.items():
        for key in ("RX", "RY", "RZ", "RW", "PX", "PY", "PZ"):
            if key not in cols:
                prop = "Rotation" if key[0] == "R" else "Position"
                raise InputError(f"rigid body {name!r} lacks its {prop} {key[1]} column", path=path, line=line)
        specs.append(_BodyColumns(name, (cols["RX"], cols["RY"], cols["RZ"], cols["RW"]),
                                  (cols["PX"], cols["PY"], cols["PZ"])))
    if not specs:
        raise InputError("no rigid body in the export (only markers?)", path=path, line=line)
    return specs


def _data_rows(all_rows: list[list[str]], start: int, ncol: int, *, path: str) -> tuple[list[list[str]], NDArray]:
    """The frames from row index ``start`` on, blank lines left out, and the file line of each."""
    data: list[list[str]] = []
    lines: list[int] = []
    for i in range(start, len(all_rows)):
        cells = all_rows[i]
        if not cells or all(c.strip() == "" for c in cells):
            continue  # a trailing blank line
        # Motive may drop trailing empty cells; more cells than the header is a ragged file.
        if len(cells) > ncol and any(c.strip() for c in cells[ncol:]):
            raise InputError(f"expected {ncol} fields, found {len(cells)}", path=path, line=i + 1)
        data.append(cells)
        lines.append(i + 1)
    if not data:
        raise InputError("the export holds no frames", path=path, line=start + 1)
    return data, np.asarray(lines, dtype=np.int64)


def _frame_times(data: list[list[str]], lines: NDArray, *, path: str) -> NDArray[np.float64]:
    t = _float_columns(data, 1, path=path, lines=lines, column="Time (Seconds)")
    if np.any(np.isnan(t)):
        k = int(np.flatnonzero(np.isnan(t))[0])
        raise InputError("frame without a time", path=path, line=int(lines[k]), column="Time (Seconds)")
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        k = int(back[0]) + 1
        raise InputError(f"time goes backwards ({t[k]!r} s after {t[k - 1]!r} s)", path=path, line=int(lines[k]),
                         column="Time (Seconds)")
    return t


_POSE_CELLS = ("Rotation X", "Rotation Y", "Rotation Z", "Rotation W", "Position X", "Position Y", "Position Z")


def _body_track(
    spec: _BodyColumns, data: list[list[str]], lines: NDArray, t: NDArray[np.float64], export: _ExportInfo, *,
    path: str,
) -> tuple[PoseTrack, int]:
    """One rigid body's tracked frames in the site frame, and how many frames it was lost in."""
    vals = np.column_stack([
        _float_columns(data, j, path=path, lines=lines, column=f"{spec.name} {n}")
        for j, n in zip(spec.rot + spec.pos, _POSE_CELLS)
    ])
    # A frame is tracked only when all seven values are there; Motive leaves all of them empty when it loses a
    # body, and a half-written row carries no usable pose either.
    ok = np.all(np.isfinite(vals), axis=1)
    q = vals[ok, :4]
    norm = check_unit_quaternions(q, path=path, lines=lines[ok], column=f"{spec.name} Rotation W")
    p_site, q_site = site_from_motive(vals[ok, 4:] * export.scale_m, q / norm[:, None], up_axis=export.up_axis)
    return PoseTrack(t[ok].copy(), p_site, q_site), int(np.sum(~ok))


def read_motive_csv(path: str | Path, *, up_axis: UpAxis | None = None) -> MocapTake:
    """Read a Motive CSV export (format 1.2x): its rigid bodies as PoseTracks in the site frame.

    up_axis: the export's up axis; None takes the file's ``Up Axis`` key where present, else Motive's default "y".
    Raises InputError naming file, line and column for a file that is not a Motive export, a rotation type other
    than Quaternion, unknown length units, a rigid body missing one of its seven columns, text in a number,
    a time going backwards or a quaternion that is not unit.
    """
    path_s = str(path)
    reader = csv.reader(io.StringIO(read_text(path), newline=""))
    try:
        all_rows = list(reader)
    except csv.Error as exc:
        raise InputError(f"malformed CSV: {exc}", path=path_s, line=reader.line_num) from None
    if not all_rows or not all_rows[0] or all_rows[0][0].strip() != "Format Version":
        raise InputError("not a Motive CSV export: line 1 must start with 'Format Version'", path=path_s, line=1)
    export = _export_info(all_rows[0], path=path_s, up_axis=up_axis)
    header, frame_row = _header_rows(all_rows, path=path_s)
    axes = [c.strip() for c in all_rows[frame_row]]
    specs = _body_columns(header, axes, path=path_s, line=frame_row + 1)
    data, lines = _data_rows(all_rows, frame_row + 1, len(axes), path=path_s)
    t = _frame_times(data, lines, path=path_s)
    tracks: dict[str, PoseTrack] = {}
    lost: dict[str, int] = {}
    for spec in specs:
        tracks[spec.name], lost[spec.name] = _body_track(spec, data, lines, t, export, path=path_s)
        if lost[spec.name]:
            log.info("%s: rigid body %s lost in %d of %d frames", path_s, spec.name, lost[spec.name], len(t))
    return MocapTake(tracks, export.rate_hz, lost, export.info, path_s)


def read_mocap(path: str | Path, *, up_axis: UpAxis | None = None) -> MocapTake:
    """Read mocap in any of the run-directory forms (BRIEF sec. 2).

    path: a Motive export; a pose CSV ``<body>.pose.csv`` (the body is named by the file); a folder of pose CSVs
    (``mocap/``); or a run directory holding ``mocap.csv`` or ``mocap/``.
    """
    p = Path(path)
    if p.is_dir():
        if (p / "mocap.csv").is_file():
            return read_mocap(p / "mocap.csv", up_axis=up_axis)
        folder = p / "mocap" if (p / "mocap").is_dir() else p
        files = sorted(folder.glob("*.pose.csv"))
        if not files:
            raise InputError("holds neither mocap.csv nor mocap/<body>.pose.csv files", path=p)
        bodies = {f.name[: -len(".pose.csv")]: read_pose_csv(f) for f in files}
        return MocapTake(bodies, None, {name: 0 for name in bodies}, {}, str(folder))
    if is_motive_csv(p):
        return read_motive_csv(p, up_axis=up_axis)
    if not p.exists():
        raise InputError("no such file", path=p)
    name = p.name[: -len(".pose.csv")] if p.name.endswith(".pose.csv") else p.stem
    return MocapTake({name: read_pose_csv(p)}, None, {name: 0}, {}, str(p))


@dataclass(frozen=True, eq=False)
class RigidBodyTrack:
    """One rigid body over F frames, for :func:`write_motive_csv`: p_site (F, 3) pivot, r_site (F, 3, 3)
    body-to-site rotation, tracked (F,) bool, marker_error_m (F,) Motive's mean marker error."""

    name: str
    body_id: int
    p_site: NDArray[np.float64]
    r_site: NDArray[np.float64]
    tracked: NDArray[np.bool_]
    marker_error_m: NDArray[np.float64]


def _body_cells(b: RigidBodyTrack, c: NDArray[np.float64], fmt: str) -> list[str]:
    """The 8 cells of one body per frame, joined: qx, qy, qz, qw, x, y, z, mean marker error (empty when lost)."""
    r_m = c[None] @ np.asarray(b.r_site)
    p = np.asarray(b.p_site, dtype=np.float64) @ c.T
    n = len(p)
    # A static body (same pose in every frame) is formatted once.
    static = bool(np.all(p == p[:1]) and np.all(r_m == r_m[:1]) and np.all(b.marker_error_m == b.marker_error_m[0]))
    q = Rotation.from_matrix(r_m[:1] if static else r_m).as_quat(canonical=True)
    if static:
        block = [fmt % tuple(np.concatenate([q[0], p[0], b.marker_error_m[:1]]).tolist())] * n
    else:
        block = [fmt % tuple(v) for v in np.column_stack([q, p, b.marker_error_m]).tolist()]
    for i in np.flatnonzero(~b.tracked).tolist():
        block[i] = ",,,,,,,"
    return block


def write_motive_csv(
    path: str | Path, bodies: list[RigidBodyTrack], *, rate_hz: float, take_name: str, capture_start: str,
) -> None:
    """Write a Y-up Motive export (format 1.23) that :func:`read_motive_csv` reads back, line by line:

    1. key/value pairs (``Format Version,1.23,Take Name,...,Rotation Type,Quaternion,Length Units,Meters,...``);
    2. blank; 3-6. ``,Type,Rigid Body,...``, ``,Name,...``, ``,ID,...``, ``,,Rotation,...,Mean Marker Error``
    (8 cells per body); 7. ``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,...``; then per frame its index, time and per body
    qx, qy, qz, qw, x, y, z, mean marker error, 8 empty cells where the body was lost.

    ``capture_start`` is Motive's ``Capture Start Time`` text, e.g. 2023-03-17 02.31.07.512 PM. Numbers carry 10
    decimals (Motive writes 6) so that a noiseless run reproduces distances to 1e-9 m.
    """
    if not bodies:
        raise ValueError("a Motive export needs at least one rigid body")
    n = len(bodies[0].p_site)
    if any(len(b.p_site) != n for b in bodies):
        raise ValueError("every body needs the same number of frames")
    head = [
        "Format Version", MOTIVE_FORMAT_VERSION, "Take Name", take_name, "Take Notes", "",
        "Capture Frame Rate", f"{rate_hz:.6f}", "Export Frame Rate", f"{rate_hz:.6f}",
        "Capture Start Time", capture_start, "Capture Start Frame", "0",
        "Total Frames in Take", str(n), "Total Exported Frames", str(n),
        "Rotation Type", "Quaternion", "Length Units", "Meters", "Coordinate Space", "Global",
    ]
    comps = ["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"]
    axes = ["X", "Y", "Z", "W", "X", "Y", "Z", ""]
    lines = [
        ",".join(head),
        "",
        ",".join(["", "Type"] + ["Rigid Body"] * 8 * len(bodies)),
        ",".join(["", "Name"] + [b.name for b in bodies for _ in range(8)]),
        ",".join(["", "ID"] + [str(b.body_id) for b in bodies for _ in range(8)]),
        ",".join(["", ""] + comps * len(bodies)),
        ",".join(["Frame", "Time (Seconds)"] + axes * len(bodies)),
    ]
    fmt = ",".join(["%.10f"] * 7) + ",%.6f"
    c = motive_axes("y")
    blocks = [[f"{i},{i / rate_hz:.10f}" for i in range(n)]] + [_body_cells(b, c, fmt) for b in bodies]
    lines += [",".join(row) for row in zip(*blocks)]
    write_text_atomic(path, "\r\n".join(lines) + "\r\n")
