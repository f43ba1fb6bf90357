"""Red team of the live path's CPU savings (branch live1): `oluc replay` and `oluc track` as a hostile user drives
them. Each test pins a promise of the README's "What OLUC promises" table that one of them broke."""

from __future__ import annotations

import json

from live_support import make_site, synthetic_walk

from app.cli import main
from calib.io.recording import RecordingWriter

BURST_LINES_PER_S = 2000.0


def _burst_recording(path, n_epochs: int) -> int:  # type: ignore[no-untyped-def]
    """A walk's lines (3 anchors) recorded at 2,000 lines/s; how many."""
    walk = synthetic_walk(minutes=n_epochs / 600.0, seed=5)
    with RecordingWriter(path) as w:
        for k, raw in enumerate(walk.lines):
            w.write(1000.0 + k / BURST_LINES_PER_S, raw + b"\r")
    return len(walk.lines)


def test_a_burst_replayed_counts_the_ranges_the_smoother_shed(tmp_path, capsys):
    # 180 lines in 90 ms: the secondary worker feeds the smoother at most 20 ranges a second an anchor (by host
    # time), so it takes at most 2 of each anchor's 60 and sheds the rest. `replay` and `track` share one worker
    # among their tags: its shedding must still reach each tag's stats ("shed", the summary's "shed N ranges").
    make_site(tmp_path / "site.toml")
    n = _burst_recording(tmp_path / "burst.uwb.log", 60)
    assert main(["replay", str(tmp_path / "burst.uwb.log"), "--site", str(tmp_path / "site.toml"), "--model", "raw",
                 "--speed", "inf", "--no-viewer", "--json"]) == 0
    (stats,) = json.loads(capsys.readouterr().out)["tags"].values()
    assert stats["good"] == n == 180
    assert stats["shed"] >= n - 2 * 3
