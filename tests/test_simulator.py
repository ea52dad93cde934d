"""The MuJoCo vehicle model and driver loop (docs/protocol.md §2)."""

import itertools

import mujoco
import numpy as np
import pytest

from conftest import drive_exploration_cleanly
from kinofleet.data.schema import COL, DT
from kinofleet.data.vehicle import CONFIG_RANGES, NOMINAL_CONFIGURATION, VehicleSpec
from kinofleet.sim.driver import ExplorationDriver, SpeedController
from kinofleet.sim.mjcf import CORNERS, STEERED, build_mjcf, build_model
from kinofleet.sim.simulator import VehicleSimulator, simulate_fleet, simulate_trajectory, trajectory_rng

BOX_CORNERS = list(itertools.product(*CONFIG_RANGES.values()))


def _spec(c, name="v"):
    return VehicleSpec.create(name, c)


@pytest.mark.slow
def test_stable_names_in_every_model():
    for c in [BOX_CORNERS[0], BOX_CORNERS[-1]]:
        m = build_model(_spec(c))
        names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)}
        assert {"chassis", *(f"wheel_{c}" for c in CORNERS), *(f"steer_{c}" for c in STEERED)} <= names
        for s in ("imu_velocimeter", "imu_gyro", "imu_accel"):
            assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, s) >= 0
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "imu") >= 0
        assert m.nu == 6


@pytest.mark.slow
def test_configuration_enters_the_model():
    base = build_model(_spec(NOMINAL_CONFIGURATION))
    heavy = build_model(_spec((2.0, 0.75, 1.0)))
    slippery = build_model(_spec((1.0, 0.6, 1.0)))
    stiff = build_model(_spec((1.0, 0.75, 1.5)))
    chassis = mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_BODY, "chassis")
    assert heavy.body_mass[chassis] == pytest.approx(2 * base.body_mass[chassis])
    assert np.allclose(heavy.body_inertia[chassis], 2 * base.body_inertia[chassis])
    tire = mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_GEOM, "tire_fl")
    assert slippery.geom_friction[tire, 0] == pytest.approx(0.6)
    assert slippery.geom_priority[tire] > slippery.geom_priority[0]  # the tire value is the one in force
    susp = mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_JOINT, "susp_rl")
    assert stiff.jnt_stiffness[susp] == pytest.approx(1.5 * base.jnt_stiffness[susp])
    assert 'angle="radian"' in build_mjcf(_spec(NOMINAL_CONFIGURATION))


@pytest.mark.slow
@pytest.mark.parametrize("config", BOX_CORNERS + [NOMINAL_CONFIGURATION], ids=str)
def test_every_corner_drives_20s_cleanly(config):
    """Loads, steps and drives 20 s of exploration with no warning, no NaN and no rollover."""
    rows = drive_exploration_cleanly(VehicleSimulator(_spec(config)))
    assert np.allclose(np.diff(rows[:, 0]), DT)


@pytest.mark.slow
def test_logged_commands_are_the_zero_order_held_samples():
    sim = VehicleSimulator(_spec(NOMINAL_CONFIGURATION))
    res = simulate_trajectory(sim, 0, seed=3, duration=2.0)
    rng = trajectory_rng(3, "v", 0, 0)
    driver = ExplorationDriver.sample(rng)
    steer, speed = driver.commands(np.arange(40) * DT)
    assert np.array_equal(res.rows[:, COL["steer_cmd"]], steer)
    assert np.array_equal(res.rows[:, COL["speed_cmd"]], speed)


def test_exploration_driver_distributions():
    lo, hi = [], []
    for i in range(300):
        d = ExplorationDriver.sample(np.random.default_rng(i))
        assert 0.1 <= d.steer_freq <= 0.5 and 0.1 <= d.speed_freq <= 2.5
        steer, speed = d.commands(np.linspace(0, 60, 6001))
        assert steer.min() >= -1 and steer.max() <= 1
        lo.append(speed.min())
        hi.append(speed.max())
    assert min(lo) >= 3.0 and max(lo) <= 4.0 + 1e-3
    assert min(hi) >= 8.0 - 1e-3 and max(hi) <= 10.0


def test_speed_controller_feedforward_and_antiwindup():
    c = SpeedController(free_speed=16.0)
    assert c(8.0, 8.0) == pytest.approx(0.5)  # at the target: pure feed-forward
    for _ in range(100):
        assert c(16.0, 0.0) == 1.0  # saturated
    assert c.integral == 0.0  # no wind-up while saturated
    c.reset()
    assert c(4.0, 5.0) < 0.25  # too fast: below feed-forward


def _accel_time(alpha_m):
    sim = VehicleSimulator(_spec((alpha_m, 0.75, 1.0)))
    speed = np.r_[np.full(100, 3.0), np.full(200, 12.0)]
    rows = sim.run(np.zeros(300), speed, n_runup=0).rows
    v, t = np.hypot(rows[:, COL["vx"]], rows[:, COL["vy"]]), rows[:, 0]
    assert v[90:100] == pytest.approx(3.0, abs=0.15)  # the controller holds 3 m/s first
    return t[100 + np.argmax(v[100:] >= 8.0)] - t[100 + np.argmax(v[100:] >= 3.0)]


def _peak_lateral_accel(mu):
    sim = VehicleSimulator(_spec((1.0, mu, 1.0)))
    rows = sim.run(np.ones(160), np.full(160, 4.0), n_runup=0).rows  # full lock at 4 m/s
    a = np.gradient(rows[:, [COL["vx"], COL["vy"]]], DT, axis=0)
    yaw = rows[:, COL["yaw"]]
    a_lat = -np.sin(yaw) * a[:, 0] + np.cos(yaw) * a[:, 1]
    return np.abs(a_lat[40:]).max()


def _roll_rms(alpha_s):
    sim = VehicleSimulator(_spec((1.0, 0.75, alpha_s)))
    t = np.arange(300) * DT
    rows = sim.run(np.sin(2 * np.pi * 0.5 * t), np.full(300, 5.0), n_runup=0).rows
    return np.sqrt(np.mean(rows[60:, COL["roll"]] ** 2))


@pytest.mark.slow
def test_heavier_chassis_accelerates_slower():
    times = [_accel_time(a) for a in (0.5, 1.0, 2.0, 4.0)]
    assert all(a < b for a, b in zip(times, times[1:])), times
    assert times[-1] > 2 * times[1]


@pytest.mark.slow
def test_lower_friction_lower_peak_lateral_acceleration():
    peaks = [_peak_lateral_accel(mu) for mu in (0.6, 0.75, 0.9)]
    assert peaks[0] < peaks[1] < peaks[2], peaks
    for mu, p in zip((0.6, 0.75, 0.9), peaks):
        assert 0.7 * mu * 9.81 < p < 1.2 * mu * 9.81  # the cornering limit is about mu * g


@pytest.mark.slow
def test_softer_springs_roll_more():
    rms = [_roll_rms(s) for s in (0.6, 1.0, 1.8)]
    assert rms[0] > rms[1] > rms[2], rms
    assert rms[0] > 1.5 * rms[2]


@pytest.mark.slow
def test_same_seed_same_rows_and_seed_matters():
    spec = _spec(NOMINAL_CONFIGURATION, "det")
    a = simulate_fleet([spec], 2, seed=5, duration=3.0, workers=1)[0].rows
    b = simulate_fleet([spec], 2, seed=5, duration=3.0, workers=1)[0].rows
    c = simulate_fleet([spec], 2, seed=6, duration=3.0, workers=1)[0].rows
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


@pytest.mark.slow
def test_rollover_is_discarded_and_redrawn(monkeypatch):
    """A run flagged as a rollover is re-drawn with the next attempt's seed and counted."""
    sim = VehicleSimulator(_spec(NOMINAL_CONFIGURATION))
    real_run = sim.run
    calls = []

    def flaky(steer, speed, n_runup, yaw0=0.0):
        calls.append(yaw0)
        out = real_run(steer, speed, n_runup, yaw0)
        if len(calls) <= 2:
            q = sim.data.qpos
            q[3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # on its side: 90 degrees of roll
            buf = np.zeros((3, 13))
            buf[:, 3:7] = q[3:7]
            out.rows, out.reason = None, sim._failure(buf)
        return out

    monkeypatch.setattr(sim, "run", flaky)
    res = simulate_trajectory(sim, 0, seed=0, duration=1.0)
    assert res.discarded == {"rollover": 2}
    assert len(set(calls)) == 3  # each attempt drew new commands
