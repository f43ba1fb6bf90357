"""Input features of the cascade: which ones, their standardisation, and the training domain.

The paper's inputs are range, RSS, FPPL and PM (sec. III-A). A data set that lacks one (MILUV has no RSS, RCV no
FPPL) still gets a model on the features it has; the feature list travels in the model file.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError, ModelError
from calib.features import FEATURE_NAMES
from calib.measurement import UwbTable

log = logging.getLogger(__name__)

ALL_FEATURES: tuple[str, ...] = FEATURE_NAMES  # declared in calib.features, in the paper's order


def parse_feature_list(text: str) -> tuple[str, ...]:
    """``"range_m,rss_dbm"`` -> ``("range_m", "rss_dbm")``, validated and in the paper's order."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [n for n in names if n not in ALL_FEATURES]
    if unknown:
        raise InputError(f"unknown feature(s) {unknown}; known: {', '.join(ALL_FEATURES)}")
    if "range_m" not in names:
        raise InputError("the feature list must include range_m (the cascade corrects it)")
    return tuple(n for n in ALL_FEATURES if n in names)


def choose_features(table: UwbTable, requested: Sequence[str] | None = None) -> tuple[str, ...]:
    """The features to train on: ``requested``, or every default feature the data actually holds.

    A requested feature the data lacks is an error; an unrequested default one that is absent is left out and logged.
    """
    if requested is not None:
        missing = [f for f in requested if not table.has(f)]
        if missing:
            raise InputError(f"the data has no values for feature(s) {missing}", path=table.source)
        return tuple(n for n in ALL_FEATURES if n in requested)
    present = tuple(f for f in ALL_FEATURES if table.has(f))
    absent = [f for f in ALL_FEATURES if f not in present]
    if absent:
        log.warning("feature(s) %s absent from the data: training on %s", absent, list(present))
    return present


def feature_matrix(table: UwbTable, features: Sequence[str]) -> NDArray[np.float64]:
    """(N, F) float64 of ``features`` in order; NaN where a row lacks a value."""
    for f in features:
        if f not in ALL_FEATURES:
            raise ModelError(f"the model uses feature '{f}', which OLUC does not know")
    return table.feature_matrix(features)


@dataclass(frozen=True)
class Standardizer:
    """z = (x - mean) / std per feature; mean and std are (F,) float64 fitted on the training rows."""

    mean: NDArray[np.float64]
    std: NDArray[np.float64]

    @classmethod
    def fit(cls, x: NDArray[np.float64]) -> "Standardizer":
        if x.ndim != 2 or x.shape[0] < 2:
            raise ValueError(f"need an (N >= 2, F) matrix to fit a standardizer, got shape {x.shape}")
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        # A constant feature carries no information; a unit std keeps it finite instead of dividing by zero.
        std = np.where(std > 1e-12, std, 1.0)
        return cls(mean=mean, std=std)

    def transform(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return (x - self.mean) / self.std

    def as_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Standardizer":
        return cls(mean=np.asarray(d["mean"], dtype=np.float64), std=np.asarray(d["std"], dtype=np.float64))


@dataclass(frozen=True)
class FeatureRange:
    """Observed range of one input feature in the training data (min/max and the 1st/99th percentiles)."""

    min: float
    max: float
    p01: float
    p99: float


@dataclass(frozen=True)
class Domain:
    """Where the model was trained: each feature's range, and the radio channels and PRFs where known."""

    features: Mapping[str, FeatureRange]
    channels: tuple[str, ...] | None
    prf_mhz: tuple[float, ...] | None

    @classmethod
    def of(cls, table: UwbTable, x: NDArray[np.float64], features: Sequence[str]) -> "Domain":
        ranges = {}
        for j, name in enumerate(features):
            col = x[:, j][np.isfinite(x[:, j])]
            ranges[name] = FeatureRange(
                min=float(col.min()), max=float(col.max()),
                p01=float(np.percentile(col, 1)), p99=float(np.percentile(col, 99)),
            )
        return cls(features=ranges, channels=_channels(table), prf_mhz=_prfs(table))

    def check(self, table: UwbTable, x: NDArray[np.float64], features: Sequence[str]) -> list[str]:
        """Sentences describing where ``table`` falls outside this domain (empty when it is inside)."""
        notes: list[str] = []
        for j, name in enumerate(features):
            fr = self.features.get(name)
            if fr is None:
                continue
            col = x[:, j]
            ok = np.isfinite(col)
            outside = ok & ((col < fr.min) | (col > fr.max))
            n_out = int(outside.sum())
            if n_out:
                notes.append(
                    f"{n_out} of {int(ok.sum())} rows ({100.0 * n_out / max(int(ok.sum()), 1):.1f} %) have {name} "
                    f"outside the training range [{fr.min:.3g}, {fr.max:.3g}]"
                )
        ch = _channels(table)
        if self.channels is not None and ch is not None and set(ch) - set(self.channels):
            notes.append(f"data on radio channel(s) {list(ch)}, model trained on channel(s) {list(self.channels)}")
        prf = _prfs(table)
        if self.prf_mhz is not None and prf is not None and set(prf) - set(self.prf_mhz):
            notes.append(f"data at PRF {list(prf)} MHz, model trained at PRF {list(self.prf_mhz)} MHz")
        return notes

    def rows_outside(self, x: NDArray[np.float64], features: Sequence[str]) -> int:
        """How many rows have at least one feature outside its training range."""
        outside = np.zeros(len(x), dtype=bool)
        for j, name in enumerate(features):
            fr = self.features.get(name)
            if fr is not None:
                col = x[:, j]
                outside |= np.isfinite(col) & ((col < fr.min) | (col > fr.max))
        return int(outside.sum())

    def as_dict(self) -> dict:
        return {
            "features": {k: vars(v).copy() for k, v in self.features.items()},
            "channels": None if self.channels is None else list(self.channels),
            "prf_mhz": None if self.prf_mhz is None else list(self.prf_mhz),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "Domain":
        feats = {k: FeatureRange(**{f: float(v[f]) for f in ("min", "max", "p01", "p99")})
                 for k, v in d["features"].items()}
        ch = d.get("channels")
        prf = d.get("prf_mhz")
        return cls(
            features=feats,
            channels=None if ch is None else tuple(str(c) for c in ch),
            prf_mhz=None if prf is None else tuple(float(p) for p in prf),
        )


def _channels(table: UwbTable) -> tuple[str, ...] | None:
    """Radio channels named in the table's ``channel`` column (an extra column importers may write)."""
    col = table.extra.get("channel")
    if col is None:
        return None
    vals = sorted({str(v).strip() for v in col.tolist()} - {""})
    return tuple(vals) or None


def _prfs(table: UwbTable) -> tuple[float, ...] | None:
    if not table.has("prf_mhz"):
        return None
    vals = table.get("prf_mhz")
    return tuple(sorted({float(v) for v in vals[np.isfinite(vals)]}))


def usable_rows(x: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Rows whose every feature is measured."""
    return np.all(np.isfinite(x), axis=1)
