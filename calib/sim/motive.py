"""Writes an OptiTrack Motive CSV export (format 1.23, BRIEF sec. 2) of rigid bodies.

Layout, line by line:

1. key/value pairs: ``Format Version,1.23,Take Name,...,Capture Frame Rate,120.000000,Export Frame Rate,
   120.000000,Capture Start Time,...,Total Frames in Take,N,Total Exported Frames,N,Rotation Type,Quaternion,
   Length Units,Meters,Coordinate Space,Global``
2. blank
3. ``,Type,Rigid Body,...`` (8 cells per body)
4. ``,Name,Tag,...``
5. ``,ID,1,...``
6. ``,,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,...``
7. ``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,...`` (the cell under Mean Marker Error is empty, as Motive writes it)
8. data: frame index, time, then per body qx, qy, qz, qw, x, y, z, mean marker error; a frame in which a body was
   lost has its 8 cells empty.

Axes: Motive's default Y-up, right-handed. From the site frame (ENU: x east, y north, z up) a point maps to
Motive as (X, Y, Z) = (x, z, -y), i.e. p_motive = C p_site with C = [[1,0,0],[0,0,1],[0,-1,0]], and back as
(x, y, z) = (X, -Z, Y). A body's quaternion rotates its own frame into Motive's axes, R_motive = C R_site, where
R_site rotates the body frame into the site frame; the body frame itself is not re-expressed (for the tag: x the
board's front, z the antenna axis). This is :mod:`calib.mocap`'s mapping. Pivots are the antennas.
Numbers carry 10 decimals (Motive writes 6) so that a noiseless run reproduces distances to 1e-9 m.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calib.atomic import write_text_atomic
from calib.sim.motion import quat_xyzw_from_rotation

SITE_TO_MOTIVE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
FORMAT_VERSION = "1.23"


@dataclass(frozen=True, eq=False)
class RigidBodyTrack:
    """One rigid body over F frames: p_site (F, 3) pivot, r_site (F, 3, 3) body-to-site rotation, tracked (F,)
    bool, marker_error_m (F,) Motive's mean marker error."""

    name: str
    body_id: int
    p_site: NDArray[np.float64]
    r_site: NDArray[np.float64]
    tracked: NDArray[np.bool_]
    marker_error_m: NDArray[np.float64]


def site_to_motive(p_site: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(p_site, dtype=np.float64) @ SITE_TO_MOTIVE.T


def write_motive_csv(
    path: str | Path,
    bodies: list[RigidBodyTrack],
    *,
    rate_hz: float,
    take_name: str,
    capture_start: str,
) -> None:
    """Write the export. ``capture_start`` is Motive's ``Capture Start Time`` text, e.g. 2023-03-17 02.31.07.512 PM."""
    if not bodies:
        raise ValueError("a Motive export needs at least one rigid body")
    n = len(bodies[0].p_site)
    if any(len(b.p_site) != n for b in bodies):
        raise ValueError("every body needs the same number of frames")
    head = [
        "Format Version", FORMAT_VERSION, "Take Name", take_name, "Take Notes", "",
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
    # One block of 8 cells per body and frame. A static body (same pose in every frame) is formatted once.
    blocks: list[list[str]] = [[f"{i},{i / rate_hz:.10f}" for i in range(n)]]
    fmt = ",".join(["%.10f"] * 7) + ",%.6f"
    for b in bodies:
        r_m = SITE_TO_MOTIVE[None] @ np.asarray(b.r_site)
        p = site_to_motive(b.p_site)
        static = bool(np.all(p == p[:1]) and np.all(r_m == r_m[:1]) and np.all(b.marker_error_m == b.marker_error_m[0]))
        if static:
            q = quat_xyzw_from_rotation(r_m[:1])
            cell = fmt % tuple(np.concatenate([q[0], p[0], b.marker_error_m[:1]]).tolist())
            block = [cell] * n
        else:
            q = quat_xyzw_from_rotation(r_m)
            values = np.column_stack([q, p, b.marker_error_m]).tolist()
            block = [fmt % tuple(v) for v in values]
        for i in np.flatnonzero(~b.tracked).tolist():
            block[i] = ",,,,,,,"
        blocks.append(block)
    lines += [",".join(row) for row in zip(*blocks)]
    write_text_atomic(path, "\r\n".join(lines) + "\r\n")
