"""ONNX export (kinofleet.control.onnx_export) and the predictors behind it: onnxruntime equals PyTorch
within 1e-5 for every model class kinofleet trains, the fitted bicycle's graph rolls out as its numpy
model and drives, the sidecar round-trips, bad cases fail in one line."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from kinofleet.cli import app
from kinofleet.control.onnx_export import (
    TOLERANCE,
    OnnxPredictor,
    Sidecar,
    export_onnx,
    read_sidecar,
    sidecar_path,
)
from kinofleet.data.transitions import Normalization, next_state
from kinofleet.errors import KinofleetError
from kinofleet.models.anycar import AnyCarConfig, AnyCarModel
from kinofleet.models.bicycle import NOMINAL, PARAM_NAMES, BicycleModel
from kinofleet.models.folders import load_folder
from kinofleet.models.history_mlp import HistoryMLP, HistoryMLPConfig
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig
from kinofleet.models.predictors import History, PlainPredictor, lift_to_world, predictor_for, shift_history

runner = CliRunner()


def _norm(s: int, seed: int = 0) -> Normalization:
    rng = np.random.default_rng(seed)
    return Normalization(*(rng.uniform(0.2, 1.5, k) * (1 if i % 2 else rng.choice([-1, 1], k)) + (i % 2) * 0.1
                           for i, k in enumerate((s, s, 2, 2, 6, 6))))  # fmt: skip


def _models():
    """One small untrained model of each class kinofleet trains (the MAML folder is a kinodynamics one)."""
    torch.manual_seed(0)
    plain = PlainMLP(PlainMLPConfig(cond_dim=3, width=24), _norm(5))
    plain.set_condition([0.3, -1.0, 2.0])
    return {
        "kinodynamics-paper": (KinodynamicsModel(KinodynamicsConfig(), _norm(4)), {}),
        "maml-extended": (KinodynamicsModel(KinodynamicsConfig(state_dim=5), _norm(5)), {"method": "maml"}),
        "plain-mlp": (plain, {"method": "kinofleet"}),
        "history-mlp-k0": (HistoryMLP(HistoryMLPConfig(state_dim=4, hidden=(16, 16)), _norm(4)), {}),
        "history-mlp-k3": (
            HistoryMLP(
                HistoryMLPConfig(state_dim=5, hidden=(16, 16), history=3, condition_dim=2),
                _norm(5),
                (np.zeros(2), np.ones(2)),
                np.array([1.0, -0.5]),
            ),
            {},
        ),  # fmt: skip
        "anycar": (AnyCarModel(AnyCarConfig(history=6, horizon=8, width=16, heads=2, mlp=32), _norm(4)), {}),
    }


MODELS = list(_models())


# The torch.onnx exporter takes ~20 s for the six models: the tests that request them are an
# integration tier (slow), beside the fast tier's single-model export tests below
SLOW_EXPORT = pytest.mark.slow


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every model saved and exported once: name -> (model folder, onnx path, sidecar)."""
    root = tmp_path_factory.mktemp("onnx")
    out = {}
    for name, (model, record) in _models().items():
        model.save(root / name, record=record)
        out[name] = (root / name, root / f"{name}.onnx", export_onnx(root / name, root / f"{name}.onnx"))
    return out


def _random_history(k: int, s: int, batch: int, gen: torch.Generator) -> History | None:
    if k == 0:
        return None
    return History(torch.randn(batch, k, s, generator=gen), torch.randn(batch, k, 2, generator=gen),
                   0.1 * torch.randn(batch, k, 6, generator=gen))  # fmt: skip


@SLOW_EXPORT
@pytest.mark.parametrize("name", MODELS)
def test_onnxruntime_equals_pytorch_on_random_batches(exported, name):
    model_dir, onnx_path, sidecar = exported[name]
    assert sidecar.check["max_abs_error"] <= TOLERANCE
    model, meta, k = load_folder(model_dir)
    torch_pred, ort_pred = predictor_for(model, k, meta), OnnxPredictor.open(onnx_path)
    assert (ort_pred.kind, ort_pred.history, ort_pred.extended) == (torch_pred.kind, k, torch_pred.extended)
    gen = torch.Generator().manual_seed(7)
    for batch, steps in ((1, 1), (64, 1), (37, 5)):
        s0 = torch.randn(batch, torch_pred.state_dim, generator=gen) * 2
        acts = torch.randn(batch, steps, 2, generator=gen) * 2
        hist = _random_history(k, torch_pred.state_dim, batch, gen)
        ref, got = torch_pred.rollout(s0, acts, hist), ort_pred.rollout(s0, acts, hist)
        assert got.shape == ref.shape == (batch, steps, 6)
        # one step within 1e-5; a rollout of an untrained model grows (to ~100 here), so relative to its size
        assert float(((got - ref).abs() / ref.abs().clamp(min=1.0)).max()) <= 1e-5


@SLOW_EXPORT
def test_sidecar_round_trips_and_describes_the_graph(exported):
    _, onnx_path, sidecar = exported["history-mlp-k3"]
    on_disk = json.loads(sidecar_path(onnx_path).read_text())
    assert read_sidecar(onnx_path) == sidecar == Sidecar.from_json(sidecar.to_json())
    assert on_disk == json.loads(json.dumps(sidecar.to_json()))
    assert [i["name"] for i in on_disk["inputs"]] == ["state", "action", "history_states", "history_actions"]
    assert on_disk["inputs"][2]["shape"] == ["batch", 3, 5]
    assert on_disk["state_names"] == ["roll", "pitch", "yaw_rate", "v", "v_lat"] and on_disk["history"] == 3
    assert on_disk["rate_hz"] == 20.0 and on_disk["source"]["model_class"] == "HistoryMLP"
    # the recorded next-state map is next_state's
    y = np.random.default_rng(0).normal(size=(4, 6))
    w, b = np.array(on_disk["next_state"]["weight"]), np.array(on_disk["next_state"]["bias"])
    np.testing.assert_allclose(y @ w + b, next_state(y, extended=True), atol=1e-12)
    anycar = exported["anycar"][2]
    assert anycar.kind == "window" and anycar.max_steps == 8
    assert [i.name for i in anycar.inputs] == ["history_states", "history_actions", "history_targets", "actions"]


@SLOW_EXPORT
def test_read_sidecar_rejects_malformed(tmp_path, exported):
    _, onnx_path, _ = exported["plain-mlp"]
    bad = json.loads(sidecar_path(onnx_path).read_text())
    bad["state_names"] = ["v"]
    (tmp_path / "m.json").write_text(json.dumps(bad))
    with pytest.raises(KinofleetError, match="state_names"):
        read_sidecar(tmp_path / "m.onnx")
    del bad["kind"]
    (tmp_path / "m.json").write_text(json.dumps(bad))
    with pytest.raises(KinofleetError, match="malformed sidecar"):
        read_sidecar(tmp_path / "m.json")
    with pytest.raises(KinofleetError, match="missing"):
        read_sidecar(tmp_path / "none.onnx")


# --- the fitted dynamic bicycle: a window graph of its numpy model (slow: ~20 s of export each) -----
BIKE_SCALES = np.array([0.05, 0.035, 0.001, 0.055, 0.016, 0.08])
# A vehicle unlike the nominal parameters (tests/test_bicycle.py's TRUE), for the extended state.
BIKE_TRUE = {
    "steer_gain": 0.32, "steer_tau": 0.04, "lf": 0.15, "lr": 0.19, "iz": 0.015, "mu": 0.7,
    "b_front": 10.0, "b_rear": 12.0, "c_shape": 1.5, "speed_tau": 0.4, "accel_max": 5.0,
    "brake_max": 8.0, "drag": 0.1, "vy_per_yaw_rate": 0.12, "roll0": 0.005, "roll_gain": 0.006,
    "roll_tau": 0.08, "pitch0": -0.01, "pitch_gain": -0.002, "pitch_tau": 0.06,
}  # fmt: skip
# The float32 graph (and the controller's float32 numpy rollout) against the float64 numpy model on
# the same inputs: one step within the export check's TOLERANCE; a 16-step window within 1e-4, what the tyre dynamics grow float32 rounding to
# (measured: <= 7e-8 after one step, <= 1.1e-5 after 16, on dyaw; tests/test_bicycle.py's float32 bounds)
BIKE_WINDOW_ATOL = 1e-4


@pytest.fixture(scope="module")
def exported_bicycles(tmp_path_factory):
    """A paper-state and an extended-state bicycle folder, each exported once: kind -> (model, onnx path, sidecar)."""
    root = tmp_path_factory.mktemp("bike")
    out = {}
    # the paper-state one with one integration substep: the same export, a graph a fifth the size
    # (export 4 s instead of 17 s); the extended one keeps the default 5 (it also drives, below)
    for kind, params, sub in (("paper", dict(zip(PARAM_NAMES, NOMINAL)), 1), ("extended", BIKE_TRUE, 5)):
        model = BicycleModel(params, substeps=sub, state_kind=kind, metric_scales=BIKE_SCALES)
        model.save(root / kind, record={"fit_mse_5d": 0.5, "nfev": 0})
        out[kind] = (model, root / f"{kind}.onnx", export_onnx(root / kind, root / f"{kind}.onnx"))
    return out


def _driving(n: int, s: int, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Exploration-like float32 inputs (n, s), (n, steps, 2): 2-8 m/s, up to 2 rad/s of yaw rate,
    sinusoidal steering over the full range, speed commands of 3-13 m/s (the tyres saturate in some)."""
    rng = np.random.default_rng(seed)
    cols = [rng.normal(0, 0.02, n), rng.normal(-0.01, 0.01, n), rng.uniform(-2, 2, n), rng.uniform(2, 8, n)]
    s0 = np.stack(cols + [rng.normal(0, 0.3, n)] * (s == 5), axis=1)
    t, phase = np.arange(steps) * 0.05, rng.uniform(0, 2 * np.pi, (n, 1))
    steer = np.sin(2 * np.pi * rng.uniform(0.2, 1.0, (n, 1)) * t + phase)
    swing = np.sin(2 * np.pi * rng.uniform(0.2, 2.5, (n, 1)) * t)
    speed = rng.uniform(3, 10, (n, 1)) + rng.uniform(0, 3, (n, 1)) * swing
    return s0.astype(np.float32), np.stack([steer, speed], axis=-1).astype(np.float32)


@SLOW_EXPORT
def test_bicycle_exports_a_window_graph_of_state_and_actions(exported_bicycles):
    for kind, (_, onnx_path, sidecar) in exported_bicycles.items():
        s = 5 if kind == "extended" else 4
        assert sidecar.check["max_abs_error"] <= TOLERANCE and read_sidecar(onnx_path) == sidecar
        assert (sidecar.kind, sidecar.state_kind, sidecar.history, sidecar.max_steps) == ("window", kind, 0, None)
        inputs = [(i.name, i.shape) for i in sidecar.inputs]
        assert inputs == [("state0", ("batch", s)), ("actions", ("batch", "steps", 2))]
        assert (sidecar.output.name, sidecar.output.shape) == ("targets", ("batch", "steps", 6))
        src = sidecar.source
        assert (src["model_class"], src["method"], src["format"], src["weights_sha256"]) == (
            "BicycleModel", "bicycle", "kinofleet-bicycle-model", None,
        )  # fmt: skip


@SLOW_EXPORT
@pytest.mark.parametrize("kind", ["paper", "extended"])
def test_bicycle_onnx_rolls_out_as_the_numpy_model(exported_bicycles, kind):
    model, onnx_path, _ = exported_bicycles[kind]
    ort_pred, torch_pred = OnnxPredictor.open(onnx_path), predictor_for(model, 0)
    assert (ort_pred.kind, ort_pred.extended, ort_pred.max_steps) == ("window", kind == "extended", None)
    for batch, steps, seed in ((1, 1, 0), (64, 5, 1), (512, 16, 2)):
        s0, acts = _driving(batch, ort_pred.state_dim, steps, seed)
        ref = model.predict(s0.astype(np.float64), acts.astype(np.float64))  # the numpy model, float64
        got = ort_pred.rollout(torch.from_numpy(s0), torch.from_numpy(acts)).double().numpy()
        assert got.shape == ref.shape == (batch, steps, 6)
        np.testing.assert_allclose(got[:, 0], ref[:, 0], rtol=0, atol=TOLERANCE)
        np.testing.assert_allclose(got, ref, rtol=0, atol=BIKE_WINDOW_ATOL)
        # the PyTorch-side predictor (the controller's) runs the numpy model in float32: the graph's bounds
        mine = torch_pred.rollout(torch.from_numpy(s0), torch.from_numpy(acts))
        assert mine.dtype == torch.float32
        np.testing.assert_allclose(mine[:, 0], ref[:, 0], rtol=0, atol=TOLERANCE)
        np.testing.assert_allclose(mine, ref, rtol=0, atol=BIKE_WINDOW_ATOL)
    # any number of steps (a Scan): a longer window's first 16 steps are the 16-step window's
    long = _driving(512, ort_pred.state_dim, 40, 2)[1]
    long[:, :16] = acts
    got40 = ort_pred.rollout(torch.from_numpy(s0), torch.from_numpy(long)).double().numpy()
    assert got40.shape == (512, 40, 6) and np.isfinite(got40).all()
    np.testing.assert_allclose(got40[:, :16], got, rtol=0, atol=1e-7)


@SLOW_EXPORT
def test_exported_bicycle_drives_in_closed_loop(exported_bicycles):
    """A few controller steps on the simulator through the exported graph, as through the numpy model."""
    from kinofleet.control.drive import DriveConfig, drive
    from kinofleet.control.mppi import MPPIConfig
    from kinofleet.control.paths import make_path
    from kinofleet.data.vehicle import VehicleSpec

    model, onnx_path, _ = exported_bicycles["extended"]
    spec = VehicleSpec.create("v", [1.0, 0.75, 1.0])
    cfg = DriveConfig(speed=4.0, max_time_s=1.0, mppi=MPPIConfig(samples=32, horizon=8))
    a = drive(predictor_for(model, 0), spec, make_path("oval"), cfg)
    b = drive(OnnxPredictor.open(onnx_path), spec, make_path("oval"), cfg)
    assert b.summary["steps"] == a.summary["steps"] > b.summary["runup_steps"]
    assert b.summary["failure"] == "timeout" and np.isfinite(b.log).all()  # stopped by max_time_s, on course
    np.testing.assert_allclose(a.column("x"), b.column("x"), atol=1e-3)
    np.testing.assert_allclose(a.column("y"), b.column("y"), atol=1e-3)


def test_a_model_without_a_graph_is_refused_with_the_reason():
    with pytest.raises(KinofleetError, match="not a torch module and has no predictor of its own"):
        PlainPredictor(lambda s, u: s[:, :1].expand(-1, 6), extended=False).export_module()


def test_check_failure_writes_nothing(tmp_path, monkeypatch):
    KinodynamicsModel(KinodynamicsConfig(), _norm(4)).save(tmp_path / "m")
    monkeypatch.setattr("kinofleet.control.onnx_export.TOLERANCE", -1.0)  # no graph can pass
    with pytest.raises(KinofleetError, match="onnxruntime differs from PyTorch.*nothing written"):
        export_onnx(tmp_path / "m", tmp_path / "m.onnx")
    assert not list(tmp_path.glob("m.*")) and not list(tmp_path.glob(".m.*"))


def test_missing_onnx_says_how_to_install(tmp_path, monkeypatch):
    KinodynamicsModel(KinodynamicsConfig(), _norm(4)).save(tmp_path / "m")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    with pytest.raises(KinofleetError, match=r"pip install 'kinofleet\[export\]'"):
        export_onnx(tmp_path / "m", tmp_path / "m.onnx")


def test_cli_export_onnx(tmp_path):
    KinodynamicsModel(KinodynamicsConfig(), _norm(4)).save(tmp_path / "m")
    res = runner.invoke(app, ["export", "onnx", str(tmp_path / "m"), "--out", str(tmp_path / "m.onnx")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "m.onnx").is_file() and read_sidecar(tmp_path / "m.json").kind == "step"
    assert "max |error|" in res.output
    res = runner.invoke(app, ["export", "onnx", str(tmp_path / "m"), "--out", str(tmp_path / "m.txt")])
    assert res.exit_code == 2 and "FILE.onnx" in res.output


def test_shift_history_and_lift_to_world_by_hand():
    h = History(torch.arange(6.0).reshape(1, 3, 2), torch.zeros(1, 3, 1), torch.zeros(1, 3, 1))
    h2 = shift_history(h, torch.tensor([[9.0, 9.0]]), torch.ones(1, 1), torch.ones(1, 1))
    assert h2.states.tolist() == [[[2.0, 3.0], [4.0, 5.0], [9.0, 9.0]]] and h2.actions[0, -1, 0] == 1
    # two steps: 1 m forward then turn 90°, then 1 m forward (in the turned frame) -> (1, 1), yaw π/2
    y = torch.zeros(1, 2, 6)
    y[0, 0, 0], y[0, 0, 5], y[0, 1, 0] = 1.0, np.pi / 2, 1.0
    poses = lift_to_world(y, torch.tensor([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(poses[0].numpy(), [[1, 0, np.pi / 2], [1, 1, np.pi / 2]], atol=1e-6)
    # from a start heading of π: the first step goes along -x
    np.testing.assert_allclose(
        lift_to_world(y[:, :1], torch.tensor([2.0, 0.0, np.pi]))[0, 0, :2], [1.0, 0.0], atol=1e-6
    )
