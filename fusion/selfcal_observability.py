"""What the walks resolve of the anchor layout, up to the motions that leave every range unchanged.

Ranges see only distances, so moving every anchor and every tag track together by a rigid motion changes no
residual: that motion (the gauge) is fixed only by the anchors' priors. An anchor's raw marginal therefore carries
the gauge's spread (for 8 anchors with 0.5 m priors about 0.2 m at a corner of a 30 m hall) however well the walks
pin the layout's shape. The figure that says whether the walks resolve an anchor is its covariance after the
gauge is projected out, the linearised counterpart of the best rigid alignment the layout is scored after.

Which motions are gauge: in 3-D every rigid motion (3 translations, 3 rotations); with the tags held at their
heights (2-D mode) only those that keep the tag plane: translation in x and y and the rotation about z.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def gauge_basis(p_anchors_site: NDArray[np.float64], *, planar: bool) -> NDArray[np.float64]:
    """(3A, g) orthonormal basis of the infinitesimal rigid motions of the anchors at ``p_anchors_site`` (A, 3):
    g = 3 (planar: x, y translations, yaw about the centroid) or 6."""
    p = np.asarray(p_anchors_site, dtype=np.float64).reshape(-1, 3)
    c = p - p.mean(axis=0)
    cols = []
    axes = (0, 1) if planar else (0, 1, 2)
    for ax in axes:
        t = np.zeros_like(p)
        t[:, ax] = 1.0
        cols.append(t.reshape(-1))
    rot_axes = (np.array([0.0, 0.0, 1.0]),) if planar else tuple(np.eye(3))
    for w in rot_axes:
        cols.append(np.cross(w, c).reshape(-1))
    g = np.stack(cols, axis=1)
    q, r = np.linalg.qr(g)
    keep = np.abs(np.diag(r)) > 1e-9 * max(1.0, float(np.abs(r).max()))  # collinear anchors: a rotation is void
    return q[:, keep]


def project_out_gauge(cov_anchors: NDArray[np.float64], p_anchors_site: NDArray[np.float64], *,
                      planar: bool) -> NDArray[np.float64]:
    """(3A, 3A) joint covariance of the anchor positions (site frame, anchors in order) with the gauge's directions
    projected out: what remains is the spread of the layout's shape, as after a best rigid alignment."""
    g = gauge_basis(p_anchors_site, planar=planar)
    proj = np.eye(g.shape[0]) - g @ g.T
    cov = proj @ np.asarray(cov_anchors, dtype=np.float64) @ proj.T
    return 0.5 * (cov + cov.T)


def best_rigid_alignment(p_site: NDArray[np.float64], p_ref_site: NDArray[np.float64], *,
                         planar: bool = False) -> NDArray[np.float64]:
    """``p_site`` (A, 3) moved by the rigid motion (no scale, no mirror) that best fits it to ``p_ref_site`` in the
    least-squares sense (Kabsch); planar: only x, y translation and rotation about z."""
    p, q = np.asarray(p_site, dtype=np.float64), np.asarray(p_ref_site, dtype=np.float64)
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    if planar:
        a, b = p[:, :2] - mp[:2], q[:, :2] - mq[:2]
        u, _, vt = np.linalg.svd(a.T @ b)
        d = np.diag([1.0, np.sign(np.linalg.det(vt.T @ u.T))])
        r2 = vt.T @ d @ u.T
        out = p.copy()
        out[:, :2] = (r2 @ a.T).T + mq[:2]
        return out
    u, _, vt = np.linalg.svd((p - mp).T @ (q - mq))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    return ((vt.T @ d @ u.T) @ (p - mp).T).T + mq


# An RMS extent of the anchors (m) along a principal axis below this: the ranges see no direction along it.
FLAT_EXTENT_M = 0.05


def layout_ambiguities(p_anchors_site: NDArray[np.float64], *, planar: bool,
                       flat_m: float = FLAT_EXTENT_M) -> tuple[str, ...]:
    """What the anchors' shape leaves the tag's track ambiguous in, whatever the walk (none: a volume, or a plane
    with the height known). Collinear anchors in 3-D keep a rotation about their line, a direction the range
    information lacks at every epoch (only the first fix's prior holds it); coplanar ones a mirror about their
    plane, and collinear ones with the height known a mirror about their line (discrete: the start picks the
    side)."""
    p = np.asarray(p_anchors_site, dtype=np.float64).reshape(-1, 3)
    if planar:
        p = p[:, :2]
    ext = np.zeros(p.shape[1])
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) / np.sqrt(len(p))
    ext[:len(s)] = s[:p.shape[1]]
    if planar:
        return ("collinear anchors: the tag's side of their line is a mirror (the start picks it)",) \
            if ext[1] < flat_m else ()
    if ext[1] < flat_m:
        return ("collinear anchors: the tag's rotation about their line is not resolved (the first fix's prior "
                "holds it)",)
    if ext[2] < flat_m:
        return ("coplanar anchors: the tag's side of their plane is a mirror (the start picks it)",)
    return ()
