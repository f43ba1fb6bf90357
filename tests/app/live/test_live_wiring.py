"""The live path on fusion's RLS and smoother: one range at a time must give what the offline run gives from the
same start."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
from live_support import TAG_HEIGHT_M, make_site, synthetic_walk

from app.cli import main
from app.live.pipeline import PassThroughCorrector, RangeMeasurement
from app.live.wiring import (
    CascadeCorrector,
    LiveEstimator,
    estimator_factory,
    live_sigma_scale,
    load_corrector,
    smoother_factory,
)
from calib.errors import InputError, ModelError
from calib.io.recording import RecordingWriter
from calib.io.site import TagSpec
from calib.io.trajectory import Trajectory, read_trajectory
from fusion import streaming
from fusion.localize import site_anchors
from fusion.metrics import score
from fusion.multilateration import initial_fix
from fusion.rls import Rls, RlsConfig
from fusion.smoother import FixedLagSmoother, SmootherConfig, smooth_fixed_lag
from fusion.types import RangeMeasurements
from models.artifact import save_model
from models.synthetic import random_cascade


def _measurements(site, walk):
    ids = site.anchor_ids()
    out = []
    for raw, t in zip(walk.lines, walk.line_t_s):
        _, _, a, r, *_ = raw.split(b"*")[0].decode().split(",")
        out.append(RangeMeasurement(float(t), a, site.anchors[a], float(r), 0.1, 1.0))
    return out, ids


def _table(meas, ids) -> RangeMeasurements:
    return RangeMeasurements.create(t_s=[m.t_host_s for m in meas], anchor_idx=[ids.index(m.anchor) for m in meas],
                                    range_m=[m.range_m for m in meas], sigma_m=[m.sigma_m for m in meas])


def _first_round_fix(site, meas, ids, n_round: int):
    t = [m.t_host_s for m in meas[:n_round]]
    return initial_fix(_table(meas[:n_round], ids), site_anchors(site), height_m=TAG_HEIGHT_M,
                       window_s=t[-1] - t[0])


def test_live_rls_starts_from_the_first_round_and_matches_the_offline_run_range_for_range(tmp_path):
    site = make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=0.5, seed=4)
    meas, ids = _measurements(site, walk)
    live = estimator_factory(site)("T1")
    got = [live.update(m) for m in meas]
    # The fix is taken over the first round (3 anchors, 3 ranges) and handed over at the range that completes the
    # next one: 5 ranges without an estimate, then one per range.
    n_start = sum(e is None for e in got)
    assert n_start == 5 and all(e is None for e in got[:n_start])

    rls = Rls(site_anchors(site), config=RlsConfig(height_m=TAG_HEIGHT_M, output_epoch_s=0.0))
    offline = rls.run(_table(meas, ids), fix=_first_round_fix(site, meas, ids, 3))
    live_p = np.array([e.p_tag_site for e in got[n_start:]])
    np.testing.assert_allclose(live_p, offline.estimate.p_site[n_start:], atol=1e-9)
    np.testing.assert_allclose([e.t_host_s for e in got[n_start:]], [m.t_host_s for m in meas[n_start:]])
    cov = np.array([e.cov_site for e in got[n_start:]])
    assert np.all(cov[:, :2] > 0) and np.all(cov[:, 2] == 0)  # 2-D at the site's tag height


def test_live_rls_hands_the_fix_over_at_the_same_range_however_slow_the_fix_is(tmp_path, monkeypatch):
    site = make_site(tmp_path / "site.toml")
    meas, _ = _measurements(site, synthetic_walk(minutes=0.05, seed=2))
    fast = [estimator_factory(site)("T1").update(m) for m in meas]

    def slow_fix(*args, **kwargs):
        time.sleep(0.3)  # far longer than the whole walk takes to feed
        return initial_fix(*args, **kwargs)

    monkeypatch.setattr(streaming, "initial_fix", slow_fix)
    slow = [estimator_factory(site)("T1").update(m) for m in meas]
    assert [e is None for e in slow] == [e is None for e in fast]
    np.testing.assert_array_equal([e.p_tag_site for e in slow if e], [e.p_tag_site for e in fast if e])


def test_live_rls_starts_on_a_round_with_an_anchor_missing():
    from calib.io.site import Site

    anchors = {"A1": (0.0, 0.0, 2.0), "A2": (8.0, 0.0, 2.2), "A3": (4.0, 7.0, 2.1), "A4": (0.0, 7.0, 2.0)}
    site = Site({a: np.array(p) for a, p in anchors.items()}, tags={"T1": TagSpec(TAG_HEIGHT_M)})
    walk = synthetic_walk(minutes=0.05, anchors={a: anchors[a] for a in ("A1", "A2", "A3")}, seed=3)
    meas, _ = _measurements(site, walk)
    live = estimator_factory(site)("T1")
    got = [live.update(m) for m in meas]
    # A4 never answers: the round is complete when A1 answers again (the 4th range), and the fix, over those 4
    # ranges from 3 anchors, is handed over a round of 3 ranges later.
    assert sum(e is None for e in got) == 6 and got[6] is not None


def test_live_smoother_starts_as_offline_and_matches_the_offline_fixed_lag_run_epoch_for_epoch(tmp_path):
    """The live smoother starts from the multilateration of its first second of ranges, as ``oluc localize
    --method gtsam-fixed-lag`` starts the same smoother (not from the RLS's first-round estimate, which put a hall-8
    tag 14 m off for 9 s), and then gives the offline run's estimates epoch for epoch."""
    site = make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=0.2, seed=6)
    meas, ids = _measurements(site, walk)
    rls, live = estimator_factory(site)("T1"), smoother_factory(site)("T1")
    got, priors = [], []
    for m in meas:
        prior = rls.update(m)
        priors.append(prior)
        if (e := live.update(m, prior)) is not None:
            got.append(e)
    offline = smooth_fixed_lag(_table(meas, ids), site_anchors(site), config=SmootherConfig(height_m=TAG_HEIGHT_M))
    # One estimate per round of 3 ranges, every round included: the ranges before the RLS started are caught up,
    # and the last round closes as soon as its third anchor answers.
    assert len(offline.estimate) == len(walk.t_s) and len(got) == len(walk.t_s)
    np.testing.assert_allclose([e.t_host_s for e in got], offline.estimate.t_s, atol=1e-12)
    np.testing.assert_allclose([e.p_tag_site for e in got], offline.estimate.p_site, atol=1e-9)


class _CountingSmoother(FixedLagSmoother):
    updates = 0
    fail_at: int | None = None

    def update(self, *args, **kwargs):
        type(self).updates += 1
        if type(self).updates == type(self).fail_at:
            raise RuntimeError("Indeterminant linear system detected\nmore")
        return super().update(*args, **kwargs)


def test_live_smoother_catches_up_a_backlog_one_epoch_per_range_and_restarts_after_a_failure(tmp_path, monkeypatch):
    site = make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=0.1, seed=7)
    meas, _ = _measurements(site, walk)
    rls = estimator_factory(site)("T1")
    priors = [rls.update(m) for m in meas]
    monkeypatch.setattr(streaming, "FixedLagSmoother", _CountingSmoother)
    _CountingSmoother.updates, _CountingSmoother.fail_at = 0, None
    live = smoother_factory(site)("T1")
    # No prior for the first 0.6 s (18 ranges, 6 rounds), as when the RLS starts late: they wait in the backlog.
    n_wait = 18
    out = []
    for k, (m, prior) in enumerate(zip(meas, priors)):
        before = _CountingSmoother.updates
        e = live.update(m, prior if k >= n_wait else None)
        assert _CountingSmoother.updates - before <= 1  # never more than one smoother update per range
        out.append(e)
    got = [e for e in out if e is not None]
    assert all(e is None for e in out[:n_wait]) and len(got) == len(walk.t_s)  # every round, the waiting ones too
    np.testing.assert_allclose([e.t_host_s for e in got], walk.t_s + 0.003, atol=1e-9)

    # A failed update: that epoch is lost, the smoother starts afresh from the next prior and goes on.
    _CountingSmoother.updates, _CountingSmoother.fail_at = 0, 10
    live = smoother_factory(site)("T1")
    got = [e for m, prior in zip(meas, priors) if (e := live.update(m, prior)) is not None]
    assert len(got) == len(walk.t_s) - 1
    assert np.linalg.norm(got[-1].p_tag_site - walk.p_site[-1]) < 0.2


def test_live_rls_start_waits_for_enough_anchors():
    from calib.io.site import Site

    site = Site({"A1": np.array([0.0, 0.0, 2.0]), "A2": np.array([8.0, 0.0, 2.0]),
                 "A3": np.array([4.0, 7.0, 2.0])})
    live = estimator_factory(site)("T1")
    assert isinstance(live, LiveEstimator)
    # Two anchors only, for two seconds: a 3-D fix needs more, so no estimate and a bounded buffer.
    for k in range(200):
        assert live.update(RangeMeasurement(0.01 * k, "A1" if k % 2 else "A2",
                                            site.anchors["A1" if k % 2 else "A2"], 4.0, 0.1, 1.0)) is None


def test_load_corrector(tmp_path):
    assert isinstance(load_corrector("raw"), PassThroughCorrector)
    with pytest.raises(InputError, match="no such model file"):
        load_corrector("/nonexistent/model.json")
    save_model(random_cascade(seed=3), tmp_path / "m.json")
    corr = load_corrector(str(tmp_path / "m.json"))
    assert isinstance(corr, CascadeCorrector) and corr.name == "m.json"
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ModelError, match="bad.json"):
        load_corrector(str(tmp_path / "bad.json"))


def test_replay_with_a_model_file_corrects_every_range(tmp_path, capsys, caplog):
    make_site(tmp_path / "site.toml")
    save_model(random_cascade(seed=4), tmp_path / "model.json")
    walk = synthetic_walk(minutes=0.2, seed=8)
    with RecordingWriter(tmp_path / "walk.uwb.log") as w:
        for raw, t in zip(walk.lines, walk.line_t_s):
            w.write(500.0 + t, raw + b"\r")
        w.write(600.0, b"from: A1\t Range: 3.10 m\t RX power: -80.00 dBm")  # no FP power: the model cannot
    assert main(["replay", str(tmp_path / "walk.uwb.log"), "--site", str(tmp_path / "site.toml"),
                 "--model", str(tmp_path / "model.json"), "--speed", "inf", "--no-viewer", "--json"]) == 0
    captured = capsys.readouterr()
    s = json.loads(captured.out)["tags"]["T1"]
    assert s["good"] == len(walk.lines) + 1 and s["uncorrectable"] == 1
    assert s["estimates"] == len(walk.lines) - 5 and 0.0 <= s["nlos_share_total"] <= 1.0
    assert any("cannot correct" in r.getMessage() for r in caplog.records)  # said once, not per line


def test_replay_on_the_app_estimator_tracks_a_real_time_walk(tmp_path, capsys):
    make_site(tmp_path / "site.toml")
    walk = synthetic_walk(minutes=1.0, seed=5)
    with RecordingWriter(tmp_path / "walk.uwb.log") as w:
        for raw, t in zip(walk.lines, walk.line_t_s):
            w.write(500.0 + t, raw + b"\r")
    assert main(["replay", str(tmp_path / "walk.uwb.log"), "--site", str(tmp_path / "site.toml"), "--model", "raw",
                 "--speed", "inf", "--no-viewer", "--out", str(tmp_path / "walk.csv"), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)["tags"]["T1"]
    # Every range after the start (two rounds less one range) gives an RLS estimate; --out holds the smoother's, one
    # per round of ranges, every round.
    assert stats["good"] == 1800 and stats["estimates"] == 1800 - 5 and stats["smoothed"] == 600
    est = read_trajectory(tmp_path / "walk.csv")
    assert len(est) == stats["smoothed"]
    s = score(est, Trajectory(walk.t_s + 500.0, walk.p_site))
    # The last round's time (its ranges' mean) lies 3 ms past the last truth sample: outside the scored span.
    assert s.n == len(est) - 1 and s.rmse_2d_m < 0.1


def test_cascade_corrector_one_reading_equals_the_batch_path():
    corr = CascadeCorrector(random_cascade(seed=2))
    rng = np.random.default_rng(1)
    r, rss = rng.uniform(1, 10, 20), rng.uniform(-90, -75, 20)
    fppl = rss - rng.uniform(0, 10, 20)
    fppl[3] = np.nan  # a DW1000Ranging line without FP power
    a = np.array(["A1"] * 20, dtype=object)
    batch = corr.correct(anchor=a, measured={"range_m": r, "rss_dbm": rss, "fppl_dbm": fppl})
    one = [corr.correct(anchor=a[i:i + 1], measured={"range_m": r[i:i + 1], "rss_dbm": rss[i:i + 1],
                                                     "fppl_dbm": fppl[i:i + 1]})
           for i in range(20)]
    for field in ("p_los", "range_m", "sigma_m"):
        got = np.array([getattr(c, field)[0] for c in one])
        np.testing.assert_allclose(got, getattr(batch, field), rtol=1e-5, atol=1e-6, equal_nan=True)
    assert np.isnan(batch.range_m[3]) and np.isfinite(np.delete(batch.range_m, 3)).all()
    assert ((batch.p_los[np.isfinite(batch.p_los)] >= 0) & (batch.p_los[np.isfinite(batch.p_los)] <= 1)).all()


def test_pipeline_runs_the_cascade_then_the_rls(tmp_path):
    import queue

    from app.live.pipeline import TagPipeline
    from app.live.serial_reader import ReceivedLine

    site = make_site(tmp_path / "site.toml")
    factory = estimator_factory(site)
    p = TagPipeline("T1", queue.Queue(), site=site, corrector=CascadeCorrector(random_cascade(seed=2)),
                    estimator=factory("T1"), raw_estimator=factory("T1"), smoother=smoother_factory(site)("T1"))
    walk = synthetic_walk(minutes=0.1)
    ups = [p.process(ReceivedLine("T1", float(t), 0.0, raw)) for raw, t in zip(walk.lines, walk.line_t_s)]
    assert all(u is not None for u in ups)
    s = p.stats()
    assert s.good == len(walk.lines) and s.uncorrectable == 0 and s.estimates == len(walk.lines) - 5
    assert s.smoothed > 0 and 0.0 <= s.nlos_share_total <= 1.0
    # The corrected ranges are the cascade's, not the raw ones.
    assert any(abs(u.range_m - u.reading.range_m) > 1e-6 for u in ups)


def test_the_live_smoother_takes_the_cascades_sigmas_at_the_raw_ranges_level_as_localize_does(tmp_path):
    """``oluc localize --sigma-scale auto`` (the default with a model) hands its smoothers the cascade's sigmas
    times raw sigma / the cascade's reference LoS sigma; the live smoother must do the same, or the live track and
    ``localize``'s part ways (issue 16: live within 10 % of localize); the RLS keeps the calibrated sigmas."""
    cascade = random_cascade(seed=0)
    # calibrated tighter than the raw ranges' 0.1 m, as on Hanyang
    cascade.regressors["los"] = dataclasses.replace(cascade.regressors["los"], sigma_m=0.04)
    k = live_sigma_scale(CascadeCorrector(cascade))
    assert k == pytest.approx(0.1 / cascade.reference_sigma_m) and k != 1.0
    assert live_sigma_scale(PassThroughCorrector()) == 1.0
    site = make_site(tmp_path / "site.toml")
    got: list[float] = []

    class _Stream:
        def update(self, t_s, anchor_idx, range_m, sigma_m, start=None):  # type: ignore[no-untyped-def]
            got.append(sigma_m)

    est = smoother_factory(site, sigma_scale=k)("T1")
    est.stream = _Stream()  # type: ignore[assignment]
    a1 = next(iter(site.anchors))
    est.update(RangeMeasurement(1.0, a1, site.anchors[a1], 3.0, 0.05, 1.0))
    assert got == [pytest.approx(0.05 * k)]
    rls = estimator_factory(site)("T1")
    assert rls._sigma_scale == 1.0
