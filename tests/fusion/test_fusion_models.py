"""Measurement model, noise rules, value types, epochs and multilateration."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.errors import InputError
from calib.records.correction import ClassRanges, Correction
from fusion.multilateration import initial_fix, multilaterate
from fusion.range_model import AnchorRange, predicted_ranges_m
from fusion.types import Anchors, RangeMeasurements, group_epochs

ANCHORS = np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [6.0, 10.0, 2.8], [0.5, 9.0, 0.4]])


def _fd_jacobian(model: AnchorRange, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    out = np.zeros((1, len(x)))
    for i in range(len(x)):
        dx = np.zeros(len(x))
        dx[i] = h
        out[0, i] = (model.evaluate(x + dx) - model.evaluate(x - dx)) / (2 * h)
    return out


coord = st.floats(-30.0, 30.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.tuples(coord, coord, coord), st.tuples(coord, coord, coord), st.booleans())
def test_range_jacobian_matches_finite_differences(anchor, tag, planar):
    a = np.array(anchor)
    x = np.array(tag)
    model = AnchorRange(a, 1.1 if planar else None)
    if planar:
        x = x[:2]
    if np.linalg.norm(model.position(x) - a) < 1e-2:
        return  # the range is not differentiable at the anchor
    jac = model.jacobian(x)
    assert jac.shape == (1, model.dim) and jac.dtype == np.float64
    np.testing.assert_allclose(jac, _fd_jacobian(model, x), atol=1e-6)


def test_range_model_values_and_covariance():
    m = AnchorRange(np.array([1.0, 2.0, 3.0]), height_m=3.0)
    assert m.evaluate(np.array([4.0, 6.0])) == pytest.approx(5.0)
    np.testing.assert_allclose(m.covariance(0.2), [[0.04]])
    with pytest.raises(InputError):
        m.covariance(0.0)
    with pytest.raises(ValueError):
        m.evaluate(np.array([1.0, 2.0, 3.0]))
    # At the anchor the direction is undefined: a finite unit vector, never NaN.
    assert np.all(np.isfinite(AnchorRange(np.zeros(3)).jacobian(np.zeros(3))))


def test_predicted_ranges_shape():
    r = predicted_ranges_m(np.zeros((5, 3)), ANCHORS)
    assert r.shape == (5, 4)
    np.testing.assert_allclose(r[0], np.linalg.norm(ANCHORS, axis=1))


def _classes(p, rl, sl, rn, sn) -> Correction:
    return Correction(p, np.full(len(p), np.nan), np.full(len(p), np.nan), ClassRanges(p, rl, sl, rn, sn))


def test_correction_combined_rules():
    p = np.array([1.0, 0.0, 0.5, 0.8])
    rl, sl = np.array([5.0, 5.0, 5.0, 5.0]), np.full(4, 0.1)
    rn, sn = np.array([4.0, 4.0, 4.0, 4.0]), np.full(4, 0.3)
    c = _classes(p, rl, sl, rn, sn).combined("class")
    np.testing.assert_allclose(c.range_m, [5.0, 4.0, 5.0, 5.0])
    np.testing.assert_allclose(c.sigma_m, [0.1, 0.3, 0.1, 0.1])
    c = _classes(p, rl, sl, rn, sn).combined("mixture")
    np.testing.assert_allclose(c.range_m, [5.0, 4.0, 4.5, 4.8])
    # p = 0.5 and class ranges 1 m apart: the spread of the two means dominates the variance.
    np.testing.assert_allclose(c.sigma_m[2], np.sqrt(0.5 * 0.01 + 0.5 * 0.09 + 0.25 * 1.0))
    np.testing.assert_allclose(c.sigma_m[:2], [0.1, 0.3])
    # a missing class output leaves that range uncorrected (NaN), the others combined
    c = _classes(np.array([np.nan, 0.5]), rl[:2], sl[:2], rn[:2], sn[:2]).combined("mixture")
    assert np.isnan(c.range_m[0]) and c.range_m[1] == pytest.approx(4.5)
    with pytest.raises(InputError):
        _classes(np.array([1.2]), rl[:1], sl[:1], rn[:1], sn[:1]).combined("mixture")
    with pytest.raises(InputError):
        _classes(p, rl, sl, rn, sn).combined("median")  # type: ignore[arg-type]


def test_class_ranges_select_and_usable_serve_the_records_built_on_them():
    """select slices every array field of a record extending ClassRanges and keeps its other fields; usable
    needs p(LoS), both class ranges and both positive sigmas."""
    from models.cascade import CascadeOutput

    a = np.arange(4.0)
    out = CascadeOutput(a / 4, a, a + 0.1, a - 1, np.array([0.2, 0.0, 0.2, 0.2]), a + 10, a + 20, a + 30, a + 40,
                        combine="mixture", p_threshold=0.3)
    sel = out.select(np.array([3, 1]))
    assert isinstance(sel, CascadeOutput) and sel.combine == "mixture" and sel.p_threshold == 0.3
    np.testing.assert_array_equal(sel.range_los_m, [3.0, 1.0])
    np.testing.assert_array_equal(sel.sigma_mix_m, [43.0, 41.0])
    np.testing.assert_array_equal(sel.range_m, [33.0, 31.0])
    c = ClassRanges(np.array([0.5, np.nan, 0.5, 0.5]), a, np.full(4, 0.1), np.array([1.0, 1.0, np.nan, 1.0]),
                    np.array([0.3, 0.3, 0.3, 0.0]))
    np.testing.assert_array_equal(c.usable(), [True, False, False, False])
    np.testing.assert_array_equal(c.select(slice(0, 2)).p_los, c.p_los[:2])


def test_mixture_same_for_floats_and_arrays():
    from calib.records.correction import mixture

    args = (0.3, 5.0, 0.1, 4.2, 0.4)
    r1, s1 = mixture(*args)
    ra, sa = mixture(*(np.array([a]) for a in args))
    assert isinstance(r1, float) and r1 == ra[0] and s1 == sa[0]


def test_range_measurements_validation():
    ok = RangeMeasurements.create(t_s=[0.0, 0.1], anchor_idx=[0, 1], range_m=[1.0, 2.0], sigma_m=0.1)
    assert len(ok) == 2 and np.all(np.isnan(ok.p_los)) and ok.sigma_m.shape == (2,)
    with pytest.raises(InputError, match="backwards"):
        RangeMeasurements.create(t_s=[0.2, 0.1], anchor_idx=[0, 1], range_m=[1.0, 2.0], sigma_m=0.1)
    with pytest.raises(InputError, match="sigma"):
        RangeMeasurements.create(t_s=[0.0, 0.1], anchor_idx=[0, 1], range_m=[1.0, 2.0], sigma_m=0.0)
    with pytest.raises(InputError, match="expected 2"):
        RangeMeasurements.create(t_s=[0.0, 0.1], anchor_idx=[0], range_m=[1.0, 2.0], sigma_m=0.1)
    with pytest.raises(InputError, match="p_los"):
        RangeMeasurements.create(t_s=[0.0], anchor_idx=[0], range_m=[1.0], sigma_m=0.1, p_los=[1.5])
    anchors = Anchors(("A", "B"), ANCHORS[:2])
    with pytest.raises(InputError, match="anchor_idx"):
        RangeMeasurements.create(t_s=[0.0], anchor_idx=[2], range_m=[1.0], sigma_m=0.1).check_anchors(anchors)
    with pytest.raises(InputError, match="'C'"):
        anchors.index_of(np.array(["A", "C"], dtype=object))
    np.testing.assert_array_equal(anchors.index_of(np.array(["B", "A"], dtype=object)), [1, 0])


def test_group_epochs_keeps_rounds_together():
    # Rounds every 0.1 s (float steps that sum to slightly under 0.1), anchors 3 ms apart.
    t = (np.arange(5)[:, None] * 0.1 + np.array([0.0, 0.003, 0.006])[None, :]).reshape(-1)
    idx = np.tile([0, 1, 2], 5)
    ep = group_epochs(t, idx, epoch_s=0.1)
    assert len(ep) == 5
    np.testing.assert_array_equal(ep.of_meas, np.repeat(np.arange(5), 3))
    np.testing.assert_allclose(ep.t_s, np.arange(5) * 0.1 + 0.003)
    # A repeated anchor starts a new round even inside epoch_s.
    ep2 = group_epochs(np.array([0.0, 0.01, 0.02]), np.array([0, 0, 1]), epoch_s=0.1)
    np.testing.assert_array_equal(ep2.of_meas, [0, 1, 1])
    ep0 = group_epochs(np.array([0.0, 0.0, 0.5]), np.array([0, 1, 0]), epoch_s=0.0)
    np.testing.assert_array_equal(ep0.start, [0, 2, 3])
    assert len(group_epochs(np.zeros(0), epoch_s=0.1)) == 0


@pytest.mark.parametrize("height", [None, 1.1])
def test_multilateration_noiseless_is_exact(height):
    p_true = np.array([7.3, 3.9, 1.1])
    r = np.linalg.norm(ANCHORS - p_true, axis=1)
    fix = multilaterate(ANCHORS, r, sigma_m=0.05, height_m=height)
    np.testing.assert_allclose(fix.p_site, p_true, atol=1e-6)
    assert fix.rms_residual_m < 1e-6 and fix.converged
    assert fix.cov_site.shape == (3, 3) and np.all(np.linalg.eigvalsh(fix.cov_site) >= -1e-12)
    if height is not None:
        assert fix.cov_site[2, 2] == 0.0


@pytest.mark.parametrize("seed", range(6))
def test_multilateration_starts_at_once_match_one_start_at_a_time(seed):
    """The solver takes every start in one array step (a live tag's start fix in 2 ms rather than 4-11): each
    start's result, iterations and convergence are the one-start solver's, bit for bit."""
    from fusion.multilateration import _gauss_newton, _gauss_newton_many, _starts

    rng = np.random.default_rng(seed)
    anchors = np.column_stack([rng.uniform(-5, 15, 8), rng.uniform(-5, 12, 8), rng.uniform(0.3, 3.0, 8)])
    for trial in range(40):
        height = None if trial % 2 else float(rng.uniform(0.5, 2.0))
        m = int(rng.integers(3, 9))
        a = anchors[rng.choice(8, m, replace=False)]
        p = np.array([rng.uniform(-3, 14), rng.uniform(-3, 11), rng.uniform(0.0, 2.5)])
        r = np.abs(np.linalg.norm(a - p, axis=1) + rng.normal(0.0, 0.3, m))
        w = 1.0 / rng.uniform(0.05, 0.5, m)
        starts = _starts(a, r, height)
        one = [_gauss_newton(x0, a, r, w, height, max_iter=50, tol_m=1e-7) for x0 in starts]
        many = _gauss_newton_many(np.array(starts), a, r, w, height, max_iter=50, tol_m=1e-7)
        for (x1, c1, n1, ok1), (x2, c2, n2, ok2) in zip(one, many, strict=True):
            assert np.array_equal(x1, x2) and c1 == c2 and n1 == n2 and ok1 == ok2


def test_initial_fixes_of_many_tags_are_each_tags_own_fix():
    """The live start of many tags solves them together: each fix is initial_fix's alone, bit for bit, whatever
    its company (2-D and 3-D, different numbers of anchors), and a tag that cannot be fixed gets its error."""
    from fusion.multilateration import initial_fixes

    rng = np.random.default_rng(3)
    p_anchors = np.column_stack([rng.uniform(-5, 15, 8), rng.uniform(-5, 12, 8), rng.uniform(0.3, 3.0, 8)])
    anchors = Anchors(tuple(f"A{i}" for i in range(8)), p_anchors)
    starts = []
    for k in range(30):
        p = np.array([rng.uniform(0, 10), rng.uniform(0, 8), 1.1])
        n = int(rng.integers(6, 20))
        idx = rng.integers(0, 8, n) if k % 7 else np.full(n, k % 8)  # every 7th: one anchor only
        r = np.abs(np.linalg.norm(p_anchors[idx] - p, axis=1) + rng.normal(0, 0.1, n))
        meas = RangeMeasurements.create(t_s=np.sort(rng.uniform(0, 0.3, n)), anchor_idx=idx, range_m=r,
                                        sigma_m=rng.uniform(0.05, 0.2, n))
        starts.append((meas, None if k % 3 == 0 else 1.1, 0.2))
    together = initial_fixes(starts, anchors)
    for (meas, height, window), got in zip(starts, together, strict=True):
        try:
            want = initial_fix(meas, anchors, height_m=height, window_s=window)
        except InputError as exc:
            assert isinstance(got, InputError) and str(got) == str(exc)
            continue
        assert not isinstance(got, Exception)
        for f in ("p_site", "cov_site"):
            assert np.array_equal(getattr(got, f), getattr(want, f))
        assert (got.n_iter, got.t_s, got.t_start_s, got.rms_residual_m) == (
            want.n_iter, want.t_s, want.t_start_s, want.rms_residual_m)
    assert sum(isinstance(f, InputError) for f in together) >= 4


def test_multilateration_far_tag_finds_the_global_minimum():
    # Hanyang-like: four anchors within 2 m, tag 40 m away. The centroid start alone ends behind the anchors.
    anchors = np.array([[0.7, 0.9, 0.5], [2.6, 0.9, 2.0], [2.6, -0.9, 2.0], [2.6, -0.9, 0.5]])
    p_true = np.array([-35.0, 18.0, 1.0])
    r = np.linalg.norm(anchors - p_true, axis=1)
    fix = multilaterate(anchors, r, height_m=1.0)
    np.testing.assert_allclose(fix.p_site, p_true, atol=1e-4)


def test_multilateration_three_anchors_3d_takes_the_lower_mirror():
    p_true = np.array([5.0, 4.0, 1.0])
    r = np.linalg.norm(ANCHORS[:3] - p_true, axis=1)
    fix = multilaterate(ANCHORS[:3], r)
    np.testing.assert_allclose(fix.p_site, p_true, atol=1e-5)


def test_collinear_anchors_leave_a_mirror_that_a_start_hint_resolves():
    # RCV sequence 2: four anchors on a line (x = 1, z = 1.1); with the height known, x = 1 +- d fit equally.
    line = np.array([[1.0, 2.3, 1.1], [1.0, 1.0, 1.1], [1.0, -0.8, 1.1], [1.0, -2.5, 1.1]])
    p_true = np.array([-0.9, 0.4, 1.5])
    r = np.linalg.norm(line - p_true, axis=1)
    mirror = np.array([2.9, 0.4, 1.5])
    for hint, want in ((np.zeros(3), p_true), (np.array([3.0, 0.0, 0.0]), mirror)):
        fix = multilaterate(line, r, height_m=1.5, near_site=hint)
        np.testing.assert_allclose(fix.p_site, want, atol=1e-4)


def test_initial_fix_waits_for_a_window_with_enough_anchors():
    """Two anchors in 2-D leave a mirror pair: the fix (and the trackers) start where a third one answers."""
    from fusion.rls import REJECT_BEFORE_FIX, Rls, RlsConfig

    anchors = Anchors(("A", "B", "C"), ANCHORS[:3])
    p = np.array([4.0, 5.0, 1.2])
    t = np.arange(0.0, 6.0, 0.1)
    idx = np.where(t < 3.0, np.arange(len(t)) % 2, np.arange(len(t)) % 3)
    r = np.linalg.norm(ANCHORS[idx] - p, axis=1)
    meas = RangeMeasurements.create(t_s=t, anchor_idx=idx, range_m=r, sigma_m=0.05)
    fix = initial_fix(meas, anchors, height_m=1.2, window_s=1.0)
    np.testing.assert_allclose(fix.p_site, p, atol=1e-6)
    assert 2.0 < fix.t_start_s < 3.2
    res = Rls(anchors, config=RlsConfig(height_m=1.2)).run(meas)
    assert res.rejected[REJECT_BEFORE_FIX] == int(np.sum(t < fix.t_start_s - 1e-9))
    assert res.estimate.t_s[0] >= fix.t_start_s


def test_multilateration_rejects_too_few_anchors():
    with pytest.raises(InputError, match="distinct anchors"):
        multilaterate(ANCHORS[:2], np.array([3.0, 4.0]))
    with pytest.raises(InputError):
        multilaterate(ANCHORS[:2], np.array([3.0]))


def test_initial_fix_uses_only_ranges_and_widens_the_window():
    anchors = Anchors(("A", "B", "C", "D"), ANCHORS)
    p = np.array([4.0, 5.0, 1.2])
    r = np.linalg.norm(ANCHORS - p, axis=1)
    # Anchor D answers only after 3 s: in 3-D (4 anchors wanted) the window widens to take it in; in 2-D three do.
    t = np.array([0.0, 0.01, 0.02, 3.0])
    meas = RangeMeasurements.create(t_s=t, anchor_idx=[0, 1, 2, 3], range_m=r, sigma_m=0.1)
    fix = initial_fix(meas, anchors, height_m=None, window_s=0.5)
    np.testing.assert_allclose(fix.p_site, p, atol=1e-5)
    assert fix.n_anchors == 4
    fix2 = initial_fix(meas, anchors, height_m=1.2, window_s=0.5)
    np.testing.assert_allclose(fix2.p_site, p, atol=1e-5)
    assert fix2.n_anchors == 3 and fix2.t_s == pytest.approx(0.01)
    with pytest.raises(InputError, match="anchors ever answered"):
        initial_fix(meas.select(np.array([0, 1])), anchors, height_m=None)


def test_bias_reduction_table():
    from fusion.metrics import bias_reduction_table

    t = bias_reduction_table({"raw": 0.8, "oluc": 0.2, "offset": 0.4, "ann": None})
    assert t == {"raw": 0.0, "oluc": pytest.approx(0.75), "offset": pytest.approx(0.5), "ann": None}
    with pytest.raises(InputError):
        bias_reduction_table({"oluc": 0.2})
