"""The live bench's line accounting (bench/bench_live_latency.py): every line estimated, in a start, or counted."""

from __future__ import annotations

from bench_support import load_bench


def test_start_lines_are_counted_in_the_order_processed_not_the_order_written():
    bench = load_bench("bench_live_latency")
    # Two anchor ports: port 2's line of tag B (written before B's first estimate) comes in after it. By line number it
    # was counted twice (in B's start and among the estimates): unaccounted -1 per such line.
    processed = [("A", False), ("B", False), ("A", False), ("B", True), ("A", True), ("B", True), ("B", True)]
    assert bench.rls_start_lines(processed) == 3  # A: 2, B: 1
    # A line of a started tag without an estimate is not a start line: it stays unaccounted.
    assert bench.rls_start_lines([("A", True), ("A", False), ("A", True)]) == 0
    assert bench.rls_start_lines([]) == 0
    assert bench.rls_start_lines([("A", False)] * 5) == 5
