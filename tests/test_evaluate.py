"""The docs/protocol.md §8 metric: hand-computed values, the generic rollout, horizon positions in metres."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kinofleet.data.frames import world_to_yaw_frame
from kinofleet.data.transitions import Normalization, make_windows
from kinofleet.fleet.evaluate import (
    evaluate_model,
    evaluate_windows,
    horizon_positions,
    rollout_predictions,
    score_predictions,
)
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel


def test_score_matches_a_hand_computation():
    true = np.zeros((2, 3, 6))
    pred = np.zeros((2, 3, 6))
    pred[0, :, 0] = 0.2  # window 0: dx off by 0.2 m at every step
    pred[1, 1, 2] = 0.004  # window 1: one dz error of 4 mm
    scales = np.array([0.1, 0.1, 0.002, 0.05, 0.05, 0.1])
    s = score_predictions(pred, true, scales)
    w0 = 3 * (0.2 / 0.1) ** 2 / 18  # per-window MSE over 3 steps x 6 dims
    w1 = (0.004 / 0.002) ** 2 / 18
    assert s.rollout_mse == pytest.approx((w0 + w1) / 2)
    assert s.rollout_mse_std == pytest.approx(abs(w0 - w1) / 2)
    v0, v1 = 3 * 4.0 / 15, 0.0  # without dz: 3 steps x 5 dims
    assert s.rollout_mse_5d == pytest.approx((v0 + v1) / 2)
    assert s.rollout_mse_5d_std == pytest.approx(abs(v0 - v1) / 2)
    assert s.per_dimension["dx"] == pytest.approx(4.0 / 2) and s.per_dimension["dz"] == pytest.approx(4.0 / 6)
    # horizon position: window 0 drifts 3 x 0.2 m along x, window 1 4 mm in z
    assert s.horizon_position_error_m == pytest.approx((0.6 + 0.004) / 2)
    assert s.horizon_position_error_std_m == pytest.approx((0.6 - 0.004) / 2)
    assert (s.windows, s.horizon) == (2, 3)
    assert set(s.to_json()) >= {"rollout_mse", "rollout_mse_std", "horizon_position_error_m", "windows"}


def test_bad_shapes_and_scales_are_refused():
    with pytest.raises(ValueError, match="must both be"):
        score_predictions(np.zeros((2, 3, 6)), np.zeros((2, 4, 6)), np.ones(6))
    with pytest.raises(ValueError, match="six positive"):
        score_predictions(np.zeros((2, 3, 6)), np.zeros((2, 3, 6)), np.zeros(6))


def test_horizon_positions_chain_the_body_frame_steps():
    y = np.zeros((1, 4, 6))
    y[0, :, 0] = 1.0  # 1 m forward each step
    y[0, :, 5] = np.pi / 2  # then turn left 90 degrees
    # steps go +x, +y, -x, -y: back at the start
    np.testing.assert_allclose(horizon_positions(y), [[0.0, 0.0, 0.0]], atol=1e-12)
    y[0, :, 5] = 0.0
    y[0, :, 2] = 0.01
    np.testing.assert_allclose(horizon_positions(y), [[4.0, 0.0, 0.04]])


def test_horizon_positions_of_true_targets_equal_the_logged_displacement(small_fleet):
    """The chained body-frame steps of a window reproduce the world-frame poses of the log."""
    rows = small_fleet.trajectories("light")[0]  # (T, 15): t, x, y, z, roll, pitch, yaw, ...
    trajs = small_fleet.transitions("light", [0])
    w = make_windows(trajs, 16)
    pos = horizon_positions(w.targets)  # (W, 3)
    # transition k of the trajectory is logged step k+1; window i covers steps i+1 .. i+17
    start, end = rows[1 : 1 + len(w)], rows[17 : 17 + len(w)]
    dx, dy = world_to_yaw_frame(end[:, 1] - start[:, 1], end[:, 2] - start[:, 2], start[:, 6])
    np.testing.assert_allclose(pos, np.stack([dx, dy, end[:, 3] - start[:, 3]], axis=1), atol=1e-9)


def test_an_oracle_callable_receives_the_true_states_and_scores_zero(small_fleet):
    trajs = small_fleet.transitions("heavy", extended=True)
    w = make_windows(trajs, 16, stride=5)
    seen, step = [], iter(range(16))

    def oracle(state, action):  # (B, S), (B, A) -> (B, 6), like any dynamics callable
        h = next(step)
        seen.append(state.numpy().copy())
        np.testing.assert_allclose(action.numpy(), w.actions[:, h], atol=1e-6)
        return torch.as_tensor(w.targets[:, h], dtype=torch.float32)

    s = evaluate_windows(oracle, w, np.ones(6))
    np.testing.assert_allclose(np.stack(seen, axis=1), w.states, rtol=1e-5, atol=2e-4)
    assert s.rollout_mse < 1e-10 and s.horizon_position_error_m < 1e-6 and s.windows == len(w)


def test_model_rollout_equals_the_generic_step_by_step_rollout(small_fleet):
    trajs = small_fleet.transitions("light")
    torch.manual_seed(0)
    model = KinodynamicsModel(KinodynamicsConfig(), Normalization.fit(trajs))
    model.train()
    w = make_windows(trajs, 16, stride=9)
    fast = rollout_predictions(model, w.state0, w.actions)  # runs in eval mode ...
    assert model.training  # ... and restores the mode
    model.eval()
    slow = rollout_predictions(lambda s, a: model(s, a), w.state0, w.actions)  # a plain callable
    np.testing.assert_allclose(fast, slow, rtol=1e-4, atol=1e-6)
    s1 = evaluate_model(model, trajs, small_fleet.metric_scales, stride=9)
    s2 = score_predictions(fast, w.targets, small_fleet.metric_scales)
    assert s1 == s2


def test_a_better_model_scores_lower(small_fleet):
    """A constant-velocity model beats a model that predicts standing still."""
    trajs = small_fleet.transitions("light")
    dt = 0.05

    def constant_velocity(state, action):
        y = torch.zeros(len(state), 6)
        y[:, 0] = state[:, 3] * dt  # dx = v dt
        y[:, 3], y[:, 4] = state[:, 0], state[:, 1]
        y[:, 5] = state[:, 2] * dt  # dyaw = yaw_rate dt
        return y

    still = lambda s, a: torch.zeros(len(s), 6)  # noqa: E731
    scales = small_fleet.metric_scales
    cv, st = evaluate_model(constant_velocity, trajs, scales), evaluate_model(still, trajs, scales)
    assert cv.rollout_mse < st.rollout_mse and cv.horizon_position_error_m < st.horizon_position_error_m
    assert st.horizon_position_error_m > 1.0  # the vehicles drive at 3-10 m/s: > 1 m in 0.8 s
