"""Vehicles that change mid-drive (kinofleet.sim.scenarios): the combined inertia against a hand-built
tensor, a payload and a grip patch acting in the physics, and reset undoing them."""

from __future__ import annotations

import numpy as np
import pytest

from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.sim.scenarios import GripPatch, Payload, Scenario, combined_inertia
from kinofleet.sim.simulator import VehicleSimulator


def _tensor(values: np.ndarray, quat: np.ndarray) -> np.ndarray:
    import mujoco

    r = np.empty(9)
    mujoco.mju_quat2Mat(r, quat)
    r = r.reshape(3, 3)
    return r @ np.diag(values) @ r.T


def test_combined_inertia_is_the_parallel_axis_sum():
    # on an axis: 2 kg with diag(1, 2, 3) at the origin + 1 kg at (1, 0, 0) -> centre (1/3, 0, 0),
    # yy and zz gain 2·(1/3)² + 1·(2/3)² = 2/3, xx nothing
    mass, com, values, quat = combined_inertia(2.0, np.zeros(3), np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0, 0]),
                                               1.0, np.array([1.0, 0.0, 0.0]))  # fmt: skip
    assert mass == 3.0
    np.testing.assert_allclose(com, [1 / 3, 0, 0], atol=1e-12)
    np.testing.assert_allclose(_tensor(values, quat), np.diag([1.0, 2 + 2 / 3, 3 + 2 / 3]), atol=1e-12)
    # off-axis, from a rotated principal frame: the tensor about the new centre, written out by hand
    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # 0.6 rad about z
    i0 = _tensor(np.array([0.02, 0.05, 0.06]), q)
    at, m0, m1 = np.array([-0.1, 0.05, 0.08]), 3.5, 1.2
    mass, com, values, quat = combined_inertia(m0, np.zeros(3), np.array([0.02, 0.05, 0.06]), q, m1, at)
    c = m1 * at / (m0 + m1)
    d0, d1 = -c, at - c
    expect = i0 + m0 * (d0 @ d0 * np.eye(3) - np.outer(d0, d0)) + m1 * (d1 @ d1 * np.eye(3) - np.outer(d1, d1))
    np.testing.assert_allclose(com, c, atol=1e-12)
    np.testing.assert_allclose(_tensor(values, quat), expect, atol=1e-12)
    assert (values > 0).all() and np.isclose(np.linalg.norm(quat), 1.0)


def test_scenarios_round_trip_and_refuse_nonsense():
    s = Scenario("both", Payload(5.0, 2.0, (-0.1, 0.0, 0.05)), (GripPatch(((1.0, 2.0), (3.0, 4.0)), 1.5, 0.4),))
    assert Scenario.from_json(s.to_json()) == s and s.change_time() == 5.0
    np.testing.assert_array_equal(s.patches[0].contains(np.array([[1.0, 3.4], [3.0, 3.0], [9.0, 9.0]])),
                                  [True, True, False])  # fmt: skip
    for bad in (lambda: Payload(-1.0, 1.0), lambda: Payload(1.0, 0.0), lambda: GripPatch(((0.0, 0.0),), 0.0, 0.5),
                lambda: GripPatch((), 1.0, 0.5), lambda: GripPatch(((0.0, 0.0),), 1.0, -0.1)):  # fmt: skip
        with pytest.raises(KinofleetError):
            bad()


def _drive(sim: VehicleSimulator, steps: int, scenario: Scenario | None = None, steer: float = 0.4) -> np.ndarray:
    poses = [sim.start()]
    for k in range(steps):
        if scenario is not None:
            scenario.apply(sim, k * 0.05)
        poses.append(sim.step(steer, 4.0))
    return np.array(poses)


@pytest.mark.slow
def test_a_payload_and_a_grip_patch_change_the_physics_and_reset_undoes_them():
    spec = VehicleSpec.create("v", [1.0, 0.75, 1.0])
    sim = VehicleSimulator(spec)
    base = _drive(sim, 60)
    total = sim.model.body_mass.sum()
    # a payload loaded at 1 s: the chassis sinks onto its springs and the turn differs from then on
    loaded = _drive(sim, 60, Scenario("payload", Payload(1.0, 3.5, (-0.1, 0.0, 0.06))))
    assert np.isclose(sim.model.body_mass.sum(), total + 3.5)
    assert np.isclose(sim.model.body_subtreemass[0], total + 3.5)  # the derived constants follow (mj_setConst)
    np.testing.assert_array_equal(loaded[:21], base[:21])  # identical until it is loaded
    assert loaded[-1, 2] < base[-1, 2] - 0.005  # sits lower
    assert np.abs(loaded[-1, :2] - base[-1, :2]).max() > 0.05
    # reset restores the vehicle as built: the same drive again, bit for bit
    np.testing.assert_array_equal(_drive(sim, 60), base)
    # a grip patch under the whole turn: the tires slide; one far away changes nothing
    far = Scenario("far", patches=(GripPatch(((100.0, 100.0),), 1.0, 0.2),))
    np.testing.assert_array_equal(_drive(sim, 60, far), base)
    wet = Scenario("wet", patches=(GripPatch(((0.0, 0.0),), 50.0, 0.25),))
    slid = _drive(sim, 60, wet)
    assert np.isclose(sim.model.geom_friction[sim._tires, 0], 0.25 * 0.75).all()

    def side_slip(p: np.ndarray) -> float:  # mean |sideways displacement| per step in the body frame, m
        d, yaw = np.diff(p[:, :2], axis=0), p[:-1, 5]
        return float(np.abs(-np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]).mean())

    assert side_slip(slid) > 2 * side_slip(base)  # less grip: the tires slide sideways
    np.testing.assert_array_equal(_drive(sim, 60), base)


@pytest.mark.slow
def test_closed_loop_step_of_a_tracked_vehicle_reproduces_run():
    """The closed loop's step mixes a tracked vehicle's throttle as the data collection's run does."""
    sim = VehicleSimulator(VehicleSpec.create("t", [1.0, 0.75, 1.0], embodiment="tracked"))
    steer, speed = np.sin(np.arange(30) * 0.2), np.full(30, 3.0)
    rows = sim.run(steer, speed, n_runup=0).rows
    poses = [sim.start()] + [sim.step(a, b) for a, b in zip(steer[:-1], speed[:-1])]
    np.testing.assert_allclose(np.array(poses), rows[:, 1:7], atol=1e-9)
