"""The estimator interface: the registry, the one result type, the one height value and the streaming forms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from calib.errors import ConfigError, InputError
from fusion import estimators
from fusion.estimator import EstimatorOptions, StreamingEstimator, Track, choose_height, no_stream
from fusion.estimators import ESTIMATORS, METHODS, get_estimator, localize
from fusion.multilateration import Fix
from fusion.rls import Rls, RlsConfig
from fusion.smoother import SmootherConfig, smooth_fixed_lag
from fusion.synthetic import DEFAULT_ANCHORS, synthetic_walk
from fusion.types import Anchors, Height, HeightProfile, RangeMeasurements, group_epochs

FAST = EstimatorOptions(height=Height(1.2), smoother=SmootherConfig(covariance=False))


@pytest.fixture(scope="module")
def walk():
    return synthetic_walk(shape="rectangle", duration_s=8.0, noise_sigma_m=0.05, seed=1)


@pytest.mark.parametrize("method", METHODS)
def test_every_registered_estimator_gives_a_track_near_the_truth(walk, method):
    track = localize(walk.meas, walk.anchors, method=method, options=FAST)
    assert isinstance(track, Track) and track.method == method
    assert track.p_tag_site.shape == (len(track), 3) and len(track) > 10
    np.testing.assert_allclose(track.p_tag_site[:, 2], 1.2)  # 2-D at the one height
    truth = np.column_stack([np.interp(track.t_s, walk.t_truth_s, walk.p_truth_site[:, k]) for k in range(2)])
    assert np.sqrt(np.mean(np.sum((track.p_tag_site[:, :2] - truth) ** 2, axis=1))) < 0.3
    assert track.fix is not None and track.info


def test_the_rls_track_reports_what_rls_run_does(walk):
    track = localize(walk.meas, walk.anchors, method="rls", options=FAST)
    res = Rls(walk.anchors, config=RlsConfig(height_m=1.2)).run(walk.meas, fix=track.fix)
    np.testing.assert_array_equal(track.p_tag_site, res.estimate.p_site)
    np.testing.assert_array_equal(track.accepted, res.accepted)
    assert track.info["rejected"] == res.rejected


def test_unknown_method_and_self_calibration_elsewhere_are_errors(walk):
    with pytest.raises(ConfigError, match="unknown method 'kalman'"):
        get_estimator("kalman")
    from fusion.selfcal import SelfCalPrior

    prior = SelfCalPrior(offset_sigma_m=np.full(len(walk.anchors), 0.5), anchor_sigma_m=np.full(len(walk.anchors), 0.02))
    with pytest.raises(InputError, match="self-calibration needs the batch smoother"):
        localize(walk.meas, walk.anchors, method="rls", options=EstimatorOptions(self_calibration=prior))
    with pytest.raises(ConfigError, match="no streaming form"):
        get_estimator("gtsam").stream(walk.anchors, FAST)
    with pytest.raises(InputError, match="no usable ranges"):
        localize(walk.meas.select(np.zeros(len(walk.meas), dtype=bool)), walk.anchors)


@dataclass(frozen=True)
class _FirstFix:
    """A toy estimator: the start fix, held. Registering it is all it takes to localize with it."""

    name: str = "first-fix"
    self_calibrates: bool = False

    def batch(self, meas: RangeMeasurements, anchors: Anchors, options: EstimatorOptions, fix: Fix) -> Track:
        return Track(self.name, np.array([fix.t_s]), fix.p_site[None, :], None, fix=fix)

    def stream(self, anchors: Anchors, options: EstimatorOptions) -> StreamingEstimator:
        raise no_stream(self.name)


def test_a_new_estimator_is_one_class_and_one_registry_entry(walk, monkeypatch):
    monkeypatch.setattr(estimators, "ESTIMATORS", {**ESTIMATORS, "first-fix": _FirstFix()})
    track = localize(walk.meas, walk.anchors, method="first-fix", options=FAST)
    assert track.method == "first-fix" and len(track) == 1 and track.p_tag_site[0, 2] == pytest.approx(1.2)


def test_choose_height_is_the_one_2d_decision():
    assert not choose_height("auto").planar
    assert choose_height("auto", site_height_m=1.1).at(5.0) == 1.1
    assert choose_height("auto", site_height_m=1.1, height_m=0.9).at(5.0) == 0.9  # the given height wins
    assert choose_height("3", site_height_m=1.1, height_m=0.9).dim == 3
    profile = HeightProfile(np.array([0.0, 10.0]), np.array([1.0, 2.0]))
    h = choose_height("2", site_height_m=1.1, profile=profile)
    assert h.at(5.0) == pytest.approx(1.5) and h.at_many(np.array([0.0, 10.0])).tolist() == [1.0, 2.0]
    with pytest.raises(ConfigError, match=r"\[tags.T7\] height_m") as exc:
        choose_height("2", tag="T7", site_path="site.toml")
    assert "site.toml" in str(exc.value)
    with pytest.raises(InputError):
        Height(float("nan"))


def test_the_configs_height_is_the_options_height():
    profile = HeightProfile(np.array([0.0, 1.0]), np.array([1.0, 1.5]))
    opts = EstimatorOptions(height=Height(2.0, profile), rls=RlsConfig(height_m=9.0))
    assert opts.rls_config().height.at(1.0) == 1.5 and opts.smoother_config().height.profile is profile
    assert RlsConfig().height.dim == 3 and SmootherConfig(height_m=1.0).height.planar


def test_rls_stream_follows_a_height_profile():
    """The streaming form honours a height profile as the batch one does (2-D at z(t))."""
    walk = synthetic_walk(shape="line", duration_s=4.0, anchors=DEFAULT_ANCHORS, seed=2)
    profile = HeightProfile(np.array([0.0, 4.0]), np.array([1.0, 1.4]))
    stream = get_estimator("rls").stream(walk.anchors, EstimatorOptions(height=Height(profile=profile)))
    m = walk.meas
    out = [stream.update(float(m.t_s[k]), int(m.anchor_idx[k]), float(m.range_m[k]), float(m.sigma_m[k]))
           for k in range(len(m))]
    got = [e for e in out if e is not None]
    assert got and all(e.p_tag_site[2] == pytest.approx(profile.at(e.t_s)) for e in got)
    assert all(e.cov_site.shape == (3, 3) and e.cov_site[2, 2] == 0.0 for e in got)


def test_fixed_lag_stream_makes_the_offline_epochs(walk):
    """Started from a prior, one range at a time, the streaming smoother closes the epochs group_epochs forms."""
    opts = EstimatorOptions(height=Height(1.2))
    m = walk.meas
    offline = smooth_fixed_lag(m, walk.anchors, config=opts.smoother_config(),
                               fix=estimators.start_fix(m, walk.anchors, opts))
    epochs = group_epochs(m.t_s, m.anchor_idx, epoch_s=opts.smoother.epoch_s)
    assert len(offline.estimate) <= len(epochs)
    stream = get_estimator("gtsam-fixed-lag").stream(walk.anchors, opts)
    prior = None
    times = []
    for k in range(len(m)):
        if prior is None:
            from fusion.estimator import StreamFix

            prior = StreamFix(float(m.t_s[k]), offline.fix.p_site, None)
        est = stream.update(float(m.t_s[k]), int(m.anchor_idx[k]), float(m.range_m[k]), float(m.sigma_m[k]), prior)
        if est is not None:
            times.append(est.t_s)
    # every anchor answers in each round, so each epoch closes at its last range: the same epoch times
    np.testing.assert_allclose(times, epochs.t_s[: len(times)], atol=1e-12)
    assert len(times) == len(epochs)
