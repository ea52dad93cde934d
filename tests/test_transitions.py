"""Transitions, windows and scales exactly as docs/protocol.md §3 and §8 define them."""

import numpy as np
import pytest
import torch

from kinofleet.data.frames import wrap_angle, yaw_frame_to_world
from kinofleet.data.schema import COL, DT, FLOAT_COLUMNS
from kinofleet.data.transitions import (
    Normalization,
    make_windows,
    metric_scales,
    next_state,
    trajectory_targets,
    trajectory_transitions,
)
from kinofleet.errors import KinofleetError


def _circle(n=50, v=4.0, omega=0.8, yaw0=2.9, z=0.1, roll=0.02, pitch=-0.01):
    """Rows of a vehicle on a circle of radius v/omega (counter-clockwise), starting at heading yaw0."""
    t = np.arange(n) * DT
    yaw = yaw0 + omega * t
    r = v / omega
    rows = np.zeros((n, len(FLOAT_COLUMNS)))
    rows[:, COL["t"]] = t
    rows[:, COL["x"]] = r * np.sin(yaw)
    rows[:, COL["y"]] = -r * np.cos(yaw)
    rows[:, COL["z"]] = z
    rows[:, COL["roll"]] = roll
    rows[:, COL["pitch"]] = pitch
    rows[:, COL["yaw"]] = wrap_angle(yaw)
    rows[:, COL["steer_cmd"]] = np.linspace(-1, 1, n)
    rows[:, COL["speed_cmd"]] = v
    return rows


def test_targets_and_states_on_a_circle_match_the_closed_form():
    v, omega = 4.0, 0.8
    rows = _circle(v=v, omega=omega)  # yaw crosses +pi: the wrap must not show in dyaw
    tr = trajectory_transitions(rows)
    r, a = v / omega, omega * DT
    assert len(tr) == len(rows) - 2
    assert np.allclose(tr.targets[:, 0], r * np.sin(a))  # dx: chord along the heading at t
    assert np.allclose(tr.targets[:, 1], r * (1 - np.cos(a)))  # dy: to the left, turning left
    assert np.allclose(tr.targets[:, 2], 0.0)
    assert np.allclose(tr.targets[:, 3:5], [0.02, -0.01])  # roll_{t+1}, pitch_{t+1}
    assert np.allclose(tr.targets[:, 5], a)  # dyaw
    # state: [roll_t, pitch_t, yaw_rate_t = dyaw_{t-1}/dt, v_t = dx_{t-1}/dt]
    assert np.allclose(tr.states[:, 2], omega)
    assert np.allclose(tr.states[:, 3], r * np.sin(a) / DT)
    assert np.array_equal(tr.actions, rows[1:-1, [COL["steer_cmd"], COL["speed_cmd"]]])
    ext = trajectory_transitions(rows, extended=True)
    assert ext.states.shape == (len(rows) - 2, 5)
    assert np.allclose(ext.states[:, 4], r * (1 - np.cos(a)) / DT)  # v_lat = dy_{t-1}/dt


def test_next_state_of_each_target_is_the_following_state():
    rng = np.random.default_rng(0)
    rows = _circle(n=30)
    rows[:, COL["roll"]] += rng.normal(0, 0.01, 30)
    rows[:, COL["x"]] += rng.normal(0, 0.01, 30)
    for extended in (False, True):
        tr = trajectory_transitions(rows, extended)
        assert np.allclose(next_state(tr.targets[:-1], DT, extended), tr.states[1:])


def test_next_state_works_on_torch_tensors():
    y = torch.tensor([[0.2, 0.01, 0.0, 0.05, -0.02, 0.1]])
    s = next_state(y)
    assert torch.allclose(s, torch.tensor([[0.05, -0.02, 0.1 / DT, 0.2 / DT]]))
    assert y[0, 5] == pytest.approx(0.1)  # input untouched


def test_chaining_body_frame_targets_reproduces_logged_poses(small_fleet):
    for name in small_fleet.names:
        for rows in small_fleet.trajectories(name):
            y = trajectory_targets(rows[:, [COL[c] for c in ("x", "y", "z", "roll", "pitch", "yaw")]])
            x, yy, z, yaw = rows[0, COL["x"]], rows[0, COL["y"]], rows[0, COL["z"]], rows[0, COL["yaw"]]
            pose = [(x, yy, z, yaw)]
            for dx, dy, dz, _, _, dyaw in y:
                wx, wy = yaw_frame_to_world(dx, dy, yaw)
                x, yy, z, yaw = x + wx, yy + wy, z + dz, yaw + dyaw
                pose.append((x, yy, z, yaw))
            pose = np.array(pose)
            assert np.allclose(pose[:, 0], rows[:, COL["x"]], atol=1e-9)
            assert np.allclose(pose[:, 1], rows[:, COL["y"]], atol=1e-9)
            assert np.allclose(pose[:, 2], rows[:, COL["z"]], atol=1e-9)
            assert np.allclose(wrap_angle(pose[:, 3] - rows[:, COL["yaw"]]), 0.0, atol=1e-9)
            assert np.allclose(y[:, 3:5], rows[1:, [COL["roll"], COL["pitch"]]])


def test_finite_difference_features_agree_with_logged_velocities(small_fleet):
    """v_t (= dx_{t-1}/dt) is the mean forward speed over the previous step: close to the logged one."""
    rows = small_fleet.trajectories("light")[0]
    tr = trajectory_transitions(rows)
    yaw = rows[:, COL["yaw"]]
    vx, vy = rows[:, COL["vx"]], rows[:, COL["vy"]]
    forward = np.cos(yaw) * vx + np.sin(yaw) * vy  # logged forward speed at each step
    mean_prev = 0.5 * (forward[:-2] + forward[1:-1])
    assert np.median(np.abs(tr.states[:, 3] - mean_prev)) < 0.1
    assert np.median(np.abs(tr.states[:, 2] - 0.5 * (rows[:-2, COL["wz"]] + rows[1:-1, COL["wz"]]))) < 0.1


def test_windows_are_consecutive_transitions():
    trajs = [trajectory_transitions(_circle(n=40)), trajectory_transitions(_circle(n=25, v=2.0))]
    w = make_windows(trajs, horizon=16)
    assert len(w) == (38 - 15) + (23 - 15)
    assert w.actions.shape == (len(w), 16, 2) and w.targets.shape == (len(w), 16, 6)
    assert np.array_equal(w.states[:, 0], w.state0)
    assert np.array_equal(w.targets[3], trajs[0].targets[3:19])
    assert np.array_equal(w.targets[23], trajs[1].targets[0:16])
    strided = make_windows(trajs, horizon=16, stride=4)
    assert np.array_equal(strided.targets[1], trajs[0].targets[4:20])
    with pytest.raises(KinofleetError, match="no trajectory has the 18 logged steps one 16-step window needs"):
        make_windows([trajectory_transitions(_circle(n=10))], horizon=16)


def test_normalization_fit_and_json_round_trip():
    trajs = [trajectory_transitions(_circle(n=40)), trajectory_transitions(_circle(n=30, v=2.0, omega=-0.3))]
    norm = Normalization.fit(trajs)
    y = np.concatenate([t.targets for t in trajs])
    assert np.allclose(norm.target_mean, y.mean(0))
    assert np.all(norm.target_std >= 1e-6)  # dz is constant: the std floor guards the division
    back = Normalization.from_json(norm.to_json())
    for k in norm.__dataclass_fields__:
        assert np.array_equal(getattr(back, k), getattr(norm, k))


def test_metric_scales_have_floors():
    trajs = [trajectory_transitions(_circle(n=40))]
    s = metric_scales(trajs)
    y = trajs[0].targets
    assert s[2] == pytest.approx(1e-3)  # flat ground: dz is ~0, floor 1 mm
    assert s[3] == pytest.approx(1e-3)  # constant roll: floor 1 mrad
    assert s[0] == pytest.approx(max(y[:, 0].std(), 1e-3))


def test_windows_min_start_skips_the_history_and_keeps_order():
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(40, 15)).cumsum(0)
    tr = trajectory_transitions(rows)
    full = make_windows([tr], horizon=5)
    late = make_windows([tr], horizon=5, min_start=10)
    assert len(late) == len(full) - 10
    np.testing.assert_array_equal(late.targets, full.targets[10:])
    with pytest.raises(KinofleetError, match="after 40 steps of history"):
        make_windows([tr], horizon=5, min_start=40)
