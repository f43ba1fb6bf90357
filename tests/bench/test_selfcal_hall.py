"""Issue 15 on the simulated hall (bench/accuracy_selfcal_hall.py): ``oluc calib site --refine-anchors`` on a
5-minute one-tag hall-8 walk, anchors perturbed 0.3 m with a 0.5 m prior, the cascade trained on the simulated lab.

What holds: the horizontal layout gets closer to the truth than the prior, and the four corner anchors' heights,
which a walk at one height never passes near, are named and kept at their priors. The issue's target (5 cm RMS in
3-D after a rigid alignment, every offset within 3 cm) is beyond what this walk holds: the graph's marginals at the
truth, the bound no solve beats, already exceed it."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_support import load_bench


@pytest.fixture(scope="module")
def hall(tmp_path_factory: pytest.TempPathFactory) -> dict:
    work: Path = tmp_path_factory.mktemp("selfcal_hall")
    return load_bench("accuracy_selfcal_hall").run_bench(work, seed=0, minutes=5.0, bound=True)


@pytest.mark.slow
def test_refinement_improves_the_horizontal_layout_and_names_unseen_heights(hall: dict) -> None:
    assert hall["prior"]["rms_horizontal_m"] > 0.2
    assert hall["refined"]["rms_horizontal_m"] < 0.75 * hall["prior"]["rms_horizontal_m"]
    assert hall["refined"]["rms_3d_m"] < hall["prior"]["rms_3d_m"]
    assert {"A1", "A3", "A5", "A7"} <= set(hall["unresolved_anchor_heights"])
    assert hall["unresolved_anchors"] == []  # offsets the walk cannot resolve may be named; the layout is the point


@pytest.mark.slow
def test_the_issue_target_is_beyond_what_one_walk_at_one_height_holds(hall: dict) -> None:
    """Bound 0.097 m in 3-D (0.027 m horizontal): the heights, 0.06-0.18 m, are what the walk cannot hold."""
    bound = hall["bound"]
    assert bound["rms_3d_m"] > 1.5 * 0.05 and bound["rms_horizontal_m"] < 0.05
    assert max(bound["height_sigma_m"].values()) > 0.1
