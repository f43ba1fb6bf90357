"""RCV accuracy chain on real data (bench/accuracy_rcv.py): import -> labels -> leave-one-sequence-out training ->
localize -> score, held-out sequence 4 (the hover, the smallest), RLS only, one seed. The full table is measured
by running the bench, not here."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from bench_support import load_bench

from calib.measurement import UwbTable
from models.artifact import load_model


def _bench():
    return load_bench("accuracy_rcv")


def test_anchor_geometry_names_what_the_anchors_leave_observable() -> None:
    geo = _bench().anchor_geometry
    square = np.array([[0, 0, 1.0], [2, 0, 1.0], [2, 2, 1.0], [0, 2, 1.0]])
    assert geo(square).kind == "coplanar" and geo(square).modes == ("2d_truth_height",)
    twisted = square + np.array([[0, 0, 0.5], [0, 0, 0], [0, 0, 0.5], [0, 0, 0]])
    assert geo(twisted).kind == "volume" and "3d" in geo(twisted).modes
    line = np.array([[3.0, -0.5, 1.1], [3.01, -0.2, 0.95], [2.99, 0.2, 0.75], [3.0, 0.5, 0.6]])  # RCV sequence 5
    assert geo(line).kind == "collinear"


def _los_walk(seed: int, sessions: tuple[str, ...]) -> UwbTable:
    """All-LoS ranges of a tag to three anchors: bias 0.25 m + 3 % of range, RSS falling with range."""
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in ("t", "anchor", "range_m", "rss_dbm", "true_range_m", "group")}
    for s in sessions:
        for a in ("1", "2", "3"):
            true = rng.uniform(0.5, 6.0, 100)
            cols["t"] += list(np.sort(rng.uniform(0.0, 60.0, 100)))
            cols["anchor"] += [a] * 100
            cols["true_range_m"] += list(true)
            cols["range_m"] += list(true + 0.25 + 0.03 * true + rng.normal(0.0, 0.03, 100))
            cols["rss_dbm"] += list(-60.0 - 20.0 * np.log10(true) + rng.normal(0.0, 1.0, 100))
            cols["group"] += [f"{s}/{a}"] * 100
    return UwbTable.from_arrays(nlos=np.zeros(len(cols["t"]), dtype=np.int8), **cols)


def test_oluc_is_trained_by_the_products_one_class_path_on_a_blocked_split() -> None:
    mod = _bench()
    model, fit = mod.train_oluc(_los_walk(0, ("s1", "s2")), mod.VARIANTS["small"], seed=0)
    assert "one_class" in model.info and "lanann" not in model.info["networks"]
    assert model.info["split"] == {"kind": "blocked", "asked": "blocked", "reason": "as asked", "seed": 0,
                                   "fractions": [0.85, 0.15]}
    assert model.features == ("range_m", "rss_dbm")
    assert model.info["networks"]["lbcann"]["config"]["units"] == 4
    # blocked: each of the six links (100 rows) gives its last 15 rows in time to validation; no test part
    assert (fit["rows_train"], fit["rows_validation"]) == (510, 90)
    held_out = _los_walk(1, ("s3",))
    out = model.predict_table(held_out, warn=False)
    raw = np.sqrt(np.mean(held_out.bias_m ** 2))
    assert np.sqrt(np.mean((out.range_m - held_out.true_range_m) ** 2)) < 0.3 * raw


@pytest.mark.data
@pytest.mark.slow
def test_held_out_sequence_4_chain_gives_finite_figures_and_oluc_beats_raw(rcv_dir: Path, tmp_path, capsys) -> None:
    mod = _bench()
    rc = mod.main(["--data", str(rcv_dir.parent), "--held-out", "4", "--methods", "rls", "--variants", "small",
                   "--seeds", "0", "--work", str(tmp_path), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    seq = res["sequences"]["sequence4"]

    # labels: one clock, offset 0 -> nearly every range labelled and consistent with its link's bias
    lab = seq["labels"]
    assert lab["n_labelled"] >= 0.98 * lab["n_in"] and lab["agreement_fraction"] > 0.95
    # leave-one-sequence-out: the model never saw the held-out sequence
    assert seq["trained_on"] == ["sequence1", "sequence2", "sequence3", "sequence5"]
    model = load_model(tmp_path / "models" / "sequence4_small_seed0.json")
    assert [Path(f).name for f in model.info["sources"]] == [f"sequence{n}.uwb.csv" for n in (1, 2, 3, 5)]
    assert model.info["rows"]["groups"] == 4 * 4  # links sequenceN/anchor: the blocked split cuts each in time
    assert "one_class" in model.info and model.features == ("range_m", "rss_dbm")
    fit = seq["fits"]["small"][0]
    assert 0.14 < fit["rows_validation"] / (fit["rows_train"] + fit["rows_validation"]) < 0.16

    r = seq["range"]
    raw, off, ol = (r[k]["rmse_m"] for k in ("raw", "offset", "oluc_small"))
    assert all(math.isfinite(v) for v in (raw, off, ol))
    # measured: raw 0.291, offset 0.101, OLUC 0.095 m (seeds 0-2: 0.095-0.097); the DW1000's ~0.25 m offset
    # dominates the raw error
    assert 0.25 < raw < 0.35
    assert off < 0.7 * raw and ol < 0.7 * raw

    assert seq["geometry"]["kind"] == "volume"
    for mode in ("2d_truth_height", "3d"):
        pos = seq["position"][mode]["rls"]
        for src in ("raw", "offset", "oluc_small"):
            assert pos[src]["n"] > 400 and math.isfinite(pos[src]["rmse_2d_m"])
        # measured (2-D known height): raw 0.44, offset 0.12, OLUC 0.11 m
        assert pos["oluc_small"]["rmse_2d_m"] < pos["raw"]["rmse_2d_m"]
        assert pos["oluc_small"]["rmse_2d_m"] < 0.2
