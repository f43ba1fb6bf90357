"""Fitting a trained cascade to a new site from a few labelled ranges (``oluc adapt``).

What moves: only each network's output layer, in two nested families, both pulled toward the trained values by
a ridge penalty:

- ``offset``: the output bias alone. For LBCANN and NBCANN that is the class offset (the site's antenna delay and
  mean excess path, in metres after the output scaling); for LaNANN it is the decision bias (a shift of the NLoS
  logit, i.e. of the p(LoS) threshold).
- ``temperature`` (LaNANN only): the bias and the scale of the NLoS logit together (Platt scaling at the new
  site). A lab-calibrated temperature can make the logits far too confident where the site differs (IIoT19 with one
  half of the hall held out: logits of +-150, whole links wrong); at that scale no bias shift a ridge allows moves
  a decision, and a log-loss fit of the bias alone moves it the wrong way, pulled by a few confidently wrong rows.
  With the scale free the same labels first temper the logit, and the bias they then ask for is a threshold.
- ``output``: the whole output layer (the last hidden layer's read-out and the bias, and for LaNANN the scale).

The hidden layers stay as trained: 20-50 labels cannot re-learn features, but a linear read-out of the learned ones
is a small, convex problem (ridge regression for the regressors, ridge logistic regression for LaNANN), solved in
milliseconds. Each network is fitted on the rows of its own role (a regressor on its true class's rows, LaNANN on
all), as in training.

How much moves is chosen by K-fold cross-validation on the labels themselves: candidates are "no change", then
each family over a grid of penalties; the out-of-fold loss (squared bias error, or log-loss) decides. Folds hold out
single rows by default (the labels stand for the site's ranges as they come), or whole links where the labels cover
at least K of them (``folds_by="links"``: the adapted model must carry to links no label covers). Of the candidates whose
out-of-fold loss is within one standard error of the best, the most regularised wins (the one-standard-error rule),
so noise in the labels leaves the model unchanged and a change must show itself on held-out labels first.
LaNANN's candidates must also leave the out-of-fold error of the combined range no worse than no change's by more
than its standard error (a better classifier routes ranges differently: on IIoT19 with a half of the hall held
out, 50 labels' range errors differ by their noise between the tempered and the lab decision).

:func:`calibrate_sigma` moves the sigma heads instead (the shift of each one's log output), fitted to block means of
the residuals (:mod:`models.adapt_sigma`) and chosen by the same cross-validation; the self-supervised path of
``oluc adapt`` uses it, where the smoother needs its sigmas to say which ranges carry a persistent excess.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Callable, Literal, Sequence

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.records.measurement import UwbTable
from models.adapt_sigma import SigmaRows, fit_shift, nll, rows_for, usable
from models.cascade import CLASSES, CascadeModel, Regressor
from models.classes import REGRESSOR_OF, RangeClass
from models.features import usable_rows
from models.infer import Mlp, sigmoid

log = logging.getLogger(__name__)

Family = Literal["none", "offset", "temperature", "output"]
FoldBy = Literal["rows", "links"]
# Ridge strengths, relative to the number of rows fitted (so a value means the same for 20 rows as for 500).
DEFAULT_PENALTIES: tuple[float, ...] = (10.0, 3.0, 1.0, 0.3, 0.1, 0.03, 0.01, 3e-3, 1e-3, 3e-4, 1e-4)
MIN_ROWS = 8  # fewer labelled rows of a network's role: that network keeps its trained weights


@dataclass(frozen=True)
class AdaptConfig:
    """folds: K of the cross-validation. folds_by: what a fold holds out, single rows (the labels stand for the
    site's rows as they come) or whole links (the adapted model must carry to links no label covers). penalties:
    the ridge grid (relative to the rows fitted). seed: fold draw. one_se: apply the one-standard-error rule
    (False: the lowest out-of-fold loss wins)."""

    folds: int = 5
    folds_by: FoldBy = "rows"
    families: tuple[Family, ...] = ("offset", "temperature", "output")
    penalties: tuple[float, ...] = DEFAULT_PENALTIES
    seed: int = 0
    one_se: bool = True

    def __post_init__(self) -> None:
        if not set(self.families) <= {"offset", "temperature", "output"}:
            raise ValueError(f"families must be among 'offset', 'temperature' and 'output', got {self.families}")
        if self.folds_by not in ("rows", "links"):
            raise ValueError(f"folds_by must be 'rows' or 'links', got {self.folds_by!r}")
        if self.folds < 2:
            raise ValueError(f"cross-validation needs at least 2 folds, got {self.folds}")
        if not self.penalties or any(not (p > 0 and math.isfinite(p)) for p in self.penalties):
            raise ValueError("penalties must be finite and positive")


@dataclass(frozen=True)
class Candidate:
    family: Family
    penalty: float  # relative ridge strength (inf for "none")

    @property
    def label(self) -> str:
        return "none" if self.family == "none" else f"{self.family}@{self.penalty:g}"


NO_CHANGE = Candidate("none", math.inf)


@dataclass(frozen=True)
class HeadChoice:
    """What cross-validation chose for one network and why: out-of-fold loss per candidate (label -> mean loss)."""

    network: str
    n_rows: int
    chosen: Candidate
    cv_loss: dict[str, float] = field(default_factory=dict)
    folds: str = "rows"

    def as_dict(self) -> dict:
        return {"rows": self.n_rows, "chosen": self.chosen.label, "folds": self.folds,
                "cv_loss": {k: float(v) for k, v in self.cv_loss.items()}}


@dataclass(frozen=True, eq=False)
class AdaptResult:
    model: CascadeModel
    choices: tuple[HeadChoice, ...]
    n_labels: int

    @property
    def changed(self) -> bool:
        return any(c.chosen.family != "none" for c in self.choices)


# --- one output layer as a linear model ---------------------------------------------------------------------------


def last_hidden(net: Mlp, z: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, H) the activations the output layer reads (standardised inputs ``z``), float64."""
    h = np.asarray(z, dtype=np.float64)
    for w, b, a in zip(net.weights[:-1], net.biases[:-1], net.activations):
        h = h @ w + b
        h = np.maximum(h, 0.0) if a == "relu" else np.tanh(h) if a == "tanh" else sigmoid(h)
    return h


def design(nets: Sequence[Mlp], z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The ensemble mean output as ``X @ theta``: X (N, sum H + 1) holds each member's last hidden layer over the
    member count and a column of ones; theta the members' read-outs and their mean output bias."""
    m = len(nets)
    cols = [last_hidden(n, z) / m for n in nets]
    x = np.hstack(cols + [np.ones((len(z), 1))])
    theta = np.concatenate([n.weights[-1][:, 0] for n in nets] + [[np.mean([n.biases[-1][0] for n in nets])]])
    return x, theta


def with_delta(nets: Sequence[Mlp], delta: NDArray[np.float64], *, scale: float = 1.0) -> tuple[Mlp, ...]:
    """The ensemble with its read-outs scaled by ``scale`` and then moved by ``delta`` (layout of :func:`design`):
    each member's output bias moves by the last entry, so their mean moves by it; the ensemble output becomes
    ``scale * X @ theta + X @ delta``."""
    out, k = [], 0
    for n in nets:
        h = n.weights[-1].shape[0]
        w = scale * n.weights[-1] + delta[k:k + h, None]
        b = scale * n.biases[-1] + delta[-1]
        out.append(Mlp(n.weights[:-1] + (w,), n.biases[:-1] + (b,), n.activations))
        k += h
    return tuple(out)


def free_columns(n_cols: int, family: Family, *, scale_col: bool = False) -> NDArray[np.bool_]:
    """Per column of a design (:func:`design`, with ``scale_col`` the trained output appended as a last column):
    True where the family lets the parameter move under the ridge."""
    free = np.zeros(n_cols, dtype=bool)
    bias = n_cols - 2 if scale_col else n_cols - 1
    if family == "none":
        return free
    if family == "output":
        free[:] = True
    free[bias] = True  # the output bias moves in every family
    if scale_col and family == "temperature":
        free[-1] = True
    return free


def fit_linear(x: NDArray, r: NDArray, family: Family, penalty: float) -> NDArray[np.float64]:
    """Ridge step ``delta`` minimising |r - x delta|^2 + penalty * n * |delta|^2 over the family's columns."""
    delta = np.zeros(x.shape[1])
    if family == "none" or not len(r):
        return delta
    free = free_columns(x.shape[1], family)
    xf = x[:, free]
    a = xf.T @ xf + penalty * len(r) * np.eye(xf.shape[1])
    delta[free] = np.linalg.solve(a, xf.T @ r)
    return delta


def fit_logistic(x: NDArray, logit0: NDArray, y: NDArray, family: Family, penalty: float, *,
                 scale_col: bool = False) -> NDArray[np.float64]:
    """Ridge logistic step: ``delta`` minimising the log-loss of ``logit0 + x delta`` against y (1 = NLoS) plus
    penalty * n / 2 * |delta|^2, by Newton's method (the problem is strictly convex). ``scale_col``: x's last
    column is ``logit0`` itself (its coefficient scales the logit; see :func:`free_columns`)."""
    delta = np.zeros(x.shape[1])
    if family == "none" or not len(y):
        return delta
    free = free_columns(x.shape[1], family, scale_col=scale_col)
    xf = x[:, free]
    lam = penalty * len(y)

    def objective(d: NDArray[np.float64]) -> float:
        z = logit0 + xf @ d
        return float(np.sum(np.logaddexp(0.0, z) - y * z) + 0.5 * lam * float(d @ d))

    d = np.zeros(xf.shape[1])
    f = objective(d)
    for _ in range(100):
        p = sigmoid(logit0 + xf @ d)
        g = xf.T @ (p - y) + lam * d
        hess = (xf * (p * (1.0 - p))[:, None]).T @ xf + lam * np.eye(len(d))
        step = np.linalg.solve(hess, g)
        # Backtracking: where the trained logits saturate (|logit| of 100 and more) the Hessian is little more
        # than the ridge and a full Newton step overshoots by orders of magnitude.
        t = 1.0
        while t > 1e-12 and objective(d - t * step) > f - 1e-4 * t * float(g @ step):
            t *= 0.5
        d = d - t * step
        f = objective(d)
        if float(np.max(np.abs(t * step))) < 1e-10:
            break
    delta[free] = d
    return delta


# The cross-validation scores LaNANN by its log-loss with p clipped to [P_CLIP, 1 - P_CLIP]: a change that only
# makes confident right answers more confident gains nothing (unclipped, on separable labels any shift that
# sharpens the logit would win, a change without a decision or a calibration behind it).
P_CLIP = 0.02
_LOGIT_CLIP = math.log((1.0 - P_CLIP) / P_CLIP)


def log_loss(logit: NDArray, y: NDArray) -> NDArray[np.float64]:
    """Per-row binary log-loss of an NLoS logit, the logit clipped to p in [P_CLIP, 1 - P_CLIP]."""
    z = np.clip(logit, -_LOGIT_CLIP, _LOGIT_CLIP)
    return np.logaddexp(0.0, z) - y * z


# --- cross-validation ---------------------------------------------------------------------------------------------


def candidates(config: AdaptConfig, *, scale: bool = False) -> list[Candidate]:
    """From the most to the least regularised: no change, the bias alone, (``scale``: a problem whose output has a
    temperature) the bias and the scale, then the whole output layer."""
    pens = sorted(config.penalties, reverse=True)
    fams = ("offset", "temperature", "output") if scale else ("offset", "output")
    return [NO_CHANGE] + [Candidate(f, p) for f in fams if f in config.families for p in pens]


def folds_for(groups: NDArray, k: int, seed: int, *, by: FoldBy = "rows") -> tuple[NDArray[np.intp], str]:
    """Fold of each row: single rows, or (``by="links"``) whole groups where there are at least k of them."""
    rng = np.random.default_rng(seed)
    uniq, inv = np.unique(np.asarray(groups).astype(str), return_inverse=True)
    if by == "links" and len(uniq) >= k:
        order = rng.permutation(len(uniq))
        fold_of_group = np.empty(len(uniq), dtype=np.intp)
        fold_of_group[order] = np.arange(len(uniq)) % k
        return fold_of_group[inv], "links"
    return rng.permutation(len(groups)) % k, "rows"


def _within_se(a: NDArray[np.float64], b: NDArray[np.float64], *, slack: bool = True) -> bool:
    """Is the mean of the paired difference a - b at most one standard error of it (``slack``; else at most 0)?"""
    diff = a - b
    se = float(np.std(diff, ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 and slack else 0.0
    return float(np.mean(diff)) <= se


def _choose(losses: dict[Candidate, NDArray[np.float64]], order: list[Candidate], one_se: bool,
            guard: dict[Candidate, NDArray[np.float64]] | None = None) -> Candidate:
    """The lowest mean out-of-fold loss, or (one-SE rule) the first in ``order`` within one standard error of the
    paired difference to it. With ``guard`` (a second out-of-fold loss), a candidate is admissible only where that
    loss is not higher than no change's by more than one standard error of their paired difference (with the
    one-SE rule; without it, not higher at all): the mirror of the rule on the first loss, which takes a change
    only where it gains by more than its noise, so a change the first loss shows is vetoed where the second shows
    a loss, not where it shows noise (50 labels' combined-range errors differ by their noise between any two
    classifiers that route a handful of rows differently)."""
    admissible = [c for c in order if guard is None or c == NO_CHANGE
                  or _within_se(guard[c], guard[NO_CHANGE], slack=one_se)]
    best = min(admissible, key=lambda c: float(np.mean(losses[c])))
    if not one_se:
        return best
    return next(c for c in admissible if _within_se(losses[c], losses[best]))


@dataclass(frozen=True, eq=False)
class _Problem:
    """One network's adaptation problem: design X, trained theta, and the rows' target (regressor: standardised
    bias; LaNANN: the label). scale_col: X's last column is the trained output itself (:func:`lanann_problem`)."""

    name: str
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    base: NDArray[np.float64]  # the trained output, x @ theta
    classifier: bool
    scale_col: bool = False

    def delta(self, rows: NDArray, c: Candidate) -> NDArray[np.float64]:
        x, y = self.x[rows], self.y[rows]
        if self.classifier:
            return fit_logistic(x, self.base[rows], y, c.family, c.penalty, scale_col=self.scale_col)
        return fit_linear(x, y - self.base[rows], c.family, c.penalty)

    def output(self, rows: NDArray, delta: NDArray) -> NDArray[np.float64]:
        """The adapted network's output on ``rows``: the trained one plus the design's change."""
        return self.base[rows] + self.x[rows] @ delta

    def loss(self, rows: NDArray, delta: NDArray) -> NDArray[np.float64]:
        out = self.output(rows, delta)
        if self.classifier:
            return log_loss(out, self.y[rows])
        e = self.y[rows] - out
        return e * e


# (rows, a candidate's delta) -> a per-row loss on those rows
GuardLoss = Callable[[NDArray[np.bool_], NDArray[np.float64]], NDArray[np.float64]]


def choose_and_fit(prob: "_Problem | _SigmaProblem", groups: NDArray, config: AdaptConfig, *, guard: GuardLoss | None = None
                   ) -> tuple[NDArray[np.float64], HeadChoice]:
    """Cross-validate every candidate on the problem's rows, refit the chosen one on all of them. ``guard(rows,
    delta)``: a second per-row loss on those rows under a candidate's delta, that no candidate may worsen."""
    n = len(prob.y)
    if n < max(MIN_ROWS, config.folds):
        return np.zeros(prob.x.shape[1]), HeadChoice(prob.name, n, NO_CHANGE, {}, "too few rows")
    fold, kind = folds_for(groups, config.folds, config.seed, by=config.folds_by)
    order = candidates(config, scale=prob.scale_col)
    losses = {c: np.empty(n) for c in order}
    guards = {c: np.empty(n) for c in order} if guard is not None else None
    for f in range(config.folds):
        test, train = fold == f, fold != f
        if not test.any() or not train.any():
            continue
        for c in order:
            delta = prob.delta(train, c)
            losses[c][test] = prob.loss(test, delta)
            if guards is not None and guard is not None:
                guards[c][test] = guard(test, delta)
    chosen = _choose(losses, order, config.one_se, guards)
    choice = HeadChoice(prob.name, n, chosen, {c.label: float(np.mean(v)) for c, v in losses.items()}, kind)
    return prob.delta(np.ones(n, dtype=bool), chosen), choice


# --- the cascade --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Labels:
    """Labelled rows for adaptation: features (N, F) raw in the model's order, nlos (N,) 0/1, bias_m (N,) raw -
    true range, groups (N,) link or walk ids (what a fold holds out)."""

    x: NDArray[np.float64]
    nlos: NDArray[np.int8]
    bias_m: NDArray[np.float64]
    groups: NDArray

    @classmethod
    def of(cls, model: CascadeModel, table: UwbTable, *, groups: NDArray | None = None) -> "Labels":
        """Rows with every feature the model reads, a class label and a true range; the others are left out and
        counted (a log line). No usable row is an error naming the file."""
        x = model.table_features(table)
        ok = usable_rows(x) & (table.nlos >= 0) & np.isfinite(table.true_range_m)
        n_drop = int((~ok).sum())
        if n_drop:
            log.warning("%s: %d of %d row(s) lack a label, the truth or a feature: not used for adaptation",
                        table.source or "labels", n_drop, len(table))
        if not ok.any():
            raise InputError("no labelled rows to adapt on (each needs true_range_m, nlos and the model's "
                             "features)", path=table.source)
        g = table.link_ids() if groups is None else np.asarray(groups)
        return cls(x[ok], table.nlos[ok], table.bias_m[ok], g[ok])

    def __len__(self) -> int:
        return len(self.nlos)


def _regressor_problem(reg: Regressor, z: NDArray, lab: Labels, rows: NDArray, name: str) -> _Problem:
    x, theta = design(reg.nets, z[rows])
    if reg.target == "bias":
        y = (lab.bias_m[rows] - reg.out_mean) / reg.out_std
    else:  # the regressor predicts the true range itself
        raw = lab.x[rows, 0]
        y = (raw - lab.bias_m[rows] - reg.out_mean) / reg.out_std
    return _Problem(name, x, y, x @ theta, classifier=False)


def lanann_problem(model: CascadeModel, z: NDArray[np.float64], nlos: NDArray) -> _Problem:
    """LaNANN's problem on standardised rows ``z``: its design (:func:`design`) with the trained NLoS logit as a
    last column, whose coefficient c scales the logit by 1 + c (the temperature family)."""
    x, theta = design(model.lanann, z)
    base = x @ theta
    return _Problem("lanann", np.hstack([x, base[:, None]]), np.asarray(nlos, dtype=np.float64), base,
                    classifier=True, scale_col=True)


def moved_lanann(model: CascadeModel, delta: NDArray[np.float64]) -> tuple[Mlp, ...]:
    """LaNANN's ensemble under a change of :func:`lanann_problem`'s layout (read-out moves, then the scale)."""
    return with_delta(model.lanann, delta[:-1], scale=1.0 + float(delta[-1]))


def _range_guard(model: CascadeModel, labels: Labels, lanann: _Problem) -> GuardLoss:
    """Squared error (m^2) of the cascade's combined range on labelled rows, as a function of the change to
    LaNANN (``lanann``: its problem, whose output is the NLoS logit; the regressors as ``model`` has them)."""
    out = model.predict(labels.x, exact=True)
    true_m = labels.x[:, 0] - labels.bias_m

    def loss(rows: NDArray[np.bool_], delta: NDArray[np.float64]) -> NDArray[np.float64]:
        p = sigmoid(-lanann.output(rows, delta))
        rl, rn = out.range_los_m[rows], out.range_nlos_m[rows]
        if model.combine == "mixture":
            p_mix = model.mixture_weight(p)  # the guarded mixture, as predict takes it
            r = p_mix * rl + (1.0 - p_mix) * rn
        else:
            r = np.where(p >= model.p_threshold, rl, rn)
        return (r - true_m[rows]) ** 2

    return loss


@dataclass(frozen=True, eq=False)
class _SigmaProblem:
    """The combined sigma's calibration (:mod:`models.adapt_sigma`) in the cross-validation's terms: two parameters,
    the shifts of the two sigma heads' log outputs."""

    rows: SigmaRows
    combine: str
    p_threshold: float
    name: str = "sigma"
    scale_col: bool = False

    @property
    def y(self) -> NDArray[np.float64]:
        return self.rows.true_range_m

    @property
    def x(self) -> NDArray[np.float64]:
        return np.zeros((len(self.rows), 2))

    def delta(self, rows: NDArray, c: Candidate) -> NDArray[np.float64]:
        if c.family == "none":
            return np.zeros(2)
        return fit_shift(self.rows.select(rows), c.penalty, combine=self.combine, p_threshold=self.p_threshold)

    def loss(self, rows: NDArray, delta: NDArray) -> NDArray[np.float64]:
        return nll(self.rows.select(rows), delta, combine=self.combine, p_threshold=self.p_threshold)


def calibrate_sigma(model: CascadeModel, x: NDArray[np.float64], true_range_m: NDArray[np.float64], groups: NDArray,
                    blocks: NDArray[np.int64], config: AdaptConfig = AdaptConfig()) -> tuple[CascadeModel, HeadChoice]:
    """``model`` with its sigma heads shifted so that the combined sigma fits the block-mean residuals
    (:mod:`models.adapt_sigma`) of rows ``x`` (raw features) against ``true_range_m`` (any class), chosen by the
    same cross-validation over ``groups`` (no shift a candidate, the one-standard-error rule; a fold holds out whole
    groups, so give blocks that do not straddle them); unchanged where no shift wins."""
    rows = rows_for(model, x, true_range_m, blocks)
    keep = usable(rows, combine=model.combine, p_threshold=model.p_threshold)
    prob = _SigmaProblem(rows.select(keep), model.combine, model.p_threshold)
    delta, ch = choose_and_fit(prob, np.asarray(groups)[keep], replace(config, families=("offset",)))
    if ch.chosen.family == "none":
        return model, ch
    regs = dict(model.regressors)
    for cls, d in zip(CLASSES, delta.tolist()):
        reg = regs[cls]
        regs[cls] = replace(reg, log_sigma_offset=reg.log_sigma_offset + d, sigma_m=reg.sigma_m * math.exp(d))
    log.info("adapt sigma: %d rows, log-sigma shifts los %+.3f nlos %+.3f", len(prob.rows), *delta.tolist())
    return replace(model, regressors=regs), ch


def adapt_cascade(model: CascadeModel, labels: Labels, *, config: AdaptConfig = AdaptConfig()) -> AdaptResult:
    """The cascade fitted to ``labels`` (see the module docstring); a network whose role has too few rows, or for
    which cross-validation prefers no change, keeps its trained weights exactly.

    The regressors are fitted first (each on its true class's rows); LaNANN then, on its log-loss, among the
    candidates that do not worsen the out-of-fold error of the combined range under those regressors: a shifted
    decision that classifies better but routes ranges to the worse correction is refused."""
    if model.features[0] != "range_m":
        raise InputError("adaptation expects range_m as the model's first feature")
    z = model.standardizer.transform(labels.x)
    choices = []
    regs = dict(model.regressors)
    for rc in RangeClass:
        cls = rc.key
        rows = labels.nlos == rc
        reg = model.regressors[cls]
        prob = _regressor_problem(reg, z, labels, rows, REGRESSOR_OF[rc])
        delta, ch = choose_and_fit(prob, labels.groups[rows], config)
        choices.append(ch)
        if ch.chosen.family != "none":
            regs[cls] = replace(reg, nets=with_delta(reg.nets, delta))
    with_regs = replace(model, regressors=regs)
    lan = lanann_problem(model, z, labels.nlos)
    delta, ch = choose_and_fit(lan, labels.groups, config, guard=_range_guard(with_regs, labels, lan))
    choices.insert(0, ch)
    lanann = model.lanann if ch.chosen.family == "none" else moved_lanann(model, delta)
    record = {"n_labels": len(labels), "networks": {c.network: c.as_dict() for c in choices},
              "folds": config.folds, "folds_by": config.folds_by, "penalties": list(config.penalties),
              "seed": config.seed}
    info = {**model.info, "adaptations": [*model.info.get("adaptations", []), record]}
    adapted = replace(model, lanann=lanann, regressors=regs, info=info)
    for c in choices:
        log.info("adapt %s: %d rows, chose %s (%s folds)", c.network, c.n_rows, c.chosen.label, c.folds)
    return AdaptResult(adapted, tuple(choices), len(labels))
