"""The rows training uses: features, label and truth present, with the isolated faults the regressors leave out."""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.records.measurement import UwbTable
from models.classes import CLASSES, LOS, NLOS, RangeClass
from models.features import choose_features, feature_matrix, usable_rows

log = logging.getLogger(__name__)


FAULT_WINDOW = 9       # rows of one link the running median of the bias is taken over
FAULT_THRESHOLD_M = 0.75


def isolated_faults(
    bias_m: NDArray[np.float64], group: NDArray, t_s: NDArray[np.float64] | None, *,
    window: int = FAULT_WINDOW, threshold_m: float = FAULT_THRESHOLD_M,
) -> NDArray[np.bool_]:
    """(N,) True where a range's bias is more than ``threshold_m`` off the running median of its link's
    ``window`` neighbours (in time order where ``t_s`` is given, else in row order).

    A DW1000 that locks onto a late path for one exchange (the gross outliers of walks, up to metres) gives a bias
    that no feature predicts; a squared loss fits it anyway, in whatever corner of the feature space it fell, and
    a few dozen of them made NBCANN predict metres of bias on LoS-looking inputs. A sustained NLoS stretch moves
    the running median with it and is kept.
    """
    b = np.asarray(bias_m, dtype=np.float64)
    _, code = np.unique(np.asarray(group).astype(str), return_inverse=True)
    out = np.zeros(len(b), dtype=bool)
    h = window // 2
    # one sort by (link, time or row) instead of a pass over all rows per link: links become contiguous runs
    order = np.lexsort((np.asarray(t_s), code) if t_s is not None else (np.arange(len(b)), code))
    starts = np.flatnonzero(np.r_[True, np.diff(code[order]) != 0, True])
    for a, e in zip(starts[:-1], starts[1:]):
        idx = order[a:e]
        if len(idx) < 3:
            continue
        padded = np.pad(b[idx], h, mode="edge")
        med = np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * h + 1), axis=1)
        out[idx] = np.abs(b[idx] - med) > threshold_m
    return out


MIN_CLASS_ROWS = 10


@dataclass(frozen=True)
class Labelled:
    """Rows usable for training: every feature, the label and the truth present. Arrays (N,) or (N, F); the
    label, the ranges and the bias are the table's own columns."""

    table: UwbTable
    features: tuple[str, ...]
    x: NDArray[np.float64]
    n_dropped: int
    nlos: NDArray[np.int8] = field(init=False)
    bias_m: NDArray[np.float64] = field(init=False)
    range_m: NDArray[np.float64] = field(init=False)
    true_range_m: NDArray[np.float64] = field(init=False)

    def __post_init__(self) -> None:
        for name in ("nlos", "bias_m", "range_m", "true_range_m"):
            object.__setattr__(self, name, getattr(self.table, name))  # frozen: set once, here

    @cached_property
    def fault(self) -> NDArray[np.bool_]:
        """(N,) True on an isolated fault (see :func:`isolated_faults`): left out of the regressors' rows."""
        return isolated_faults(self.bias_m, self.table.link_ids(), self.table.t_s if self.table.has("t") else None)

    @classmethod
    def of(cls, table: UwbTable, features: Sequence[str] | None = None) -> "Labelled":
        if len(table) == 0:
            raise InputError("no measurements to train on", path=table.source)
        feats = choose_features(table, features)
        x = feature_matrix(table, feats)
        ok = usable_rows(x) & (table.nlos >= 0) & np.isfinite(table.true_range_m)
        n_drop = int((~ok).sum())
        if n_drop:
            log.warning("%s: %d of %d row(s) lack a label, the truth or a feature: not used for training",
                        table.source or "data", n_drop, len(table))
        t = table.select(ok)
        lab = cls(t, feats, x[ok], n_drop)
        counts = {c: int(np.sum(lab.nlos == c)) for c in CLASSES}
        if all(n < MIN_CLASS_ROWS for n in counts.values()):
            raise InputError(f"training the cascade needs at least {MIN_CLASS_ROWS} labelled rows of a class; the "
                             f"data has {counts[LOS]} LoS and {counts[NLOS]} NLoS", path=table.source)
        if len(lab.classes) == 1:
            (present,) = lab.classes
            absent = NLOS if present == LOS else LOS
            log.warning("%s: only %d %s row(s): no LaNANN is trained, the model calls every range %s",
                        table.source or "data", counts[absent], absent.label, present.label)
        return lab

    @property
    def classes(self) -> tuple[RangeClass, ...]:
        """The classes with enough rows to train a regressor on."""
        return tuple(c for c in CLASSES if int(np.sum(self.nlos == c)) >= MIN_CLASS_ROWS)

    def select(self, mask: NDArray) -> "Labelled":
        return Labelled(self.table.select(mask), self.features, self.x[mask], 0)

    def sha256(self) -> str:
        """Hash of what training saw: feature names and values, labels, truth and groups."""
        h = hashlib.sha256()
        h.update(",".join(self.features).encode())
        h.update(np.ascontiguousarray(self.x, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.nlos, dtype="i1").tobytes())
        h.update(np.ascontiguousarray(self.true_range_m, dtype="<f8").tobytes())
        h.update("\x1f".join(self.table.link_ids().astype(str).tolist()).encode())
        return h.hexdigest()


