"""The cascade's input features, declared once: name, unit, and how each is computed from what the radio measures.

A record (a :class:`~calib.measurement.UwbTable` row) and a serial line (a :class:`~calib.protocol.Reading`) both
carry the :data:`MEASURED` quantities; every feature is a function of some of them, given once in Python (for
tables, training, inference and the live path) and once in C (for the exported network, :mod:`models.export_c`).
Adding a feature is one :class:`Feature` line in :data:`FEATURES`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence, TypeVar

import numpy as np
from numpy.typing import NDArray

# What a record and a serial line carry, in the order the C measurement function takes them.
MEASURED: tuple[str, ...] = ("range_m", "rss_dbm", "fppl_dbm")
MEASURED_UNITS: Mapping[str, str] = {"range_m": "m", "rss_dbm": "dBm", "fppl_dbm": "dBm"}

V = TypeVar("V", float, NDArray[np.float64])


@dataclass(frozen=True)
class Feature:
    """One input of the cascade. inputs: the :data:`MEASURED` quantities it is computed from; compute: the
    computation over them (floats or arrays alike, in ``inputs`` order); c_expr: the same in C over the inputs'
    names; unit: of the value."""

    name: str
    unit: str
    inputs: tuple[str, ...]
    compute: Callable[..., V]
    c_expr: str
    description: str

    @property
    def measured(self) -> bool:
        """True when the feature is one of the measured quantities itself (stored in files, never derived)."""
        return self.inputs == (self.name,)

    def of(self, values: Mapping[str, V]) -> V:
        """The feature from measured values by name (floats or (N,) arrays)."""
        return self.compute(*(values[i] for i in self.inputs))


def _same(x: V) -> V:
    return x


def _pm(rss_dbm: V, fppl_dbm: V) -> V:
    return rss_dbm - fppl_dbm


# The paper's inputs (sec. III-A), in its order: the order of a model's feature list.
FEATURES: tuple[Feature, ...] = (
    Feature("range_m", "m", ("range_m",), _same, "range_m", "the radio's range"),
    Feature("rss_dbm", "dBm", ("rss_dbm",), _same, "rss_dbm", "received signal power"),
    Feature("fppl_dbm", "dBm", ("fppl_dbm",), _same, "fppl_dbm", "first-path power level"),
    Feature("pm_db", "dB", ("rss_dbm", "fppl_dbm"), _pm, "rss_dbm - fppl_dbm", "power margin RSS - FPPL"),
)
FEATURE_NAMES: tuple[str, ...] = tuple(f.name for f in FEATURES)
BY_NAME: Mapping[str, Feature] = {f.name: f for f in FEATURES}
DERIVED: tuple[str, ...] = tuple(f.name for f in FEATURES if not f.measured)


def feature(name: str) -> Feature:
    """The feature of this name; KeyError naming the known ones."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown feature '{name}' (known: {', '.join(FEATURE_NAMES)})") from None


def feature_columns(names: Sequence[str], measured: Mapping[str, NDArray[np.float64]]) -> NDArray[np.float64]:
    """(N, F) float64 of the named features from (N,) measured arrays by name (NaN where not measured)."""
    return np.column_stack([np.asarray(feature(n).of(measured), dtype=np.float64) for n in names])


class RowBuilder:
    """A fast one-row map: the :data:`MEASURED` values (in that order) -> the named features (in ``names`` order).
    A class rather than a closure so that a model holding one still pickles."""

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self._specs = [(feature(n).compute, tuple(MEASURED.index(i) for i in feature(n).inputs)) for n in self.names]

    def __call__(self, values: Sequence[float]) -> tuple[float, ...]:
        return tuple(fn(*(values[i] for i in idx)) for fn, idx in self._specs)
