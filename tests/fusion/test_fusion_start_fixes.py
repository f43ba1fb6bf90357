"""The live start fixes of many tags, solved together (fusion.streaming.StartFixes): each the tag's own."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.multilateration import initial_fix, initial_fixes
from fusion.streaming import StartFixes, _start_measurements
from fusion.types import Anchors, Height

P_ANCHORS = np.array([[0.0, 0.0, 2.5], [10.0, 0.0, 2.2], [10.0, 8.0, 2.8], [0.0, 8.0, 2.0], [5.0, -1.0, 2.4]])
ANCHORS = Anchors(("A1", "A2", "A3", "A4", "A5"), P_ANCHORS)


def _requests(n: int, seed: int = 0) -> list[list[tuple[float, int, float, float]]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = np.array([rng.uniform(1, 9), rng.uniform(1, 7), 1.1])
        out.append([(0.0125 * k, k, float(np.linalg.norm(P_ANCHORS[k] - p) + rng.normal(0, 0.05)), 0.1)
                    for k in range(5)])
    return out


def test_requests_are_solved_in_groups_each_fix_its_own_and_a_repeat_solved_once(monkeypatch):
    calls: list[int] = []
    real = initial_fixes

    def counting(starts, anchors):
        calls.append(len(starts))
        return real(starts, anchors)

    monkeypatch.setattr("fusion.streaming.initial_fixes", counting)
    fixes = StartFixes(ANCHORS, group=4)
    height = Height(constant_m=1.1)
    requests = _requests(10)
    jobs = [fixes.submit(items, height) for items in requests]
    assert calls == [4, 4]  # two groups solved as they filled, two requests still waiting
    again = fixes.submit(requests[5], height)  # the same ranges again (a raw-range estimator under --model raw)
    assert calls == [4, 4] and again.result() is jobs[5].result()
    for job, items in zip(jobs, requests):
        want = initial_fix(_start_measurements(items), ANCHORS, height_m=1.1, window_s=items[-1][0] - items[0][0])
        got = job.result()
        assert np.array_equal(got.p_site, want.p_site) and np.array_equal(got.cov_site, want.cov_site)
    assert calls == [4, 4, 2]  # the first ask for a waiting one solved the rest
    with pytest.raises(ValueError, match="group"):
        StartFixes(ANCHORS, group=0)
