"""Position from ranges alone: weighted Gauss-Newton least squares, from several starts.

Used to initialise the RLS and the smoothers, so no truth enters an estimate. With far-away, closely spaced anchors
(Hanyang) the cost has more than one basin; starting from a ring of points at the measured distance around the
anchors and keeping the lowest cost finds the global one where a single start from the anchor centroid does not.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from fusion.types import Anchors, RangeMeasurements

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Fix:
    """One multilateration result.

    p_site: (3,) metres, site frame (z = the known height in 2-D mode). cov_site: (3, 3) m^2 from the sigmas
    (zero row and column for z in 2-D mode). rms_residual_m: RMS of the range residuals. t_s: the time it is for;
    t_start_s: where the ranges it was taken from begin (trackers start there).
    """

    p_site: NDArray[np.float64]
    cov_site: NDArray[np.float64]
    rms_residual_m: float
    n_iter: int
    converged: bool
    n_anchors: int
    t_s: float = math.nan
    t_start_s: float = -math.inf


def _cost_and_jacobian(
    x: NDArray[np.float64], a: NDArray[np.float64], r: NDArray[np.float64], w: NDArray[np.float64],
    height_m: float | None,
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    p = x if height_m is None else np.array([x[0], x[1], height_m])
    d = p[None, :] - a
    n = np.linalg.norm(d, axis=1)
    n_safe = np.maximum(n, 1e-9)
    res = (n - r) * w
    jac = (d / n_safe[:, None])[:, : len(x)] * w[:, None]
    return float(res @ res), res, jac


def _gauss_newton(
    x0: NDArray[np.float64], a: NDArray[np.float64], r: NDArray[np.float64], w: NDArray[np.float64],
    height_m: float | None, *, max_iter: int, tol_m: float,
) -> tuple[NDArray[np.float64], float, int, bool]:
    x = x0.copy()
    cost, res, jac = _cost_and_jacobian(x, a, r, w, height_m)
    lam = 1e-6
    for it in range(1, max_iter + 1):
        jtj = jac.T @ jac
        g = jac.T @ res
        # Levenberg damping: a pure GN step overshoots when the start lies far from the solution.
        while True:
            step = -np.linalg.solve(jtj + lam * (np.diag(np.diag(jtj)) + 1e-12 * np.eye(len(x))), g)
            cand = x + step
            c_cost, c_res, c_jac = _cost_and_jacobian(cand, a, r, w, height_m)
            if c_cost <= cost or lam > 1e12:
                break
            lam *= 10.0
        if c_cost > cost:
            return x, cost, it, True
        x, cost, res, jac = cand, c_cost, c_res, c_jac
        lam = max(lam / 10.0, 1e-9)
        if float(np.linalg.norm(step)) < tol_m:
            return x, cost, it, True
    return x, cost, max_iter, False


def _costs_and_jacobians(
    x: NDArray[np.float64], a: NDArray[np.float64], r: NDArray[np.float64], w: NDArray[np.float64],
    height_m: float | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """:func:`_cost_and_jacobian` of S points at once: x (S, dim) -> cost (S,), res (S, M), jac (S, M, dim). a (M, 3)
    or each row's own (S, M, 3); r and w (M,) or (S, M)."""
    if height_m is None:
        p = x
    else:
        p = np.empty((len(x), 3))
        p[:, :2] = x
        p[:, 2] = height_m
    d = p[:, None, :] - a
    n = np.sqrt(np.add.reduce(d * d, axis=2))  # as np.linalg.norm sums, so that the starts agree with one-start runs
    n_safe = np.maximum(n, 1e-9)
    res = (n - r) * w
    jac = (d / n_safe[:, :, None])[:, :, : x.shape[1]] * w[..., None]
    return (res[:, None, :] @ res[:, :, None])[:, 0, 0], res, jac


def _gauss_newton_many(
    x0: NDArray[np.float64], a: NDArray[np.float64], r: NDArray[np.float64], w: NDArray[np.float64],
    height_m: float | None, *, max_iter: int, tol_m: float,
) -> list[tuple[NDArray[np.float64], float, int, bool]]:
    """:func:`_gauss_newton` from each of the S starts x0 (S, dim) at once, each start with its own damping and its
    own end, step for step as the one-start solver takes them (the same operations, the same results): one array
    operation a step for all the starts rather than one per start (a fix from 9 or 17 starts took 4-11 ms CPU in
    small numpy operations). a, r, w: one problem's (M, 3), (M,), (M,), or each start's own (S, M, 3), (S, M),
    (S, M): many problems of M ranges at once, each row's arithmetic its own. The starts still going are taken
    apart from the ended ones once they are fewer than half (a few slow starts set the number of steps)."""
    x = np.array(x0, dtype=np.float64)
    n_s, dim = x.shape
    per_row = a.ndim == 3
    cost, res, jac = _costs_and_jacobians(x, a, r, w, height_m)
    lam = np.full(n_s, 1e-6)
    n_iter = np.full(n_s, max_iter)
    converged = np.zeros(n_s, dtype=bool)
    rows = np.arange(n_s)  # the starts in the working arrays below, all still going
    xs, cs, rs, js, ls = x, cost, res, jac, lam
    a_s, r_s, w_s = a, r, w
    for it in range(1, max_iter + 1):
        step, c_cost, c_res, c_jac, ls = _iteration(xs, cs, js, rs, ls, (a_s, r_s, w_s, height_m))
        worse = c_cost > cs
        better = ~worse
        n_iter[rows[worse]], converged[rows[worse]] = it, True
        xs[better] += step[better]
        cs[better], rs[better], js[better] = c_cost[better], c_res[better], c_jac[better]
        ls = np.where(better, np.maximum(ls / 10.0, 1e-9), ls)
        small = better & (np.sqrt(np.add.reduce(step * step, axis=1)) < tol_m)
        n_iter[rows[small]], converged[rows[small]] = it, True
        going = ~(worse | small)
        # the working rows' state back into the full arrays, then only the starts still going carry on
        x[rows], cost[rows], lam[rows] = xs, cs, ls
        if not going.any():
            break
        if not going.all():
            rows = rows[going]
            xs, cs, rs, js, ls = xs[going], cs[going], rs[going], js[going], ls[going]
            if per_row:
                a_s, r_s, w_s = a_s[going], r_s[going], w_s[going]
    return [(x[k].copy(), float(cost[k]), int(n_iter[k]), bool(converged[k])) for k in range(n_s)]


_Ranges = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], "float | None"]  # a, r, w, height_m


def _iteration(x: NDArray[np.float64], cost: NDArray[np.float64], jac: NDArray[np.float64], res: NDArray[np.float64],
               lam: NDArray[np.float64], ranges: _Ranges) -> tuple[NDArray[np.float64], ...]:
    """One Levenberg iteration of every row: the step (more damping, tried again, where it raised the cost), the
    cost, residuals and Jacobian where it lands, and the damping it took."""
    dim = x.shape[1]
    eye = np.eye(dim)
    jac_t = jac.transpose(0, 2, 1)
    jtj = jac_t @ jac
    g = jac_t @ res[:, :, None]
    damp = np.einsum("sii->si", jtj)[:, :, None] * eye + 1e-12 * eye
    step, c_cost, c_res, c_jac = _damped_step(jtj, g, damp, lam, x, ranges)
    searching = ~((c_cost <= cost) | (lam > 1e12))  # raised the cost: more damping, try again
    while searching.any():
        lam = np.where(searching, lam * 10.0, lam)
        st, cc, cr, cj = _damped_step(jtj, g, damp, lam, x, ranges)
        step[searching], c_cost[searching], c_res[searching], c_jac[searching] = (
            st[searching], cc[searching], cr[searching], cj[searching])
        searching &= ~((cc <= cost) | (lam > 1e12))
    return step, c_cost, c_res, c_jac, lam


def _damped_step(jtj: NDArray[np.float64], g: NDArray[np.float64], damp: NDArray[np.float64],
                 lam: NDArray[np.float64], x: NDArray[np.float64], ranges: _Ranges,
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Each start's Levenberg step at its damping ``lam`` and the cost, residuals and Jacobian where it lands."""
    step = np.asarray(-np.linalg.solve(jtj + lam[:, None, None] * damp, g)[:, :, 0], dtype=np.float64)
    return (step, *_costs_and_jacobians(x + step, *ranges))


def _starts(a: NDArray[np.float64], r: NDArray[np.float64], height_m: float | None) -> list[NDArray[np.float64]]:
    c = a.mean(axis=0)
    dim = 3 if height_m is None else 2
    if height_m is None:
        dz = 0.0
    else:
        dz = float(np.mean(np.abs(a[:, 2] - height_m)))
    rho = math.sqrt(max(_median(r.tolist()) ** 2 - dz * dz, 0.0))
    starts = [c[:dim].copy()]
    for k in range(8):
        phi = 2 * math.pi * k / 8
        xy = c[:2] + rho * np.array([math.cos(phi), math.sin(phi)])
        if dim == 2:
            starts.append(xy)
        else:
            # Below the anchors first: tags are carried lower than anchors are mounted, and with coplanar anchors
            # the mirror image above them has the same cost.
            for z in (c[2] - 0.5 * rho - 1.0, c[2]):
                starts.append(np.array([xy[0], xy[1], z]))
    return starts


@dataclass(frozen=True, eq=False)
class _Problem:
    """One multilateration, checked and with its starts (S, dim), ready for the solver; weights w = 1 / sigma."""

    a: NDArray[np.float64]
    r: NDArray[np.float64]
    w: NDArray[np.float64]
    height_m: float | None
    near_site: NDArray[np.float64] | None
    n_anchors: int
    starts: NDArray[np.float64]


def _problem(
    p_anchors_site: NDArray[np.float64], range_m: NDArray[np.float64], *, sigma_m: NDArray[np.float64] | float,
    height_m: float | None, p0_site: NDArray[np.float64] | None, near_site: NDArray[np.float64] | None,
) -> _Problem:
    a = np.asarray(p_anchors_site, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(range_m, dtype=np.float64).reshape(-1)
    if a.shape[0] != r.shape[0]:
        raise InputError(f"{a.shape[0]} anchor positions for {r.shape[0]} ranges")
    sig = np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), r.shape)
    if not np.all(sig > 0):
        raise InputError("sigma_m must be positive")
    dim = 3 if height_m is None else 2
    n_anchors = len(set(map(tuple, a.tolist())))  # distinct positions (np.unique on rows took 0.5 ms of a live start)
    if n_anchors < dim:
        raise InputError(f"{n_anchors} distinct anchors cannot fix a {dim}-D position")
    if n_anchors == dim:
        log.warning("%d anchors for a %d-D position: the fix has a mirror ambiguity", n_anchors, dim)
    starts = _starts(a, r, height_m)
    if p0_site is not None:
        starts.insert(0, np.asarray(p0_site, dtype=np.float64).reshape(3)[:dim].copy())
    return _Problem(a, r, 1.0 / sig, height_m, near_site, n_anchors, np.array(starts))


def multilaterate(
    p_anchors_site: NDArray[np.float64],
    range_m: NDArray[np.float64],
    *,
    sigma_m: NDArray[np.float64] | float = 0.1,
    height_m: float | None = None,
    p0_site: NDArray[np.float64] | None = None,
    near_site: NDArray[np.float64] | None = None,
    max_iter: int = 50,
    tol_m: float = 1e-7,
) -> Fix:
    """Least-squares tag position from M ranges.

    p_anchors_site: (M, 3), the anchor of each range (an anchor may repeat). range_m: (M,) metres. sigma_m: (M,) or
    scalar. height_m: known tag z for 2-D mode. p0_site: (3,) a start to try besides the built-in ones.

    Collinear anchors (or coplanar ones in 3-D) leave mirror solutions the ranges cannot tell apart: solutions
    whose cost is within one chi-square unit of the best are ties. ``near_site`` (3,), a rough idea of where the
    tag is (a take-off pad, a door), picks the tie nearest to it; without it the lowest in 3-D (tags are carried
    below the anchors) and the first found in 2-D.
    """
    pr = _problem(p_anchors_site, range_m, sigma_m=sigma_m, height_m=height_m, p0_site=p0_site, near_site=near_site)
    return _solved(pr, _gauss_newton_many(pr.starts, pr.a, pr.r, pr.w, pr.height_m, max_iter=max_iter, tol_m=tol_m))


def _solve_many(problems: list[_Problem], *, max_iter: int = 50, tol_m: float = 1e-7) -> list[Fix]:
    """:func:`multilaterate` of many problems, in one solver call for each group of the same number of ranges, mode
    and starts: each problem's fix is the one it gets alone, bit for bit (every row's arithmetic is its own)."""
    groups: dict[tuple[int, bool, float | None, int], list[int]] = {}
    for i, pr in enumerate(problems):
        groups.setdefault((len(pr.r), pr.height_m is None, pr.height_m, len(pr.starts)), []).append(i)
    out: list[Fix | None] = [None] * len(problems)
    for (_, _, height_m, n_starts), members in groups.items():
        prs = [problems[i] for i in members]
        rep = [np.repeat(np.stack([getattr(pr, f) for pr in prs]), n_starts, axis=0) for f in ("a", "r", "w")]
        sols = _gauss_newton_many(np.concatenate([pr.starts for pr in prs]), rep[0], rep[1], rep[2], height_m,
                                  max_iter=max_iter, tol_m=tol_m)
        for j, (i, pr) in enumerate(zip(members, prs)):
            out[i] = _solved(pr, sols[j * n_starts:(j + 1) * n_starts])
    return [f for f in out if f is not None]


def _solved(pr: _Problem, sols: list[tuple[NDArray[np.float64], float, int, bool]]) -> Fix:
    """The fix among the starts' solutions (ties by the rule of :func:`multilaterate`) and its covariance."""
    a, r, w, height_m, near_site = pr.a, pr.r, pr.w, pr.height_m, pr.near_site
    dim = 3 if height_m is None else 2
    best_cost = min(s[1] for s in sols)
    ties = [s for s in sols if s[1] <= best_cost + 1.0]
    if near_site is not None:
        hint = np.asarray(near_site, dtype=np.float64).reshape(3)[:dim]
        x, _, n_iter, converged = min(ties, key=lambda s: float(np.linalg.norm(s[0] - hint)))
    elif dim == 3:
        x, _, n_iter, converged = min(ties, key=lambda s: s[0][2])
    else:
        x, _, n_iter, converged = min(ties, key=lambda s: s[1])
    if any(float(np.linalg.norm(s[0] - x)) > 0.1 for s in ties):
        log.warning("multilateration: more than one position fits the ranges equally well (collinear or coplanar "
                    "anchors); took %s%s", np.round(x, 2),
                    "" if near_site is not None else " (give a rough start position to choose)")
    _, _, jac = _cost_and_jacobian(x, a, r, w, height_m)
    info = jac.T @ jac
    cov = np.full((3, 3), np.inf)
    try:
        cov_x = np.linalg.inv(info)
        cov = np.zeros((3, 3))
        cov[:dim, :dim] = cov_x
    except np.linalg.LinAlgError:
        log.warning("multilateration: singular geometry, covariance unknown")
    p = x if height_m is None else np.array([x[0], x[1], height_m])
    res_m = np.linalg.norm(p[None, :] - a, axis=1) - r
    return Fix(p, cov, float(np.sqrt(np.mean(res_m**2))), n_iter, converged, pr.n_anchors)


def _medians_by_anchor(idx: NDArray[np.int64], range_m: NDArray[np.float64], sigma_m: NDArray[np.float64],
                       ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """The anchors (sorted) and each one's median range and sigma, as np.median gives them (the middle value, or the
    mean of the two middle ones), in floats: a window holds one or two ranges per anchor, and np.median per anchor
    cost a live start more than its solve."""
    by: dict[int, tuple[list[float], list[float]]] = {}
    for a, r, sg in zip(idx.tolist(), range_m.tolist(), sigma_m.tolist()):
        rs, ss = by.setdefault(a, ([], []))
        rs.append(r)
        ss.append(sg)
    ids = sorted(by)
    return (np.array(ids, dtype=np.int64), np.array([_median(by[a][0]) for a in ids]),
            np.array([_median(by[a][1]) for a in ids]))


def _median(values: list[float]) -> float:
    """np.median's value of a list of floats (the middle one, or the mean of the two middle ones), without its
    ~50 us of overhead; NaN anywhere goes to np.median, which gives NaN."""
    if any(x != x for x in values):
        return float(np.median(values))
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2.0


def _first_window(
    t_s: NDArray[np.float64], anchor_idx: NDArray[np.int64], *, window_s: float, need: int
) -> tuple[int, int] | None:
    """Index range [i, j) of the earliest ``window_s`` span in which ``need`` distinct anchors answered."""
    counts: dict[int, int] = {}
    j = 0
    n = len(t_s)
    t, idx = t_s.tolist(), anchor_idx.tolist()  # floats and ints: numpy scalars cost a live start more than the fix
    for i in range(n):
        while j < n and t[j] <= t[i] + window_s:
            a = idx[j]
            counts[a] = counts.get(a, 0) + 1
            j += 1
        if len(counts) >= need:
            return i, j
        a = idx[i]
        counts[a] -= 1
        if counts[a] == 0:
            del counts[a]
    return None


def initial_fix(
    meas: RangeMeasurements,
    anchors: Anchors,
    *,
    height_m: float | None = None,
    window_s: float = 1.0,
    near_site: NDArray[np.float64] | None = None,
) -> Fix:
    """A fix from the earliest ``window_s`` seconds of ranges in which enough anchors answered (dim + 1, or all of
    them if fewer), by the median range per anchor; the window is widened if no such span exists. The tag should
    move little within the window; the median keeps single extreme ranges out.

    The fix's ``t_start_s`` is where that window begins: before it the ranges cannot place the tag uniquely (two
    anchors in 2-D leave a mirror pair), so trackers start there.
    """
    start = _initial_problem(meas, anchors, height_m=height_m, window_s=window_s, near_site=near_site)
    return start.fixed(_solve_many([start.problem])[0])


def initial_fixes(starts: list[tuple[RangeMeasurements, float | None, float]], anchors: Anchors,
                  ) -> list[Fix | Exception]:
    """:func:`initial_fix` of many tags at once, each (meas, height_m, window_s): the solver's steps of all the
    tags in one array operation (the live start of 50 tags in a few ms, where one by one took 2-4 ms each). Each
    fix is the one :func:`initial_fix` gives, bit for bit; a tag whose ranges cannot be fixed gets its InputError in
    its place, the others are fixed all the same."""
    out: list[Fix | Exception] = []
    prepared: list[tuple[int, _InitialProblem]] = []
    for k, (meas, height_m, window_s) in enumerate(starts):
        try:
            prepared.append((k, _initial_problem(meas, anchors, height_m=height_m, window_s=window_s)))
            out.append(InputError("not fixed"))  # replaced below
        except InputError as exc:
            out.append(exc)
    try:
        fixes = _solve_many([p.problem for _, p in prepared])
    except np.linalg.LinAlgError:  # one tag's singular geometry must not cost the others their fix
        for k, p in prepared:
            try:
                out[k] = p.fixed(_solve_many([p.problem])[0])
            except np.linalg.LinAlgError as exc:
                out[k] = exc
        return out
    for (k, p), fix in zip(prepared, fixes):
        out[k] = p.fixed(fix)
    return out


@dataclass(frozen=True, eq=False)
class _InitialProblem:
    """An initial fix before its solve: the median ranges' problem, the fix's time, its window's start and width."""

    problem: _Problem
    t_s: float
    t_start_s: float
    window_s: float

    def fixed(self, fix: Fix) -> Fix:
        log.info("initial fix at t=%.3f s from %d anchors over %.2f s: %s (rms residual %.3f m)",
                 self.t_s, len(self.problem.r), self.window_s, np.round(fix.p_site, 3), fix.rms_residual_m)
        return Fix(fix.p_site, fix.cov_site, fix.rms_residual_m, fix.n_iter, fix.converged, fix.n_anchors, self.t_s,
                   self.t_start_s)


def _initial_problem(meas: RangeMeasurements, anchors: Anchors, *, height_m: float | None, window_s: float,
                     near_site: NDArray[np.float64] | None = None) -> _InitialProblem:
    if len(meas) == 0:
        raise InputError("no measurements to initialise from")
    meas.check_anchors(anchors)
    dim = 3 if height_m is None else 2
    need = min(dim + 1, len(set(meas.anchor_idx.tolist())))
    if need < dim:
        raise InputError(f"only {need} anchors ever answered: a {dim}-D position cannot be fixed")
    span = max(float(meas.t_s[-1]) - float(meas.t_s[0]), 0.0)
    w = window_s
    while True:
        found = _first_window(meas.t_s, meas.anchor_idx, window_s=w, need=need)
        if found is not None or w >= span:
            break
        w *= 2.0
    i, j = found if found is not None else (0, len(meas))
    ids, r_med, s_med = _medians_by_anchor(meas.anchor_idx[i:j], meas.range_m[i:j], meas.sigma_m[i:j])
    problem = _problem(anchors.p_site[ids], r_med, sigma_m=s_med, height_m=height_m, p0_site=None,
                       near_site=near_site)
    return _InitialProblem(problem, _median(meas.t_s[i:j].tolist()), float(meas.t_s[i]), w)
