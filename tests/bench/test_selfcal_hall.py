"""Issue 15 on the simulated hall (bench/accuracy_selfcal_hall.py): ``oluc calib site --refine-anchors`` on a
5-minute one-tag hall-8 walk, anchors perturbed 0.3 m with a 0.5 m prior, the cascade trained on the simulated lab.

What holds: the horizontal layout gets closer to the truth than the prior, and the four corner anchors' heights,
which a walk at one height never passes near, are named and kept at their priors. What does not (strict xfail, so
that a fix shows): 5 cm RMS after a rigid alignment and every offset within 3 cm of the simulator's LoS bias."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_support import load_bench


@pytest.fixture(scope="module")
def hall(tmp_path_factory: pytest.TempPathFactory) -> dict:
    work: Path = tmp_path_factory.mktemp("selfcal_hall")
    return load_bench("accuracy_selfcal_hall").run_bench(work, seed=0, minutes=5.0)


@pytest.mark.slow
def test_refinement_improves_the_horizontal_layout_and_names_unseen_heights(hall: dict) -> None:
    assert hall["prior"]["rms_horizontal_m"] > 0.2
    assert hall["refined"]["rms_horizontal_m"] < 0.75 * hall["prior"]["rms_horizontal_m"]
    assert {"A1", "A3", "A5", "A7"} <= set(hall["unresolved_anchor_heights"])
    assert hall["unresolved_anchors"] == []  # offsets the walk cannot resolve may be named; the layout is the point


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="one walk at one height holds the anchor heights only through many ranges: "
                   "0.20 m RMS (0.15 m horizontal), offsets up to 0.08 m off; exact LoS ranges alone 0.16 m")
def test_refinement_meets_the_issue_target(hall: dict) -> None:
    assert hall["meets_target"] is True
