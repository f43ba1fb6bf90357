from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InputError
from calib.io.trajectory import Trajectory
from fusion.metrics import bias_reduction_rate, loop_closure_m, score


def _truth() -> Trajectory:
    t = np.linspace(0.0, 10.0, 11)
    return Trajectory(t, np.column_stack([t, np.zeros_like(t), np.ones_like(t)]))


def test_perfect_estimate_scores_zero():
    t = np.linspace(0.5, 9.5, 50)
    est = Trajectory(t, np.column_stack([t, np.zeros_like(t), np.ones_like(t)]))
    s = score(est, _truth())
    assert s.n == 50 and s.rmse_2d_m == pytest.approx(0.0, abs=1e-12) and s.rmse_3d_m == pytest.approx(0.0, abs=1e-12)


def test_known_offsets_give_known_figures_and_window_and_span_are_respected():
    t = np.array([-1.0, 1.0, 2.0, 3.0, 4.0, 11.0])
    p = np.column_stack([t, np.full(6, 3.0), np.full(6, 5.0)])  # 3 m off in y, 4 m in z
    s = score(Trajectory(t, p), _truth(), window_s=(1.5, 3.5))
    assert s.n == 2  # t=2 and t=3 only: -1 and 11 lie outside the truth, 1 and 4 outside the window
    assert s.rmse_2d_m == pytest.approx(3.0) and s.rmse_3d_m == pytest.approx(5.0)
    assert s.mean_2d_m == pytest.approx(3.0) and s.p95_2d_m == pytest.approx(3.0)


def test_truth_is_interpolated_linearly():
    est = Trajectory(np.array([0.25]), np.array([[0.25, 0.0, 1.0]]))
    assert score(est, _truth()).rmse_3d_m == pytest.approx(0.0, abs=1e-12)


def test_loop_closure_and_bias_reduction():
    est = Trajectory(np.array([0.0, 1.0, 2.0]), np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 0.0], [0.3, 0.4, 9.0]]))
    assert loop_closure_m(est) == pytest.approx(0.5)
    s = score(est, loop=True)
    assert s.loop_closure_m == pytest.approx(0.5) and s.rmse_2d_m is None
    assert bias_reduction_rate(0.25, 1.0) == pytest.approx(0.75)


def test_nothing_to_score_is_an_input_error():
    est = Trajectory(np.array([20.0]), np.zeros((1, 3)))
    with pytest.raises(InputError, match="inside"):
        score(est, _truth())
