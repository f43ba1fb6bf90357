"""The CLI on inputs cut short or out of what a DW1000 reports (issue 12)."""

from __future__ import annotations

import json
import subprocess
import sys

from app.cli import main


def test_score_warns_and_drops_only_a_cut_last_row(tmp_path, capsys, caplog):
    traj = tmp_path / "e.csv"
    # The tracker stopped mid-row (disk full): "0.3" of the last row's x was cut to "0.".
    traj.write_text("t,x,y,z\n0,0,0,0\n1,1,0,0\n2,0.", encoding="utf-8")
    truth = tmp_path / "truth.csv"
    truth.write_text("t,x,y,z\n0,0,0,0\n2,2,0,0\n", encoding="utf-8")
    with caplog.at_level("WARNING"):
        assert main(["score", str(traj), "--truth", str(truth), "--loop", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n"] == 2
    assert f"{traj}:4: last row has no line end" in caplog.text


def test_info_refuses_a_range_no_dw1000_reports_with_line_and_column(tmp_path):
    p = tmp_path / "x.uwb.csv"
    p.write_text("t,anchor,range_m\n0,A,1\n0.1,A,1e300\n", encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "app.cli", "info", str(p)], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert f"{p}:3 column 'range_m': '1e300' is out of [-1000, 1000] m" in r.stderr


def test_info_on_a_recording_counts_bad_lines_by_rule(tmp_path, capsys):
    p = tmp_path / "walk.uwb.log"
    p.write_bytes(b"1.0 R,1,A1,1.25,-80,-81\n2.0 R,2,A1,1e300,-80,-81\n3.0 D,3,A1,2.5,8000,9000,7000,6000,0,64\n"
                  b"4.0 R,4,A1,2.5,-80,-81\n")
    assert main(["info", str(p), "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["rows"] == 2
    assert obj["bad_lines"] == {"range_m out of [-1, 1000] m": 1, "rxpacc below 1": 1}
