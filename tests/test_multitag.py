"""Many tags in one file: gateway T lines through recordings, `oluc localize` per tag, `oluc score` per tag, and the
simulator's ceiling file localized like any UWB CSV."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from app.cli import main
from calib.errors import InputError
from calib.protocol import with_checksum
from calib.recording import RecordingWriter, scan_recording
from calib.sim.ceiling import CEILING_FILE, per_range_ceiling
from calib.trajectory import Trajectory, read_trajectory, write_trajectory
from calib.uwbcsv import read_uwb_csv
from fusion.metrics import score, score_tags

SCORE_KEYS = {"n", "rmse_2d_m", "rmse_3d_m", "mean_2d_m", "p95_2d_m", "loop_closure_m"}


@pytest.fixture(scope="module")
def hall(tmp_path_factory):
    """hall-8, 3 tags, 1 minute, with its ceiling file."""
    run = tmp_path_factory.mktemp("mt") / "hall"
    assert main(["simulate", "hall-8", "--out", str(run), "--seed", "4", "--minutes", "1", "--tags", "3",
                 "--ceiling"]) == 0
    return run


def test_a_recording_of_t_lines_keeps_every_byte_and_reads_with_its_tags(tmp_path, caplog):
    path = tmp_path / "g.uwb.log"
    raws = [with_checksum(f"T,{100 + i},T{i % 2 + 1},A{i % 4 + 1},{3 + i / 100:.3f},-80.00,-82.00").encode() + b"\r"
            for i in range(8)]
    raws.insert(3, b"T,5,T1,A1,oops,-80,-81")  # a bad line: counted, never stops the reader
    with RecordingWriter(path) as w:
        for i, raw in enumerate(raws):
            w.write(10.0 + 0.01 * i, raw)
    text = path.read_bytes()
    assert text.split(b"\n")[0] == b"10.000000 " + raws[0]
    with caplog.at_level(logging.INFO, logger="calib.recording"):
        table, stats = scan_recording(path)
    assert stats.good == 8 and stats.bad == {"number": 1}
    # The bad line named once, in one line, by file, line and field.
    said = [r.getMessage() for r in caplog.records if "not a reading" in r.getMessage()]
    assert len(said) == 1 and said[0].startswith(f"{path}:4: ") and "range b'oops'" in said[0]
    assert "\n" not in said[0]
    assert table.tag.tolist() == ["T1", "T2", "T1", "T2", "T1", "T2", "T1", "T2"]
    assert table.anchor.tolist()[:4] == ["A1", "A2", "A3", "A4"]
    np.testing.assert_array_equal(table.t_dev_ms, [100, 101, 102, 103, 104, 105, 106, 107])
    # A port's own tag names the lines that carry none.
    mixed = tmp_path / "m.uwb.log"
    with RecordingWriter(mixed) as w:
        w.write(1.0, b"R,1,A1,3.000,-80.00,-82.00")
        w.write(1.1, raws[0])
    assert scan_recording(mixed, tag="P")[0].tag.tolist() == ["P", "T1"]
    assert scan_recording(mixed)[0].tag.tolist() == ["", "T1"]


def _line_traj(t: np.ndarray, y: float, dx: float, tag: str | None) -> Trajectory:
    p = np.column_stack([t + dx, np.full(len(t), y), np.zeros(len(t))])
    return Trajectory(t, p, None, None if tag is None else np.full(len(t), tag, dtype=object))


def _concat(*ts: Trajectory) -> Trajectory:
    return Trajectory(np.concatenate([t.t_s for t in ts]), np.concatenate([t.p_site for t in ts]), None,
                      np.concatenate([t.tag for t in ts]))


def test_score_tags_scores_each_tag_against_its_own_truth_and_pools_them():
    t = np.linspace(0.0, 10.0, 101)
    truth = _concat(_line_traj(t, 0.0, 0.0, "A"), _line_traj(t, 5.0, 0.0, "B"))
    est = _concat(_line_traj(t, 0.0, 0.1, "A"), _line_traj(t[:51], 5.0, 0.3, "B"), _line_traj(t, 9.0, 0.0, "C"))
    pooled, per = score_tags(est, truth)
    assert set(per) == {"A", "B"}
    assert per["A"].rmse_2d_m == pytest.approx(0.1) and per["A"].n == 101
    assert per["B"].rmse_2d_m == pytest.approx(0.3) and per["B"].n == 51
    assert pooled.n == 152
    assert pooled.rmse_2d_m == pytest.approx(np.sqrt((101 * 0.01 + 51 * 0.09) / 152))
    # Scoring all tags against one truth, as plain score() would, is not what per-tag scoring gives.
    assert score(est.for_tag("B"), truth.for_tag("B")).rmse_2d_m == pytest.approx(0.3)
    # A tag of the truth that was not estimated scores n 0.
    _, per2 = score_tags(est.select(est.tag != "B"), truth)
    assert per2["B"].n == 0 and per2["B"].rmse_2d_m is None
    with pytest.raises(InputError, match="no tag column"):
        score_tags(Trajectory(est.t_s, est.p_site), truth)


def test_score_cli_json_has_the_pooled_keys_and_every_tag(tmp_path, capsys):
    t = np.linspace(0.0, 10.0, 101)
    write_trajectory(_concat(_line_traj(t, 0.0, 0.0, "A"), _line_traj(t, 5.0, 0.0, "B")), tmp_path / "truth.csv")
    write_trajectory(_concat(_line_traj(t, 0.0, 0.1, "A"), _line_traj(t, 5.0, 0.2, "B")), tmp_path / "est.csv")
    assert main(["score", str(tmp_path / "est.csv"), "--truth", str(tmp_path / "truth.csv"), "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert set(obj) == SCORE_KEYS | {"tags"}
    assert set(obj["tags"]) == {"A", "B"} and all(set(v) == SCORE_KEYS for v in obj["tags"].values())
    assert obj["tags"]["B"]["rmse_2d_m"] == pytest.approx(0.2)
    assert obj["rmse_2d_m"] == pytest.approx(np.sqrt(0.025))
    # --tag scores that tag against its own truth only.
    assert main(["score", str(tmp_path / "est.csv"), "--truth", str(tmp_path / "truth.csv"), "--tag", "A",
                 "--json"]) == 0
    one = json.loads(capsys.readouterr().out)
    assert set(one) == SCORE_KEYS and one["rmse_2d_m"] == pytest.approx(0.1)
    assert main(["score", str(tmp_path / "est.csv"), "--truth", str(tmp_path / "truth.csv"), "--tag", "Z"]) == 2
    assert "no tag 'Z'" in capsys.readouterr().err


def _localize_and_score(run, uwb, out, capsys, *extra: str) -> dict:
    assert main(["localize", str(uwb), "--site", str(run / "site.toml"), "--out", str(out), *extra]) == 0
    capsys.readouterr()
    assert main(["score", str(out), "--truth", str(run / "truth.csv"), "--site", str(run / "site.toml"),
                 "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_localize_estimates_each_tag_of_a_gateway_log_and_score_scores_each(hall, tmp_path, capsys):
    raw = _localize_and_score(hall, hall / "uwb.log", tmp_path / "raw.csv", capsys)
    traj = read_trajectory(tmp_path / "raw.csv")
    assert set(traj.tag.tolist()) == {"T1", "T2", "T3"}
    assert set(raw["tags"]) == {"T1", "T2", "T3"}
    for tag, s in raw["tags"].items():
        assert s["n"] > 400, tag  # about 10 estimates a second over the window
        assert s["rmse_2d_m"] < 2.0, tag  # raw NLoS ranges in a hall of shelving, but a track, not noise
    # Each tag's estimates follow that tag: scored against another tag's truth they are far off.
    t1 = traj.for_tag("T1")
    truth = read_trajectory(hall / "truth.csv")
    wrong = score(Trajectory(t1.t_s, t1.p_site), truth.for_tag("T2"))
    assert wrong.rmse_2d_m > 3 * raw["tags"]["T1"]["rmse_2d_m"]


def test_the_ceiling_file_localizes_with_its_sigmas_and_beats_raw(hall, tmp_path, capsys):
    ceiling = read_uwb_csv(hall / CEILING_FILE)
    labels = read_uwb_csv(hall / "labels.uwb.csv")
    assert len(ceiling) == len(labels) and ceiling.tag.tolist() == labels.tag.tolist()
    assert (hall / CEILING_FILE).read_text().splitlines()[0] == "t,tag,anchor,range_m,sigma_m"
    sigma = np.array([float(s) for s in ceiling.extra["sigma_m"]])
    assert np.all(sigma > 0)
    # The same values per_range_ceiling gives for that run.
    c = per_range_ceiling("hall-8", seed=4, minutes=1, tags=3)
    np.testing.assert_array_equal(ceiling.range_m, c.range_mean_m)
    raw = _localize_and_score(hall, hall / "uwb.log", tmp_path / "raw.csv", capsys)
    ceil = _localize_and_score(hall, hall / CEILING_FILE, tmp_path / "ceil.csv", capsys)
    for tag in ("T1", "T2", "T3"):
        assert ceil["tags"][tag]["rmse_2d_m"] < 0.6 * raw["tags"][tag]["rmse_2d_m"], tag
    # The sigma_m column is what localize used: naming it gives the same track, a flat sigma another.
    explicit = _localize_and_score(hall, hall / CEILING_FILE, tmp_path / "ceil2.csv", capsys,
                                   "--sigma-column", "sigma_m")
    assert explicit == ceil
    assert (tmp_path / "ceil2.csv").read_bytes() == (tmp_path / "ceil.csv").read_bytes()


def test_one_tag_output_keeps_its_layout(tmp_path, capsys):
    run = tmp_path / "one"
    assert main(["simulate", "hall-8", "--out", str(run), "--seed", "4", "--minutes", "0.5", "--ceiling"]) == 0
    capsys.readouterr()
    assert main(["localize", str(run / "uwb.log"), "--site", str(run / "site.toml"), "--out",
                 str(tmp_path / "e.csv")]) == 0
    assert (tmp_path / "e.csv").read_text().splitlines()[0] == "t,x,y,z,cov_xx,cov_yy,cov_zz"
    capsys.readouterr()
    assert main(["score", str(tmp_path / "e.csv"), "--truth", str(run / "truth.csv"), "--json"]) == 0
    assert set(json.loads(capsys.readouterr().out)) == SCORE_KEYS
    assert read_uwb_csv(run / CEILING_FILE).tag.tolist()[:1] == ["T1"]


def test_simulate_refuses_tags_a_scenario_cannot_take(tmp_path, capsys):
    assert main(["simulate", "lab-los", "--out", str(tmp_path / "x"), "--tags", "2"]) == 2
    err = capsys.readouterr().err
    assert "--tags" in err and "one tag" in err
    assert main(["simulate", "hall-8", "--out", str(tmp_path / "x"), "--tags", "0"]) == 2
