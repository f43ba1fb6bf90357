"""Found by trying the newer commands (report, adapt, calib labels' hints) as a hostile user would: each test failed
before its fix.

- ``oluc report`` given a named pipe (as an input, ``--model`` or ``--commands``) blocked for ever; a ``--commands``
  file that is not UTF-8 or a directory, or a ``--model`` that is a directory, was a traceback;
- ``oluc report`` of a header-only trajectory without truth was an IndexError traceback; its errors about a truth
  with fewer than two rows or an estimate outside the truth's span named no file;
- ``oluc adapt --folds 1`` (or 0, or negative) was a traceback;
- ``oluc calib labels --site-out`` naming the ``--site`` input (given, or by default ``OUT.site.toml``) replaced it;
- a UWB CSV given as a named pipe (``localize <(cat x.uwb.csv)``, or a FIFO no one writes) was a traceback or
  blocked for ever;
- ``oluc import rosbag`` wrote a uwb.csv its own reader refuses (an empty anchor id, a range of 1e300 m), took ids
  with a newline or a list for an id, and ``--range-scale inf`` was a traceback; a failed write left half a run
  directory, and an earlier import's site.toml stayed beside a new bag's ranges;
- ``oluc export mcap`` named its output file, not the trajectory and line, for two tags sharing a topic;
- ``oluc replay`` of a gateway recording fused the T lines of every tag into one track;
- ``oluc score`` pooled several estimated tags against one untagged truth, and ``--evo`` of a multi-tag truth wrote
  a reference (9 m RMSE) that had nothing to do with the 0.8 m scored;
- ``oluc report`` of two runs of one name kept one TUM copy of the two;
- ``oluc adapt`` of a header-only file said the model needed features the file has.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_support import REPO, run_bounded

from app.cli import main
from calib.io.uwbcsv import write_uwb_csv
from calib.sim.run import simulate
from models.artifact import save_model
from models.synthetic import random_cascade, synthetic_links


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rt2") / "run"
    simulate("lab-los", d, seed=3, minutes=0.5)
    (d / "estimates").mkdir()
    assert main(["localize", str(d), "--site", str(d / "site.toml"), "--out",
                 str(d / "estimates" / "raw+rls.csv")], read_config=False) == 0
    return d


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _one_error_line(capsys: pytest.CaptureFixture, command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"oluc {command}: error: ") and "Traceback" not in err[0], err
    return err[0]


# -- oluc report ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("where", ["input", "--model", "--commands", "--truth"])
def test_report_given_a_fifo_is_one_line(run_dir: Path, tmp_path: Path, where: str) -> None:
    fifo = tmp_path / "x.csv"
    os.mkfifo(fifo)
    argv = ["report", str(fifo) if where == "input" else str(run_dir / "estimates" / "raw+rls.csv"),
            "--out", str(tmp_path / "r.html")]
    if where != "input":
        argv += [where, str(fifo)]
    rc, err = run_bounded(argv)
    assert rc == 2 and len(err) == 1, err
    assert str(fifo) in err[0] and "not a regular file" in err[0]
    assert not (tmp_path / "r.html").exists()


@pytest.mark.parametrize("case", ["commands-not-utf8", "commands-directory", "model-directory"])
def test_report_bad_commands_or_model_file_is_one_line(run_dir: Path, tmp_path: Path, case: str,
                                                       capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad"
    if case == "commands-not-utf8":
        bad.write_bytes(b"oluc simulate lab-los\noluc localize \xff\n")
    else:
        bad.mkdir()
    opt = "--model" if case.startswith("model") else "--commands"
    out = tmp_path / "r.html"
    assert main(["report", str(run_dir), "--out", str(out), opt, str(bad)], read_config=False) == 2
    err = _one_error_line(capsys, "report")
    assert str(bad) in err
    if case == "commands-not-utf8":
        assert ":2" in err and "UTF-8" in err
    assert not out.exists()


@pytest.mark.parametrize("with_truth", [False, True])
def test_report_header_only_trajectory_is_one_line_naming_it(run_dir: Path, tmp_path: Path, with_truth: bool,
                                                             capsys: pytest.CaptureFixture) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_text("t,x,y,z\n")
    argv = ["report", str(empty), "--out", str(tmp_path / "r.html")]
    if with_truth:
        argv += ["--truth", str(run_dir / "truth.csv")]
    assert main(argv, read_config=False) == 2
    err = _one_error_line(capsys, "report")
    assert str(empty) in err and "no estimates" in err


def test_report_estimate_outside_the_truth_names_the_estimate(run_dir: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    late = tmp_path / "late.csv"
    late.write_text("t,x,y,z\n1000,2,3,1\n1001,2,3,1\n")
    assert main(["report", str(late), "--truth", str(run_dir / "truth.csv"), "--out", str(tmp_path / "r.html")],
                read_config=False) == 2
    err = _one_error_line(capsys, "report")
    assert str(late) in err and "truth" in err


def test_report_truth_of_one_row_names_the_truth(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    truth = tmp_path / "truth1.csv"
    truth.write_text("t,x,y,z\n1,2,3,1\n")
    assert main(["report", str(run_dir / "estimates" / "raw+rls.csv"), "--truth", str(truth),
                 "--out", str(tmp_path / "r.html")], read_config=False) == 2
    err = _one_error_line(capsys, "report")
    assert str(truth) in err and "two" in err


# -- oluc adapt -------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def adapt_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("rt2adapt")
    save_model(random_cascade(seed=2), d / "model.json")
    write_uwb_csv(synthetic_links(n_links=10, rows_per_link=6, seed=5), d / "few.uwb.csv")
    return {"model": d / "model.json", "few": d / "few.uwb.csv", "dir": d}


@pytest.mark.parametrize("folds", ["1", "0", "-3"])
def test_adapt_folds_below_two_is_a_usage_error(adapt_files: dict[str, Path], folds: str,
                                                capsys: pytest.CaptureFixture) -> None:
    out = adapt_files["dir"] / f"a{folds}.json"
    with pytest.raises(SystemExit) as exc:
        main(["adapt", "--model", str(adapt_files["model"]), "--labels", str(adapt_files["few"]), "--out", str(out),
              "--folds", folds], read_config=False)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--folds" in err and "at least 2" in err
    assert not out.exists()


# -- oluc calib labels ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("given", [True, False])
def test_calib_labels_site_out_onto_the_site_input_is_refused(run_dir: Path, tmp_path: Path, given: bool,
                                                              capsys: pytest.CaptureFixture) -> None:
    # Without --site-out the surveyed site goes to OUT.site.toml: here that is the --site file itself.
    site = tmp_path / "lab.site.toml"
    site.write_bytes((run_dir / "site.toml").read_bytes())
    before = _digest(site)
    argv = ["calib", "labels", "--mocap", str(run_dir / "mocap.csv"), "--uwb", str(run_dir / "uwb.log"),
            "--site", str(site), "--out", str(tmp_path / "lab.csv")]
    if given:
        argv += ["--site-out", str(site)]
    assert main(argv, read_config=False) == 2
    err = _one_error_line(capsys, "calib")
    assert str(site) in err and "input" in err
    assert _digest(site) == before
    assert not (tmp_path / "lab.csv").exists()


# -- CSV inputs that are pipes ----------------------------------------------------------------------------------------


def test_uwb_csv_that_is_a_fifo_nobody_writes_is_one_line(run_dir: Path, tmp_path: Path) -> None:
    fifo = tmp_path / "in.uwb.csv"
    os.mkfifo(fifo)
    rc, err = run_bounded(["localize", str(fifo), "--site", str(run_dir / "site.toml"),
                            "--out", str(tmp_path / "t.csv")])
    assert rc == 2 and len(err) == 1, err
    assert str(fifo) in err[0] and "not a regular file" in err[0]


def test_uwb_csv_from_a_pipe_is_one_line(run_dir: Path, tmp_path: Path) -> None:
    labels = run_dir / "labels.uwb.csv"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.run(["bash", "-c", f'"{sys.executable}" -m app.cli localize <(cat "{labels}") --site '
                                      f'"{run_dir / "site.toml"}" --out "{tmp_path / "t.csv"}"'],
                       capture_output=True, text=True, env=env, cwd=REPO, timeout=60)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1, err
    assert "Traceback" not in p.stderr and "not a regular file" in err[0]


# -- oluc import rosbag -----------------------------------------------------------------------------------------------


def _json_mcap(path: Path, messages: list[dict]) -> Path:
    """An MCAP of JSON range messages on /dw, 10 ms apart (t from the log time)."""
    import json

    from mcap.writer import Writer as McapWriter

    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start()
        ch = w.register_channel("/dw", "json", w.register_schema("r", "jsonschema", b'{"type": "object"}'))
        for i, m in enumerate(messages):
            ns = 1_000_000_000 + i * 10_000_000
            w.add_message(ch, log_time=ns, publish_time=ns, data=json.dumps(m).encode())
        w.finish()
    return path


@pytest.mark.parametrize("case,message,column", [
    ("empty-anchor", {"anchor": "", "range": 3.0}, "anchor"),
    ("newline-anchor", {"anchor": "A\n1", "range": 3.0}, "anchor"),
    ("list-anchor", {"anchor": ["A1"], "range": 3.0}, "anchor"),
    ("range-1e300", {"anchor": "A1", "range": 1e300}, "range_m"),
    ("rss-positive", {"anchor": "A1", "range": 3.0, "rss": 40.0}, "rss_dbm"),
])
def test_import_rosbag_refuses_what_its_own_csv_reader_would(tmp_path: Path, case: str, message: dict, column: str,
                                                             capsys: pytest.CaptureFixture) -> None:
    first = {"anchor": "A2", "range": 2.0, **({"rss": -80.0} if "rss" in message else {})}
    bag = _json_mcap(tmp_path / f"{case}.mcap", [first, message])
    out = tmp_path / "out"
    assert main(["import", "rosbag", str(bag), "--out", str(out), "--field", "t=log_time"], read_config=False) == 2
    err = _one_error_line(capsys, "import")
    assert str(bag) in err and f"column '{column}'" in err and "message 2" in err
    assert not out.exists()


def test_import_rosbag_range_scale_inf_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = _json_mcap(tmp_path / "ok.mcap", [{"anchor": "A1", "range": 3.0}])
    assert main(["import", "rosbag", str(bag), "--out", str(tmp_path / "o"), "--field", "t=log_time",
                 "--range-scale", "inf"], read_config=False) == 2
    assert "--range-scale" in _one_error_line(capsys, "import")


# -- oluc export mcap, oluc score -------------------------------------------------------------------------------------


def test_export_mcap_tags_sharing_a_topic_name_the_trajectory_and_line(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture) -> None:
    traj = tmp_path / "tagged.csv"
    traj.write_text("t,x,y,z,tag\n1,1,2,3,a/b\n2,1,2,3,a/b\n3,1,2,3,a b\n")
    out = tmp_path / "e.mcap"
    assert main(["export", "mcap", str(traj), "--out", str(out)], read_config=False) == 2
    err = _one_error_line(capsys, "export")
    assert f"{traj}:4 column 'tag'" in err and "'a b'" in err
    assert not out.exists()


def test_score_errors_name_the_file(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    late = tmp_path / "late.csv"
    late.write_text("t,x,y,z\n1000,2,3,1\n1001,2,3,1\n")
    assert main(["score", str(late), "--truth", str(run_dir / "truth.csv")], read_config=False) == 2
    assert str(late) in _one_error_line(capsys, "score")
    truth = tmp_path / "truth1.csv"
    truth.write_text("t,x,y,z\n1,2,3,1\n")
    assert main(["score", str(run_dir / "estimates" / "raw+rls.csv"), "--truth", str(truth)],
                read_config=False) == 2
    assert str(truth) in _one_error_line(capsys, "score")


def test_import_rosbag_writes_its_run_directory_whole_or_not_at_all(run_dir: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch,
                                                                     capsys: pytest.CaptureFixture) -> None:
    import app.commands.import_rosbag as import_rosbag
    from calib.errors import OutputError

    first = _json_mcap(tmp_path / "first.mcap", [{"anchor": "A1", "range": 3.0}] * 3)
    second = _json_mcap(tmp_path / "second.mcap", [{"anchor": "A2", "range": 4.0}] * 5)
    out = tmp_path / "walk"
    base = ["--field", "t=log_time"]
    assert main(["import", "rosbag", str(first), "--out", str(out), "--site", str(run_dir / "site.toml"), *base],
                read_config=False) == 0
    before = _digest(out / "uwb.csv")

    def full_disk(*_a: object, **_k: object) -> None:
        raise OutputError("cannot write: No space left on device", path=out / "site.toml")

    monkeypatch.setattr(import_rosbag, "write_site", full_disk)
    assert main(["import", "rosbag", str(second), "--out", str(out), "--site", str(run_dir / "site.toml"), *base],
                read_config=False) == 2
    _one_error_line(capsys, "import")
    assert _digest(out / "uwb.csv") == before and (out / "site.toml").exists()
    assert not list(tmp_path.glob("*.partial"))
    monkeypatch.undo()
    # A new import without --site: the first bag's site.toml is not left beside the second bag's ranges.
    assert main(["import", "rosbag", str(second), "--out", str(out), *base], read_config=False) == 0
    assert sorted(p.name for p in out.iterdir()) == ["uwb.csv"]


# -- replay of a gateway recording --------------------------------------------------------------------------------------


def test_replay_of_a_gateway_recording_does_not_fuse_two_tags_into_one_track(tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture) -> None:
    # Each gateway tag gets its own track: the lines of a second tag on the port never pull the first one's.
    import json

    run = tmp_path / "hall"
    simulate("hall-8", run, seed=1, minutes=0.5, tags=2)
    save_model(random_cascade(seed=2), tmp_path / "model.json")
    from calib.io.protocol import BadLine, parse_line

    tags = []
    for line in (run / "uwb.log").read_bytes().splitlines():
        try:
            tags.append(parse_line(line.split(b" ", 1)[1]).tag)
        except BadLine:
            pass
    assert tags.count("T2") > 100
    assert main(["replay", str(run / "uwb.log"), "--site", str(run / "site.toml"), "--model",
                 str(tmp_path / "model.json"), "--speed", "10000", "--no-viewer", "--no-smoother", "--json"],
                read_config=False) == 0
    per_tag = json.loads(capsys.readouterr().out)["tags"]
    assert set(per_tag) == {"T1", "T2"}
    for name in ("T1", "T2"):
        assert per_tag[name]["good"] == tags.count(name) and per_tag[name]["estimates"] > 0


# -- oluc score of several tags -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hall(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("rt2hall") / "hall"
    simulate("hall-8", run, seed=1, minutes=0.5, tags=2)
    assert main(["localize", str(run), "--site", str(run / "site.toml"), "--out", str(run / "est.csv")],
                read_config=False) == 0
    return run


def test_score_evo_of_several_tags_is_refused_without_tag(hall: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    # evo compares one trajectory with one reference: the tags pooled made a reference of one tag's truth
    # interpolated at another's times (9 m against the 0.8 m scored).
    evo = tmp_path / "evo"
    assert main(["score", str(hall / "est.csv"), "--truth", str(hall / "truth.csv"), "--evo", str(evo)],
                read_config=False) == 2
    assert "--tag" in _one_error_line(capsys, "score")
    assert not evo.exists()
    assert main(["score", str(hall / "est.csv"), "--truth", str(hall / "truth.csv"), "--evo", str(evo),
                 "--tag", "T2", "--json"], read_config=False) == 0
    import json

    import numpy as np

    s = json.loads(capsys.readouterr().out)
    e, r = np.loadtxt(evo / "estimate.tum"), np.loadtxt(evo / "reference.tum")
    assert np.sqrt(np.mean(np.sum((e[:, 1:4] - r[:, 1:4]) ** 2, axis=1))) == pytest.approx(s["rmse_3d_m"], abs=1e-5)


def test_score_of_several_tags_against_one_truth_is_refused(hall: Path, run_dir: Path,
                                                            capsys: pytest.CaptureFixture) -> None:
    assert main(["score", str(hall / "est.csv"), "--truth", str(run_dir / "truth.csv")], read_config=False) == 2
    err = _one_error_line(capsys, "score")
    assert str(hall / "est.csv") in err and "--tag" in err


def test_score_truth_tag_of_one_row_names_the_truth_and_tag(hall: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture) -> None:
    lines = (hall / "truth.csv").read_text().splitlines()
    truth = tmp_path / "truth.csv"
    truth.write_text("\n".join([lines[0], *[x for x in lines if x.endswith(",T1")],
                                next(x for x in lines if x.endswith(",T2"))]) + "\n")
    assert main(["score", str(hall / "est.csv"), "--truth", str(truth)], read_config=False) == 2
    err = _one_error_line(capsys, "score")
    assert str(truth) in err and "T2" in err


def test_report_of_two_runs_of_one_name_keeps_both(run_dir: Path, tmp_path: Path) -> None:
    import shutil

    other = tmp_path / "elsewhere" / run_dir.name
    shutil.copytree(run_dir, other)
    out = tmp_path / "r.html"
    assert main(["report", str(run_dir), str(other), "--out", str(out)], read_config=False) == 0
    assert len(list((tmp_path / "r_tum").iterdir())) == 2  # one TUM copy per reported trajectory, none replaced
    page = out.read_text()
    assert f"Run elsewhere/{run_dir.name}" in page


def test_adapt_header_only_labels_say_so(adapt_files: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    # Was "the model needs feature(s) ['range_m', ...], which the data does not have" of a file that has them all.
    empty = adapt_files["dir"] / "empty.uwb.csv"
    empty.write_text(adapt_files["few"].read_text().splitlines()[0] + "\n")
    out = adapt_files["dir"] / "e.json"
    assert main(["adapt", "--model", str(adapt_files["model"]), "--labels", str(empty), "--out", str(out)],
                read_config=False) == 2
    err = _one_error_line(capsys, "adapt")
    assert str(empty) in err and "no rows" in err and "needs feature" not in err
    assert not out.exists()
