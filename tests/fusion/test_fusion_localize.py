"""``oluc localize``: synthetic run directories end to end, range baselines, corrected columns, real Hanyang walks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from calib.io.site import Site, TagSpec, write_site
from calib.io.trajectory import Trajectory, read_trajectory, write_trajectory
from calib.io.uwbcsv import write_uwb_csv
from calib.records.measurement import UwbTable
from fusion.baselines import fit_constant_offset, pm_exclusion_mask, tune_pm_threshold
from fusion.estimator import EstimatorOptions
from fusion.estimators import localize
from fusion.localize import measurements_for_tags, site_anchors
from fusion.metrics import score
from fusion.synthetic import synthetic_walk
from fusion.types import Height

OFFSET_M = 0.25


def _run_dir(tmp_path, *, offset_m=0.0, noise=0.05, extra=None, two_tags=False):
    walk = synthetic_walk(shape="rectangle", duration_s=30.0, noise_sigma_m=noise, seed=1)
    m = walk.meas
    ids = np.array(walk.anchors.ids, dtype=object)
    cols = dict(t=m.t_s, anchor=ids[m.anchor_idx], range_m=m.range_m + offset_m,
                true_range_m=m.range_m - np.random.default_rng(0).normal(0, noise, len(m)))
    if two_tags:
        cols = {k: np.concatenate([v, v]) for k, v in cols.items()}
        cols["tag"] = np.array(["T1"] * len(m) + ["T2"] * len(m), dtype=object)
        order = np.argsort(cols["t"], kind="stable")
        cols = {k: v[order] for k, v in cols.items()}
    table = UwbTable.from_arrays(**cols, extra=extra)
    d = tmp_path / "run"
    write_uwb_csv(table, d / "uwb.csv")
    site = Site(anchors=dict(zip(walk.anchors.ids, walk.anchors.p_site)), tags={"T1": TagSpec(1.2)},
                eval_window_s=(1.0, 29.0))
    write_site(site, d / "site.toml")
    write_trajectory(Trajectory(walk.t_truth_s, walk.p_truth_site), d / "truth.csv")
    return d, walk


@pytest.mark.parametrize("method", ["rls", "gtsam", "gtsam-fixed-lag"])
def test_localize_run_dir_end_to_end(tmp_path, capsys, method):
    d, _ = _run_dir(tmp_path)
    out = tmp_path / "traj.csv"
    tum = tmp_path / "traj.tum"
    rc = main(["localize", str(d), "--site", str(d / "site.toml"), "--method", method, "--out", str(out),
               "--tum", str(tum), "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert info["method"] == method and info["tags"][""]["dim"] == 2
    traj = read_trajectory(out)
    assert traj.cov_site is not None and len(tum.read_text().splitlines()) == len(traj)
    np.testing.assert_allclose(traj.p_site[:, 2], 1.2)
    rc = main(["score", str(out), "--truth", str(d / "truth.csv"), "--site", str(d / "site.toml"), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["rmse_2d_m"] < 0.1


def test_offset_baseline_removes_a_constant_bias(tmp_path, capsys):
    d, walk = _run_dir(tmp_path, offset_m=OFFSET_M)
    lab = tmp_path / "lab.uwb.csv"
    ids = np.array(walk.anchors.ids, dtype=object)
    rng = np.random.default_rng(3)
    true_r = rng.uniform(2, 10, 300)
    write_uwb_csv(UwbTable.from_arrays(anchor=ids[np.arange(300) % 3], range_m=true_r + OFFSET_M,
                                       true_range_m=true_r), lab)
    errs = {}
    for name, extra in (("raw", []), ("offset", ["--offset-from", str(lab)])):
        out = tmp_path / f"{name}.csv"
        assert main(["localize", str(d / "uwb.csv"), "--site", str(d / "site.toml"), "--method", "rls",
                     "--out", str(out), *extra]) == 0
        capsys.readouterr()
        errs[name] = score(read_trajectory(out), Trajectory(walk.t_truth_s, walk.p_truth_site)).mean_2d_m
    assert errs["offset"] < 0.5 * errs["raw"]


def test_corrected_columns_and_tags(tmp_path, capsys):
    d, walk = _run_dir(tmp_path, offset_m=OFFSET_M, two_tags=True)
    # A corrector's output: the offset removed, a sigma and p(LoS) per range, as columns of the same file.
    from calib.io.uwbcsv import read_uwb_csv

    t = read_uwb_csv(d / "uwb.csv")
    corrected = t.with_extra(range_corrected_m=[repr(float(v)) for v in t.range_m - OFFSET_M],
                             sigma_corrected_m=["0.05"] * len(t), p_los=["0.9"] * len(t))
    write_uwb_csv(corrected, d / "uwb.csv")
    out = tmp_path / "c.csv"
    assert main(["localize", str(d / "uwb.csv"), "--site", str(d / "site.toml"), "--method", "gtsam",
                 "--corrected", "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info["tags"]) == {"T1", "T2"}
    traj = read_trajectory(out)
    assert traj.tag is not None and set(traj.tag) == {"T1", "T2"}
    truth = Trajectory(walk.t_truth_s, walk.p_truth_site)
    assert score(traj.for_tag("T2"), truth).rmse_2d_m < 0.1


def test_noise_rules_from_class_columns(tmp_path, capsys):
    """Per-class corrector columns: the NLoS rows' bias is only removed by their NLoS regressor."""
    d, walk = _run_dir(tmp_path, noise=0.03)
    from calib.io.uwbcsv import read_uwb_csv

    t = read_uwb_csv(d / "uwb.csv")
    rng = np.random.default_rng(5)
    nlos = rng.random(len(t)) < 0.3
    raw = t.range_m + np.where(nlos, 0.8, 0.0)
    p = np.where(nlos, 0.05, 0.95)

    def col(v):
        return [repr(float(x)) for x in v]

    t = t.with_columns(range_m=raw).with_extra(
        p_los=col(p), range_los_m=col(raw), sigma_los_m=col(np.full(len(t), 0.05)),
        range_nlos_m=col(raw - 0.8), sigma_nlos_m=col(np.full(len(t), 0.1)))
    write_uwb_csv(t, d / "uwb.csv")
    truth = Trajectory(walk.t_truth_s, walk.p_truth_site)
    err = {}
    for name, extra in (("raw", []), ("class", ["--noise", "class"]), ("mixture", ["--noise", "mixture"])):
        out = tmp_path / f"{name}.csv"
        assert main(["localize", str(d / "uwb.csv"), "--site", str(d / "site.toml"), "--method", "gtsam",
                     "--out", str(out), *extra]) == 0
        capsys.readouterr()
        err[name] = score(read_trajectory(out), truth).rmse_2d_m
    assert err["class"] < 0.1 < err["raw"]
    assert err["mixture"] < 0.5 * err["raw"]


def _correction(n, *, sigma, rng):
    from calib.records.correction import ClassRanges, Correction

    r = rng.uniform(2.0, 8.0, n)
    classes = ClassRanges(np.full(n, 0.7), r - 0.1, np.full(n, sigma), r - 0.5, np.full(n, 2 * sigma))
    return Correction(classes.p_los, r - 0.2, np.full(n, 1.5 * sigma), classes)


@pytest.mark.parametrize("noise_rule", [None, "class", "mixture"])
def test_sigma_scale_scales_the_correctors_sigmas_only(noise_rule):
    """sigma_scale multiplies the corrector's sigmas (combined and per class) and leaves ranges, p(LoS) and the
    default sigma of uncorrected ranges alone."""
    from fusion.localize import RangeSource

    rng = np.random.default_rng(4)
    n = 40
    anchors = site_anchors(Site(anchors={"A": np.zeros(3), "B": np.array([5.0, 0, 0])}))
    table = UwbTable.from_arrays(t=np.arange(n) * 0.1, anchor=np.array(["A", "B"] * (n // 2), dtype=object),
                                 range_m=rng.uniform(2.0, 8.0, n))
    corr = _correction(n, sigma=0.04, rng=rng)
    one, three = ([measurements_for_tags(table, anchors, correction=corr, source=RangeSource(
        noise_rule=noise_rule, sigma_scale=k))[0].meas for k in (1.0, 3.0)])
    np.testing.assert_allclose(three.sigma_m, 3.0 * one.sigma_m)
    np.testing.assert_array_equal(three.range_m, one.range_m)
    np.testing.assert_array_equal(three.p_los, one.p_los)
    assert one.classes is not None and three.classes is not None
    np.testing.assert_allclose(three.classes.sigma_los_m, 3.0 * one.classes.sigma_los_m)
    np.testing.assert_allclose(three.classes.sigma_nlos_m, 3.0 * one.classes.sigma_nlos_m)
    if noise_rule is None:
        raw = measurements_for_tags(table, anchors, source=RangeSource(sigma_scale=3.0))[0].meas
        np.testing.assert_array_equal(raw.sigma_m, RangeSource().default_sigma_m)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_sigma_scale_must_be_positive_and_finite(bad):
    from calib.errors import InputError
    from fusion.localize import RangeSource

    with pytest.raises(InputError, match="sigma scale"):
        RangeSource(sigma_scale=bad)


def test_sigma_scale_option(tmp_path, capsys):
    """Without a model ``auto`` is 1; a number is taken as given; a bad value is one line, exit 2."""
    d, _ = _run_dir(tmp_path)
    out = str(tmp_path / "x.csv")
    common = ["localize", str(d), "--site", str(d / "site.toml"), "--out", out, "--json"]
    assert main(common) == 0
    assert json.loads(capsys.readouterr().out)["sigma_scale"] == 1.0
    assert main([*common, "--sigma-scale", "2.5", "--range-column", "range_m"]) == 0
    assert json.loads(capsys.readouterr().out)["sigma_scale"] == 2.5
    with pytest.raises(SystemExit) as exc:
        main([*common, "--sigma-scale", "-1"])
    assert exc.value.code == 2 and "positive" in capsys.readouterr().err


def _run_dir_with_powers(tmp_path):
    from calib.io.uwbcsv import read_uwb_csv

    d, walk = _run_dir(tmp_path)
    t = read_uwb_csv(d / "uwb.csv")
    rng = np.random.default_rng(2)
    rss = -80.0 - 3.0 * rng.random(len(t))
    write_uwb_csv(t.with_columns(rss_dbm=rss, fppl_dbm=rss - rng.uniform(0.5, 9.0, len(t))), d / "uwb.csv")
    return d, walk


def test_sigma_scale_auto_rescales_the_cascade_for_the_smoothers_only(tmp_path, capsys):
    from models.artifact import load_model, save_model
    from models.synthetic import random_cascade

    d, _ = _run_dir_with_powers(tmp_path)
    model = tmp_path / "m.json"
    save_model(random_cascade(seed=1), model)
    ref = load_model(model).reference_sigma_m
    common = ["localize", str(d / "uwb.csv"), "--site", str(d / "site.toml"), "--model", str(model), "--out",
              str(tmp_path / "x.csv"), "--no-covariance", "--json"]
    got = {}
    for method, extra in (("rls", []), ("gtsam", []), ("gtsam-fixed-lag", ["--sigma-m", "0.2"]),
                          ("gtsam", ["--sigma-scale", "1"])):
        assert main([*common, "--method", method, *extra]) == 0
        got[(method, *extra)] = json.loads(capsys.readouterr().out)["sigma_scale"]
    assert got[("rls",)] == 1.0 and got[("gtsam", "--sigma-scale", "1")] == 1.0
    assert got[("gtsam",)] == pytest.approx(0.1 / ref)
    assert got[("gtsam-fixed-lag", "--sigma-m", "0.2")] == pytest.approx(0.2 / ref)


@pytest.mark.slow
def test_model_option_equals_correct_then_corrected_columns(tmp_path, capsys):
    """``--model`` applies the cascade in process; it must give what ``oluc correct`` + ``--corrected`` gives, at
    the sigma scale ``auto`` chose (``--sigma-m`` / the model's reference sigma), and as calibrated with 1."""
    from models.artifact import load_model, save_model
    from models.synthetic import random_cascade

    d, _ = _run_dir_with_powers(tmp_path)
    model = tmp_path / "m.json"
    save_model(random_cascade(seed=1), model)
    a, b, corr = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "corr.uwb.csv"
    common = ["--site", str(d / "site.toml"), "--method", "gtsam", "--no-covariance"]
    k = 0.1 / load_model(model).reference_sigma_m
    assert main(["correct", "--model", str(model), str(d / "uwb.csv"), "--out", str(corr)]) == 0
    for scale, given in (("auto", str(k)), ("1", "1")):
        assert main(["localize", str(d / "uwb.csv"), "--model", str(model), "--out", str(a), *common,
                     "--sigma-scale", scale]) == 0
        assert main(["localize", str(corr), "--corrected", "--out", str(b), *common, "--sigma-scale", given]) == 0
        capsys.readouterr()
        ta, tb = read_trajectory(a), read_trajectory(b)
        np.testing.assert_allclose(ta.p_site, tb.p_site, atol=1e-6)
    raw = tmp_path / "raw.csv"
    assert main(["localize", str(d / "uwb.csv"), "--out", str(raw), *common]) == 0
    assert np.abs(read_trajectory(raw).p_site - ta.p_site).max() > 1e-3


def test_localize_errors_are_one_line_exit_2(tmp_path, capsys):
    d, _ = _run_dir(tmp_path)
    out = str(tmp_path / "x.csv")
    assert main(["localize", str(d), "--site", str(d / "site.toml"), "--model", str(tmp_path / "none.npz"),
                 "--out", out]) == 2
    assert "model file not found" in capsys.readouterr().err
    assert main(["localize", str(d), "--site", str(d / "site.toml"), "--range-column", "nope", "--out", out]) == 2
    assert "nope" in capsys.readouterr().err
    bad_site = tmp_path / "bad.toml"
    write_site(Site(anchors={"Z9": np.zeros(3)}), bad_site)
    assert main(["localize", str(d), "--site", str(bad_site), "--out", out]) == 2
    assert "not in the site file" in capsys.readouterr().err


def test_range_baselines():
    anchor = np.array(["a", "b"] * 50, dtype=object)
    true_r = np.linspace(1, 10, 100)
    r = true_r + np.where(anchor == "a", 0.1, 0.3)
    r[7] = -100.0  # a gross fault is not antenna delay: trimmed from the fit
    off = fit_constant_offset(anchor, r, true_r)
    assert off.anchor_m["a"] == pytest.approx(0.1) and off.anchor_m["b"] == pytest.approx(0.3)
    assert off.n_rows == 99
    assert fit_constant_offset(anchor, r, true_r, trim_m=None).anchor_m["b"] < 0
    np.testing.assert_allclose(off.apply(np.array(["a", "c"], dtype=object), np.array([1.1, 1.2])),
                               [1.0, 1.2 - off.global_m])
    pm = np.array([2.0, 5.0, 7.0, 12.0, np.nan])
    np.testing.assert_array_equal(pm_exclusion_mask(pm), [True, True, False, False, True])
    # midway between the last LoS and the first NLoS value (calib.labelling.baselines.PmThreshold.tune)
    assert tune_pm_threshold(np.array([1.0, 2.0, 3.0, 9.0, 10.0]), np.array([0, 0, 0, 1, 1])) == 6.0


@pytest.mark.data
@pytest.mark.slow
def test_hanyang_walk_beats_the_authors_eskf(hanyang_dir):
    """Raw ranges, 2-D at the tag's height, started from the ranges alone: below the authors' ESKF 2-D RMSE."""
    from calib.importers.hanyang import read_hanyang_dynamic_run

    run = read_hanyang_dynamic_run(hanyang_dir / "Dynamic_measurements" / "LOS" / "Trajectory_B" / "Case_3")
    anchors = site_anchors(run.site)
    (inp,) = measurements_for_tags(run.uwb, anchors)
    from fusion.smoother import SmootherConfig

    eskf = score(run.baselines["ESKF"], run.truth, window_s=run.site.eval_window_s).rmse_2d_m
    assert eskf == pytest.approx(run.reference["ESKF"]["rmse_2d_m"], abs=1e-3)
    h = run.site.tag_height_m("")
    for method in ("rls", "gtsam"):
        options = EstimatorOptions(height=Height(h), smoother=SmootherConfig(covariance=False))
        est = localize(inp.meas, anchors, method=method, options=options)
        s = score(Trajectory(est.t_s, est.p_tag_site), run.truth, window_s=run.site.eval_window_s)
        assert s.rmse_2d_m < eskf, method
