"""The live latency bench's line accounting (issue 16): every line estimated, in its tag's RLS start, dropped or bad,
counted in the order the tracker processed them."""

from __future__ import annotations

import pytest
from bench_support import load_bench


def test_a_line_processed_after_its_tags_first_estimate_is_not_also_counted_in_the_start():
    bench = load_bench("bench_live_latency")
    # One tag through two anchor ports: lines 0..3 written in that order, but port 2's line 1 reaches the tracker
    # after line 2 (the hand-over, the first estimate) and line 3 before it. The old count (the lines written before
    # the first estimated one) took line 1 as both estimated and start, and missed line 3: -1 + 1 here, -2 in a run.
    processed = [("T", False), ("T", False), ("T", True), ("T", True)]  # lines 0, 3, 2, 1 as processed
    assert bench.account_lines(processed) == {"estimated": 2, "rls_start_lines": 2, "late_without_estimate": 0}
    # two tags interleaved, and a line without an estimate after its tag's start: counted apart, not as start
    processed = [("A", False), ("B", False), ("A", True), ("B", False), ("A", False), ("B", True)]
    assert bench.account_lines(processed) == {"estimated": 2, "rls_start_lines": 3, "late_without_estimate": 1}


@pytest.mark.slow
def test_ten_tags_through_four_anchor_ports_every_line_accounted_for():
    bench = load_bench("bench_live_latency")
    r = bench.run_multi_once(seconds=3.0, n_tags=10, n_anchors=8, rate_hz=10.0, model="raw", smoother=True, seed=0,
                             anchor_ports=4)
    assert r["lines"] == 10 * 4 * 30 and r["recorded_exact"] and r["tags_tracked"] == 10
    assert (r["drops"], r["bad"], r["errors"], r["unaccounted"], r["without_estimate_after_start"]) == (0, 0, 0, 0, 0)
    assert 10 * 4 <= r["rls_start_lines"] <= 10 * 4 * 3  # per tag: a round of its 4 anchors, then one more
