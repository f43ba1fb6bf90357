"""What a set of walks could resolve at best: the self-calibration graph linearised at a known answer.

Where the truth is known (a simulation, a mocap-tracked flight), the graph of :func:`fusion.selfcal.self_calibrate`
built at the true tracks, anchors and offsets gives, through its marginal covariance, the linearised Cramér-Rao
bound of every variable under the graph's own noise models and priors. It answers whether a target is out of reach
for lack of information (the bound already exceeds it) or for a fault of the solve (the bound is well inside it).
The bound is optimistic: it takes each range's error as independent, while multipath and NLoS errors are
correlated in time and space, so a solve can only do worse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import A, B
from numpy.typing import NDArray

from calib.errors import InputError
from fusion.selfcal import _COMMON_KEY, SelfCalConfig, SelfCalPrior, Walk, _build, _prepare
from fusion.selfcal_observability import project_out_gauge
from fusion.types import Anchors


@dataclass(frozen=True, eq=False)
class SelfCalBound:
    """offset_sigma_m (A,): each offset's posterior sigma; common_offset_sigma_m: that of the offset common to
    all anchors (NaN without ``offset_spread_m``); layout_cov (3A, 3A): the anchors' joint covariance with every
    rigid motion projected out (site frame, m^2; zeros without anchor refinement); rms_3d_m: the expected RMS
    anchor error after the best rigid alignment, sqrt(trace / A); rms_horizontal_m: the same in x, y after the best
    alignment in the plane; height_sigma_m (A,): each anchor's height sigma with the planar gauge projected out."""

    offset_sigma_m: NDArray[np.float64]
    common_offset_sigma_m: float
    layout_cov: NDArray[np.float64]
    rms_3d_m: float
    rms_horizontal_m: float
    height_sigma_m: NDArray[np.float64]


def information_bound(walks: list[Walk], anchors_true: Anchors, prior: SelfCalPrior, offset_true_m: NDArray[np.float64],
                      *, config: SelfCalConfig = SelfCalConfig()) -> SelfCalBound:
    """The marginals of the self-calibration graph (every offset free, anchors free with ``prior.refine_anchors``)
    at the truth: ``walks`` carry their true tracks as ``start``, ``anchors_true`` is the true layout and
    ``offset_true_m`` (A,) the true remaining offsets (what the solve's ``offset_m`` estimates). The robust
    kernels weigh each range by its residual at the truth."""
    if any(w.start is None for w in walks):
        raise InputError("the bound needs every walk's true track as its start")
    n = len(anchors_true)
    prepared = _prepare(walks, anchors_true)
    free_b, free_a = np.ones(n, dtype=bool), np.full((n, 3), prior.refine_anchors)
    graph, values, _, _ = _build(prepared, anchors_true, prior, free_b, free_a, config)
    b = np.asarray(offset_true_m, dtype=np.float64).reshape(-1)
    for j in range(n):
        values.update(B(j), b[j:j + 1])
    if values.exists(_COMMON_KEY):
        values.update(_COMMON_KEY, np.array([float(np.mean(b))]))
    marg = gtsam.Marginals(graph, values)
    sig_b = np.array([math.sqrt(float(marg.marginalCovariance(B(j))[0, 0])) for j in range(n)])
    sig_c = math.sqrt(float(marg.marginalCovariance(_COMMON_KEY)[0, 0])) if values.exists(_COMMON_KEY) else math.nan
    if not prior.refine_anchors:
        zeros = np.zeros((3 * n, 3 * n))
        return SelfCalBound(sig_b, sig_c, zeros, 0.0, 0.0, np.zeros(n))
    joint = marg.jointMarginalCovariance(gtsam.KeyVector([A(j) for j in range(n)])).fullMatrix()
    cov3 = project_out_gauge(joint, anchors_true.p_site, planar=False)
    cov2 = project_out_gauge(joint, anchors_true.p_site, planar=True)
    xy = np.array([3 * j + k for j in range(n) for k in (0, 1)])
    return SelfCalBound(
        sig_b, sig_c, cov3, math.sqrt(float(np.trace(cov3)) / n),
        math.sqrt(float(np.trace(cov2[np.ix_(xy, xy)])) / n),
        np.sqrt(np.clip(np.diag(cov2)[2::3], 0.0, None)),
    )
