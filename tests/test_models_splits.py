"""Grouped, blocked and random partitions."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InputError
from calib.measurement import UwbTable
from models.splits import assign_parts, kfold
from models.synthetic import synthetic_links


def test_grouped_folds_never_share_a_link_and_hold_both_classes() -> None:
    t = synthetic_links(n_links=50, rows_per_link=7, seed=2)
    folds = kfold(t, 5, seed=0)
    links = t.link_ids()
    for g in np.unique(links):
        assert len(np.unique(folds[links == g])) == 1
    for f in range(5):
        assert {0, 1} <= set(t.nlos[folds == f].tolist())
    sizes = np.bincount(folds)
    assert sizes.max() - sizes.min() <= 3 * 7  # balanced to a few links


def test_grouped_split_is_seeded() -> None:
    t = synthetic_links(n_links=40, rows_per_link=3, seed=0)
    a = kfold(t, 4, seed=0)
    assert np.array_equal(a, kfold(t, 4, seed=0))
    assert not np.array_equal(a, kfold(t, 4, seed=1))


def test_fractions_and_random_split() -> None:
    t = synthetic_links(n_links=20, rows_per_link=50, seed=0)
    parts = assign_parts(t, [0.7, 0.15, 0.15], kind="random", seed=3)
    assert np.bincount(parts).tolist() == [700, 150, 150]
    grouped = assign_parts(t, [0.7, 0.15, 0.15], kind="grouped", seed=3)
    assert abs(np.mean(grouped == 0) - 0.7) < 0.1


def test_blocked_split_is_contiguous_in_time() -> None:
    n = 100
    t = UwbTable.from_arrays(anchor=["A"] * n, range_m=np.ones(n), t=np.arange(n) * 0.1,
                             nlos=np.arange(n) % 2)
    parts = assign_parts(t, [0.6, 0.2, 0.2], kind="blocked")
    assert parts.tolist() == [0] * 60 + [1] * 20 + [2] * 20
    folds = kfold(t, 4, kind="blocked")
    assert np.all(np.diff(folds) >= 0)


def test_blocked_split_cuts_every_link_of_a_session_at_the_same_time() -> None:
    """Two sessions of three anchors each, ranged in turn: validation is the last stretch of every link, not
    whole links of the last session."""
    rows = [(f"s{s}", a, 100.0 * s + 0.1 * k + 0.03 * j) for s in (0, 1) for k in range(100)
            for j, a in enumerate(("A1", "A2", "A3"))]
    t = UwbTable.from_arrays(anchor=[a for _, a, _ in rows], range_m=np.ones(len(rows)),
                             t=[x for *_, x in rows], nlos=np.zeros(len(rows), dtype=np.int8),
                             group=[f"{s}/{a}" for s, a, _ in rows])
    parts = assign_parts(t, [0.8, 0.2], kind="blocked")
    links = t.link_ids()
    for g in np.unique(links):
        sel = links == g
        assert np.mean(parts[sel] == 1) == pytest.approx(0.2)
        assert t.t_s[sel][parts[sel] == 1].min() > t.t_s[sel][parts[sel] == 0].max()


def test_split_errors() -> None:
    t = synthetic_links(n_links=3, rows_per_link=2, seed=0)
    with pytest.raises(InputError, match="k >= 2"):
        kfold(t, 1)
    with pytest.raises(InputError, match="needs >= 5 groups"):
        kfold(t, 5)
    with pytest.raises(InputError, match="time"):
        kfold(t, 2, kind="blocked")
    with pytest.raises(ValueError, match="fractions"):
        assign_parts(t, [0.5, 0.6])


def test_auto_split_is_grouped_with_enough_links_of_each_class_else_blocked_else_random() -> None:
    from models.splits import resolve_split

    fr = [0.7, 0.15, 0.15]
    many = synthetic_links(n_links=80, rows_per_link=5, seed=0)
    assert resolve_split(many, fr).kind == "grouped"
    assert resolve_split(many, fr, "random").kind == "random"
    # two sessions of three links, one LoS and one NLoS: too few links to hold whole ones out
    rows = [(f"s{s}", a, 0.1 * k, s) for s in (0, 1) for k in range(50) for a in ("A1", "A2", "A3")]
    timed = UwbTable.from_arrays(anchor=[a for _, a, _, _ in rows], range_m=np.ones(len(rows)),
                                 t=[t for *_, t, _ in rows], nlos=[c for *_, c in rows],
                                 group=[f"{s}/{a}" for s, a, _, _ in rows])
    choice = resolve_split(timed, fr)
    assert choice.kind == "blocked" and "3 LoS and 3 NLoS" in choice.reason
    parts = assign_parts(timed, fr, kind="auto")
    assert set(parts.tolist()) == {0, 1, 2} and set(timed.nlos[parts == 2].tolist()) == {0, 1}
    untimed = UwbTable.from_arrays(anchor=timed.anchor, range_m=timed.range_m, nlos=timed.nlos,
                                   group=timed.link_ids())
    assert resolve_split(untimed, fr).kind == "random"
