"""ANN fusion baseline on synthetic data: learns a venue's position distortion, and only that venue's."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InputError, ModelError
from fusion.synthetic import path_site
from models.ann_fusion import AnnFusion, AnnFusionConfig, pair_with_truth, train_ann_fusion

CFG = AnnFusionConfig(hidden=(32, 32), epochs=600, max_pairs=400, seed=0)


def _distort(p):
    """A smooth position error field, the kind biased ranges leave in an RLS track."""
    return p + np.column_stack([0.4 * np.sin(p[:, 0] / 2.0), 0.3 * np.cos(p[:, 1] / 1.5), np.zeros(len(p))])


def _err(a, b):
    return float(np.mean(np.linalg.norm(a[:, :2] - b[:, :2], axis=1)))


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 120.0, 0.1)
    truth = np.vstack([path_site("rectangle", t), path_site("lemniscate", t)])
    est = _distort(truth) + rng.normal(0, 0.03, truth.shape) * [1, 1, 0]
    return train_ann_fusion(est, truth, config=CFG)


def test_learns_the_venue_walks(trained):
    rng = np.random.default_rng(1)
    truth = path_site("rectangle", np.arange(0.0, 60.0, 0.1) + 3.7)  # a repeat of a trained walk
    est = _distort(truth) + rng.normal(0, 0.03, truth.shape) * [1, 1, 0]
    out = trained.predict(est)
    assert out.shape == est.shape
    assert _err(out, truth) < 0.4 * _err(est, truth)
    np.testing.assert_array_equal(out[:, 2], est[:, 2])


def test_unseen_walk_gains_less_than_seen(trained):
    """Outside the trained walks the correction is extrapolated: less of the error goes (the paper's point)."""
    seen = path_site("lemniscate", np.arange(0.0, 60.0, 0.1) + 1.3)
    unseen = path_site("circle", np.arange(0.0, 60.0, 0.1), center_xy=(1.0, 10.0), size_m=4.0)
    gain = [_err(trained.predict(_distort(p)), p) / _err(_distort(p), p) for p in (seen, unseen)]
    assert np.all(np.isfinite(gain))
    assert gain[1] > gain[0]


def test_numpy_inference_matches_torch_and_round_trips(trained, tmp_path):
    import torch

    p = np.array([[3.0, 4.0, 1.2], [9.0, 1.0, 1.2]])
    h = torch.from_numpy((p[:, :2] - trained.x_mean_m) / trained.x_scale_m)
    for i, (w, b) in enumerate(zip(trained.weights, trained.biases)):
        h = h @ torch.from_numpy(w) + torch.from_numpy(b)
        if i < len(trained.weights) - 1:
            h = torch.tanh(h)
    np.testing.assert_allclose(trained.correction_m(p), h.numpy() * trained.y_scale_m, rtol=1e-12)
    path = tmp_path / "fusion.npz"
    trained.save(path)
    again = AnnFusion.load(path)
    np.testing.assert_array_equal(again.predict(p), trained.predict(p))
    bad = tmp_path / "bad.npz"
    np.savez(bad, format=np.array("something-else"))
    with pytest.raises(ModelError):
        AnnFusion.load(bad)


def test_training_is_deterministic_and_validates():
    rng = np.random.default_rng(2)
    truth = path_site("rectangle", np.arange(0.0, 30.0, 0.1))
    est = _distort(truth) + rng.normal(0, 0.03, truth.shape)
    cfg = AnnFusionConfig(hidden=(8,), epochs=50, seed=3)
    a, b = train_ann_fusion(est, truth, config=cfg), train_ann_fusion(est, truth, config=cfg)
    np.testing.assert_array_equal(a.predict(est), b.predict(est))
    with pytest.raises(InputError):
        train_ann_fusion(est[:5], truth[:5], config=cfg)
    with pytest.raises(InputError):
        AnnFusionConfig(hidden=())


def test_pair_with_truth_keeps_the_truth_span():
    t_truth = np.array([1.0, 2.0, 3.0])
    p_truth = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    est, tr = pair_with_truth(np.array([0.5, 1.5, 2.5, 3.5]), np.zeros((4, 3)), t_truth, p_truth)
    assert len(est) == 2
    np.testing.assert_allclose(tr[:, 0], [0.5, 1.5])
