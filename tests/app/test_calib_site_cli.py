"""``oluc calib site`` and ``oluc localize --self-calibrate`` end to end on a synthetic walk with known offsets:
the site written holds the offsets, ``localize`` applies a site's offsets, unresolved offsets are named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main, run_captured
from calib.io.site import Site, read_site, write_site
from calib.io.trajectory import read_trajectory
from calib.io.uwbcsv import write_uwb_csv
from calib.records.measurement import UwbTable
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors

IDS = ("A1", "A2", "A3", "A4")
P_ANCHORS = np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [12.0, 9.0, 2.8], [0.0, 9.0, 2.4]])
OFFSETS_M = np.array([0.25, 0.30, 0.22, 0.28])


def _walk(tmp_path: Path) -> tuple[Path, Path, object]:
    w = synthetic_walk(shape="lemniscate", duration_s=30.0, anchors=Anchors(IDS, P_ANCHORS), noise_sigma_m=0.03,
                       seed=5)
    m = w.meas
    table = UwbTable.from_arrays(t=m.t_s, anchor=np.array(IDS)[m.anchor_idx],
                                 range_m=m.range_m + OFFSETS_M[m.anchor_idx])
    uwb = tmp_path / "walk.uwb.csv"
    write_uwb_csv(table, uwb)
    site = tmp_path / "site.toml"
    write_site(Site({a: p for a, p in zip(IDS, P_ANCHORS)}, tags={}, extra={}), site)
    site.write_text(site.read_text() + '\n[tags.T]\nheight_m = 1.2\n')
    return uwb, site, w


def _rmse_2d(traj: Path, w) -> float:
    tr = read_trajectory(traj)
    p = np.column_stack([np.interp(tr.t_s, w.t_truth_s, w.p_truth_site[:, i]) for i in range(2)])
    return float(np.sqrt(np.mean(np.sum((tr.p_site[:, :2] - p) ** 2, axis=1))))


def test_calib_site_writes_offsets_that_localize_applies(tmp_path: Path) -> None:
    uwb, site, w = _walk(tmp_path)
    out = tmp_path / "site2.toml"
    res = json.loads(run_captured(["calib", "site", str(uwb), "--site", str(site), "--out", str(out), "--json"]))
    assert set(res) >= {"offsets_m", "offsets_sigma_m", "anchors_moved_m", "n_ranges", "unresolved_offsets"}
    got = np.array([res["offsets_m"][a] for a in IDS])
    np.testing.assert_allclose(got, OFFSETS_M, atol=0.02)
    s2 = read_site(out)
    np.testing.assert_allclose([s2.range_offsets_m[a] for a in IDS], got)
    assert all(0 < s2.range_offsets_sigma_m[a] < 0.35 for a in IDS)
    assert s2.tag_height_m("") == 1.2  # the rest of the site is kept
    t_raw, t_cal = tmp_path / "raw.csv", tmp_path / "cal.csv"
    for s, t in ((site, t_raw), (out, t_cal)):
        run_captured(["localize", str(uwb), "--site", str(s), "--method", "gtsam", "--out", str(t)])
    assert _rmse_2d(t_cal, w) < 0.5 * _rmse_2d(t_raw, w)


def test_localize_self_calibrate_reports_offsets_and_needs_gtsam(tmp_path: Path) -> None:
    uwb, site, w = _walk(tmp_path)
    traj = tmp_path / "t.csv"
    info = json.loads(run_captured(["localize", str(uwb), "--site", str(site), "--method", "gtsam", "--out",
                                    str(traj), "--self-calibrate", "--json"]))
    sc = info["tags"][""]["self_calibration"]
    np.testing.assert_allclose([sc["offsets_m"][a] for a in IDS], OFFSETS_M, atol=0.02)
    assert _rmse_2d(traj, w) < 0.05
    assert main(["localize", str(uwb), "--site", str(site), "--method", "rls", "--out", str(traj),
                 "--self-calibrate"]) == 2


def test_an_anchor_the_walks_never_hear_is_named_and_keeps_its_prior(tmp_path: Path, capsys) -> None:
    uwb, site, _ = _walk(tmp_path)
    text = site.read_text().replace("[anchors]", '[anchors]\nA5 = [6.0, 20.0, 2.0]')
    site.write_text(text + '\n[range_offsets_m]\nA5 = 0.1\n[range_offsets_sigma_m]\nA5 = 0.2\n')
    out = tmp_path / "site2.toml"
    assert main(["calib", "site", str(uwb), "--site", str(site), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["unresolved_offsets"] == ["A5"]
    assert res["offsets_m"]["A5"] == pytest.approx(0.1) and res["offsets_sigma_m"]["A5"] == pytest.approx(0.2)


def test_offset_baseline_replaces_the_sites_offsets_rather_than_adding_to_them(tmp_path: Path) -> None:
    uwb, site, w = _walk(tmp_path)
    from calib.io.uwbcsv import read_uwb_csv

    t = read_uwb_csv(uwb)
    true = t.range_m - OFFSETS_M[np.searchsorted(np.array(IDS), t.anchor.astype(str))]
    labelled = tmp_path / "lab.uwb.csv"
    write_uwb_csv(UwbTable.from_arrays(t=t.t_s, anchor=t.anchor, range_m=t.range_m, true_range_m=true), labelled)
    with_offsets = tmp_path / "site_off.toml"
    with_offsets.write_text(site.read_text() + "\n[range_offsets_m]\n" + "".join(f"{a} = 0.5\n" for a in IDS))
    trajs = []
    for s in (site, with_offsets):
        out = tmp_path / f"{s.stem}.csv"
        run_captured(["localize", str(uwb), "--site", str(s), "--method", "rls", "--out", str(out),
                      "--offset-from", str(labelled)])
        trajs.append(read_trajectory(out).p_site)
    np.testing.assert_allclose(trajs[0], trajs[1])


def test_refined_anchors_report_the_heights_they_hold_and_a_bad_walk_setting_is_refused(tmp_path: Path,
                                                                                          capsys) -> None:
    uwb, site, _ = _walk(tmp_path)
    site.write_text(site.read_text() + "\n[anchors_sigma_m]\n" + "".join(f"{a} = 0.3\n" for a in IDS))
    out = tmp_path / "site2.toml"
    assert main(["calib", "site", str(uwb), "--site", str(site), "--out", str(out), "--refine-anchors",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    # One walk at one height over four anchors: the heights move every range by a hair and are held.
    assert res["unresolved_anchor_heights"] and res["unresolved_anchors"] == []
    held = res["unresolved_anchor_heights"]
    p_out = read_site(out).p_anchors_site(list(IDS))
    for a in held:
        assert p_out[IDS.index(a), 2] == pytest.approx(P_ANCHORS[IDS.index(a), 2])
    assert main(["calib", "site", str(uwb), "--site", str(site), "--out", str(tmp_path / "s3.toml"),
                 "--nlos-bias-walk", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "q_m_per_sqrt_s" in err[0]


def test_calib_site_range_scale_writes_a_site_wide_scale_that_localize_applies(tmp_path: Path) -> None:
    """A walk of known height whose ranges read 4 % long: ``--range-scale`` writes ``[range_scale] default`` and
    its sigma; ``localize`` on that site divides it out (the track as good as on the true ranges less the
    offsets); without the flag no scale is written."""
    w = synthetic_walk(shape="lemniscate", duration_s=40.0, anchors=Anchors(IDS, P_ANCHORS), noise_sigma_m=0.01,
                       seed=3, stagger_s=0.0)  # one round at one instant: see tests/fusion/test_fusion_selfcal_scale.py
    m = w.meas
    uwb = tmp_path / "walk.uwb.csv"
    write_uwb_csv(UwbTable.from_arrays(t=m.t_s, anchor=np.array(IDS)[m.anchor_idx],
                                       range_m=1.04 * m.range_m + OFFSETS_M[m.anchor_idx]), uwb)
    site = tmp_path / "site.toml"
    write_site(Site({a: p for a, p in zip(IDS, P_ANCHORS)}, tags={}, extra={}), site)
    site.write_text(site.read_text() + '\n[tags.T]\nheight_m = 1.2\n')
    out, plain = tmp_path / "site2.toml", tmp_path / "site3.toml"
    res = json.loads(run_captured(["calib", "site", str(uwb), "--site", str(site), "--out", str(out), "--json",
                                   "--sigma-m", "0.02", "--range-scale"]))
    assert res["unresolved_range_scale"] is False
    s2 = read_site(out)
    assert set(s2.range_scale) == {"default"} and s2.range_scale["default"] == pytest.approx(1.04, abs=0.01)
    assert 0 < s2.range_scale_sigma["default"] < 0.01
    np.testing.assert_allclose([s2.range_offsets_m[a] for a in IDS], OFFSETS_M, atol=0.05)
    run_captured(["calib", "site", str(uwb), "--site", str(site), "--out", str(plain), "--sigma-m", "0.02"])
    assert read_site(plain).range_scale == {}
    traj, traj_plain = tmp_path / "cal.csv", tmp_path / "plain.csv"
    for s, t in ((out, traj), (plain, traj_plain)):
        run_captured(["localize", str(uwb), "--site", str(s), "--method", "gtsam", "--out", str(t)])
    assert _rmse_2d(traj, w) < 0.03 < _rmse_2d(traj_plain, w)


def test_range_scale_and_anchor_refinement_are_refused_together(tmp_path: Path, capsys) -> None:
    uwb, site, _ = _walk(tmp_path)
    out = tmp_path / "site2.toml"
    assert main(["calib", "site", str(uwb), "--site", str(site), "--out", str(out), "--range-scale",
                 "--refine-anchors"]) == 2
    assert "layout's size" in capsys.readouterr().err and not out.exists()
