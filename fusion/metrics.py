"""Position metrics (BRIEF sec. 4): truth interpolated at each estimate's time inside the evaluation window."""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.trajectory import Trajectory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Score:
    n: int
    rmse_2d_m: float | None
    rmse_3d_m: float | None
    mean_2d_m: float | None
    p95_2d_m: float | None
    loop_closure_m: float | None

    def as_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def interpolate_truth(truth: Trajectory, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Truth positions at ``t_s`` by linear interpolation; mask of times inside the truth span (no extrapolation)."""
    tt = truth.t_s
    inside = (t_s >= tt[0]) & (t_s <= tt[-1]) if len(tt) else np.zeros(len(t_s), bool)
    p = np.column_stack([np.interp(t_s, tt, truth.p_site[:, k]) for k in range(3)]) if len(tt) else np.zeros((len(t_s), 3))
    return p, inside


def scored_pairs(
    est: Trajectory, truth: Trajectory, *, window_s: tuple[float, float] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The estimates scored under the protocol and the truth beside each: (t_s (M,), p_est_site (M, 3),
    p_true_site (M, 3)), metres, site frame; what ``oluc score --evo`` hands to evo."""
    if len(truth) < 2:
        raise InputError("truth needs at least two samples to interpolate")
    t0, t1 = window_s if window_s is not None else (truth.t_s[0], truth.t_s[-1])
    p_true, inside = interpolate_truth(truth, est.t_s)
    keep = inside & (est.t_s >= t0) & (est.t_s <= t1)
    return est.t_s[keep], est.p_site[keep], p_true[keep]


def position_errors(
    est: Trajectory, truth: Trajectory, *, window_s: tuple[float, float] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per-estimate (t_s, 2-D error m, 3-D error m) for the estimates scored under the protocol."""
    t_s, p_est, p_true = scored_pairs(est, truth, window_s=window_s)
    d = p_est - p_true
    return t_s, np.hypot(d[:, 0], d[:, 1]), np.linalg.norm(d, axis=1)


def loop_closure_m(est: Trajectory, *, edge_s: float = 0.0) -> float | None:
    """Distance between the estimated start and end (mean over the first/last ``edge_s`` seconds)."""
    if len(est) < 2:
        return None
    if edge_s > 0:
        start = est.p_site[est.t_s <= est.t_s[0] + edge_s].mean(axis=0)
        end = est.p_site[est.t_s >= est.t_s[-1] - edge_s].mean(axis=0)
    else:
        start, end = est.p_site[0], est.p_site[-1]
    return float(np.linalg.norm(end[:2] - start[:2]))


def _rms(x: NDArray[np.float64]) -> float | None:
    return float(math.sqrt(np.mean(x * x))) if len(x) else None


def score(
    est: Trajectory,
    truth: Trajectory | None = None,
    *,
    window_s: tuple[float, float] | None = None,
    loop: bool = False,
    loop_edge_s: float = 0.0,
) -> Score:
    """Score an estimate against truth (RMSE 2-D/3-D, mean, p95) and/or by loop closure."""
    if truth is None and not loop:
        raise InputError("score needs truth or loop closure")
    lc = loop_closure_m(est, edge_s=loop_edge_s) if loop else None
    if truth is None:
        return Score(len(est), None, None, None, None, lc)
    _, e2, e3 = position_errors(est, truth, window_s=window_s)
    if len(e2) == 0:
        raise InputError("no estimate falls inside the truth span and evaluation window")
    return _from_errors(e2, e3, lc)


def _tag_ids(traj: Trajectory) -> list[str]:
    return [] if traj.tag is None else sorted(set(traj.tag.tolist()))


def score_tags(
    est: Trajectory,
    truth: Trajectory,
    *,
    window_s: tuple[float, float] | None = None,
    loop: bool = False,
    loop_edge_s: float = 0.0,
) -> tuple[Score, dict[str, Score]]:
    """Score every tag of a truth with a ``tag`` column against the estimates of that tag: (all tags pooled, per
    tag). Pooled: the errors of every tag together; its loop closure the mean of the tags'. A tag without
    estimates in the window scores n = 0 and nulls; a tag estimated but absent from the truth is not scored."""
    tags = _tag_ids(truth)
    if not tags:
        raise InputError("the truth has no tag column: score it with score()")
    if est.tag is None and len(tags) > 1:
        raise InputError(f"the truth has {len(tags)} tags but the trajectory no tag column: give --tag")
    if missing := sorted(set(_tag_ids(est)) - set(tags)):
        log.warning("estimates of tag(s) %s have no truth and are not scored", ", ".join(missing))
    per: dict[str, Score] = {}
    e2_all, e3_all, loops = [], [], []
    for tag in tags:
        e = est.for_tag(tag)
        _, e2, e3 = position_errors(e, truth.for_tag(tag), window_s=window_s)
        lc = loop_closure_m(e, edge_s=loop_edge_s) if loop else None
        per[tag] = _from_errors(e2, e3, lc)
        e2_all.append(e2)
        e3_all.append(e3)
        if lc is not None:
            loops.append(lc)
    e2, e3 = np.concatenate(e2_all), np.concatenate(e3_all)
    if len(e2) == 0:
        raise InputError("no estimate of any tag falls inside its truth span and the evaluation window")
    return _from_errors(e2, e3, float(np.mean(loops)) if loops else None), per


def _from_errors(e2: NDArray[np.float64], e3: NDArray[np.float64], lc: float | None) -> Score:
    if len(e2) == 0:
        return Score(0, None, None, None, None, lc)
    return Score(n=int(len(e2)), rmse_2d_m=_rms(e2), rmse_3d_m=_rms(e3), mean_2d_m=float(np.mean(e2)),
                 p95_2d_m=float(np.percentile(e2, 95)), loop_closure_m=lc)


def bias_reduction_rate(mean_err_method_m: float, mean_err_raw_m: float) -> float:
    """1 - mean error(method) / mean error(raw ranges, same estimator)."""
    if mean_err_raw_m <= 0:
        raise ValueError("raw mean error must be positive")
    return 1.0 - mean_err_method_m / mean_err_raw_m


def bias_reduction_table(mean_err_m: dict[str, float | None], *, raw: str = "raw") -> dict[str, float | None]:
    """Bias reduction rate of every method against ``raw`` (same estimator): {method: rate}; None where a mean
    error is missing."""
    base = mean_err_m.get(raw)
    if base is None:
        raise InputError(f"no mean error for the raw-range baseline '{raw}'")
    return {k: None if v is None else bias_reduction_rate(v, base) for k, v in mean_err_m.items()}
