"""The C inference kernel (models.native) against the numpy paths: same outputs to 1e-6, NaN rows, fallback."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models import native
from models.cascade import CascadeModel
from models.infer import Head
from models.synthetic import random_cascade, random_mlp

LIB = native.load_library()
needs_cc = pytest.mark.skipif(LIB is None, reason="no C compiler: the numpy path is the only one")
NAMES = ("p_los", "range_los_m", "sigma_los_m", "range_nlos_m", "sigma_nlos_m", "range_routed_m",
         "sigma_routed_m", "range_mix_m", "sigma_mix_m")


def _x(model: CascadeModel, n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    raw = np.column_stack([rng.uniform(0.5, 25, n), rng.uniform(-105, -75, n), rng.uniform(-115, -78, n)])
    allf = np.column_stack([raw, raw[:, 1] - raw[:, 2]])
    return allf[:, [("range_m", "rss_dbm", "fppl_dbm", "pm_db").index(f) for f in model.features]]


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)))) if len(b) else 0.0


@needs_cc
@pytest.mark.parametrize("combine", ["routed", "mixture"])
@pytest.mark.parametrize("target", ["bias", "range"])
@pytest.mark.parametrize("features", [("range_m", "rss_dbm", "fppl_dbm", "pm_db"), ("range_m", "pm_db"),
                                      ("range_m",)])
def test_kernel_matches_numpy_float32_and_float64(combine, target, features):
    model = random_cascade(features=features, combine=combine, target=target, seed=3, lanann_members=2)
    assert model.native is not None
    x = _x(model, 3001)  # not a multiple of the kernel's block of rows
    fast, f32, f64 = model.predict(x), model._predict_numpy(x, exact=False), model.predict(x, exact=True)
    for name in NAMES:
        got = getattr(fast, name)
        assert got.shape == (3001,) and got.dtype == np.float64
        # float32 networks either way: both within about 1e-6 of float64 and of each other
        assert _rel(got, getattr(f64, name)) < 2e-6, name
        assert _rel(got, getattr(f32, name)) < 2e-6, name
    np.testing.assert_array_equal(fast.is_los, fast.p_los >= model.p_threshold)


@needs_cc
def test_kernel_gives_nan_rows_where_a_feature_is_missing():
    model = random_cascade(seed=4)
    x = _x(model, 40)
    x[3, 1] = np.nan
    x[17, 0] = np.inf
    fast, ref = model.predict(x), model._predict_numpy(x, exact=False)
    for name in NAMES:
        a, b = getattr(fast, name), getattr(ref, name)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        assert np.isnan(a[[3, 17]]).all() and not np.isnan(np.delete(a, [3, 17])).any()
    assert len(model.predict(x[:0]).p_los) == 0


@needs_cc
@pytest.mark.parametrize("combine", ["routed", "mixture"])
def test_one_measurement_matches_batched_and_numpy_one_row(combine):
    model = random_cascade(combine=combine, target="bias", seed=5)
    raw = np.column_stack([np.linspace(0.5, 25, 50), np.linspace(-105, -75, 50), np.linspace(-115, -78, 50)])
    x = np.column_stack([raw, raw[:, 1] - raw[:, 2]])
    batch = model.predict(x)
    for i, (r, s, f) in enumerate(raw.tolist()):
        one = model.predict_one(r, s, f)
        ref = model._predict_one_numpy(r, s, f)
        np.testing.assert_allclose(one, ref, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(one, [batch.p_los[i], batch.range_m[i], batch.sigma_m[i], batch.range_los_m[i],
                                         batch.sigma_los_m[i], batch.range_nlos_m[i], batch.sigma_nlos_m[i]],
                                   rtol=1e-6, atol=1e-6)
    assert all(np.isnan(model.predict_one(5.0, float("nan"), -90.0)))


@needs_cc
def test_unused_powers_may_be_nan_for_a_range_only_model():
    model = random_cascade(features=("range_m",), seed=6)
    one = model.predict_one(7.5)
    np.testing.assert_allclose(one, model._predict_one_numpy(7.5), rtol=1e-6, atol=1e-6)


@needs_cc
def test_a_layer_wider_than_the_kernel_falls_back_to_numpy():
    rng = np.random.default_rng(0)
    wide = random_mlp(rng, 4, (200,), ("relu",))
    model = random_cascade(seed=7)
    heads = model._heads()
    heads[2] = Head((wide,), heads[2].out_scale, heads[2].out_offset)
    with pytest.raises(ValueError, match="limits"):
        native.NativeCascade(LIB, heads, model.standardizer.mean, model.standardizer.std, features=model.features,
                             bias=(True, True), p_threshold=0.5, mixture=False)


def test_switched_off_the_numpy_path_runs(monkeypatch):
    monkeypatch.setenv("OLUC_NATIVE", "0")
    native.load_library.cache_clear()
    try:
        assert native.load_library() is None
        model = random_cascade(seed=8)
        assert model.native is None
        x = _x(model, 100)
        np.testing.assert_array_equal(model.predict(x).p_los, model._predict_numpy(x, exact=False).p_los)
        assert model.predict_one(3.0, -90.0, -95.0) == model._predict_one_numpy(3.0, -90.0, -95.0)
    finally:
        monkeypatch.undo()
        native.load_library.cache_clear()


@needs_cc
def test_build_goes_to_the_cache_folder_once(monkeypatch, tmp_path):
    monkeypatch.setenv("OLUC_CACHE_DIR", str(tmp_path / "cache"))
    native.load_library.cache_clear()
    try:
        assert native.load_library() is not None
        built = list((tmp_path / "cache").glob("oluc_kernel_*.so"))
        assert len(built) == 1 and not list((tmp_path / "cache").glob("*.tmp*"))
        native.load_library.cache_clear()
        mtime = built[0].stat().st_mtime_ns
        assert native.load_library() is not None and built[0].stat().st_mtime_ns == mtime  # reused, not rebuilt
    finally:
        monkeypatch.undo()
        native.load_library.cache_clear()


def test_a_model_that_ran_on_the_kernel_still_pickles():
    import pickle

    model = random_cascade(seed=9)
    first = model.predict_one(4.0, -88.0, -93.0)
    copy = pickle.loads(pickle.dumps(model))
    assert "native" not in copy.__dict__
    assert copy.predict_one(4.0, -88.0, -93.0) == first


@needs_cc
def test_one_measurement_through_the_extension_equals_the_ctypes_call():
    from models.cascade import Corrected

    model = random_cascade(seed=10)
    assert native.load_one_module() is not None, "the CPython extension should build where the kernel does"
    for args in ((4.0, -88.0, -93.0), (12.5, -101.0, -110.0), (0.3, -70.0, -71.0), (4.0, math.nan, -93.0)):
        got = model.predict_one(*args)
        assert type(got) is Corrected
        ref = Corrected._make(model.native.forward_one(*args))
        np.testing.assert_array_equal(np.array(got), np.array(ref))
    with pytest.raises(TypeError):
        native.load_one_module().one(0, 1, tuple, 1.0, 2.0, 3.0)  # no model at address 0


@needs_cc
def test_without_the_extension_the_ctypes_call_builds_the_same_result(monkeypatch):
    from models.cascade import Corrected

    model = random_cascade(seed=10)
    args = (12.5, -101.0, -110.0)
    with_extension = model.native.bind_one(Corrected)(*args)
    monkeypatch.setattr(native, "load_one_module", lambda: None)
    got = model.native.bind_one(Corrected)(*args)
    assert type(got) is Corrected and got == with_extension


def _probe(lib, acts: tuple[str, str, str]) -> native.NativeCascade:
    """A kernel model whose LoS range, NLoS range and log LoS sigma are acts[0..2] of range_m itself (one unit,
    weights 1, biases 0): the kernel's activation functions, one row per input value."""
    from models.infer import Mlp

    def head(act: str) -> Head:
        net = Mlp(weights=(np.ones((1, 1)), np.ones((1, 1))), biases=(np.zeros(1), np.zeros(1)), activations=(act,))
        return Head((net,), np.ones(1), np.zeros(1))

    heads = [head("relu"), head(acts[0]), head(acts[1]), head(acts[2]), head("relu")]
    return native.NativeCascade(lib, heads, np.zeros(1), np.ones(1), features=("range_m",), bias=(False, False),
                                p_threshold=0.5, mixture=False)


@needs_cc
def test_kernel_activations_stay_within_their_error_bounds():
    z = np.concatenate([np.linspace(-30.0, 30.0, 60_001), [-1e4, -100.0, -88.5, -87.5, 87.5, 88.5, 100.0, 1e4],
                        [0.0, -0.0, 1e-30, -1e-30, 1e-6, -1e-6]])
    z32 = z.astype(np.float32).astype(np.float64)  # what the kernel's float networks see
    with np.errstate(over="ignore"):
        sigmoid = 1.0 / (1.0 + np.exp(-z32))
    tanh = np.tanh(z32)
    o = _probe(LIB, ("sigmoid", "tanh", "relu")).forward(z[:, None])
    # exp is Cephes' polynomial (about 1 ulp): sigmoid within 1.5e-7 absolute and 3e-7 relative down to 1e-30,
    # tanh = 1 - 2 / (exp(2z) + 1) within about two float ulps of 1; ReLU exact; the limits at +-inf are exact but
    # sigmoid's 0 (exp is clamped to exp(88): about 6e-39 there)
    assert np.max(np.abs(o[1] - sigmoid)) < 1.5e-7
    big = sigmoid > 1e-30
    assert np.max(np.abs(o[1] - sigmoid)[big] / sigmoid[big]) < 3e-7
    assert np.max(np.abs(o[3] - tanh)) < 2.5e-7
    # (through sigma = exp(relu) in double: log gives it back to about 1e-16)
    np.testing.assert_allclose(np.log(o[2])[np.abs(z) < 80], np.maximum(z32, 0.0)[np.abs(z) < 80], rtol=0,
                               atol=1e-13)
    assert np.all(o[1][[-14, -13]] < 1e-38) and np.all(o[1][[-8, -7]] == 1.0)
    np.testing.assert_array_equal(o[3][[-14, -13, -8, -7]], [-1.0, -1.0, 1.0, 1.0])


@needs_cc
@pytest.mark.parametrize("width", [4, 8, 16])
def test_every_simd_width_matches_numpy(width, monkeypatch, tmp_path):
    # 4 floats: what NEON and SSE builds use, 8: AVX, 16: AVX-512; each compiles (slowly) on any target
    monkeypatch.setenv("OLUC_CACHE_DIR", str(tmp_path))
    lib = native.build_library((f"-DOLUC_VW={width}",))
    assert lib is not None
    model = random_cascade(combine="mixture", seed=11, lanann_members=2)
    fast = native.NativeCascade(lib, model._heads(), model.standardizer.mean, model.standardizer.std,
                                features=model.features, bias=(True, True), p_threshold=model.p_threshold,
                                mixture=True)
    x = _x(model, 1003)
    out, ref = fast.forward(x), model.predict(x, exact=True)
    for k, name in enumerate(NAMES):
        assert _rel(out[k], getattr(ref, name)) < 2e-6, name
    for i in (0, 500, 1002):
        one, ref_one = fast.forward_one(*x[i, :3]), model._predict_one_numpy(*x[i, :3])
        np.testing.assert_allclose(one, ref_one, rtol=1e-6, atol=1e-6)
    o = _probe(lib, ("sigmoid", "tanh", "relu")).forward(np.linspace(-30.0, 30.0, 1001)[:, None])
    z = np.linspace(-30.0, 30.0, 1001).astype(np.float32).astype(np.float64)
    assert np.max(np.abs(o[1] - 1.0 / (1.0 + np.exp(-z)))) < 1.5e-7 and np.max(np.abs(o[3] - np.tanh(z))) < 2.5e-7
