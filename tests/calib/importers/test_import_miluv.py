from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from refusal_support import refusal, replace_line, set_cell, source_rows

from app.cli import main
from calib.errors import InputError
from calib.importers import miluv
from calib.io.site import read_site
from calib.io.uwbcsv import read_uwb_csv
from calib.records.pose import read_pose_csv

RUNS = {
    # run: tag-to-anchor rows, tag-to-tag rows, tags (counted from the source with the csv module)
    "cirObstaclesOneTag_1_static_0/ifo001": (562, 0, ["10"]),
    "cirObstacles_1_random3_0/ifo001": (954, 0, ["10", "11"]),
    "cirObstacles_3_random_0/ifo001": (65, 83, ["10", "11"]),
    "cirObstacles_3_random_0/ifo002": (68, 81, ["20", "21"]),
    "cirObstacles_3_random_0/ifo003": (61, 82, ["30", "31"]),
}


@pytest.fixture(scope="module")
def imported(miluv_dir: Path, tmp_path_factory) -> tuple[miluv.ImportReport, Path]:
    out = tmp_path_factory.mktemp("miluv")
    return miluv.import_dataset(miluv_dir, out), out


@pytest.fixture(scope="module")
def loaded(imported) -> dict[str, tuple]:
    """Each run's files as the project's readers load them: (UwbTable, PoseTrack, Site)."""
    _, out = imported
    return {
        run: (
            read_uwb_csv(out / run / "uwb.csv"),
            read_pose_csv(out / run / "mocap" / f"{run.split('/')[1]}.pose.csv"),
            read_site(out / run / "site.toml"),
        )
        for run in RUNS
    }


def test_rows_per_file_are_those_the_readers_load(imported, loaded, miluv_dir):
    report, _ = imported
    assert set(report.rows) == {f"{r}/uwb.csv" for r in RUNS} | {
        f"{r}/mocap/{r.split('/')[1]}.pose.csv" for r in RUNS
    }
    for run, (n_t2a, _, _) in RUNS.items():
        robot = run.split("/")[1]
        table, pose, _ = loaded[run]
        assert report.rows[f"{run}/uwb.csv"] == len(table) == n_t2a
        with open(miluv_dir / run / "mocap.csv") as fh:
            n_mocap = sum(1 for _ in fh) - 1
        assert report.rows[f"{run}/mocap/{robot}.pose.csv"] == len(pose) == n_mocap
    # The data README's totals: 1,710 tag-to-anchor rows; 56 % of the 3-robot run is tag-to-tag.
    assert sum(n for name, n in report.rows.items() if name.endswith("uwb.csv")) == 1710
    n_t2t = report.dropped["tag-to-tag range (set aside)"]
    assert n_t2t == sum(n for _, n, _ in RUNS.values()) == 246
    n_3robots = sum(
        n for name, n in report.rows.items() if name.startswith("cirObstacles_3_") and name.endswith("uwb.csv")
    )
    assert round(n_t2t / (n_t2t + n_3robots), 2) == 0.56


def test_uwb_columns_units_and_values_follow_the_source(imported, loaded, miluv_dir):
    _, out = imported
    for run, (n_t2a, _, tags) in RUNS.items():
        table = loaded[run][0]
        header = (out / run / "uwb.csv").read_text().splitlines()[0].split(",")
        assert header == [
            "t", "tag", "anchor", "range_m", "rss_dbm", "fppl_dbm", "true_range_m", "nlos",
            "range_miluv_m", "range_std_miluv_m", "fpp2_dbm",
        ]
        src = [r for r in source_rows(miluv_dir / run / "uwb_range.csv") if int(r["to_id"]) < 10]
        assert len(src) == n_t2a
        np.testing.assert_array_equal(table.t_s, [float(r["timestamp"]) for r in src])
        np.testing.assert_array_equal(table.range_m, [float(r["range_raw"]) for r in src])
        np.testing.assert_array_equal(table.true_range_m, [float(r["gt_range"]) for r in src])
        np.testing.assert_array_equal(table.fppl_dbm, [float(r["fpp1"]) for r in src])
        assert table.extra["range_miluv_m"].tolist() == [repr(float(r["range"])) for r in src]
        assert table.extra["fpp2_dbm"].tolist() == [repr(float(r["fpp2"])) for r in src]
        assert table.tag.tolist() == [r["from_id"] for r in src]
        assert table.anchor.tolist() == [r["to_id"] for r in src]
        assert sorted(set(table.tag.tolist())) == tags
        assert set(table.anchor.tolist()) <= {"0", "1", "2", "3", "4", "5"}
        # seconds from the experiment start, metres, dBm; RSS is not recorded and LoS is not labelled
        assert 0.0 <= table.t_s[0] and table.t_s[-1] < 300.0
        assert np.all((table.range_m > 0.5) & (table.range_m < 10.0))
        assert np.all((table.fppl_dbm > -110.0) & (table.fppl_dbm < -75.0))
        assert not table.has("rss_dbm") and not table.has("pm_db") and not table.has("nlos")


def test_site_holds_anchor_set_0_and_lever_arms_per_body_and_tag(loaded, miluv_dir):
    for run, (_, _, tags) in RUNS.items():
        experiment, robot = run.split("/")
        site = loaded[run][2]
        assert site.anchor_ids() == ["0", "1", "2", "3", "4", "5"]
        np.testing.assert_array_equal(site.anchors["0"], [3.273827392578125, 3.46404736328125, 1.8093309326171875])
        np.testing.assert_array_equal(site.anchors["5"], [-2.734676513671875, 3.65854248046875, 1.890254638671875])
        assert sorted(site.lever_arms_m) == [f"{robot}/{t}" for t in tags]
        assert site.extra["miluv"]["anchor_constellation"] == "0"
        shift = (miluv_dir / experiment / "timeshift.yaml").read_text().split()
        assert site.extra["miluv"]["timeshift_ns"] == int(shift[shift.index("timeshift_ns:") + 1])
        assert site.extra["miluv"]["timeshift_s"] == int(shift[shift.index("timeshift_s:") + 1])
    site = loaded["cirObstacles_3_random_0/ifo002"][2]
    np.testing.assert_array_equal(site.lever_arms_m["ifo002/21"], [-0.15467, 0.16972, -0.01680])


def test_the_written_files_fit_together_true_range_from_pose_lever_arm_and_anchor(loaded):
    """gt_range is MILUV's label; the written pose, lever arms and anchors must give it back (metres, seconds)."""
    for run, (table, pose, site) in loaded.items():
        robot = run.split("/")[1]
        at = pose.interpolate(table.t_s)
        diff = np.empty(len(table))
        for tag in set(table.tag.tolist()):
            m = table.tag == tag
            p_tag = at.select(m).points_site(site.lever_arms_m[f"{robot}/{tag}"])
            p_anchor = site.p_anchors_site(table.anchor[m].tolist())
            diff[m] = np.linalg.norm(p_tag - p_anchor, axis=1) - table.true_range_m[m]
        assert np.median(np.abs(diff)) < 1e-3
        assert np.mean(np.abs(diff) < 0.01) > 0.99


def test_raw_bias_matches_the_data_readme(imported, loaded):
    report, _ = imported
    tables = [table for table, _, _ in loaded.values()]
    bias = np.concatenate([t.bias_m for t in tables])
    calibrated = np.concatenate([np.asarray(t.extra["range_miluv_m"], dtype=float) - t.true_range_m for t in tables])
    # data README: mean bias 0.20 m raw, 0.10 m after MILUV's calibration
    assert abs(np.mean(bias) - 0.20) < 0.01
    assert abs(np.mean(calibrated) - 0.10) < 0.01
    assert any(f"mean {np.mean(bias):.3f} m" in n for n in report.notes)


def test_a_small_real_copy_imports(miluv_copy, tmp_path):
    report = miluv.import_dataset(tmp_path / "src", tmp_path / "out")
    assert report.rows["cirObstacles_1_random3_0/ifo001/uwb.csv"] == 39
    assert report.rows["cirObstacles_1_random3_0/ifo001/mocap/ifo001.pose.csv"] == 399


def test_a_broken_config_line_and_an_unknown_experiment_are_refused(miluv_copy, miluv_dir, tmp_path):
    tags = tmp_path / "src" / "config" / "tags.yaml"
    replace_line(tags, 4, '  "11": "[-0.17542, oops, -0.05307]"')
    where = refusal(miluv.import_dataset, tmp_path / "src", tmp_path / "out", match="not a list of numbers")
    assert where[:2] == (str(tags), 4)

    shutil.copy(miluv_dir / "config" / "tags.yaml", tags)
    (tmp_path / "src" / "cirObstacles_1_random3_0").rename(tmp_path / "src" / "someOtherExperiment_0")
    with pytest.raises(InputError, match="not in config/experiments.csv"):
        miluv.import_dataset(tmp_path / "src", tmp_path / "out")


def test_cli_reports_bad_input_in_one_line_and_exits_2(miluv_copy, tmp_path, capsys):
    set_cell(miluv_copy / "uwb_range.csv", 12, "fpp1", "loud")
    rc = main(["import", "miluv", str(tmp_path / "src"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1
    assert "uwb_range.csv:12 column 'fpp1'" in err
