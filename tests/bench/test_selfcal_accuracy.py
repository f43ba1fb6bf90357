"""Issue 15 acceptance on RCV (bench/accuracy_selfcal.py): ``oluc calib site`` on a sequence's own uwb.csv, no
truth, gives range RMSE <= 1.25 x the truth-fitted per-anchor offset and <= 0.6 x raw. Sequence 3 misses it: in
3-D its anchors leave the tag's height and the common offset trading off (the solve lands at z = -0.9 m with
offsets near -0.4 m, truth z = 1.0 m and +0.23 m); held as a strict xfail so that a fix shows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bench_support import load_bench


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("sequence", [1, 4, pytest.param(3, marks=pytest.mark.xfail(strict=True, reason=(
    "3-D height / common-offset ambiguity, the wrong minimum fits the ranges better: self-calibrated RMSE "
    "0.58 m against 0.12 m truth-fitted")))])
def test_self_calibrated_offsets_meet_the_rcv_target(sequence: int, rcv_dir: Path, tmp_path, capsys) -> None:
    mod = load_bench("accuracy_selfcal")
    assert mod.main(["--data", str(rcv_dir.parent), "--sequences", str(sequence), "--work", str(tmp_path),
                     "--json"]) == 0
    fig = json.loads(capsys.readouterr().out)["rcv"][f"sequence{sequence}"]
    assert fig["ratio_to_truth_offset"] <= 1.25 and fig["ratio_to_raw"] <= 0.6
    assert fig["meets_target"] is True


@pytest.mark.data
@pytest.mark.slow
def test_sequence3_misses_for_lack_of_information_and_collinear_ones_are_named(rcv_dir: Path, tmp_path,
                                                                               capsys) -> None:
    """Sequence 3: the solve's own minimum has a lower graph error than the one reached from the truth, and the
    latter's offsets miss the target too (0.154 m, 1.31 x). Sequence 2: the observability check names its line."""
    mod = load_bench("accuracy_selfcal")
    assert mod.main(["--data", str(rcv_dir.parent), "--sequences", "2", "3", "--work", str(tmp_path),
                     "--diagnose-start", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["rcv"]
    d = res["sequence3"]["start_diagnosis"]
    assert d["rls_start"]["graph_error"] < d["truth_start"]["graph_error"]
    assert d["rls_start"]["mean_z_m"] < 0.0 < d["truth_mean_z_m"]
    assert d["truth_start"]["range_rmse_m"] > 1.25 * res["sequence3"]["truth_offset_m"]
    assert any("rotation about their line" in note for note in res["sequence2"]["ambiguities"])
