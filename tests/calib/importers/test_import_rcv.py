from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from refusal_support import refusal, replace_line, source_rows

from calib.importers import rcv
from calib.io.site import read_site
from calib.io.trajectory import read_trajectory
from calib.io.uwbcsv import read_uwb_csv
from calib.records.pose import read_pose_csv

# sequence4 (a hover) is the smallest sequence: the fast tests import it alone, through a folder of links.
SEQ = "sequence4"


@pytest.fixture(scope="module")
def imported(rcv_dir: Path, tmp_path_factory) -> tuple[rcv.ImportReport, Path]:
    src = tmp_path_factory.mktemp("rcv_src")
    (src / SEQ).symlink_to(rcv_dir / SEQ, target_is_directory=True)
    out = tmp_path_factory.mktemp("rcv_out")
    return rcv.import_dataset(src, out), out / SEQ


@pytest.fixture(scope="module")
def merged_source(rcv_dir: Path) -> list[tuple[dt.datetime, str, dict[str, str]]]:
    """The four anchor files merged by time, as the importer must merge them (stable: ties in file order)."""
    rows = []
    for k in (1, 2, 3, 4):
        rows += [(dt.datetime.fromisoformat(r["Time"]), str(k), r)
                 for r in source_rows(rcv_dir / SEQ / f"anchor_{k}.csv")]
    return sorted(rows, key=lambda r: r[0])


def test_rows_per_file_are_those_the_readers_load(imported, rcv_dir):
    report, run = imported
    n_ranges = sum(len(source_rows(rcv_dir / SEQ / f"anchor_{k}.csv")) for k in (1, 2, 3, 4))
    n_gt = len(source_rows(rcv_dir / SEQ / "gt.csv"))
    assert (n_ranges, n_gt) == (2123, 9126)
    assert report.rows == {
        f"{SEQ}/uwb.csv": n_ranges,
        f"{SEQ}/mocap/tag.pose.csv": n_gt,
        f"{SEQ}/truth.csv": n_gt,
    }
    assert len(read_uwb_csv(run / "uwb.csv")) == n_ranges
    assert len(read_pose_csv(run / "mocap" / "tag.pose.csv")) == n_gt
    assert len(read_trajectory(run / "truth.csv")) == n_gt
    assert sorted(p.name for p in run.iterdir()) == ["mocap", "site.toml", "truth.csv", "uwb.csv"]


def test_uwb_columns_units_and_values_follow_the_source(imported, merged_source):
    _, run = imported
    table = read_uwb_csv(run / "uwb.csv")
    header = (run / "uwb.csv").read_text().splitlines()[0].split(",")
    assert header == ["t", "anchor", "range_m", "rss_dbm", "fppl_dbm", "address",
                      "tag_x_m", "tag_y_m", "tag_z_m", "tag_qx", "tag_qy", "tag_qz", "tag_qw"]
    site = read_site(run / "site.toml")
    t0 = dt.datetime.fromisoformat(site.extra["rcv"]["t0_wall_clock"])
    assert t0 <= merged_source[0][0]
    expected_t = [(when - t0).total_seconds() for when, _, _ in merged_source]
    np.testing.assert_allclose(table.t_s, expected_t, rtol=0, atol=1e-9)
    assert table.anchor.tolist() == [a for _, a, _ in merged_source]
    np.testing.assert_array_equal(table.range_m, [float(r["Range"]) for _, _, r in merged_source])
    np.testing.assert_array_equal(table.rss_dbm, [float(r["Rxpower"]) for _, _, r in merged_source])
    assert table.extra["address"].tolist() == [r["Address"] for _, _, r in merged_source]
    for col, src in zip(("tag_x_m", "tag_z_m", "tag_qw"), ("Position X", "Position Z", "Orientation W")):
        assert table.extra[col].tolist() == [r[src] for _, _, r in merged_source]
    # seconds, non-decreasing (the reader checks it too); dBm; no FPPL recorded, so no PM
    assert np.all(np.diff(table.t_s) >= 0) and table.t_s[-1] - table.t_s[0] < 200.0
    assert np.all((table.rss_dbm > -110.0) & (table.rss_dbm < -50.0))
    assert not table.has("fppl_dbm") and not table.has("pm_db")


def test_tag_pose_truth_and_site_come_from_gt_and_anchor_yaml(imported, rcv_dir):
    _, run = imported
    gt = source_rows(rcv_dir / SEQ / "gt.csv")
    pose = read_pose_csv(run / "mocap" / "tag.pose.csv")
    truth = read_trajectory(run / "truth.csv")
    site = read_site(run / "site.toml")
    t0 = dt.datetime.fromisoformat(site.extra["rcv"]["t0_wall_clock"])
    t_gt = [(dt.datetime.fromisoformat(r["Time"]) - t0).total_seconds() for r in gt]
    np.testing.assert_allclose(pose.t_s, t_gt, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(truth.t_s, pose.t_s)
    np.testing.assert_array_equal(truth.p_site, pose.p_site)
    np.testing.assert_array_equal(pose.p_site[:, 2], [float(r["Position Z"]) for r in gt])
    np.testing.assert_array_equal(pose.q_xyzw[:, 3], [float(r["Orientation W"]) for r in gt])
    assert site.anchor_ids() == ["1", "2", "3", "4"]
    np.testing.assert_array_equal(site.anchors["3"], [1.110, -0.982, 0.749])
    assert site.extra["rcv"]["anchor_q_xyzw"]["1"][3] == pytest.approx(0.7153472540798673)


def test_gross_outliers_are_kept_and_reported(imported, rcv_dir):
    report, run = imported
    table = read_uwb_csv(run / "uwb.csv")
    site = read_site(run / "site.toml")
    p_tag = np.column_stack([np.asarray(table.extra[c], dtype=float) for c in ("tag_x_m", "tag_y_m", "tag_z_m")])
    bias = table.range_m - np.linalg.norm(p_tag - site.p_anchors_site(table.anchor.tolist()), axis=1)
    gross = np.abs(bias) > rcv.GROSS_OUTLIER_M
    negative_in_source = sum(
        float(r["Range"]) < 0 for k in (1, 2, 3, 4) for r in source_rows(rcv_dir / SEQ / f"anchor_{k}.csv")
    )
    assert int(np.sum(table.range_m < 0)) == negative_in_source == 6
    assert int(gross.sum()) == 6
    # A sane import: the clean ranges carry the usual DW1000 offset of a few decimetres.
    assert 0.2 < np.mean(bias[~gross]) < 0.35
    (note,) = [n for n in report.notes if n.startswith(f"{SEQ}:")]
    assert "per anchor 1: 5, 2: 1, 3: 0, 4: 0" in note and "6 negative" in note


@pytest.mark.slow
def test_all_five_sequences_import_with_every_row(rcv_dir, tmp_path):
    report = rcv.import_dataset(rcv_dir, tmp_path)
    for n in (1, 2, 3, 4, 5):
        seq = rcv_dir / f"sequence{n}"
        n_ranges = sum(len(source_rows(seq / f"anchor_{k}.csv")) for k in (1, 2, 3, 4))
        n_gt = len(source_rows(seq / "gt.csv"))
        assert report.rows[f"sequence{n}/uwb.csv"] == n_ranges
        assert report.rows[f"sequence{n}/mocap/tag.pose.csv"] == report.rows[f"sequence{n}/truth.csv"] == n_gt
    assert sum(v for k, v in report.rows.items() if k.endswith("uwb.csv")) == 18844
    assert not report.dropped


def test_a_malformed_anchor_yaml_is_refused_at_its_line(rcv_copy, tmp_path):
    anchors = rcv_copy / "anchor.yaml"
    line = 1 + next(i for i, s in enumerate(anchors.read_text().splitlines()) if "data:" in s)
    replace_line(anchors, line, "      data: [-0.984, 0.955]")
    where = refusal(rcv.import_dataset, tmp_path / "src", tmp_path / "out", match="position needs 3")
    assert where[:2] == (str(anchors), line)
