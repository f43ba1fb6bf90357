"""The cascade as a value: LaNANN -> LBCANN | NBCANN (paper eq. 8), its outputs, and the soft mixture.

For every measurement the cascade gives p(LoS), the bias-free range of each class with its sigma, the routed
range of eq. (8) (the LoS regressor where p >= 0.5, else the NLoS one) and, as an option, the mixture of both
weighted by p. Which of the two is "the" corrected range is the model's ``combine`` setting.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Literal, Mapping, NamedTuple

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.records.correction import (
    CLASS_COLUMNS,
    P_LOS_COLUMN,
    RANGE_COLUMN,
    SIGMA_COLUMN,
    ClassRanges,
    Correction,
    mixture,
    route,
)
from calib.records.features import RowBuilder
from calib.records.measurement import UwbTable
from models.classes import CLASS_KEYS as CLASSES
from models.features import Domain, Standardizer, feature_matrix, usable_rows
from models.guard import MixtureGuard
from models.infer import FusedStack, Head, MemberStack, Mlp
from models.native import NativeCascade, load_library

log = logging.getLogger(__name__)

__all__ = ["CLASSES", "CascadeModel", "CascadeOutput", "Combine", "Corrected", "Regressor", "Target", "mixture",
           "route"]

Combine = Literal["routed", "mixture"]
Target = Literal["bias", "range"]


@dataclass(frozen=True)
class Regressor:
    """LBCANN or NBCANN with its sigma head.

    nets: an ensemble (one or more networks of the same architecture, trained from different seeds) whose mean
    output maps standardised features to the standardised target; target = out * out_std + out_mean, where the
    target is the
    range bias (raw - true, m; the bias-free range is raw - target) or, for ``target="range"``, the range itself.
    sigma_net: standardised features -> s, with sigma_m = exp(s + log_sigma_offset) (the offset holds the target
    scale and the calibration on validation residuals). sigma_m: the class's constant sigma (validation RMSE).
    """

    nets: tuple[Mlp, ...]
    sigma_net: Mlp
    target: Target
    out_mean: float
    out_std: float
    log_sigma_offset: float
    sigma_m: float

    def __post_init__(self) -> None:
        if self.target not in ("bias", "range"):
            raise ValueError(f"unknown regression target '{self.target}'")
        if not self.nets:
            raise ValueError("a regressor needs at least one network")
        if any(n.n_out != 1 for n in self.nets) or self.sigma_net.n_out != 1:
            raise ValueError("a regressor and its sigma head each have one output")
        for name in ("out_mean", "out_std", "log_sigma_offset", "sigma_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"regressor {name} must be finite")
        if self.out_std <= 0 or self.sigma_m <= 0:
            raise ValueError("regressor out_std and sigma_m must be positive")


class Corrected(NamedTuple):
    """One measurement through the cascade (metres)."""

    p_los: float
    range_m: float
    sigma_m: float
    range_los_m: float
    sigma_los_m: float
    range_nlos_m: float
    sigma_nlos_m: float


@dataclass(frozen=True)
class CascadeOutput(ClassRanges):
    """Cascade outputs for N measurements, each (N,) float64 (NaN where a row lacks a feature), metres: the class
    outputs, then the routed and the mixture range and sigma."""

    range_routed_m: NDArray[np.float64]
    sigma_routed_m: NDArray[np.float64]
    range_mix_m: NDArray[np.float64]
    sigma_mix_m: NDArray[np.float64]
    combine: Combine = "routed"
    p_threshold: float = 0.5

    @property
    def is_los(self) -> NDArray[np.bool_]:
        return self.p_los >= self.p_threshold

    @property
    def range_m(self) -> NDArray[np.float64]:
        """The corrected range under the model's ``combine`` setting."""
        return self.range_routed_m if self.combine == "routed" else self.range_mix_m

    @property
    def sigma_m(self) -> NDArray[np.float64]:
        return self.sigma_routed_m if self.combine == "routed" else self.sigma_mix_m

    def correction(self) -> Correction:
        """The correction the estimators take: p(LoS), the range and sigma under ``combine``, and each class's."""
        return Correction(self.p_los, self.range_m, self.sigma_m,
                          ClassRanges(self.p_los, self.range_los_m, self.sigma_los_m, self.range_nlos_m,
                                      self.sigma_nlos_m))

    def columns(self) -> dict[str, NDArray[np.float64]]:
        """Named output columns, as ``oluc correct`` writes them (:mod:`calib.records.correction` reads them back)."""
        classes = dict(zip(CLASS_COLUMNS, (self.p_los, self.range_los_m, self.sigma_los_m, self.range_nlos_m,
                                           self.sigma_nlos_m)))
        return {
            P_LOS_COLUMN: self.p_los,
            RANGE_COLUMN: self.range_m,
            SIGMA_COLUMN: self.sigma_m,
            **classes,
            "range_routed_m": self.range_routed_m,
            "sigma_routed_m": self.sigma_routed_m,
            "range_mix_m": self.range_mix_m,
            "sigma_mix_m": self.sigma_mix_m,
        }


@dataclass(frozen=True, eq=False)
class CascadeModel:
    """A trained cascade: everything inference needs, and what the model file records about its training.

    features: input names in order (a subset of range_m, rss_dbm, fppl_dbm, pm_db, with range_m).
    lanann: an ensemble of networks, standardised features -> logit of NLoS; the members' logits are averaged and
    p(LoS) = sigmoid(-logit). One logit is the paper's two-node softmax output in its equivalent form.
    regressors: ``"los"`` (LBCANN) and ``"nlos"`` (NBCANN).
    baselines: parameters of the baselines fitted on the same training rows (see :mod:`calib.labelling.baselines`).
    guard: the mixture guard (:mod:`models.guard`) the combined output is taken with; None: the plain mixture.
    info: training record (data hash, split, hyperparameters, metrics, versions); free-form, JSON-ready.
    """

    features: tuple[str, ...]
    standardizer: Standardizer
    lanann: tuple[Mlp, ...]
    regressors: Mapping[str, Regressor]
    combine: Combine = "routed"
    p_threshold: float = 0.5
    domain: Domain | None = None
    baselines: Mapping = field(default_factory=dict)
    info: Mapping = field(default_factory=dict)
    guard: MixtureGuard | None = None

    def __post_init__(self) -> None:
        if "range_m" not in self.features:
            raise ValueError("the cascade's features must include range_m")
        if set(self.regressors) != set(CLASSES):
            raise ValueError(f"the cascade needs regressors {CLASSES}, got {sorted(self.regressors)}")
        nf = len(self.features)
        if self.standardizer.mean.shape != (nf,) or self.standardizer.std.shape != (nf,):
            raise ValueError("standardizer does not match the feature list")
        if not self.lanann:
            raise ValueError("LaNANN needs at least one network")
        nets = list(self.lanann) + [n for r in self.regressors.values() for n in (*r.nets, r.sigma_net)]
        for net in nets:
            if net.n_in != nf:
                raise ValueError(f"a network takes {net.n_in} inputs, the model has {nf} features")
        if any(n.n_out != 1 for n in self.lanann):
            raise ValueError("LaNANN has one output (the NLoS logit)")
        if self.combine not in ("routed", "mixture"):
            raise ValueError(f"unknown combine mode '{self.combine}'")
        if not 0.0 < self.p_threshold < 1.0:
            raise ValueError("p_threshold must lie in (0, 1)")

    def __getstate__(self) -> dict:
        """Pickled without the C kernel's handle (ctypes pointers do not pickle): a copy in another process
        builds its own on first use."""
        state = dict(self.__dict__)
        state.pop("native", None)
        state.pop("_one_native", None)
        return state

    @property
    def reference_sigma_m(self) -> float:
        """The sigma of a typical LoS range after correction where the cascade was trained: LBCANN's validation
        RMSE, m. The scale its per-range sigmas are calibrated to, which an estimator may map to its own level."""
        return self.regressors["los"].sigma_m

    # --- inference ---------------------------------------------------------------------------------------------

    def _heads(self) -> list[Head]:
        """Output groups in order: NLoS logit, LoS and NLoS target, LoS and NLoS log sigma."""
        one = np.ones(1)
        zero = np.zeros(1)
        heads = [Head(tuple(self.lanann), one, zero)]
        for c in CLASSES:
            r = self.regressors[c]
            heads.append(Head(tuple(r.nets), np.array([r.out_std]), np.array([r.out_mean])))
        for c in CLASSES:
            r = self.regressors[c]
            heads.append(Head((r.sigma_net,), one, np.array([r.log_sigma_offset])))
        return heads

    @cached_property
    def fused(self) -> FusedStack:
        """The one-row path: every network in one fused float64 stack (built on first use)."""
        return FusedStack(self._heads(), self.standardizer.mean, self.standardizer.std)

    @cached_property
    def batched(self) -> dict[type, MemberStack]:
        """The many-row paths by dtype (float32 for speed, float64 for exactness), built on first use."""
        return {dt: MemberStack(self._heads(), self.standardizer.mean, self.standardizer.std, dtype=dt)
                for dt in (np.float32, np.float64)}

    @cached_property
    def native(self) -> NativeCascade | None:
        """The C kernel for this model (:mod:`models.native`), or None where numpy runs instead."""
        lib = load_library()
        if lib is None:
            return None
        try:
            return NativeCascade(lib, self._heads(), self.standardizer.mean, self.standardizer.std,
                                 features=self.features, bias=self._one_row[1], p_threshold=self.p_threshold,
                                 mixture=self.combine == "mixture")
        except ValueError as exc:
            log.info("cascade inference runs on numpy: %s", exc)
            return None

    @cached_property
    def _one_row(self):
        pick = RowBuilder(self.features)  # the measured values -> this model's features
        bias = tuple(self.regressors[c].target == "bias" for c in CLASSES)
        return pick, bias

    def predict(self, x: NDArray[np.float64], *, exact: bool = False) -> CascadeOutput:
        """(N, F) raw features in ``features`` order -> outputs; rows with a missing feature give NaN.

        The networks run in float32 (about 1e-7 of each output, well inside 1e-6 of the float64 reference), on
        the C kernel where it is built (:attr:`native`), else on numpy; ``exact`` runs them in float64 on numpy.
        Ranges are formed in float64 either way.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(self.features):
            raise InputError(f"expected an (N, {len(self.features)}) feature matrix, got shape {x.shape}")
        if not exact and self.native is not None:
            o = self.native.forward(x)
            out = CascadeOutput(p_los=o[0], range_los_m=o[1], sigma_los_m=o[2], range_nlos_m=o[3],
                                sigma_nlos_m=o[4], range_routed_m=o[5], sigma_routed_m=o[6], range_mix_m=o[7],
                                sigma_mix_m=o[8], combine=self.combine, p_threshold=self.p_threshold)
        else:
            out = self._predict_numpy(x, exact=exact)
        if self.guard is None:
            return out
        r_mix, s_mix = mixture(self.mixture_weight(out.p_los), out.range_los_m, out.sigma_los_m,
                               out.range_nlos_m, out.sigma_nlos_m)
        return replace(out, range_mix_m=r_mix, sigma_mix_m=s_mix)

    def mixture_weight(self, p_los: NDArray[np.float64]) -> NDArray[np.float64]:
        """The weight the combined mixture takes the LoS class at: the guard's (:mod:`models.guard`), or p(LoS)."""
        return p_los if self.guard is None else self.guard.mixture_p(p_los)

    def _predict_numpy(self, x: NDArray[np.float64], *, exact: bool) -> CascadeOutput:
        n = x.shape[0]
        ok = usable_rows(x)
        stack = self.batched[np.float64 if exact else np.float32]
        if ok.all():
            out = stack.forward(x)
        else:
            # NaN outputs on incomplete rows carry through every formula below
            out = np.full((n, 5), np.nan, order="F")
            if ok.any():
                out[ok] = stack.forward(x[ok])
        raw = x[:, self.features.index("range_m")]
        with np.errstate(over="ignore"):
            # p(LoS) = sigmoid(-logit) = 1 / (1 + exp(logit)); exp overflowing to inf gives p = 0
            p_los = np.exp(out[:, 0])
            p_los += 1.0
            np.reciprocal(p_los, out=p_los)
        rng = []
        for k, c in enumerate(CLASSES):
            y = out[:, 1 + k]
            rng.append(raw - y if self.regressors[c].target == "bias" else y.copy())
        sig_l, sig_n = np.exp(out[:, 3]), np.exp(out[:, 4])
        r_route, s_route = route(p_los, rng[0], sig_l, rng[1], sig_n, p_threshold=self.p_threshold)
        r_mix, s_mix = mixture(p_los, rng[0], sig_l, rng[1], sig_n)
        return CascadeOutput(
            p_los=p_los, range_los_m=rng[0], sigma_los_m=sig_l, range_nlos_m=rng[1], sigma_nlos_m=sig_n,
            range_routed_m=r_route, sigma_routed_m=s_route, range_mix_m=r_mix, sigma_mix_m=s_mix,
            combine=self.combine, p_threshold=self.p_threshold,
        )

    def predict_one(self, range_m: float, rss_dbm: float = math.nan, fppl_dbm: float = math.nan) -> Corrected:
        """One measurement (the real-time path): float32 networks, outputs within about 1e-6 of :meth:`predict`.
        Not thread-safe: it reuses preallocated buffers."""
        one = self._one_native
        c = one(range_m, rss_dbm, fppl_dbm) if one is not None else self._predict_one_numpy(range_m, rss_dbm, fppl_dbm)
        if self.guard is None or self.combine != "mixture":
            return c
        r, s = mixture(self.guard.mixture_p_one(c.p_los), c.range_los_m, c.sigma_los_m, c.range_nlos_m, c.sigma_nlos_m)
        return c._replace(range_m=r, sigma_m=s)

    @cached_property
    def _one_native(self) -> Callable[[float, float, float], Corrected] | None:
        native = self.native
        return None if native is None else native.bind_one(Corrected)

    def _predict_one_numpy(self, range_m: float, rss_dbm: float = math.nan, fppl_dbm: float = math.nan) -> Corrected:
        pick, (bias_l, bias_n) = self._one_row
        a, b, c, s_l, s_n = self.fused.forward_one(pick((range_m, rss_dbm, fppl_dbm)))
        # p(LoS) = sigmoid(-a), in the form that cannot overflow
        if a <= 0.0:
            p = 1.0 / (1.0 + math.exp(a))
        else:
            e = math.exp(-a)
            p = e / (1.0 + e)
        r_l = range_m - b if bias_l else b
        r_n = range_m - c if bias_n else c
        sig_l = math.exp(s_l)
        sig_n = math.exp(s_n)
        if self.combine == "routed":
            r, s = (r_l, sig_l) if p >= self.p_threshold else (r_n, sig_n)
        else:
            r, s = mixture(p, r_l, sig_l, r_n, sig_n)
        return Corrected(p, r, s, r_l, sig_l, r_n, sig_n)

    def table_features(self, table: UwbTable) -> NDArray[np.float64]:
        """The model's features from a table; a feature the table lacks entirely is an error naming it."""
        missing = [f for f in self.features if not table.has(f)]
        if missing:
            raise InputError(
                f"the model needs feature(s) {missing}, which the data does not have; "
                f"train a model on {[f for f in self.features if f not in missing]} instead",
                path=table.source,
            )
        return feature_matrix(table, self.features)

    def predict_table(self, table: UwbTable, *, warn: bool = True) -> CascadeOutput:
        """Outputs for every row of ``table``; warns (log) where inputs leave the training domain."""
        x = self.table_features(table)
        if warn:
            self._warn_domain(table, x)
            n_bad = int((~usable_rows(x)).sum())
            if n_bad:
                log.warning("%s: %d row(s) lack a feature the model uses: their outputs are empty",
                            table.source or "data", n_bad)
        return self.predict(x)

    def _warn_domain(self, table: UwbTable, x: NDArray[np.float64]) -> None:
        """One warning line for the table (a few rows outside the range of a feature are usual); each feature's
        detail at INFO (``oluc -v``)."""
        notes = self.domain_notes(table, x)
        if not notes or self.domain is None:
            return
        source = table.source or "data"
        n_out = self.domain.rows_outside(x, self.features)
        parts = [f"{n_out} of {len(x)} rows ({100.0 * n_out / max(len(x), 1):.1f} %)"] if n_out else []
        parts += [n for n in notes if "outside the training range" not in n]  # channel, PRF: whole-table notes
        log.warning("%s: outside the model's training domain: %s%s", source, "; ".join(parts),
                    "" if log.isEnabledFor(logging.INFO) else " (-v: which features)")
        for note in notes:
            log.info("%s: %s", source, note)

    def domain_notes(self, table: UwbTable, x: NDArray[np.float64] | None = None) -> list[str]:
        if self.domain is None:
            return []
        if x is None:
            x = self.table_features(table)
        return self.domain.check(table, x, self.features)
