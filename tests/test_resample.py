"""Resampling of real streams to the 20 Hz grid (kinofleet.data.importers.resample): maths and properties."""

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kinofleet.data.frames import quat_to_rpy, rpy_to_quat
from kinofleet.data.importers.commands import SteerOptions, steer_command
from kinofleet.data.importers.resample import (
    NS,
    WINDOW_STEPS,
    CommandStream,
    PoseStream,
    ResampleOptions,
    quat_rotate,
    resample,
    sample_poses,
)
from kinofleet.data.schema import COL

MS = 1_000_000


def _wxyz(r: Rotation) -> np.ndarray:
    q = r.as_quat()  # scipy: x, y, z, w
    return q[:, [3, 0, 1, 2]]


def _line(t_ns, v=(2.0, -1.0, 0.0), yaw_rate=0.3):
    """Straight motion at constant velocity, turning at a constant yaw rate (exact under lerp + slerp)."""
    t = t_ns / NS
    pos = np.outer(t, v) + [1.0, 2.0, 0.1]
    yaw = yaw_rate * t
    quat = rpy_to_quat(np.stack([0 * t, 0 * t, yaw], axis=1))
    return PoseStream(np.asarray(t_ns, np.int64), pos, quat)


def _cmds(t_ns, steer=0.1, speed=2.0):
    n = len(t_ns)
    return CommandStream(np.asarray(t_ns, np.int64), np.tile([steer, speed], (n, 1)))


# --- quaternion maths against hand-built references ----------------------------------------------
def _textbook_slerp(q0, q1, u):
    """sin((1-u)θ)/sin θ · q0 + sin(uθ)/sin θ · q1 on the short arc (Shoemake 1985), one pair at a time."""
    if q0 @ q1 < 0:
        q1 = -q1
    theta = np.arccos(min(1.0, q0 @ q1))
    if theta < 1e-12:
        return q0
    return (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


def _orientation_at(pose: PoseStream, t_ns) -> np.ndarray:
    return sample_poses(pose, np.asarray(t_ns, np.int64))[1]


def test_orientation_is_the_slerp_of_the_two_poses_around_each_time():
    r = Rotation.random(201, random_state=1)
    t = np.cumsum(np.random.default_rng(0).integers(5, 30, 201)) * MS
    pose = PoseStream(t, np.zeros((201, 3)), _wxyz(r))
    rng = np.random.default_rng(2)
    i = rng.integers(0, 200, 300)
    u = rng.uniform(0, 1, 300)
    at = t[i] + np.round(u * (t[i + 1] - t[i])).astype(np.int64)
    u = (at - t[i]) / (t[i + 1] - t[i])
    got = _orientation_at(pose, at)
    want = np.array([_textbook_slerp(pose.quat[a], pose.quat[a + 1], x) for a, x in zip(i, u)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)  # same sign too: the earlier pose's
    # at its own poses the stream is returned (to rounding); the last one in the sign of the one before
    own = _orientation_at(pose, t)
    np.testing.assert_allclose(own[:-1], pose.quat[:-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(own[-1] * np.sign(own[-1] @ pose.quat[-1]), pose.quat[-1], rtol=0, atol=1e-12)


def test_orientation_of_a_constant_rate_turn_is_exact():
    """About a fixed axis at a constant rate, slerp between samples is the motion itself."""
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    rate = 2.5  # rad/s: 0.075 rad between poses 30 ms apart
    t = np.arange(0, 3001, 30) * MS
    quat_at = lambda tt: np.column_stack([np.cos(rate * tt / NS / 2), np.outer(np.sin(rate * tt / NS / 2), axis)])
    got = _orientation_at(PoseStream(t, np.zeros((len(t), 3)), quat_at(t)), np.arange(0, 3000, 7) * MS)
    np.testing.assert_allclose(got, quat_at(np.arange(0, 3000, 7) * MS), rtol=0, atol=1e-12)


def test_slerp_takes_the_short_way_and_handles_identical_quaternions():
    a = rpy_to_quat(np.array([[0.0, 0.0, 3.1]]))
    b = rpy_to_quat(np.array([[0.0, 0.0, -3.1]]))  # 0.083 rad away across ±π
    t = np.array([0, 1000]) * MS
    mid = quat_to_rpy(_orientation_at(PoseStream(t, np.zeros((2, 3)), np.concatenate([a, b])), [500 * MS]))
    assert abs(abs(mid[0, 2]) - np.pi) < 1e-9
    same = _orientation_at(PoseStream(t, np.zeros((2, 3)), np.concatenate([a, a])), [300 * MS])
    np.testing.assert_allclose(same, a, atol=1e-15)


def test_quat_rotate_matches_scipy():
    r = Rotation.random(50, random_state=3)
    v = np.random.default_rng(4).normal(size=(50, 3))
    np.testing.assert_allclose(quat_rotate(_wxyz(r), v), r.apply(v), atol=1e-12)
    np.testing.assert_allclose(quat_rotate(_wxyz(r), r.apply(v), inverse=True), v, atol=1e-12)


def test_steering_units():
    opts = SteerOptions("yaw-rate", max_steer=0.45, wheelbase=0.34)
    yaw_rate, v = np.array([0.5, -0.5, 0.5, 0.2]), np.array([2.0, 2.0, -2.0, 0.0])
    got, clipped = steer_command(yaw_rate, v, opts)
    delta = np.arctan(0.34 * yaw_rate[:3] / v[:3])
    np.testing.assert_allclose(got[:3], delta / 0.45)
    assert got[3] == 1.0 and clipped == 1  # at standstill: atan(0.34 * 0.2 / 0.1) > full lock
    got, clipped = steer_command(np.array([0.5, 2.0]), np.zeros(2), SteerOptions("normalized"))
    assert got.tolist() == [0.5, 1.0] and clipped == 1


# --- resampling behaviour -------------------------------------------------------------------------
def test_positions_and_yaw_are_exact_for_uniform_motion_at_irregular_times():
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(3, 17, 1500)).astype(np.int64) * MS  # 3-17 ms jittered samples, ~15 s
    pose = _line(t)
    out = resample(pose, _cmds(t), ResampleOptions(trajectory_length_s=100))
    assert len(out.steps_per_traj) == 1
    g = out.start_ns[0] + np.arange(out.steps_per_traj[0]) * 50 * MS
    want = _line(g)
    np.testing.assert_allclose(out.rows[:, 1:4], want.position, atol=1e-9)
    np.testing.assert_allclose(out.rows[:, COL["yaw"]], quat_to_rpy(want.quat)[:, 2], atol=1e-9)
    np.testing.assert_allclose(np.diff(out.rows[:, 0]), 0.05)
    assert out.start_ns[0] == t[0]  # the grid starts at the first pose


def test_commands_are_held_not_interpolated():
    t = np.arange(0, 3001, 10) * MS  # poses at 100 Hz for 3 s
    ct = np.array([0, 1020, 2000]) * MS  # a command at 1.02 s: the 1.00 s step still has the old one
    cmd = CommandStream(ct, np.array([[0.1, 1.0], [0.5, 2.0], [-0.2, 3.0]]))
    out = resample(_line(t), cmd, ResampleOptions(max_gap_s=1.5))
    steer = out.rows[:, COL["steer_cmd"]]
    tt = out.rows[:, 0]
    np.testing.assert_array_equal(steer[tt < 1.02], 0.1)
    np.testing.assert_array_equal(steer[(tt >= 1.02) & (tt < 2.0)], 0.5)
    np.testing.assert_array_equal(steer[tt >= 2.0], -0.2)


def test_split_at_pose_gaps_and_stale_commands():
    a = np.arange(0, 5001, 10) * MS
    b = a + 5400 * MS  # a 0.4 s pose gap
    t = np.concatenate([a, b])
    out = resample(_line(t), _cmds(t), ResampleOptions(max_gap_s=0.2))
    assert out.steps_per_traj == (101, 101) and out.stretches == 2
    out = resample(_line(t), _cmds(t), ResampleOptions(max_gap_s=0.5))
    assert len(out.steps_per_traj) == 1  # the same gap, allowed
    # Commands stop for 1 s in the middle of continuous poses.
    ct = t[(t < 2000 * MS) | (t > 3000 * MS)]
    out = resample(_line(a), _cmds(ct), ResampleOptions(max_gap_s=0.2))
    assert out.stretches == 2 and sum(out.steps_per_traj) < 101


def test_cut_into_trajectories_and_keep_remainders_of_one_window():
    t = np.arange(0, 50_001, 10) * MS  # 50 s: 1001 grid steps
    out = resample(_line(t), _cmds(t), ResampleOptions(trajectory_length_s=20))
    assert out.steps_per_traj == (400, 400, 201) and out.discarded == 0
    t = np.arange(0, 40_450, 10) * MS  # 40.44 s: 809 grid steps, remainder 9 < one window
    out = resample(_line(t), _cmds(t), ResampleOptions(trajectory_length_s=20))
    assert out.steps_per_traj == (400, 400) and out.discarded == 1 and out.discarded_steps == 9
    t = np.arange(0, (WINDOW_STEPS - 1) * 50 + 1, 10) * MS  # exactly one window: 18 steps
    assert resample(_line(t), _cmds(t)).steps_per_traj == (WINDOW_STEPS,)
    t = np.arange(0, (WINDOW_STEPS - 2) * 50 + 1, 10) * MS  # one step short of a window
    out = resample(_line(t), _cmds(t))
    assert out.steps_per_traj == () and out.longest_stretch_steps == WINDOW_STEPS - 1


def test_equal_timestamps_use_the_last_sample():
    t = np.array([0, 10, 10, 20, 30] + list(range(40, 2000, 10))) * MS
    pose = _line(t)
    pos = pose.position.copy()
    pos[1] += 5.0  # the first of the two samples at 10 ms is a stale duplicate
    out = resample(PoseStream(t, pos, pose.quat), _cmds(t))
    assert np.abs(out.rows[:, 1:4] - _line(out.start_ns[0] + np.arange(len(out.rows)) * 50 * MS).position).max() < 1e-9


# --- properties -----------------------------------------------------------------------------------
@st.composite
def streams(draw):
    n = draw(st.integers(2, 400))
    max_dt = draw(st.sampled_from([20, 60, 400]))  # ms; 400: gaps above every max_gap
    dts = draw(st.lists(st.integers(1, max_dt), min_size=n - 1, max_size=n - 1))
    t = np.concatenate([[0], np.cumsum(dts)]).astype(np.int64) * MS + draw(st.integers(0, 10**12)) * MS
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0) * draw(st.sampled_from([1e-3, 1.0, 1e3]))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    m = draw(st.integers(1, 200))
    ct = np.sort(rng.choice(np.arange(t[0] - 50 * MS, t[-1] + 50 * MS, MS), size=m))
    cvals = np.stack([rng.uniform(-1, 1, m), rng.uniform(0, 10, m)], axis=1)
    opts = ResampleOptions(
        max_gap_s=draw(st.sampled_from([0.05, 0.2, 0.5])),
        trajectory_length_s=draw(st.sampled_from([1.0, 5.0, 20.0])),
    )
    return PoseStream(t, pos, quat), CommandStream(ct, cvals), opts


@settings(max_examples=50, deadline=None)
@given(streams())
def test_resample_properties(data):
    pose, cmd, opts = data
    out = resample(pose, cmd, opts)
    event(f"trajectories: {min(len(out.steps_per_traj), 3)}")
    assert len(out.rows) == sum(out.steps_per_traj)
    assert out.rows.shape[1] == 15
    # No NaN except the (absent) velocities; times count 0, 0.05, ... in every trajectory.
    finite = np.delete(out.rows, [COL[c] for c in ("vx", "vy", "vz", "wx", "wy", "wz")], axis=1)
    assert np.isfinite(finite).all()
    off = np.cumsum([0, *out.steps_per_traj])
    for a, b in zip(off[:-1], off[1:]):
        assert opts.min_steps <= b - a <= opts.trajectory_steps
        np.testing.assert_allclose(out.rows[a:b, 0], np.arange(b - a) * 0.05, atol=1e-12)
    assert all(b > a for a, b in zip(out.start_ns[:-1], out.start_ns[1:]))  # monotonic log time
    # Positions interpolate: inside the input's bounding box. Commands are held input values.
    if len(out.rows):
        lo, hi = pose.position.min(0), pose.position.max(0)
        tol = 1e-9 * (1 + np.abs(pose.position).max())
        assert (out.rows[:, 1:4] >= lo - tol).all() and (out.rows[:, 1:4] <= hi + tol).all()
        held = {tuple(v) for v in cmd.values}
        assert all(tuple(v) in held for v in out.rows[:, 13:15])
        rpy = out.rows[:, 4:7]
        assert (np.abs(rpy) <= np.pi + 1e-12).all()


@pytest.mark.parametrize("rate", [100.0, 37.0])
def test_sampled_stream_round_trip(rate):
    """Sampling at the grid points of a faster stream of the same motion reproduces the motion."""
    step = round(NS / rate)
    t = np.arange(0, 10 * NS + 1, step)
    out = resample(_line(t), _cmds(t))
    g = out.start_ns[0] + np.arange(len(out.rows)) * 50 * MS
    np.testing.assert_allclose(out.rows[:, 1:4], _line(g).position, atol=1e-9)
