"""The measurement record: one home for UWB ranges and their signals, stored column-wise.

A :class:`UwbTable` holds N measurements. Float columns use NaN for "not measured"; ``nlos`` uses -1 for
"unknown"; string columns use "" for "not given". Columns a file had but OLUC does not know travel in ``extra``
as the strings read, so a read/write round trip keeps them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Generic, Iterable, Literal, Mapping, TypeVar, overload

import numpy as np
from numpy.typing import NDArray

from calib.records import dw1000
from calib.records.features import DERIVED, FEATURE_NAMES, feature

ColumnKind = Literal["float", "str", "label"]


@dataclass(frozen=True)
class ColumnSpec:
    kind: ColumnKind
    required: bool = False


# Canonical order of the UWB CSV columns (BRIEF sec. 2). ``t`` is in seconds on the host clock.
COLUMNS: dict[str, ColumnSpec] = {
    "t": ColumnSpec("float"),
    "tag": ColumnSpec("str"),
    "anchor": ColumnSpec("str", required=True),
    "range_m": ColumnSpec("float", required=True),
    "rss_dbm": ColumnSpec("float"),
    "fppl_dbm": ColumnSpec("float"),
    "t_dev_ms": ColumnSpec("float"),
    "true_range_m": ColumnSpec("float"),
    "nlos": ColumnSpec("label"),
    "group": ColumnSpec("str"),
    "fp_ampl1": ColumnSpec("float"),
    "fp_ampl2": ColumnSpec("float"),
    "fp_ampl3": ColumnSpec("float"),
    "cir_pwr": ColumnSpec("float"),
    "rxpacc": ColumnSpec("float"),
    "prf_mhz": ColumnSpec("float"),
}
REGISTER_COLUMNS = ("fp_ampl1", "fp_ampl2", "fp_ampl3", "cir_pwr", "rxpacc", "prf_mhz")
# Derived on every read and never stored: a stale PM in a file must not disagree with its RSS and FPPL.
DERIVED_COLUMNS = DERIVED
FEATURES = FEATURE_NAMES


def _empty(kind: ColumnKind, n: int) -> NDArray:
    if kind == "float":
        return np.full(n, np.nan)
    if kind == "label":
        return np.full(n, -1, dtype=np.int8)
    return np.full(n, "", dtype=object)


def _coerce(name: str, values: Iterable | NDArray, n: int | None) -> NDArray:
    kind = COLUMNS[name].kind
    arr: NDArray
    if kind == "float":
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
    elif kind == "label":
        arr = np.asarray(values, dtype=np.int8).reshape(-1)
        if np.any((arr != 0) & (arr != 1) & (arr != -1)):
            raise ValueError(f"column 'nlos' must hold 0, 1 or -1 (unknown), got {np.unique(arr)}")
    else:
        arr = np.asarray([str(v) for v in np.asarray(values, dtype=object).reshape(-1)], dtype=object)
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"column '{name}' has {arr.shape[0]} values, expected {n}")
    return arr


_ScalarT = TypeVar("_ScalarT", bound=np.generic)


class _Column(Generic[_ScalarT]):
    """A typed read-only accessor of a table's known column (see :meth:`UwbTable.get`)."""

    def __init__(self, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, table: None, owner: type | None = None) -> "_Column[_ScalarT]": ...
    @overload
    def __get__(self, table: "UwbTable", owner: type | None = None) -> NDArray[_ScalarT]: ...

    def __get__(self, table: "UwbTable | None", owner: type | None = None) -> "NDArray[_ScalarT] | _Column[_ScalarT]":
        return self if table is None else table.get(self.name)


@dataclass(frozen=True, eq=False)
class UwbTable:
    """N UWB measurements.

    columns: known columns (see :data:`COLUMNS`) that are present, each an (N,) array.
    extra: unknown columns, (N,) object arrays of the strings as read, in file order.
    source: where the table came from, for messages.
    """

    columns: Mapping[str, NDArray]
    extra: Mapping[str, NDArray] = field(default_factory=dict)
    source: str | None = None

    def __post_init__(self) -> None:
        for name in ("anchor", "range_m"):
            if name not in self.columns:
                raise ValueError(f"a UwbTable needs column '{name}'")
        n = len(self.columns["range_m"])
        for name, arr in self.columns.items():
            if name not in COLUMNS:
                raise ValueError(f"unknown column '{name}' (put it in extra)")
            if len(arr) != n:
                raise ValueError(f"column '{name}' has {len(arr)} values, expected {n}")
        for name, arr in self.extra.items():
            if len(arr) != n:
                raise ValueError(f"extra column '{name}' has {len(arr)} values, expected {n}")

    @classmethod
    def from_arrays(
        cls,
        *,
        extra: Mapping[str, Iterable] | None = None,
        source: str | None = None,
        **arrays: Iterable | NDArray,
    ) -> "UwbTable":
        """Build a table from keyword arrays named like the CSV columns (``t``, ``anchor``, ``range_m``...)."""
        if "range_m" not in arrays:
            raise ValueError("a UwbTable needs column 'range_m'")
        n = len(np.asarray(arrays["range_m"]).reshape(-1))
        cols: dict[str, NDArray] = {}
        for name in COLUMNS:
            if name in arrays and arrays[name] is not None:
                cols[name] = _coerce(name, arrays[name], n)
        unknown = set(arrays) - set(COLUMNS) - set(DERIVED_COLUMNS)
        if unknown:
            raise ValueError(f"unknown column(s) {sorted(unknown)}: pass them in extra=")
        ext = {k: np.asarray([str(v) for v in vals], dtype=object) for k, vals in (extra or {}).items()}
        return cls(cols, ext, source)

    def __len__(self) -> int:
        return len(self.columns["range_m"])

    def has(self, name: str) -> bool:
        """True when the column is present and at least one value is measured."""
        if name in DERIVED:
            return bool(np.any(np.isfinite(self.get(name))))
        if name not in self.columns:
            return False
        arr = self.columns[name]
        kind = COLUMNS[name].kind
        if kind == "float":
            return bool(np.any(np.isfinite(arr)))
        if kind == "label":
            return bool(np.any(arr >= 0))
        return bool(np.any(arr != ""))

    def get(self, name: str) -> NDArray:
        """A known column, filled with its "missing" value when absent."""
        if name in DERIVED:
            f = feature(name)
            return f.of({i: self.get(i) for i in f.inputs})
        if name in self.columns:
            return self.columns[name]
        return _empty(COLUMNS[name].kind, len(self))

    # Typed accessors: units in the names, shapes (N,).
    t_s = _Column[np.float64]("t")
    t_dev_ms = _Column[np.float64]("t_dev_ms")
    anchor = _Column[Any]("anchor")
    tag = _Column[Any]("tag")
    range_m = _Column[np.float64]("range_m")
    rss_dbm = _Column[np.float64]("rss_dbm")
    fppl_dbm = _Column[np.float64]("fppl_dbm")
    pm_db = _Column[np.float64]("pm_db")
    true_range_m = _Column[np.float64]("true_range_m")
    nlos = _Column[np.int8]("nlos")
    group = _Column[Any]("group")

    @property
    def bias_m(self) -> NDArray[np.float64]:
        """Raw range minus true range (NaN where unlabelled)."""
        return self.range_m - self.true_range_m

    def link_ids(self) -> NDArray:
        """Grouping key for grouped splits: ``group`` where given, else ``tag|anchor`` (BRIEF sec. 4)."""
        grp = self.group
        fallback = np.asarray([f"{t}|{a}" for t, a in zip(self.tag, self.anchor)], dtype=object)
        return np.where(grp != "", grp, fallback)

    def feature_matrix(self, features: Iterable[str] = FEATURES) -> NDArray[np.float64]:
        """(N, F) float64 of the named features (:data:`calib.records.features.FEATURES`)."""
        return np.column_stack([self.get(f).astype(np.float64) for f in features])

    def select(self, index: NDArray) -> "UwbTable":
        """Rows by boolean mask or integer index."""
        return UwbTable(
            {k: v[index] for k, v in self.columns.items()},
            {k: v[index] for k, v in self.extra.items()},
            self.source,
        )

    def with_columns(self, **arrays: Iterable | NDArray | None) -> "UwbTable":
        """A copy with known columns replaced or added (None removes one)."""
        cols = dict(self.columns)
        for name, values in arrays.items():
            if name not in COLUMNS:
                raise ValueError(f"unknown column '{name}'")
            if values is None:
                cols.pop(name, None)
            else:
                cols[name] = _coerce(name, values, len(self))
        return UwbTable(cols, dict(self.extra), self.source)

    def with_extra(self, **arrays: Iterable) -> "UwbTable":
        ext = dict(self.extra)
        for name, values in arrays.items():
            if name in COLUMNS:
                raise ValueError(f"'{name}' is a known column: use with_columns")
            ext[name] = np.asarray([str(v) for v in values], dtype=object)
        return UwbTable(dict(self.columns), ext, self.source)

    def derive_powers(self, *, high_power_correction: bool = False) -> "UwbTable":
        """Fill empty RSS/FPPL from the DW1000 registers where those are all given."""
        if not all(name in self.columns for name in REGISTER_COLUMNS):
            return self
        g = self.get
        rss = dw1000.rss_dbm(g("cir_pwr"), g("rxpacc"), g("prf_mhz"), high_power_correction=high_power_correction)
        fppl = dw1000.fppl_dbm(
            g("fp_ampl1"), g("fp_ampl2"), g("fp_ampl3"), g("rxpacc"), g("prf_mhz"),
            high_power_correction=high_power_correction,
        )
        cur_rss, cur_fppl = self.rss_dbm, self.fppl_dbm
        return self.with_columns(
            rss_dbm=np.where(np.isfinite(cur_rss), cur_rss, rss),
            fppl_dbm=np.where(np.isfinite(cur_fppl), cur_fppl, fppl),
        )


def concat(tables: Iterable[UwbTable]) -> UwbTable:
    """Stack tables; a column missing from some gets its "missing" value there."""
    tabs = list(tables)
    if not tabs:
        raise ValueError("concat needs at least one table")
    names = [n for n in COLUMNS if any(n in t.columns for t in tabs)]
    extra_names: list[str] = []
    for t in tabs:
        extra_names += [k for k in t.extra if k not in extra_names]
    cols = {n: np.concatenate([t.get(n) for t in tabs]) for n in names}
    ext = {
        k: np.concatenate([t.extra.get(k, np.full(len(t), "", dtype=object)) for t in tabs]) for k in extra_names
    }
    return UwbTable(cols, ext, tabs[0].source if len(tabs) == 1 else None)
