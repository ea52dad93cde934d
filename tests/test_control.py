"""MPPI path tracking (kinofleet.control.mppi), reference paths (kinofleet.control.paths) and the closed loop
(kinofleet.control.drive): an analytic kinematic car tracks a line and a circle; on the simulator a
well-matched model tracks a path and another vehicle's model does measurably worse (slow)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from kinofleet.cli import app
from kinofleet.control.drive import DriveConfig, drive, observe, pure_pursuit, write_drive
from kinofleet.control.mppi import MPPIConfig, MPPIController, SequenceMPPI, TrackingCost
from kinofleet.control.onnx_export import OnnxPredictor, export_onnx
from kinofleet.control.paths import make_path, nearest_column, polyline
from kinofleet.data.schema import DT
from kinofleet.data.transitions import Normalization, next_state, trajectory_transitions
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.models.anycar import AnyCarConfig, AnyCarModel
from kinofleet.models.history_mlp import HistoryMLP, HistoryMLPConfig
from kinofleet.models.predictors import History, PlainPredictor, predictor_for
from kinofleet.sim.simulator import VehicleSimulator

runner = CliRunner()

# Tracking bounds of the analytic tests: the mean |cross-track| after the first 2 s, and the largest
# (measured with _track, the defaults and 256 samples: line 0.020 m mean / 0.064 m max from a 0.5 m
# offset, circle of radius 6 m at 5 m/s 0.028 m / 0.082 m).
LINE_MEAN_M, CIRCLE_MEAN_M, MAX_M = 0.05, 0.06, 0.20


class KinematicCar:
    """An analytic kinematic car as a kinodynamics model (state [roll, pitch, yaw_rate, v]): first-order
    speed response (tau), yaw rate ``v tan(lock · steer) / L``, pose change along the mean heading."""

    def __init__(self, wheelbase: float = 0.34, lock: float = 0.45, tau: float = 0.3) -> None:
        self.wheelbase, self.lock, self.tau = wheelbase, lock, tau

    def __call__(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        v = s[:, 3] + (u[:, 1] - s[:, 3]) * (1 - math.exp(-DT / self.tau))
        dyaw = v * torch.tan(self.lock * u[:, 0]) / self.wheelbase * DT
        z = torch.zeros_like(v)
        return torch.stack([v * DT * torch.cos(dyaw / 2), v * DT * torch.sin(dyaw / 2), z, z, z, dyaw], dim=1)


def _track(path, pose, steps: int, samples: int = 256, seed: int = 0, risk: float = 0.0, spread=None):
    """Close the loop on the kinematic car itself; |cross-track| per step and the commands."""
    car = KinematicCar()
    config = MPPIConfig(samples=samples, seed=seed, risk=risk)
    ctrl = MPPIController(PlainPredictor(car, extended=False), path, config, speed=5.0, spread=spread)
    state, pose = torch.tensor([0.0, 0.0, 0.0, 5.0]), np.asarray(pose, dtype=np.float64)
    errs, cmds = [], []
    for _ in range(steps):
        u = ctrl.command(pose, state.numpy())
        y = car(state[None], torch.tensor(u, dtype=torch.float32)[None])[0].double().numpy()
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose = pose + np.array([c * y[0] - s * y[1], s * y[0] + c * y[1], y[5]])
        state = next_state(torch.tensor(y, dtype=torch.float32))
        _, e, _ = path.locate(torch.tensor(pose[:2]), ctrl.progress - 4, 40)
        errs.append(abs(float(e)))
        cmds.append(u)
    return np.array(errs), np.array(cmds)


def test_mppi_tracks_a_straight_line_from_an_offset():
    line = polyline("line", np.stack([np.linspace(0, 80, 801), np.zeros(801)], 1), False, 0.25)
    errs, cmds = _track(line, [0.0, 0.5, 0.0], 200)
    assert errs[:5].mean() > 0.4  # it starts off the line
    assert errs[40:].mean() < LINE_MEAN_M and errs[40:].max() < MAX_M
    assert abs(cmds[40:, 1].mean() - 5.0) < 1.0  # and keeps near the reference speed


def test_mppi_tracks_a_circle():
    r = 6.0
    t = np.linspace(0, 2 * np.pi, 2001)
    circle = polyline("circle", np.stack([r * np.sin(t), r - r * np.cos(t)], 1), True, 0.25)
    errs, cmds = _track(circle, [0.0, 0.0, 0.0], int(circle.length / 5.0 / DT))
    assert errs[40:].mean() < CIRCLE_MEAN_M and errs.max() < MAX_M
    # steady left turn: the mean command is the kinematic steer for radius r
    steer_ss = math.atan(0.34 / r) / 0.45
    assert abs(np.median(cmds[40:, 0]) - steer_ss) < 0.05


def test_controller_is_seeded_and_leaves_the_global_rng_alone():
    path = make_path("oval")
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = _track(path, [0.0, 0.0, 0.0], 5, samples=64, seed=3)[1]
    assert torch.equal(torch.get_rng_state(), before)
    b = _track(path, [0.0, 0.0, 0.0], 5, samples=64, seed=3)[1]
    c = _track(path, [0.0, 0.0, 0.0], 5, samples=64, seed=4)[1]
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_sequence_mppi_gives_pytorch_mppis_commands_bitwise():
    """SequenceMPPI skips pytorch_mppi's per-step loop (held pose, zero running cost): the same
    commands, bit for bit, as the library's own MPPI over the same terminal cost."""
    from pytorch_mppi import MPPI

    def drive_with(cls):
        car = KinematicCar()
        ctrl = MPPIController(PlainPredictor(car, extended=False), make_path("figure8"), MPPIConfig(samples=128, seed=5),
                              speed=5.0)  # fmt: skip
        assert type(ctrl.mppi) is SequenceMPPI
        ctrl.mppi.__class__ = cls
        state, pose, cmds = torch.tensor([0.0, 0.0, 0.0, 5.0]), np.array([0.0, 0.1, 0.05]), []
        for _ in range(25):
            u = ctrl.command(pose, state.numpy())
            y = car(state[None], torch.tensor(u, dtype=torch.float32)[None])[0].double().numpy()
            c, s = math.cos(pose[2]), math.sin(pose[2])
            pose = pose + np.array([c * y[0] - s * y[1], s * y[0] + c * y[1], y[5]])
            state = next_state(torch.tensor(y, dtype=torch.float32))
            cmds.append(u)
        return np.array(cmds), ctrl.mppi.U.clone()

    (ours, u_ours), (theirs, u_theirs) = drive_with(SequenceMPPI), drive_with(MPPI)
    assert np.array_equal(ours, theirs) and torch.equal(u_ours, u_theirs)
    assert np.ptp(ours[:, 0]) > 0.05  # it steered: the comparison is not of constant commands


def test_risk_penalises_predicted_spread_and_a_constant_spread_changes_nothing():
    line = polyline("line", np.stack([np.linspace(0, 80, 801), np.zeros(801)], 1), False, 0.25)

    def steering_spread(state0, actions):  # a model unsure of itself when it steers: 0.3 m per unit of steer
        std = 0.3 * torch.cumsum(actions[..., :1].abs(), dim=1)  # (N, T, 1)
        return std.expand(-1, -1, 3)

    def constant_spread(state0, actions):
        return torch.full((*actions.shape[:2], 3), 0.2)

    errs, cmds = _track(line, [0.0, 0.5, 0.0], 30)
    _, same = _track(line, [0.0, 0.5, 0.0], 30, risk=1.0, spread=constant_spread)
    # the same cost added to every sample: the same choice (up to float rounding, which the loop amplifies later)
    np.testing.assert_allclose(same[:5], cmds[:5], atol=1e-4)
    risky_errs, risky = _track(line, [0.0, 0.5, 0.0], 30, risk=5.0, spread=steering_spread)
    assert np.abs(risky[:15, 0]).mean() < 0.7 * np.abs(cmds[:15, 0]).mean()  # it steers less ...
    assert risky_errs[:5].mean() > errs[:5].mean() and risky_errs.max() < 0.6  # slower back, never running away
    with pytest.raises(KinofleetError, match="risk > 0 needs the model's predictive spread"):
        MPPIController(PlainPredictor(KinematicCar(), extended=False), line, MPPIConfig(risk=1.0), speed=5.0)
    with pytest.raises(KinofleetError, match="MPPI risk must be a number >= 0"):
        MPPIConfig(risk=-1.0)


def test_tracking_cost_by_hand():
    line = polyline("line", np.stack([np.linspace(0, 20, 81), np.zeros(81)], 1), False, 0.25)
    cost = TrackingCost(line, 5.0, w_cross_track=2.0, w_heading=3.0, w_speed=0.5, w_steer_rate=7.0)
    poses = torch.tensor([[[1.0, 0.0, 0.0], [1.25, 0.0, 0.0]], [[1.0, 0.3, 0.0], [1.25, 0.3, math.pi / 2]]])
    targets = torch.zeros(2, 2, 6)
    targets[..., 0] = 5.0 * DT  # exactly the reference speed
    actions = torch.zeros(2, 2, 2)
    actions[1, 1, 0] = 0.5
    c = cost(poses, targets, actions, 0, 80, 0.0)
    assert float(c[0]) == pytest.approx(0.0, abs=1e-9)
    assert float(c[1]) == pytest.approx(2 * 2 * 0.09 + 3 * 1.0 + 7 * 0.25, rel=1e-5)


def test_paths_start_at_the_origin_along_x_with_the_right_lengths():
    r = 6.0
    for name, length in (("figure8", 4 * math.pi * r), ("oval", 4 * r + 2 * math.pi * r)):
        p = make_path(name, size=r)
        assert p.closed and p.length == pytest.approx(length, rel=2e-3)
        assert np.allclose(p.points[0], 0) and abs(p.headings[0]) < 0.05
    s = make_path("slalom", size=r)
    assert not s.closed and s.points[-1, 0] == pytest.approx(10 * r, abs=0.3) and abs(s.points[:, 1]).max() <= r / 2
    idx, cross, _ = make_path("oval").locate(torch.tensor([[3.0, 0.5], [3.0, -0.2]]), 0, 40)
    assert idx.tolist() == [12, 12] and cross.tolist() == pytest.approx([0.5, -0.2])  # left positive
    with pytest.raises(KinofleetError, match="--path"):
        make_path("spiral")


def test_nearest_path_point_is_the_brute_force_nearest_of_the_window():
    """``locate`` (one product for the squared distances, one integer minimum) and ``nearest`` against
    the plain distance to every window point, on positions scattered round a closed path's
    wrap-around and a figure-8's crossing, in float64 and in the controller's float32."""
    gen = torch.Generator().manual_seed(0)
    for name, start in (("oval", -20), ("figure8", 40)):
        path = make_path(name)
        count = 51
        win = path.window(start, count)
        near = torch.as_tensor(path.points[win])[torch.randint(count, (300,), generator=gen)]  # (300, 2)
        xy = near + 0.8 * torch.randn(300, 2, generator=gen, dtype=torch.float64)
        idx, cross, head = path.locate(xy.view(20, 15, 2), start, count)  # any leading shape
        pts = torch.as_tensor(path.points[win])
        brute = ((xy[:, None, :] - pts[None]) ** 2).sum(-1).argmin(-1)  # (300,) into the window
        assert idx.reshape(-1).tolist() == torch.as_tensor(win)[brute].tolist()
        off = xy - pts[brute]
        h = torch.as_tensor(path.headings[win])[brute]
        torch.testing.assert_close(cross.reshape(-1), -torch.sin(h) * off[:, 0] + torch.cos(h) * off[:, 1])
        # the controller's progress: the same nearest point of one position, exact in float64
        assert [path.nearest(p, start, count) for p in xy.numpy()] == torch.as_tensor(win)[brute].tolist()
        # float32, as the controller's cost calls it: the point taken is the nearest within the
        # search's resolution (2^-17 of the squared distance, 51 points) and its offsets are its own
        idx32, cross32, head32 = path.locate(xy.float(), start, count)
        pos = {int(i): k for k, i in enumerate(win)}
        taken = torch.tensor([pos[int(i)] for i in idx32])  # (300,) into the window
        d2 = ((xy[:, None, :] - pts[None]) ** 2).sum(-1)  # (300, W) float64
        best, got = d2.gather(1, brute[:, None])[:, 0], d2.gather(1, taken[:, None])[:, 0]
        assert bool((got <= best * (1 + 2e-5) + 1e-9).all()) and (taken == brute).float().mean() > 0.99
        h32 = torch.as_tensor(path.headings[win])[taken]
        off32 = xy - pts[taken]
        torch.testing.assert_close(head32.double(), h32, atol=1e-6, rtol=0)
        torch.testing.assert_close(
            cross32.double(), -torch.sin(h32) * off32[:, 0] + torch.cos(h32) * off32[:, 1], atol=2e-5, rtol=0
        )


def test_nearest_column_packs_the_index_into_the_distance_by_hand():
    """The integer minimum over distances with the column in their low bits: the smallest of each
    row, the first of two equal ones, a distance rounded just below zero still the smallest, and
    two distances closer than the packing's resolution resolved to the first column."""
    d2 = torch.tensor([
        [4.0, 1.0, 9.0, 1.0],  # tie: the first
        [0.5, 0.25, -1e-7, 3.0],  # rounded below zero: still the nearest
        [2.0 * (1 + 2**-22), 2.0 * (1 + 2**-23), 2.0, 7.0],  # 2 and 1 float32 steps above 2: in one bucket
        [1e-3, 1e-4, 1e-5, 1e-6],  # the last
    ])  # fmt: skip
    assert nearest_column(d2.clone()).tolist() == [1, 2, 0, 3]  # 4 columns: 2 low bits of each
    assert nearest_column(d2.double()).tolist() == [1, 2, 2, 3]  # float64: the exact smallest
    with pytest.raises(KinofleetError, match="float32 or float64"):
        nearest_column(d2.half())


def test_observe_gives_the_states_and_history_the_data_defines():
    rng = np.random.default_rng(0)
    rows = np.zeros((12, 15))
    rows[:, 1] = np.cumsum(rng.uniform(0.2, 0.3, 12))  # x
    rows[:, 2] = np.cumsum(rng.uniform(-0.05, 0.05, 12))  # y
    rows[:, 4:7] = rng.normal(scale=0.1, size=(12, 3))  # roll, pitch, yaw
    rows[:, 13:15] = rng.normal(size=(12, 2))
    poses, actions = rows[:, 1:7], rows[:, 13:15]
    tr = trajectory_transitions(rows, extended=True)  # states s_1..s_10, actions u_1..u_10, targets y_1..y_10
    t, k = 10, 3  # now: pose 10, actions 0..9 given
    state, hist = observe(poses[: t + 1], actions[:t], k, extended=True)
    np.testing.assert_allclose(state, tr.states[t - 1])  # s_t
    np.testing.assert_allclose(hist.states[0].numpy(), tr.states[t - 1 - k : t - 1], atol=1e-6)
    np.testing.assert_allclose(hist.actions[0].numpy(), tr.actions[t - 1 - k : t - 1], atol=1e-6)
    np.testing.assert_allclose(hist.targets[0].numpy(), tr.targets[t - 1 - k : t - 1], atol=1e-6)
    assert observe(poses[: t + 1], actions[:t], 0, extended=False)[1] is None


def test_pure_pursuit_of_the_run_up_by_hand():
    line = polyline("line", np.stack([np.linspace(0, 20, 81), np.zeros(81)], 1), False, 0.25)
    assert pure_pursuit(np.array([0.0, 0.0, 0, 0, 0, 0.0]), line, 0) == pytest.approx(0.0, abs=1e-12)
    # 0.5 m left of the line, heading along it: the target 2 m ahead is at bearing -atan(0.5/2)
    alpha, d = -math.atan2(0.5, 2.0), math.hypot(0.5, 2.0)
    expected = math.atan(2 * 0.34 * math.sin(alpha) / d) / 0.45
    assert pure_pursuit(np.array([0.0, 0.5, 0, 0, 0, 0.0]), line, 0) == pytest.approx(expected)
    # heading across the line (+y): the target is 90° to the right
    assert pure_pursuit(np.array([0.0, 0.0, 0, 0, 0, math.pi / 2]), line, 0) == pytest.approx(math.atan(-0.34) / 0.45)


def test_history_models_get_their_history_and_bounds_are_checked():
    norm = Normalization(np.zeros(4), np.ones(4), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6))
    torch.manual_seed(0)
    pred = predictor_for(AnyCarModel(AnyCarConfig(history=4, horizon=8, width=16, heads=2, mlp=32), norm), 4)
    path = make_path("oval")
    with pytest.raises(KinofleetError, match="at most 8 steps"):
        MPPIController(pred, path, MPPIConfig(samples=16, horizon=16), speed=5.0)
    ctrl = MPPIController(pred, path, MPPIConfig(samples=16, horizon=8), speed=5.0)
    with pytest.raises(KinofleetError, match="last 4 transitions"):
        ctrl.command([0, 0, 0], [0, 0, 0, 5.0], None)
    hist = History(torch.zeros(1, 4, 4), torch.zeros(1, 4, 2), torch.zeros(1, 4, 6))
    u = ctrl.command([0, 0, 0], [0, 0, 0, 5.0], hist)
    assert u.shape == (2,) and -1 <= u[0] <= 1 and 0 <= u[1] <= 12
    with pytest.raises(KinofleetError, match="--speed"):
        MPPIController(pred, path, MPPIConfig(horizon=8), speed=40.0)


def test_drive_cli_rejects_bad_input_in_one_line(tmp_path):
    from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel

    norm = Normalization(np.zeros(4), np.ones(4), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6))
    KinodynamicsModel(KinodynamicsConfig(), norm).save(tmp_path / "m")
    for args, fragment in (
        (["--vehicle", "v"], "expected NAME=ALPHA_M,MU_F,ALPHA_S"),
        (["--vehicle", "v=1,0.75,1", "--path", "spiral"], "--path 'spiral': expected one of figure8, oval, slalom"),
        (["--vehicle", "v=1,0.75,1", "--speed", "40"], "--speed 40"),
        (["--vehicle", "v=1,0.75,1", "--samples", "0"], "MPPI samples must be a positive integer"),
        (["--vehicle", "v=1,0.75,1", "--risk", "1"], "has no predictive spread"),
        (["--vehicle", "v=1,0.75,1", "--risk", "-1"], "--risk -1: expected a weight >= 0"),
        (["--vehicle", "v=1,0.75,1", "--scenario", "wet"], "--scenario 'wet': expected one of none, payload, low-grip"),
        (["--vehicle", "v=1,0.75,1", "--path", "slalom", "--laps", "2"], "laps need a closed path"),
        (["--vehicle", "v=1,0.75,1", "--kb", str(tmp_path)], "--kb: the knowledge base --online rehearses"),
        (["--vehicle", "v=1,0.75,1", "--online"], "--online: give --kb"),
        (["--vehicle", "v=1,0.75,1", "--configuration-known"], "--configuration-known: conditions the fleet prior"),
        (["--vehicle", "v=1,0.75,1", "--pretrained", str(tmp_path)], "--pretrained: the fleet prior's models"),
        (["--vehicle", "v=1,0.75,1", "--scenario", "payload", "--payload-kg", "0"], "payload mass 0.0 kg"),
    ):
        res = runner.invoke(app, ["drive", str(tmp_path / "m"), *args])
        assert res.exit_code == 2 and fragment in res.output, res.output
    res = runner.invoke(app, ["drive", str(tmp_path / "none"), "--vehicle", "v=1,0.75,1"])
    assert res.exit_code == 2 and "none" in res.output


# --- closed loop on the MuJoCo simulator (slow) ----------------------------------------------------
@pytest.mark.slow
def test_simulator_step_reproduces_run():
    sim = VehicleSimulator(VehicleSpec.create("v", [1.0, 0.75, 1.0]))
    steer, speed = np.sin(np.arange(30) * 0.2), np.full(30, 5.0)
    rows = sim.run(steer, speed, n_runup=0).rows
    poses = [sim.start()] + [sim.step(a, b) for a, b in zip(steer[:-1], speed[:-1])]
    np.testing.assert_allclose(np.array(poses), rows[:, 1:7], atol=1e-9)


@pytest.mark.slow
def test_history_models_and_onnx_drive_in_closed_loop(tmp_path):
    """Untrained history models get their history in the loop (run-up K + 1 steps), and an exported
    graph drives as its PyTorch model does."""
    norm = Normalization(np.array([0, 0, 0, 5.0, 0]), np.ones(5), np.array([0, 5.0]), np.ones(2),
                         np.array([0.25, 0, 0, 0, 0, 0]), np.full(6, 0.1))  # fmt: skip
    torch.manual_seed(0)
    spec = VehicleSpec.create("v", [1.0, 0.75, 1.0])
    cfg = DriveConfig(speed=4.0, max_time_s=1.5, mppi=MPPIConfig(samples=32, horizon=8))
    hist = HistoryMLP(HistoryMLPConfig(state_dim=5, hidden=(16, 16), history=3), norm)
    paper = Normalization(norm.state_mean[:4], norm.state_std[:4], *(norm.action_mean, norm.action_std),
                          *(norm.target_mean, norm.target_std))  # fmt: skip
    anycar = AnyCarModel(AnyCarConfig(history=5, horizon=8, width=16, heads=2, mlp=32), paper)
    for model in (hist, anycar):
        res = drive(predictor_for(model, model.history), spec, make_path("oval"), cfg)
        assert res.summary["runup_steps"] == model.history + 1
        assert res.summary["steps"] > model.history + 1 and np.isfinite(res.log).all()
    hist.save(tmp_path / "m")
    export_onnx(tmp_path / "m", tmp_path / "m.onnx")
    a = drive(predictor_for(hist, 3), spec, make_path("oval"), cfg)
    b = drive(OnnxPredictor.open(tmp_path / "m.onnx"), spec, make_path("oval"), cfg)
    assert len(a.log) == len(b.log)
    np.testing.assert_allclose(a.column("x"), b.column("x"), atol=1e-3)
    files = write_drive(b, tmp_path / "drive", {"title": "v"})
    assert json.loads(files["summary"].read_text())["runup_steps"] == 4
    assert files["tracking"].read_text().splitlines()[0].startswith("t,x,y,yaw")


# The closed-loop test's setting (docs/deployment.md): the heavy vehicle on the slalom at 6 m/s, MPPI
# 512 samples. Measured (seed 0): 0.111 m mean |cross-track| with its own model, 0.168 m with the light
# vehicle's (controller seeds 1, 2: 0.116 / 0.193 and 0.117 / 0.184); re-measured for issue 21 (seed 0):
# 0.122 / 0.164 m. Smaller budgets do not keep the ordering: 10 trajectories and 1,000 steps (256
# samples) or 20 and 1,000 (512) gave matched models worse than the mismatched one on controller
# seeds 0-2 (this test's commands with those flags), so the test keeps its budget.
MATCHED_MEAN_M = 0.15  # the stated tracking error of a well-matched model
WORSE_FACTOR = 1.3  # the mismatched model's mean |cross-track| is at least this much larger


@pytest.mark.slow
def test_closed_loop_matched_model_tracks_and_mismatched_does_worse(tmp_path):
    """A model trained on ample data of a vehicle (20 trajectories of 20 s) tracks a path on it within
    MATCHED_MEAN_M; the same controller with another vehicle's model (4.4 times lighter, more grip)
    does measurably worse. About 2-3 minutes on one loaded core (most of it training the two models).
    1500 training steps (2026-12-25, one drive each): matched 0.098 m, mismatched 0.176 m (1.8x; 0.214 m
    before the path search's packed minimum, which resolves near-ties differently); with 2000 steps
    0.145 / 0.231 m (the matched one 3 % under its bound), with 1200 0.097 / 0.122 m (1.26x: the drives
    are chaotic, one controller seed is one draw)."""
    fleet = tmp_path / "fleet"
    res = runner.invoke(app, ["simulate", str(fleet), "--vehicle", "light=0.8,0.85,1.0", "--vehicle",
                              "heavy=3.5,0.65,1.5", "--trajectories", "20", "--duration", "20", "--workers", "1"])  # fmt: skip
    assert res.exit_code == 0, res.output
    summaries = {}
    for name in ("heavy", "light"):
        res = runner.invoke(
            app,
            ["train", str(fleet), "--vehicle", name, "--out", str(tmp_path / name), "--steps", "1500", "--no-estimate"],
        )
        assert res.exit_code == 0, res.output
        out = tmp_path / f"drive-{name}"
        res = runner.invoke(app, ["drive", str(tmp_path / name), "--vehicle", "heavy=3.5,0.65,1.5", "--path", "slalom",
                                  "--speed", "6", "--size", "6", "--samples", "512", "--out", str(out)])  # fmt: skip
        assert res.exit_code == 0, res.output
        summaries[name] = json.loads((out / "summary.json").read_text())
    matched, mismatched = summaries["heavy"], summaries["light"]
    assert matched["completed"] and matched["failure"] is None
    assert matched["mean_abs_cross_track_m"] < MATCHED_MEAN_M
    assert mismatched["mean_abs_cross_track_m"] > WORSE_FACTOR * matched["mean_abs_cross_track_m"]
