"""Mocap readers: the OptiTrack Motive CSV export (format 1.2x) and the plain pose CSV (BRIEF sec. 2).

Every reader returns one :class:`~calib.pose.PoseTrack` per rigid body, in the site frame (ENU: x east, y north,
z up, metres), on the mocap clock, with lost frames left out (the gaps are then visible in ``t_s``).

Axis mapping (Motive axes X, Y, Z -> site x, y, z):

- Y-up (Motive's default): Motive is right-handed with Y up, so ``x = X, y = -Z, z = Y``. That is a rotation of
  +90 degrees about X (``R = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]``, det +1), so an orientation maps as
  ``q_site = q_R * q_motive`` with ``q_R = (sin 45°, 0, 0, cos 45°)`` (x, y, z, w).
- Z-up: ``x = X, y = Y, z = Z`` (identity).

The rigid body's own frame is the one Motive defined for it (its pivot and local axes); it is not re-expressed, so a
lever arm in ``[lever_arms_m]`` is in the body frame exactly as Motive's quaternion reports it. The export does not say
which axis is up: the caller says (``up_axis``); a key ``Up Axis,Y|Z`` on line 1, which a writer may add, is honoured.
:func:`site_from_motive` and :func:`motive_from_site` are the two directions of this one mapping, so a writer (the
simulator) and this reader cannot disagree.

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

from calib.csvtext import read_text
from calib.errors import InputError
from calib.inputfile import open_regular
from calib.pose import PoseTrack, read_pose_csv

log = logging.getLogger(__name__)

UpAxis = Literal["y", "z"]

_LENGTH_SCALE_M = {"meters": 1.0, "meter": 1.0, "m": 1.0, "centimeters": 0.01, "cm": 0.01,
                   "millimeters": 0.001, "millimeter": 0.001, "mm": 0.001}
# Rotation of +90 deg about X: Motive Y-up axes into ENU.
_R_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_Q_Y_UP = np.array([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
# Motive writes 6 decimals: a quaternion further than this from unit norm is a corrupt or mis-ordered column.
_UNIT_TOLERANCE = 1e-3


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


def _quat_mul(a: NDArray, b: NDArray) -> NDArray:
    """Hamilton product a * b of (..., 4) x, y, z, w quaternions."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def site_from_motive(
    p_motive: NDArray[np.float64], q_motive_xyzw: NDArray[np.float64], *, up_axis: UpAxis,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions (N, 3) in metres and body-to-Motive quaternions (N, 4) -> site (ENU) positions and quaternions."""
    p = np.asarray(p_motive, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q_motive_xyzw, dtype=np.float64).reshape(-1, 4)
    if up_axis == "z":
        return p.copy(), q.copy()
    if up_axis != "y":
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
    return p @ _R_Y_UP.T, _quat_mul(_Q_Y_UP, q)


def motive_from_site(
    p_site: NDArray[np.float64], q_site_xyzw: NDArray[np.float64], *, up_axis: UpAxis,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The inverse of :func:`site_from_motive`: what a Motive export holds for poses given in the site frame."""
    p = np.asarray(p_site, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q_site_xyzw, dtype=np.float64).reshape(-1, 4)
    if up_axis == "z":
        return p.copy(), q.copy()
    if up_axis != "y":
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
    q_inv = _Q_Y_UP * np.array([-1.0, -1.0, -1.0, 1.0])
    return p @ _R_Y_UP, _quat_mul(q_inv, q)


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


def _float_columns(
    rows: list[list[str]], col: int, *, path: str, first_line: int, column: str,
) -> NDArray[np.float64]:
    """One column as float64, NaN for an empty cell; text or nan/inf in a cell is an InputError."""
    cells = [r[col].strip() if col < len(r) else "" for r in rows]
    try:
        arr = np.asarray([c if c else "nan" for c in cells], dtype=np.float64)
    except ValueError:
        for i, c in enumerate(cells):
            try:
                float(c or "nan")
            except ValueError:
                raise InputError(f"'{c}' is not a number", path=path, line=first_line + i, column=column) from None
        raise
    bad = ~np.isfinite(arr) & np.asarray([c != "" for c in cells])
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"'{cells[i]}' is not a finite number", path=path, line=first_line + i, column=column)
    return arr


def read_motive_csv(path: str | Path, *, up_axis: UpAxis | None = None) -> MocapTake:
    """Read a Motive CSV export (format 1.2x): its rigid bodies as PoseTracks in the site frame.

    up_axis: the export's up axis; None takes the file's ``Up Axis`` key where present, else Motive's default "y".
    Raises InputError naming file, line and column for a file that is not a Motive export, a rotation type other
    than Quaternion, unknown length units, a rigid body missing one of its seven columns, text in a number,
    a time going backwards or a quaternion that is not unit.
    """
    path_s = str(path)
    text = read_text(path)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        all_rows = list(reader)
    except csv.Error as exc:
        raise InputError(f"malformed CSV: {exc}", path=path_s, line=reader.line_num) from None
    if not all_rows or not all_rows[0] or all_rows[0][0].strip() != "Format Version":
        raise InputError("not a Motive CSV export: line 1 must start with 'Format Version'", path=path_s, line=1)
    first = [c.strip() for c in all_rows[0]]
    info = {first[i]: first[i + 1] for i in range(0, len(first) - 1, 2) if first[i]}
    version = info.get("Format Version", "")
    if not version.startswith("1."):
        raise InputError(f"format version {version!r} is not supported (1.2x expected)", path=path_s, line=1,
                         column="Format Version")
    if not version.startswith("1.2"):
        log.warning("%s: Motive format version %s; this reader follows 1.2x", path_s, version)
    rot_type = info.get("Rotation Type", "Quaternion")
    if rot_type.lower() != "quaternion":
        raise InputError(f"rotation type {rot_type!r}: export with Rotation Type Quaternion", path=path_s, line=1,
                         column="Rotation Type")
    units = info.get("Length Units", "Meters")
    if units.lower() not in _LENGTH_SCALE_M:
        raise InputError(f"unknown length units {units!r}", path=path_s, line=1, column="Length Units")
    scale = _LENGTH_SCALE_M[units.lower()]
    space = info.get("Coordinate Space", "Global")
    if space.lower() != "global":
        log.warning("%s: coordinate space %s; rigid-body poses are read as global", path_s, space)
    if up_axis is None:
        up = info.get("Up Axis", "Y").strip().lower()
        if up not in ("y", "z"):
            raise InputError(f"up axis {up!r} must be Y or Z", path=path_s, line=1, column="Up Axis")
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

    # Header rows up to the one starting with "Frame".
    header: dict[str, list[str]] = {}
    frame_line = None
    for i in range(1, len(all_rows)):
        cells = [c.strip() for c in all_rows[i]]
        if not cells or all(c == "" for c in cells):
            continue
        if cells[0] == "Frame":
            frame_line = i
            break
        if cells[0] != "":
            raise InputError(f"unexpected header row starting with {cells[0]!r}", path=path_s, line=i + 1)
        header["Property" if cells[1] == "" else cells[1]] = cells
    if frame_line is None:
        raise InputError("no 'Frame,Time (Seconds),...' header row", path=path_s)
    axes = [c.strip() for c in all_rows[frame_line]]
    if len(axes) < 2 or not axes[1].startswith("Time"):
        raise InputError("second column must be 'Time (Seconds)'", path=path_s, line=frame_line + 1, column="Time")
    for needed in ("Type", "Name", "Property"):
        if needed not in header:
            what = "the row with two empty cells (Rotation/Position)" if needed == "Property" else f"',{needed},...'"
            raise InputError(f"header row {what} is missing", path=path_s, line=frame_line + 1)
    ncol = len(axes)

    def cell(row: str, j: int) -> str:
        cells = header[row]
        return cells[j] if j < len(cells) else ""

    bodies: dict[str, dict[str, int]] = {}
    order: list[str] = []
    for j in range(2, ncol):
        if cell("Type", j) != "Rigid Body":
            continue
        name = cell("Name", j)
        prop, axis = cell("Property", j), axes[j]
        if prop not in ("Rotation", "Position"):
            continue  # Mean Marker Error, Marker Quality: not poses
        key = f"{prop[0]}{axis}"
        cols = bodies.setdefault(name, {})
        if name not in order:
            order.append(name)
        if key in cols:
            raise InputError(f"rigid body {name!r} has two {prop} {axis} columns", path=path_s, line=frame_line + 1)
        cols[key] = j
    specs: list[_BodyColumns] = []
    for name in order:
        cols = bodies[name]
        for key in ("RX", "RY", "RZ", "RW", "PX", "PY", "PZ"):
            if key not in cols:
                prop = "Rotation" if key[0] == "R" else "Position"
                raise InputError(f"rigid body {name!r} lacks its {prop} {key[1]} column", path=path_s,
                                 line=frame_line + 1)
        specs.append(_BodyColumns(name, (cols["RX"], cols["RY"], cols["RZ"], cols["RW"]),
                                  (cols["PX"], cols["PY"], cols["PZ"])))
    if not specs:
        raise InputError("no rigid body in the export (only markers?)", path=path_s, line=frame_line + 1)

    data_start = frame_line + 1
    data: list[list[str]] = []
    lines: list[int] = []
    for i in range(data_start, len(all_rows)):
        cells = all_rows[i]
        if not cells or all(c.strip() == "" for c in cells):
            continue  # a trailing blank line
        # Motive may drop trailing empty cells; more cells than the header is a ragged file.
        if len(cells) > ncol and any(c.strip() for c in cells[ncol:]):
            raise InputError(f"expected {ncol} fields, found {len(cells)}", path=path_s, line=i + 1)
        data.append(cells)
        lines.append(i + 1)
    if not data:
        raise InputError("the export holds no frames", path=path_s, line=data_start + 1)
    first_line = lines[0]
    contiguous = lines[-1] - lines[0] + 1 == len(lines)

    def line_of(k: int) -> int:
        return first_line + k if contiguous else lines[k]

    t = _float_columns(data, 1, path=path_s, first_line=first_line, column="Time (Seconds)")
    if np.any(np.isnan(t)):
        k = int(np.flatnonzero(np.isnan(t))[0])
        raise InputError("frame without a time", path=path_s, line=line_of(k), column="Time (Seconds)")
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        k = int(back[0]) + 1
        raise InputError(f"time goes backwards ({t[k]!r} s after {t[k - 1]!r} s)", path=path_s, line=line_of(k),
                         column="Time (Seconds)")

    tracks: dict[str, PoseTrack] = {}
    lost: dict[str, int] = {}
    for spec in specs:
        names = ("Rotation X", "Rotation Y", "Rotation Z", "Rotation W", "Position X", "Position Y", "Position Z")
        vals = np.column_stack([
            _float_columns(data, j, path=path_s, first_line=first_line, column=f"{spec.name} {n}")
            for j, n in zip(spec.rot + spec.pos, names)
        ])
        # A frame is tracked only when all seven values are there; Motive leaves all of them empty when it loses a
        # body, and a half-written row carries no usable pose either.
        ok = np.all(np.isfinite(vals), axis=1)
        lost[spec.name] = int(np.sum(~ok))
        q = vals[ok, :4]
        norm = np.linalg.norm(q, axis=1)
        off = np.abs(norm - 1.0) > _UNIT_TOLERANCE
        if np.any(off):
            k = int(np.flatnonzero(ok)[np.flatnonzero(off)[0]])
            raise InputError(f"quaternion norm {norm[off][0]:.6g} is not 1", path=path_s, line=line_of(k),
                             column=f"{spec.name} Rotation W")
        p_site, q_site = site_from_motive(vals[ok, 4:] * scale, q / norm[:, None], up_axis=up_axis)
        tracks[spec.name] = PoseTrack(t[ok].copy(), p_site, q_site)
        if lost[spec.name]:
            log.info("%s: rigid body %s lost in %d of %d frames", path_s, spec.name, lost[spec.name], len(t))
    return MocapTake(tracks, rate, lost, info, path_s)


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
