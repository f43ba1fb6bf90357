"""bench/bench_readers.py on a small case: its files read cleanly and alike by both readers, and every reader it
times returns every row."""

from __future__ import annotations

import numpy as np
import pytest
from bench_support import load_bench

from calib.io.recording import scan_recording
from calib.io.uwbcsv import read_uwb_csv


def test_generated_recording_and_csv_hold_the_same_rows(tmp_path):
    bench = load_bench("bench_readers")
    rec, csv_path = bench.generate(tmp_path, 3000)
    table, stats = scan_recording(rec)
    assert stats.good == 3000 and stats.n_bad == 0  # every checksum right
    back = read_uwb_csv(csv_path)
    np.testing.assert_array_equal(table.range_m, back.range_m)
    np.testing.assert_array_equal(table.t_s, back.t_s)
    assert table.anchor.tolist() == back.anchor.tolist()


@pytest.mark.slow
def test_every_timed_reader_returns_every_row(tmp_path):
    bench = load_bench("bench_readers")
    rec, csv_path = bench.generate(tmp_path, 3000)
    for kind, path in (("oluc-recording", rec), ("oluc-recording-rows", rec), ("oluc-csv", csv_path),
                       ("oluc-csv-rows", csv_path), ("loadtxt-csv", csv_path)):
        r = bench.measure(kind, path, 1)
        assert r["rows"] == 3000 and r["lines_per_s_cpu"] > 0, kind
