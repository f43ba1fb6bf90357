"""Train/validation/test partitions per BRIEF sec. 4.

- ``auto`` (the default): chosen from the data by :func:`resolve_split`: grouped where each class has enough links,
  else blocked where every row has a time, else random.
- ``grouped`` (static data, the default): whole groups (links: ``group``, else tag|anchor) go to one part, so a link
  never appears on both sides; groups are stratified by their majority label so every part holds both classes.
- ``blocked`` (walks): contiguous time blocks: each group (link) cut at the same shares of its rows in time order.
- ``random``: rows shuffled, the paper's split (its rows of one static link are near-duplicates, so it flatters).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
from numpy.typing import NDArray

from calib.errors import ConfigError, InputError
from calib.records.measurement import UwbTable

SplitKind = Literal["auto", "grouped", "blocked", "random"]
SPLITS: tuple[str, ...] = ("auto", "grouped", "blocked", "random")
# A grouped split needs this many links of each class expected in its smallest part: with fewer, a part can get no
# link of a class at all (two lab sessions have three links each).
MIN_LINKS_PER_PART = 2


@dataclass(frozen=True)
class SplitChoice:
    kind: SplitKind       # never "auto"
    reason: str           # why, in words (for the output)


def links_per_class(table: UwbTable) -> dict[int, int]:
    """Links (groups) whose labelled rows are mostly of each class (0 LoS, 1 NLoS)."""
    uniq, inv = np.unique(table.link_ids().astype(str), return_inverse=True)
    lab = table.nlos >= 0
    n_lab = np.bincount(inv, weights=lab.astype(np.float64), minlength=len(uniq))
    n_nlos = np.bincount(inv, weights=(table.nlos == 1).astype(np.float64), minlength=len(uniq))
    has = n_lab > 0
    major = (n_nlos > 0.5 * n_lab)[has]
    return {0: int(np.sum(~major)), 1: int(np.sum(major))}


def resolve_split(table: UwbTable, fractions: Sequence[float] | NDArray[np.float64], kind: SplitKind = "auto"
                  ) -> SplitChoice:
    """The split ``kind`` stands for on this data. "auto": grouped by link where each class present has at least
    :data:`MIN_LINKS_PER_PART` links expected in the smallest part, else contiguous time blocks per link where
    every row has a time, else random rows (which flatter: rows of one link fall on both sides)."""
    if kind != "auto":
        return SplitChoice(kind, "as asked")
    links = links_per_class(table)
    need = int(np.ceil(MIN_LINKS_PER_PART / min(fractions)))
    present = {c: n for c, n in links.items() if n > 0}
    counts = f"{links[0]} LoS and {links[1]} NLoS link(s)"
    if all(n >= need for n in present.values()):
        return SplitChoice("grouped", f"{counts}, at least {need} of each class: whole links held out")
    if np.all(np.isfinite(table.t_s)):
        return SplitChoice("blocked", f"{counts}, fewer than {need} of a class to hold whole links out: "
                                      "contiguous time blocks of every link")
    return SplitChoice("random", f"{counts} and rows without a time: random rows (figures flatter, rows of one "
                                 "link fall on both sides)")


def assign_parts(
    table: UwbTable,
    fractions: Sequence[float],
    *,
    kind: SplitKind = "grouped",
    seed: int = 0,
) -> NDArray[np.intp]:
    """Part index (0 .. len(fractions) - 1) of each row; part sizes follow ``fractions`` (which sum to 1)."""
    fr = np.asarray(fractions, dtype=np.float64)
    if fr.ndim != 1 or len(fr) < 2 or np.any(fr < 0) or not np.isclose(fr.sum(), 1.0):
        raise ValueError(f"fractions must be >= 2 non-negative shares summing to 1, got {list(fractions)}")
    n = len(table)
    kind = resolve_split(table, fr, kind).kind
    if kind == "random":
        perm = np.random.default_rng(seed).permutation(n)
        cuts = np.round(np.cumsum(fr)[:-1] * n).astype(int)
        parts = np.empty(n, dtype=np.intp)
        for i, chunk in enumerate(np.split(perm, cuts)):
            parts[chunk] = i
        return parts
    if kind == "blocked":
        return _blocked(table, fr)
    if kind == "grouped":
        return _grouped(table.link_ids(), table.nlos, fr, seed)
    raise ValueError(f"unknown split '{kind}', expected one of {SPLITS}")


def kfold(table: UwbTable, k: int, *, kind: SplitKind = "grouped", seed: int = 0) -> NDArray[np.intp]:
    """Fold index (0 .. k - 1) of each row, equal shares."""
    if k < 2:
        raise ConfigError(f"cross-validation needs k >= 2 folds, got {k}")
    parts = assign_parts(table, [1.0 / k] * k, kind=kind, seed=seed)
    if kind == "grouped":
        n_groups = len(np.unique(table.link_ids()))
        if n_groups < k:
            raise InputError(f"grouped {k}-fold cross-validation needs >= {k} groups (links), the data has {n_groups}")
    return parts


def _grouped(groups: NDArray, nlos: NDArray, fr: NDArray, seed: int) -> NDArray[np.intp]:
    rng = np.random.default_rng(seed)
    uniq, inv = np.unique(groups.astype(str), return_inverse=True)
    size = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    n_nlos = np.bincount(inv, weights=(nlos == 1).astype(np.float64), minlength=len(uniq))
    n_lab = np.bincount(inv, weights=(nlos >= 0).astype(np.float64), minlength=len(uniq))
    stratum = np.where(n_lab > 0, (n_nlos > 0.5 * n_lab).astype(int), 2)
    part_of_group = np.empty(len(uniq), dtype=np.intp)
    for s in (0, 1, 2):
        gs = np.flatnonzero(stratum == s)
        if not len(gs):
            continue
        gs = gs[rng.permutation(len(gs))]
        total = size[gs].sum()
        filled = np.zeros(len(fr))
        for g in gs:
            # the part furthest below its share of this stratum takes the group
            i = int(np.argmax(fr * total - filled))
            part_of_group[g] = i
            filled[i] += size[g]
    return part_of_group[inv]


def _blocked(table: UwbTable, fr: NDArray) -> NDArray[np.intp]:
    t = table.t_s
    if not np.all(np.isfinite(t)):
        raise InputError("a blocked split needs a time 't' on every row", path=table.source, column="t")
    groups = table.link_ids().astype(str)
    edges = np.cumsum(fr)[:-1]
    parts = np.empty(len(t), dtype=np.intp)
    # Each link (a session's anchor) is cut at the same shares of its own rows in time order: the anchors of one
    # session are ranged in turn, so their cuts fall at about the same instant and every part is one stretch of the
    # walk. Cutting the links laid end to end instead would hand whole anchors of the last session to validation.
    for g in np.unique(groups):
        rows = np.flatnonzero(groups == g)
        rows = rows[np.argsort(t[rows], kind="stable")]
        cuts = np.round(edges * len(rows)).astype(int)
        for i, chunk in enumerate(np.split(rows, cuts)):
            parts[chunk] = i
    return parts
