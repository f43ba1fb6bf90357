"""Plain pose tracks of one rigid body: the pose CSV ``t,x,y,z,qx,qy,qz,qw`` (BRIEF sec. 2, ``mocap/<body>.pose.csv``).

A pose maps the body frame into the site frame: ``p_site = p_body_site + R(q_body_site) @ p_body``.
Quaternions are stored x, y, z, w (Hamilton, unit norm).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from calib.errors import InputError
from calib.io.atomic import write_text_atomic
from calib.io.csvtext import read_records

log = logging.getLogger(__name__)

POSE_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
# Mocap systems write 6 decimals: a quaternion further than this from unit norm is a corrupt or mis-ordered column.
UNIT_TOLERANCE = 1e-3


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """N poses of one rigid body.

    t_s: (N,) float64, s, host clock, non-decreasing.
    p_site: (N, 3) float64, metres, body origin in the site frame.
    q_xyzw: (N, 4) float64, unit quaternion x, y, z, w rotating body-frame vectors into the site frame.
    """

    t_s: NDArray[np.float64]
    p_site: NDArray[np.float64]
    q_xyzw: NDArray[np.float64]

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if self.t_s.shape != (n,):
            raise ValueError(f"t_s must be ({n},), got {self.t_s.shape}")
        if self.p_site.shape != (n, 3):
            raise ValueError(f"p_site must be ({n}, 3), got {self.p_site.shape}")
        if self.q_xyzw.shape != (n, 4):
            raise ValueError(f"q_xyzw must be ({n}, 4), got {self.q_xyzw.shape}")
        if n and np.any(np.diff(self.t_s) < 0):
            raise ValueError("t_s must be non-decreasing")

    def __len__(self) -> int:
        return len(self.t_s)

    def select(self, index: NDArray) -> "PoseTrack":
        return PoseTrack(self.t_s[index], self.p_site[index], self.q_xyzw[index])

    def interpolate(self, t_s: NDArray[np.float64]) -> "PoseTrack":
        """Poses at the times ``t_s`` (M,): position linear, orientation slerp between the two bracketing samples.

        Raises ValueError for a time outside the track's span: extrapolating a mocap track is never right.
        """
        t_q = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if len(self) < 2:
            raise ValueError("interpolation needs at least two poses")
        if len(t_q) and (t_q.min() < self.t_s[0] or t_q.max() > self.t_s[-1]):
            raise ValueError(
                f"times {t_q.min():.3f}..{t_q.max():.3f} s leave the track's span "
                f"{self.t_s[0]:.3f}..{self.t_s[-1]:.3f} s"
            )
        hi = np.clip(np.searchsorted(self.t_s, t_q, side="right"), 1, len(self) - 1)
        lo = hi - 1
        dt = self.t_s[hi] - self.t_s[lo]
        u = np.divide(t_q - self.t_s[lo], dt, out=np.zeros_like(t_q), where=dt > 0)
        p = self.p_site[lo] + u[:, None] * (self.p_site[hi] - self.p_site[lo])
        # Slerp per bracketing pair, as scipy's Slerp does it (a pose CSV may repeat a time, which Slerp refuses):
        # the relative rotation's vector is its shortest form, so q and -q interpolate alike.
        r_lo = Rotation.from_quat(self.q_xyzw[lo])
        step = (r_lo.inv() * Rotation.from_quat(self.q_xyzw[hi])).as_rotvec()
        return PoseTrack(t_q, p, (r_lo * Rotation.from_rotvec(u[:, None] * step)).as_quat())

    def points_site(self, p_body: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) site-frame positions of a point fixed in the body (e.g. an antenna lever arm), metres."""
        lever = np.asarray(p_body, dtype=np.float64).reshape(3)
        return self.p_site + rotate(self.q_xyzw, lever)


def rotate(q_xyzw: NDArray, v: NDArray, *, inverse: bool = False) -> NDArray:
    """Rotate v ((3,), or (N, 3): one per quaternion) by each quaternion (N, 4) x, y, z, w; with ``inverse``, by
    its conjugate (site-frame vectors into the body frame)."""
    return Rotation.from_quat(q_xyzw).apply(v, inverse=inverse)


def check_unit_quaternions(
    q_xyzw: NDArray[np.float64], *, path: str | Path, lines: Sequence[int] | NDArray[np.integer], column: str
) -> NDArray[np.float64]:
    """The norms (N,) of quaternions read from a file; InputError naming the line of the first that is not unit."""
    norm = np.linalg.norm(np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4), axis=1)
    off = np.flatnonzero(np.abs(norm - 1.0) > UNIT_TOLERANCE)
    if len(off):
        k = int(off[0])
        raise InputError(f"quaternion norm {norm[k]:.6g} is not 1", path=str(path), line=int(lines[k]), column=column)
    return norm


def read_pose_csv(path: str | Path) -> PoseTrack:
    """Read a pose CSV. Raises InputError naming file, line and column for a missing column, a ragged row,
    a non-number or non-finite value, an empty cell, a quaternion that is not unit, or time going backwards."""
    path_s = str(path)
    header, records = read_records(
        path, POSE_COLUMNS, empty_message=f"empty file: header '{','.join(POSE_COLUMNS)}' required"
    )
    idx = [header.index(n) for n in POSE_COLUMNS]
    arr = float_block(records, idx, POSE_COLUMNS, path=path_s)
    lines = [line for line, _ in records]
    back = np.flatnonzero(np.diff(arr[:, 0]) < 0)
    if len(back):
        k = int(back[0]) + 1
        raise InputError(
            f"time goes backwards ({arr[k, 0]!r} s after {arr[k - 1, 0]!r} s)", path=path_s, line=lines[k], column="t"
        )
    check_unit_quaternions(arr[:, 4:8], path=path_s, lines=lines, column="qw")
    return PoseTrack(arr[:, 0].copy(), arr[:, 1:4].copy(), arr[:, 4:8].copy())


def float_block(
    records: list[tuple[int, list[str]]], idx: list[int], names: tuple[str, ...], *, path: str
) -> NDArray[np.float64]:
    """(N, len(idx)) floats from CSV records ``(line, cells)``; InputError naming the line and column of the
    first cell that is empty, not a number, or not finite. Rows must already have the header's length."""
    pick = itemgetter(*idx) if len(idx) > 1 else (lambda cells: (cells[idx[0]],))
    try:
        # numpy parses like float(): surrounding blanks are fine, an empty cell is not.
        arr = np.array([pick(cells) for _, cells in records], dtype=np.float64)
    except ValueError:
        arr = None
    if arr is None:
        # Slow path, only to say where: numpy does not tell which cell it could not parse.
        rows = []
        for line, cells in records:
            row = []
            for name, i in zip(names, idx):
                cell = cells[i].strip()
                try:
                    row.append(float(cell))
                except ValueError:
                    msg = "empty cell: a value is required" if cell == "" else f"'{cell}' is not a number"
                    raise InputError(msg, path=path, line=line, column=name) from None
            rows.append(row)
        arr = np.asarray(rows, dtype=np.float64)
    arr = arr.reshape(len(records), len(idx))
    bad = np.argwhere(~np.isfinite(arr))
    if len(bad):
        r, c = (int(v) for v in bad[0])
        raise InputError(
            f"'{records[r][1][idx[c]].strip()}' is not a finite number", path=path, line=records[r][0], column=names[c]
        )
    return arr


def write_pose_csv(track: PoseTrack, path: str | Path) -> None:
    """Write ``t,x,y,z,qx,qy,qz,qw``; floats as ``repr`` so a read gives the same numbers back."""
    values = np.column_stack([track.t_s, track.p_site, track.q_xyzw])
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
        raise ValueError(f"pose row {bad} holds a non-finite value")
    lines = [",".join(POSE_COLUMNS)] + [",".join(map(repr, row)) for row in values.tolist()]
    write_text_atomic(path, "\n".join(lines) + "\n")
