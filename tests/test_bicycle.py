"""Dynamic bicycle baseline (docs/protocol.md §12): model maths, identification, checkpoints, evaluator."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from kinofleet.baselines.bicycle_fit import fit_bicycle, fit_windows, from_unit, to_unit
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import Transitions, Windows
from kinofleet.errors import KinofleetError
from kinofleet.fleet.evaluate import evaluate_model, score_predictions
from kinofleet.models.bicycle import (
    FORMAT,
    NOMINAL,
    PARAM_NAMES,
    BicycleGraph,
    BicycleModel,
    load_bicycle,
    simulate,
    simulate_torch,
)

SCALES = np.array([0.05, 0.035, 0.001, 0.055, 0.016, 0.08])  # of the order of a simulated fleet's
# A vehicle unlike the nominal start of the fit (every parameter moved).
TRUE = {
    "steer_gain": 0.32, "steer_tau": 0.04, "lf": 0.15, "lr": 0.19, "iz": 0.015, "mu": 0.7,
    "b_front": 10.0, "b_rear": 12.0, "c_shape": 1.5, "speed_tau": 0.4, "accel_max": 5.0,
    "brake_max": 8.0, "drag": 0.1, "vy_per_yaw_rate": 0.12, "roll0": 0.005, "roll_gain": 0.006,
    "roll_tau": 0.08, "pitch0": -0.01, "pitch_gain": -0.002, "pitch_tau": 0.06,
}  # fmt: skip
X_TRUE = np.array([TRUE[k] for k in PARAM_NAMES])


def _params(**changes) -> dict[str, float]:
    return {**dict(zip(PARAM_NAMES, NOMINAL)), **changes}


def _inputs(n: int, seed: int, extended: bool = False, horizon: int = 16):
    """Random initial states (n, S) and exploration-like actions (n, H, 2): sinusoidal steering
    over the full range, speed commands of 3–13 m/s (so the tyres saturate in some windows)."""
    rng = np.random.default_rng(seed)
    cols = [rng.normal(0, 0.02, n), rng.normal(-0.01, 0.01, n), rng.uniform(-2, 2, n), rng.uniform(2, 8, n)]
    if extended:
        cols.append(rng.normal(0, 0.3, n))
    t = np.arange(horizon) * 0.05
    phase = rng.uniform(0, 2 * np.pi, (n, 1))
    steer = np.sin(2 * np.pi * rng.uniform(0.2, 1.0, (n, 1)) * t + phase)
    speed = rng.uniform(3, 10, (n, 1)) + rng.uniform(0, 3, (n, 1)) * np.sin(
        2 * np.pi * rng.uniform(0.2, 2.5, (n, 1)) * t + phase
    )
    return np.stack(cols, axis=1), np.stack([steer, speed], axis=-1)


def _windows(n: int, seed: int, *, noise: float = 0.0, extended: bool = False, substeps: int = 2) -> Windows:
    """Windows whose targets the bicycle model with TRUE made (plus noise in metric-scale units)."""
    s0, acts = _inputs(n, seed, extended)
    y = simulate(X_TRUE, s0, acts, substeps=substeps)[0]
    y = y + noise * SCALES * np.random.default_rng(seed + 1).standard_normal(y.shape)
    return Windows(s0, acts, y, np.repeat(s0[:, None], acts.shape[1], axis=1))


def _as_trajectory(w: Windows) -> Transitions:
    """One 'trajectory' whose consecutive 16-row blocks are the windows (stride-16 windows give them back)."""
    n, h = w.actions.shape[:2]
    return Transitions(w.states.reshape(n * h, -1), w.actions.reshape(n * h, 2), w.targets.reshape(n * h, 6))


def _fit_cost(x: np.ndarray, w: Windows, substeps: int = 2) -> float:
    pred = simulate(x, w.state0, w.actions, substeps=substeps)[0]
    dims = [0, 1, 3, 4, 5]
    return float((((pred - w.targets)[..., dims] / SCALES[dims]) ** 2).mean())


# --- the model's maths against hand-built references -------------------------------------------
def test_straight_line_at_the_commanded_speed_is_uniform_motion():
    # no steering, speed command = speed, no drag: v stays, dx = v dt, nothing else moves;
    # roll and pitch relax exactly exponentially to their offsets (no acceleration)
    x = np.array(list(_params(drag=0.0, roll0=0.01, roll_tau=0.1, pitch0=-0.02, pitch_tau=0.3).values()))
    s0 = np.array([[0.03, 0.0, 0.0, 5.0], [0.0, 0.01, 0.0, 2.0]])
    acts = np.zeros((2, 16, 2))
    acts[:, :, 1] = s0[:, 3:4]
    y = simulate(x, s0, acts)[0]  # (2, 16, 6)
    np.testing.assert_allclose(y[..., 0], np.repeat(s0[:, 3:4], 16, 1) * 0.05, rtol=1e-12)
    np.testing.assert_allclose(y[..., [1, 2, 5]], 0.0, atol=1e-12)
    k = np.arange(1, 17)
    np.testing.assert_allclose(y[..., 3], 0.01 + (s0[:, :1] - 0.01) * np.exp(-0.05 * k / 0.1), rtol=1e-10)
    np.testing.assert_allclose(y[..., 4], -0.02 + (s0[:, 1:2] + 0.02) * np.exp(-0.05 * k / 0.3), rtol=1e-10)


def test_speed_follows_the_first_order_response_with_drag():
    # dv/dt = (v_cmd - v)/tau - c v, unsaturated: v(t) = v_inf + (v0 - v_inf) e^{-t/T}
    tau, c, v0, vc = 0.5, 0.2, 4.0, 5.0
    x = np.array(list(_params(speed_tau=tau, drag=c, accel_max=40.0, brake_max=40.0, mu=2.5).values()))
    acts = np.zeros((1, 16, 2))
    acts[..., 1] = vc
    y = simulate(x, np.array([[0.0, 0.0, 0.0, v0]]), acts, substeps=200)[0]
    rate = 1 / tau + c
    v_inf = vc / tau / rate
    t0, t1 = np.arange(16) * 0.05, np.arange(1, 17) * 0.05
    dx = v_inf * 0.05 + (v0 - v_inf) / rate * (np.exp(-rate * t0) - np.exp(-rate * t1))
    np.testing.assert_allclose(y[0, :, 0], dx, rtol=2e-3)


def test_mirrored_steering_mirrors_the_motion():
    x = np.array(list(_params(roll0=0.0, pitch0=0.0).values()))
    s0, acts = _inputs(20, seed=3)
    s0[:, :2] = [0.0, 0.0]
    mirror_s0, mirror_acts = s0 * [1, 1, -1, 1], acts * [-1, 1]
    y, ym = simulate(x, s0, acts)[0], simulate(x, mirror_s0, mirror_acts)[0]
    np.testing.assert_allclose(ym[..., [0, 2, 4]], y[..., [0, 2, 4]], atol=1e-12)
    np.testing.assert_allclose(ym[..., [1, 3, 5]], -y[..., [1, 3, 5]], atol=1e-12)


def test_parameter_sets_run_side_by_side_as_one_at_a_time():
    s0, acts = _inputs(7, seed=4, extended=True)
    xs = np.stack([NOMINAL, X_TRUE])
    both = simulate(xs, s0, acts)
    for i in range(2):
        np.testing.assert_array_equal(both[i], simulate(xs[i], s0, acts)[0])


def test_extended_state_sets_the_initial_lateral_velocity():
    # a car sliding sideways at 1 m/s with no yaw: the first step moves sideways, the paper state cannot
    x = np.array(list(_params(vy_per_yaw_rate=0.3).values()))
    acts = np.zeros((1, 16, 2))
    acts[..., 1] = 3.0
    y_ext = simulate(x, np.array([[0.0, 0.0, 0.0, 3.0, 1.0]]), acts)[0]
    y_paper = simulate(x, np.array([[0.0, 0.0, 0.0, 3.0]]), acts)[0]
    assert 0.03 < y_ext[0, 0, 1] < 0.05  # decelerating from 1 m/s over 50 ms
    assert y_paper[0, 0, 1] == 0.0  # v_lat = 0.3 m x yaw rate 0


# The torch maths (the ONNX export's graph) against simulate on the same inputs: in float64 to
# rounding; in float32 the first step to float32 rounding, a 16-step window to what the tyre dynamics
# grow that rounding to (measured over 8 seeds x 512 windows, both parameter sets, both state kinds:
# <= 3e-14 in float64; <= 7e-8 after one step, <= 1.0e-5 after 16 in float32, largest on dyaw)
TORCH_F64_ATOL, TORCH_F32_STEP_ATOL, TORCH_F32_WINDOW_ATOL = 1e-12, 1e-6, 1e-4


@pytest.mark.parametrize("extended", [False, True])
def test_torch_maths_equal_simulate(extended):
    for x, substeps in ((X_TRUE, 5), (NOMINAL, 3)):
        s0, acts = _inputs(256, seed=11, extended=extended)
        y64 = simulate_torch(x, torch.from_numpy(s0), torch.from_numpy(acts), substeps=substeps)
        assert y64.dtype == torch.float64 and y64.shape == (256, 16, 6)
        ref = simulate(x, s0, acts, substeps=substeps)[0]
        np.testing.assert_allclose(y64.numpy(), ref, rtol=0, atol=TORCH_F64_ATOL)
        s32, a32 = torch.from_numpy(s0).float(), torch.from_numpy(acts).float()
        ref = simulate(x, s32.double().numpy(), a32.double().numpy(), substeps=substeps)[0]  # the float32 inputs
        y32 = simulate_torch(x, s32, a32, substeps=substeps)
        assert y32.dtype == torch.float32
        np.testing.assert_allclose(y32[:, 0].double().numpy(), ref[:, 0], rtol=0, atol=TORCH_F32_STEP_ATOL)
        np.testing.assert_allclose(y32.double().numpy(), ref, rtol=0, atol=TORCH_F32_WINDOW_ATOL)
        # the export's module runs these steps (eagerly in a loop; traced, scanned: tests/test_export.py)
        model = BicycleModel(dict(zip(PARAM_NAMES, x)), substeps=substeps)
        torch.testing.assert_close(BicycleGraph(model)(s32, a32), y32, rtol=0, atol=0)
        # simulate in float32 (the controller's rollout, BicyclePredictor): the same float32 bounds
        n32 = simulate(x, s32.numpy(), a32.numpy(), substeps=substeps, dtype=np.float32)[0]
        assert n32.dtype == np.float32
        np.testing.assert_allclose(n32[:, 0], ref[:, 0], rtol=0, atol=TORCH_F32_STEP_ATOL)
        np.testing.assert_allclose(n32, ref, rtol=0, atol=TORCH_F32_WINDOW_ATOL)
        assert np.abs(n32 - ref).max() > 0  # it did run in float32
        y_pred = model.predictor().rollout(s32, a32)
        assert y_pred.dtype == torch.float32 and np.array_equal(y_pred.numpy(), n32)
    with pytest.raises(ValueError, match="20 entries"):
        simulate_torch(NOMINAL[:-1], s32, a32)


def test_unit_box_maps_back_and_forth():
    np.testing.assert_allclose(from_unit(to_unit(X_TRUE)), X_TRUE, rtol=1e-12)
    assert (to_unit(X_TRUE) > 0).all() and (to_unit(X_TRUE) < 1).all()


# --- identification ------------------------------------------------------------------------------
def test_fit_recovers_known_parameters_from_noise_free_data():
    w = _windows(150, seed=0)
    fit = fit_windows(w, SCALES, substeps=2, starts=1, start_nfev=200, max_nfev=200)
    got = np.array([fit.model.params[k] for k in PARAM_NAMES])
    np.testing.assert_allclose(got, X_TRUE, rtol=1e-3, atol=1e-6)
    assert fit.record["fit_mse_5d"] < 1e-8
    assert fit.record["fit"]["fixed"] == []


def test_fit_recovers_known_parameters_from_noisy_data():
    w = _windows(150, seed=1, noise=0.05)  # noise of 5 % of each metric scale on every target
    fit = fit_windows(w, SCALES, substeps=2, starts=2, start_nfev=100, max_nfev=200, seed=0)
    got = np.array([fit.model.params[k] for k in PARAM_NAMES])
    np.testing.assert_allclose(got, X_TRUE, rtol=0.05, atol=2e-4)
    # the optimum found is at least as good as the truth on the data it was fitted to
    assert _fit_cost(got, w) <= _fit_cost(X_TRUE, w) + 1e-9
    assert fit.record["fit_mse_5d"] == pytest.approx(_fit_cost(got, w), rel=1e-6)
    assert len(fit.record["start_costs_5d"]) == 2 and fit.record["nfev"] >= 2


def test_fit_from_trajectories_with_extended_state_fixes_the_unused_parameter():
    w = _windows(150, seed=2, extended=True)
    fit = fit_bicycle([_as_trajectory(w)], SCALES, stride=16, substeps=2, starts=1, start_nfev=100, max_nfev=100)
    rec = fit.record
    assert rec["fit"]["windows"] == 150 and rec["fit"]["trajectories"] == 1 and rec["fit"]["stride"] == 16
    assert rec["fit"]["fixed"] == ["vy_per_yaw_rate"] and fit.model.config.extended
    assert fit.model.params["vy_per_yaw_rate"] == pytest.approx(NOMINAL[PARAM_NAMES.index("vy_per_yaw_rate")])
    for k in PARAM_NAMES[:13]:  # the planar parameters
        assert fit.model.params[k] == pytest.approx(TRUE[k], rel=1e-3), k


def test_fit_is_deterministic_for_a_seed():
    w = _windows(40, seed=5, noise=0.05)
    a = fit_windows(w, SCALES, substeps=2, starts=2, start_nfev=5, max_nfev=10, seed=3)
    b = fit_windows(w, SCALES, substeps=2, starts=2, start_nfev=5, max_nfev=10, seed=3)
    assert a.model.params == b.model.params


def test_fit_rejects_bad_settings():
    w = _windows(5, seed=6)
    with pytest.raises(KinofleetError, match="metric scales"):
        fit_windows(w, [1.0, 1.0, 0.0, 1.0, 1.0, 1.0])
    with pytest.raises(KinofleetError, match="starts"):
        fit_windows(w, SCALES, starts=0)
    with pytest.raises(KinofleetError, match="16-step window"):
        fit_bicycle([_as_trajectory(w)], SCALES, min_start=100)


# --- the model as a kinodynamics model: evaluator, shapes, checkpoints --------------------------------
def test_rollout_and_one_step_call_on_torch_tensors():
    model = BicycleModel(TRUE)
    s0, acts = _inputs(6, seed=7)
    y = model.rollout(torch.tensor(s0, dtype=torch.float32), torch.tensor(acts, dtype=torch.float32))
    assert isinstance(y, torch.Tensor) and y.shape == (6, 16, 6)
    one = model(torch.tensor(s0), torch.tensor(acts[:, 0]))
    assert one.shape == (6, 6)
    np.testing.assert_allclose(one.numpy(), model.predict(s0, acts)[:, 0], rtol=1e-12)


def test_evaluate_model_scores_the_model_own_rollout():
    w = _windows(30, seed=8)
    traj = _as_trajectory(w)
    model = BicycleModel(TRUE, substeps=2)
    score = evaluate_model(model, [traj], SCALES, stride=16)
    assert score.windows == 30
    # its own data (the evaluator hands the model float32 inputs)
    assert score.rollout_mse_5d < 1e-10 and score.horizon_position_error_m < 1e-5
    other = evaluate_model(BicycleModel(_params()), [traj], SCALES, stride=16)
    ref = score_predictions(BicycleModel(_params()).predict(w.state0, w.actions), w.targets, SCALES)
    assert other.rollout_mse == pytest.approx(ref.rollout_mse, rel=1e-6) and other.rollout_mse > 0.1


@pytest.mark.parametrize(
    ("state_shape", "action_shape", "fragment"),
    [((4, 3), (4, 16, 2), "state0 must be"), ((4, 4), (4, 16, 3), "actions must be"), ((4, 5), (3, 16, 2), "W = 4")],
)
def test_bad_shapes_are_named(state_shape, action_shape, fragment):
    with pytest.raises(ValueError, match=fragment):
        BicycleModel(TRUE).predict(np.zeros(state_shape), np.zeros(action_shape))


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="mu=-1"):
        BicycleModel(_params(mu=-1.0))
    with pytest.raises(ValueError, match="missing \\['drag'\\]"):
        BicycleModel({k: v for k, v in _params().items() if k != "drag"})
    with pytest.raises(ValueError, match="substeps"):
        BicycleModel(TRUE, substeps=0)


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    w = _windows(40, seed=9, noise=0.05)
    fit = fit_windows(w, SCALES, substeps=2, starts=1, start_nfev=5, max_nfev=5)
    fit.model.save(tmp_path / "bike", record=fit.record)
    assert sorted(p.name for p in (tmp_path / "bike").iterdir()) == ["config.json"]  # JSON only, no pickle
    model, meta = load_bicycle(tmp_path / "bike")
    assert meta["format"] == FORMAT and meta["format_version"] == 1 and meta["state_kind"] == "paper"
    assert meta["nfev"] == fit.record["nfev"] and meta["model"]["substeps"] == 2 and meta["method"] == "bicycle"
    assert model.params == fit.model.params
    np.testing.assert_array_equal(model.metric_scales, SCALES)
    for ext in (False, True):
        s0, acts = _inputs(10, seed=10, extended=ext)
        np.testing.assert_array_equal(model.predict(s0, acts), fit.model.predict(s0, acts))
    assert BicycleModel.load(tmp_path / "bike").params == model.params


def test_load_reports_malformed_folders(tmp_path):
    with pytest.raises(KinofleetError, match="does not exist"):
        load_bicycle(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(KinofleetError, match="config.json: missing"):
        load_bicycle(tmp_path / "empty")
    BicycleModel(TRUE).save(tmp_path / "bike")
    path = tmp_path / "bike" / "config.json"
    meta = json.loads(path.read_text())
    for change, fragment in (
        ({"format": "kinofleet-kinodynamics-model"}, "field 'format' must be 'kinofleet-bicycle-model'"),
        ({"format_version": 99}, "format_version 99 is not supported"),
        ({"model": {"params": {**TRUE, "iz": math.inf}, "substeps": 5, "dt": 0.05}}, "parameter iz=inf"),
        ({"model": {"params": TRUE, "substeps": 5, "dt": 0.1}}, "model.dt"),
        ({"model": [1, 2]}, "field 'model' must be an object"),
        ({"state_kind": "any"}, "state_kind must be 'paper' or 'extended'"),
        ({"metric_scales": {"dx": 1.0}}, "field 'metric_scales'"),
    ):
        path.write_text(json.dumps({**meta, **change}))
        with pytest.raises(KinofleetError, match=fragment.replace("(", "\\(").replace("[", "\\[")):
            load_bicycle(tmp_path / "bike")


# --- on simulated driving (MuJoCo) ------------------------------------------------------------------
class ConstantVelocity:
    """The trivial model: speed, yaw rate (and v_lat) held, roll and pitch held, dz = 0."""

    def rollout(self, state0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        s = state0.double()
        h = actions.shape[1]
        v_lat = s[:, 4] if s.shape[1] == 5 else torch.zeros_like(s[:, 0])
        y = torch.stack([s[:, 3] * 0.05, v_lat * 0.05, 0 * s[:, 0], s[:, 0], s[:, 1], s[:, 2] * 0.05], dim=1)
        return y[:, None, :].expand(-1, h, -1)


@pytest.mark.slow
@pytest.mark.parametrize("extended", [False, True])
def test_fit_on_simulated_driving_beats_constant_velocity(adapt_dirs, extended):
    new, test = FleetDataset.open(adapt_dirs["new"]), FleetDataset.open(adapt_dirs["test"])
    name = new.names[0]
    scales = new.metric_scales
    fit = fit_bicycle(
        new.transitions(name, extended=extended), scales, stride=4, starts=2, start_nfev=10, max_nfev=40, seed=0
    )
    held_out = test.transitions(name, extended=extended)
    bike = evaluate_model(fit.model, held_out, scales, stride=4, min_start=100)
    trivial = evaluate_model(ConstantVelocity(), held_out, scales, stride=4, min_start=100)
    assert bike.windows == trivial.windows > 100
    assert bike.rollout_mse_5d < 0.7 * trivial.rollout_mse_5d, (bike, trivial)
    assert bike.horizon_position_error_m < 0.7 * trivial.horizon_position_error_m, (bike, trivial)
