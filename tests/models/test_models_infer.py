"""Numpy inference: the plain MLP against torch, the fused stack against the plain MLPs, one row against many."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.infer import FusedStack, Head, MemberStack, Mlp, sigmoid
from models.networks import MlpShape, TorchCascade, build_mlp, mlp_from_torch, torch_from_mlp
from models.synthetic import random_cascade, random_mlp


def _inputs(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(0.5, 25, n), rng.uniform(-105, -75, n), rng.uniform(-115, -78, n)])
    return np.column_stack([x, x[:, 1] - x[:, 2]])


@pytest.mark.parametrize("act", ["sigmoid", "relu", "tanh"])
def test_mlp_matches_torch(act: str) -> None:
    torch.manual_seed(0)
    net = build_mlp(MlpShape(4, 3, 7, act), dtype=torch.float64)
    z = np.random.default_rng(0).normal(size=(200, 4))
    ref = net(torch.from_numpy(z)).detach().numpy()
    out = mlp_from_torch(net).forward(z)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)


def test_torch_from_mlp_round_trip_is_exact() -> None:
    mlp = random_mlp(np.random.default_rng(3), 4, (10, 10), ("sigmoid", "relu"))
    back = mlp_from_torch(torch_from_mlp(mlp))
    for a, b in zip(mlp.weights + mlp.biases, back.weights + back.biases):
        np.testing.assert_array_equal(a, b)


def test_sigmoid_is_stable_at_extremes() -> None:
    z = np.array([-1000.0, -30.0, 0.0, 30.0, 1000.0])
    s = sigmoid(z)
    assert np.all(np.isfinite(s))
    np.testing.assert_allclose(s, [0.0, 1 / (1 + np.exp(30)), 0.5, 1 / (1 + np.exp(-30)), 1.0], rtol=1e-12)


def test_mlp_rejects_inconsistent_layers() -> None:
    w = (np.zeros((4, 5)), np.zeros((6, 1)))
    with pytest.raises(ValueError, match="inputs after a layer"):
        Mlp(weights=w, biases=(np.zeros(5), np.zeros(1)), activations=("relu",))
    with pytest.raises(ValueError, match="unknown activation"):
        Mlp(weights=(np.zeros((4, 5)), np.zeros((5, 1))), biases=(np.zeros(5), np.zeros(1)), activations=("gelu",))
    with pytest.raises(ValueError, match="finite"):
        Mlp(weights=(np.full((4, 1), np.nan),), biases=(np.zeros(1),), activations=())


def _heads(rng: np.random.Generator, n_in: int) -> list[Head]:
    # different depths, activations, ensemble sizes and output widths: everything the fusion has to handle
    return [
        Head(tuple(random_mlp(rng, n_in, (10, 10), ("sigmoid", "sigmoid")) for _ in range(3)),
             np.array([1.0]), np.array([0.0])),
        Head((random_mlp(rng, n_in, (11, 11, 11), ("relu",) * 3),), np.array([0.3]), np.array([-0.07])),
        Head((random_mlp(rng, n_in, (8,), ("tanh",)),), np.array([1.0]), np.array([-2.0])),
        Head(tuple(random_mlp(rng, n_in, (6, 5, 4, 3), ("relu", "tanh", "sigmoid", "relu")) for _ in range(2)),
             np.array([2.0]), np.array([1.0])),
    ]


def _reference(heads: list[Head], x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    z = (x - mean) / std
    return np.column_stack([np.mean([n.forward(z) for n in h.nets], axis=0) * h.out_scale + h.out_offset
                            for h in heads])


@settings(max_examples=25, deadline=None)
@given(n_rows=st.integers(0, 40), n_feat=st.integers(1, 4), seed=st.integers(0, 10_000),
       chunk=st.integers(1, 17))
def test_stacks_equal_separate_networks(n_rows: int, n_feat: int, seed: int, chunk: int) -> None:
    rng = np.random.default_rng(seed)
    heads = _heads(rng, n_feat)
    mean, std = rng.normal(size=n_feat) * 5, rng.uniform(0.5, 3, n_feat)
    x = mean + std * rng.normal(size=(n_rows, n_feat))
    ref = _reference(heads, x, mean, std)
    out = MemberStack(heads, mean, std, dtype=np.float64).forward(x, chunk_rows=chunk)
    assert out.shape == (n_rows, 4) and out.dtype == np.float64
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)
    fused = FusedStack(heads, mean, std, dtype=np.float64)
    fused32 = FusedStack(heads, mean, std)
    for i in range(min(n_rows, 5)):
        np.testing.assert_allclose(fused.forward_one(x[i].tolist()), ref[i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(fused32.forward_one(x[i].tolist()), ref[i], rtol=1e-5, atol=1e-5)


def test_float32_stack_stays_within_1e6_of_float64() -> None:
    rng = np.random.default_rng(5)
    heads = _heads(rng, 4)
    x = _inputs(5000)
    mean, std = x.mean(axis=0), x.std(axis=0)
    out32 = MemberStack(heads, mean, std, dtype=np.float32).forward(x)
    ref = _reference(heads, x, mean, std)
    assert np.max(np.abs(out32 - ref) / np.maximum(1.0, np.abs(ref))) < 1e-6


def test_stacks_reject_wrong_width() -> None:
    rng = np.random.default_rng(0)
    stack = MemberStack(_heads(rng, 4), np.zeros(4), np.ones(4))
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        stack.forward(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="features"):
        FusedStack(_heads(rng, 3), np.zeros(4), np.ones(4))


@pytest.mark.parametrize("combine", ["routed", "mixture"])
@pytest.mark.parametrize("target", ["bias", "range"])
def test_numpy_cascade_matches_torch_within_1e6(combine: str, target: str) -> None:
    model = random_cascade(combine=combine, target=target, seed=2)
    x = _inputs(20_000)
    ref = TorchCascade(model)(torch.from_numpy(x)).numpy()
    for exact, tol in ((False, 1e-6), (True, 1e-12)):
        out = model.predict(x, exact=exact)
        got = np.column_stack([out.p_los, out.range_los_m, out.range_nlos_m, out.sigma_los_m, out.sigma_nlos_m])
        if target == "bias":
            # ranges are raw - bias, formed in float64: float32 networks still give 1e-6 m
            assert np.max(np.abs(got - ref)) < tol
        else:
            # a network that outputs the range itself carries float32's relative precision
            assert np.max(np.abs(got - ref) / np.maximum(1.0, np.abs(ref))) < tol
    assert 0.05 < np.mean(out.is_los) < 0.95  # both branches of eq. (8) are exercised


def test_predict_one_equals_batch() -> None:
    for combine in ("routed", "mixture"):
        model = random_cascade(combine=combine, seed=4)
        x = _inputs(50, seed=7)
        out = model.predict(x, exact=True)
        for i in range(len(x)):
            one = model.predict_one(x[i, 0], x[i, 1], x[i, 2])  # float32 networks
            assert one.p_los == pytest.approx(out.p_los[i], abs=1e-5)
            assert one.range_nlos_m == pytest.approx(out.range_nlos_m[i], abs=1e-6)
            assert one.sigma_los_m == pytest.approx(out.sigma_los_m[i], rel=1e-5)
            if abs(out.p_los[i] - 0.5) > 1e-4:  # eq. (8) routes both the same way
                assert one.range_m == pytest.approx(out.range_m[i], abs=1e-5)
                assert one.sigma_m == pytest.approx(out.sigma_m[i], rel=1e-5)


def test_predict_one_with_a_reduced_feature_set() -> None:
    model = random_cascade(features=("range_m", "rss_dbm"), seed=1)
    x = _inputs(10)[:, :2]
    out = model.predict(x, exact=True)
    one = model.predict_one(float(x[3, 0]), float(x[3, 1]))
    assert one.range_los_m == pytest.approx(out.range_los_m[3], abs=1e-6)
    assert one.p_los == pytest.approx(out.p_los[3], abs=1e-5)
