"""bench/accuracy_venue.py trains as the demo does: ``oluc train`` with its own default split unless told one."""

from __future__ import annotations

from pathlib import Path

import pytest
from bench_support import load_bench


@pytest.mark.parametrize(("split", "expected"), [(None, None), ("grouped", "grouped")])
def test_venue_bench_trains_with_trains_default_split(tmp_path: Path, monkeypatch, split, expected) -> None:
    bench = load_bench("accuracy_venue")
    calls: list[list[str]] = []
    monkeypatch.setattr(bench, "run_captured", lambda argv: calls.append([str(a) for a in argv]) or "")
    model = bench.train_on_lab(tmp_path, seed=3, minutes=0.5, split=split)
    train = [c for c in calls if c[0] == "train"]
    assert len(train) == 1 and train[0][train[0].index("--out") + 1] == str(model)
    argv = train[0]
    assert (argv[argv.index("--split") + 1] if "--split" in argv else None) == expected
    assert argv[argv.index("--seed") + 1] == "3"
