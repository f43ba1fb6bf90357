"""The range correction: what a corrector (the cascade, or none) gives each range, and what the estimators take.

One type for files and live alike. Per range: p(LoS), the corrected range and its sigma, and (where the corrector
has them) each class's bias-free range and sigma, from which :meth:`Correction.combined` forms range and sigma by the
``routed`` (class) or ``mixture`` rule. The rules are coded here only.

In files the correction is columns (``oluc correct`` writes them under :data:`COLUMNS`); :func:`read_correction`
reads them back from a table, naming the file, line and column of a bad cell.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal, Self, TypeVar

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.records.measurement import UwbTable

Rule = Literal["routed", "mixture"]
NoiseRule = Literal["class", "mixture"]  # the estimators' names: "class" is the routed rule at p = 0.5
P_THRESHOLD = 0.5

# Column names in a corrected measurement file: the combined output, then each class's.
RANGE_COLUMN, SIGMA_COLUMN, P_LOS_COLUMN = "range_corrected_m", "sigma_corrected_m", "p_los"
CLASS_COLUMNS = ("p_los", "range_los_m", "sigma_los_m", "range_nlos_m", "sigma_nlos_m")

F = TypeVar("F", float, NDArray[np.float64])


def route(p_los: NDArray, range_los_m: NDArray, sigma_los_m: NDArray, range_nlos_m: NDArray, sigma_nlos_m: NDArray,
          *, p_threshold: float = P_THRESHOLD) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The paper's eq. (8): the LoS class's range and sigma where p(LoS) >= threshold, else the NLoS one's."""
    los = p_los >= p_threshold
    return np.where(los, range_los_m, range_nlos_m), np.where(los, sigma_los_m, sigma_nlos_m)


def mixture(p_los: F, range_los_m: F, sigma_los_m: F, range_nlos_m: F, sigma_nlos_m: F) -> tuple[F, F]:
    """Mean and standard deviation of the two-component Gaussian mixture weighted by p(LoS); floats or arrays.

    var = p s_L^2 + (1 - p) s_N^2 + p (1 - p) (r_L - r_N)^2: disagreement between the classes widens sigma.
    """
    # In place on arrays (on a million rows the temporaries cost more than the arithmetic); floats just rebind.
    q = 1.0 - p_los
    d = range_los_m - range_nlos_m
    mean = p_los * d
    mean += range_nlos_m
    d *= d
    d *= p_los
    d *= q
    t = sigma_los_m * sigma_los_m
    t *= p_los
    d += t
    t = sigma_nlos_m * sigma_nlos_m
    t *= q
    d += t
    return mean, d**0.5


@dataclass(frozen=True, eq=False)
class ClassRanges:
    """Per range, (N,) float64: p(LoS) in [0, 1] and each class's bias-free range and sigma, m."""

    p_los: NDArray[np.float64]
    range_los_m: NDArray[np.float64]
    sigma_los_m: NDArray[np.float64]
    range_nlos_m: NDArray[np.float64]
    sigma_nlos_m: NDArray[np.float64]

    def usable(self) -> NDArray[np.bool_]:
        """Where p(LoS) and both class ranges exist and both sigmas are positive."""
        return (np.isfinite(self.p_los) & np.isfinite(self.range_los_m) & np.isfinite(self.range_nlos_m)
                & (self.sigma_los_m > 0) & (self.sigma_nlos_m > 0))

    def select(self, index: NDArray | slice) -> Self:
        """The rows ``index`` of every array field (a subclass's too; its other fields kept)."""
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return dataclasses.replace(self, **{k: v[index] for k, v in arrays.items() if isinstance(v, np.ndarray)})


@dataclass(frozen=True, eq=False)
class Correction:
    """Per range, (N,) float64: p_los in [0, 1] (NaN: no classifier); range_m the corrected range, m; sigma_m its
    1-sigma, m. A range the corrector could not correct (a feature it needs is missing) has NaN range_m. classes:
    the per-class outputs the combined range came from, where the corrector has them."""

    p_los: NDArray[np.float64]
    range_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    classes: ClassRanges | None = None

    def __len__(self) -> int:
        return len(self.range_m)

    @classmethod
    def uncorrected(cls, range_m: NDArray[np.float64], *, sigma_m: float) -> "Correction":
        """No corrector: the ranges as measured, one sigma, every one taken as LoS."""
        r = np.asarray(range_m, dtype=np.float64)
        return cls(np.ones_like(r), r.copy(), np.full_like(r, sigma_m))

    def usable(self) -> NDArray[np.bool_]:
        """Where a range and a positive sigma exist."""
        return np.isfinite(self.range_m) & np.isfinite(self.sigma_m) & (self.sigma_m > 0)

    def combined(self, rule: NoiseRule | Rule, *, p_threshold: float = P_THRESHOLD) -> "Correction":
        """Range and sigma formed anew from :attr:`classes` by ``rule`` (``class``/``routed`` or ``mixture``); NaN
        where a class output is missing."""
        c = self.classes
        if c is None:
            raise InputError("combining classes needs the corrector's per-class outputs")
        if rule not in ("class", "routed", "mixture"):
            raise InputError(f"unknown noise rule '{rule}' (class or mixture)")
        p, rl, sl, rn, sn = c.p_los, c.range_los_m, c.sigma_los_m, c.range_nlos_m, c.sigma_nlos_m
        ok = c.usable()
        if np.any((p[ok] < 0) | (p[ok] > 1)):
            raise InputError("p_los must lie in [0, 1]")
        r, s = np.full(len(p), np.nan), np.full(len(p), np.nan)
        if rule == "mixture":
            r[ok], s[ok] = mixture(p[ok], rl[ok], sl[ok], rn[ok], sn[ok])
        else:
            r[ok], s[ok] = route(p[ok], rl[ok], sl[ok], rn[ok], sn[ok], p_threshold=p_threshold)
        return Correction(p, r, s, c)


def _cells(table: UwbTable, name: str) -> NDArray[np.float64]:
    """A column of numbers by name: a known float column, or an extra one parsed (empty cells NaN)."""
    if name in table.columns:
        return np.asarray(table.columns[name], dtype=np.float64)
    if name not in table.extra:
        raise InputError(f"the measurement table has no column '{name}'", path=table.source, column=name)
    cells = table.extra[name]
    out = np.empty(len(cells))
    for k, c in enumerate(cells):
        try:
            out[k] = float(c) if str(c).strip() != "" else np.nan
        except ValueError:
            # line k + 2: the header is line 1
            raise InputError(f"'{c}' is not a number", path=table.source, line=k + 2, column=name) from None
    return out


def read_correction(
    table: UwbTable, *, range_column: str | None = RANGE_COLUMN, sigma_column: str | None = SIGMA_COLUMN,
    p_los_column: str | None = P_LOS_COLUMN, classes: bool = False, default_sigma_m: float = 0.1,
) -> Correction:
    """The correction a corrector wrote into ``table``'s columns. Without a range column the raw ``range_m``;
    without a sigma column every range gets
    ``default_sigma_m``; without a p(LoS) column p is NaN. classes: read the per-class columns too
    (:data:`CLASS_COLUMNS`)."""
    n = len(table)
    r = table.range_m.copy() if range_column is None else _cells(table, range_column)
    s = np.full(n, default_sigma_m) if sigma_column is None else _cells(table, sigma_column)
    p = np.full(n, np.nan) if p_los_column is None else _cells(table, p_los_column)
    cls = ClassRanges(*(_cells(table, c) for c in CLASS_COLUMNS)) if classes else None
    return Correction(p, r, s, cls)
