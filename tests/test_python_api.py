"""The Python API (kinofleet.api, docs/python-api.md): the documented example runs end to end, the
names are reached lazily from a light ``import kinofleet``, and each call does what its command does."""

from __future__ import annotations

import json
import math
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import kinofleet
from conftest import write_synthetic_fleet
from kinofleet import api
from kinofleet.adapt.pretrained_mlp import PretrainConfig
from kinofleet.cli import app
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.fleet.evaluate import evaluate_folder
from kinofleet.methods import kinofleet as kinofleet_method
from kinofleet.models.predictors import lift_to_world
from kinofleet.models.scoring import horizon_positions, rollout_predictions

DOC = Path(__file__).resolve().parents[1] / "docs" / "python-api.md"
# the example's sizes, and smaller ones for the test (kinofleet's first-use pretraining too)
DOC_SIZES, TEST_SIZES = "ENCODER_ITERS, STEPS = 20, 200", "ENCODER_ITERS, STEPS = 5, 60"
TINY_PRETRAINING = PretrainConfig(steps=100, batch_size=32)


def example_code() -> str:
    """The one fenced ``python`` block of docs/python-api.md."""
    blocks = re.findall(r"^```python\n(.*?)^```$", DOC.read_text(), flags=re.S | re.M)
    assert len(blocks) == 1, f"{DOC}: expected one ```python block, found {len(blocks)}"
    return blocks[0]


# --- the documented example (MuJoCo: slow) --------------------------------------------------------
@pytest.mark.slow
def test_the_documented_example_runs_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(kinofleet_method.PROFILES, "fleet", TINY_PRETRAINING)
    monkeypatch.chdir(tmp_path)
    code = example_code()
    assert code.count(DOC_SIZES) == 1, f"{DOC}: the example's sizes line changed; update DOC_SIZES"
    ns: dict = {"__name__": "python_api_example"}
    exec(compile(code.replace(DOC_SIZES, TEST_SIZES), str(DOC), "exec"), ns)
    work = tmp_path / ns["work"]
    assert "pretraining kinofleet's fleet models" in capsys.readouterr().out  # warn=print heard it

    fleet, new, kb = ns["fleet"], ns["new"], ns["kb"]
    assert fleet.names == ["light", "heavy"] and new.names == ["mid", "mid-test"]
    assert kb.fleet_vehicles == fleet.names and (work / "kb" / "kinofleet" / "fleet").is_dir()

    # the neighbours are training vehicles, weights summing to one; the fleet may be trusted
    report = ns["report"]
    names = [n.name for n in report.neighbors]
    assert names and set(names) <= set(fleet.names)
    assert math.isclose(sum(n.weight for n in report.neighbors), 1.0, rel_tol=1e-6)
    assert report.out_of_distribution is False and report.to_json()["verdict"]["rule"] == "calibrated"
    adapted = ns["adapted"]
    assert adapted.record["method"] == "kinofleet"
    assert {n["name"] for n in adapted.summary["neighbors"]} <= set(fleet.names)

    # kinofleet's method beats From Scratch trained with the same steps on the same three trajectories
    scores = ns["scores"]
    assert all(math.isfinite(s) and s > 0 for s in scores.values()), scores
    assert scores["kinofleet"] < scores["scratch"], scores
    # ... and the API scores what the CLI scores
    cli = CliRunner().invoke(app, ["evaluate", str(work / "mid-kinofleet"), str(work / "new"), "--vehicle",
                                   "mid-test", "--json"])  # fmt: skip
    assert cli.exit_code == 0, cli.output
    assert json.loads(cli.stdout)["rollout_mse"] == pytest.approx(scores["kinofleet"], rel=1e-9)

    # the rollout is the metric's (the same model rolled out by the scorer), and the ONNX graph predicts it
    model, test, pred, pred_onnx = ns["model"], ns["test"], ns["pred"], ns["pred_onnx"]
    assert pred.targets.shape == (16, 6) and pred.poses.shape == (16, 3) and np.isfinite(pred.poses).all()
    ref = rollout_predictions(model.model, test.states[:1], test.actions[None, :16])[0]
    np.testing.assert_allclose(pred.targets, ref, atol=1e-6)
    assert np.abs(pred_onnx.targets - pred.targets).max() < 1e-4
    assert (work / "mid.onnx").is_file() and (work / "mid.json").is_file()

    # the drive ran to its 3 s limit at 20 Hz on the course, and wrote what `kinofleet drive --out` writes
    result = ns["result"]
    assert result.summary["failure"] == "timeout" and result.summary["steps"] == len(result.log) == 60
    assert np.isfinite(result.column("cross_track")).all()
    assert {p.name for p in (work / "drive").iterdir()} == {"tracking.csv", "summary.json", "path.png"}


# --- the names and the light import ----------------------------------------------------------------
def test_import_kinofleet_loads_no_heavy_dependency():
    code = (
        "import sys, kinofleet\n"
        "assert 'adapt_vehicle' in dir(kinofleet) and 'simulate' in kinofleet.__all__\n"
        "print(kinofleet.__version__)\n"
        "print(sorted(m for m in ('torch', 'mujoco', 'pyarrow', 'kinofleet.api') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == kinofleet.__version__ and out[1] == "[]"


def test_the_package_offers_the_api_names_lazily():
    assert tuple(kinofleet.API) == tuple(api.__all__)
    assert set(kinofleet.__all__) == {"__version__", *api.__all__} and set(api.__all__) <= set(dir(kinofleet))
    for name in api.__all__:
        assert getattr(kinofleet, name) is getattr(api, name)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        kinofleet.nope  # noqa: B018
    # a name of the API never shadows a subpackage or module (kinofleet.adapt is the adaptation package)
    modules = {m.name for m in pkgutil.iter_modules(kinofleet.__path__)}
    assert "adapt" in modules and not modules & set(api.__all__)


def test_every_function_documents_its_arguments_and_source():
    for name in api.__all__:
        fn = getattr(api, name)
        if not callable(fn) or isinstance(fn, type):
            continue
        doc = fn.__doc__ or ""
        assert "paper §" in doc or "beyond the paper" in doc or "docs/" in doc, name


# --- each call on a synthetic fleet (no MuJoCo) ---------------------------------------------------
@pytest.fixture(scope="module")
def scratch_model(small_fleet_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("api") / "light"
    adapted = kinofleet.train(small_fleet_dir, "light", out, steps=20, batch=16)
    assert adapted.record["training"]["steps_run"] == 20
    return out


def test_rollout_is_the_metrics_rollout_and_lifts_to_world_poses(scratch_model, small_fleet):
    model = kinofleet.load_model(scratch_model)
    tr = small_fleet.transitions("heavy")[1]
    starts = np.array([0, 10, 50])
    state0, actions = tr.states[starts], np.stack([tr.actions[i : i + 16] for i in starts])
    batch = kinofleet.rollout(model, state0, actions)
    assert batch.targets.shape == (3, 16, 6) and batch.poses.shape == (3, 16, 3)
    np.testing.assert_allclose(batch.targets, rollout_predictions(model.model, state0, actions), atol=1e-6)
    # from the origin the last pose is the metric's horizon position; a folder path gives the same rollout
    np.testing.assert_allclose(batch.poses[:, -1, :2], horizon_positions(batch.targets)[:, :2], atol=1e-5)
    one = kinofleet.rollout(scratch_model, state0[1], actions[1], pose0=[1.0, -2.0, np.pi / 2])
    np.testing.assert_allclose(one.targets, batch.targets[1], atol=1e-6)
    lifted = lift_to_world(torch.as_tensor(batch.targets[1:2]), torch.tensor([1.0, -2.0, np.pi / 2]))[0]
    np.testing.assert_allclose(one.poses, lifted.numpy(), atol=1e-5)
    with pytest.raises(KinofleetError, match=r"state0: expected \(N, 4\)"):
        kinofleet.rollout(model, np.zeros(5), actions[0])
    with pytest.raises(KinofleetError, match="actions: expected"):
        kinofleet.rollout(model, state0, actions[0])


def test_evaluate_is_the_commands_score(scratch_model, small_fleet_dir, small_fleet):
    got = kinofleet.evaluate(scratch_model, small_fleet, vehicle="heavy", scales=small_fleet)
    want = evaluate_folder(scratch_model, small_fleet_dir, vehicle="heavy", scales=small_fleet_dir)
    assert got.score == want.score and got.vehicle == "heavy" and got.metric_scales_source == str(small_fleet_dir)


@pytest.fixture(scope="module")
def new_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("apinew") / "new"
    write_synthetic_fleet(root, (VehicleSpec.create("newbie", [2.0, 0.75, 1.2]),), 3, seed=1)
    return root


def test_knowledge_base_neighbours_and_both_methods(small_fleet_dir, new_dir, tmp_path, monkeypatch):
    """build_kb -> neighbors (what `neighbors --json` prints) -> adapt_vehicle, kinofleet's method and CAR."""
    monkeypatch.setitem(kinofleet_method.PROFILES, "fleet", PretrainConfig(steps=20, batch_size=16))
    kb = kinofleet.build_kb(small_fleet_dir, tmp_path / "kb", max_iters=5, model_steps=20, workers=1)
    assert kb.fleet_vehicles == ["light", "heavy"] and kinofleet.open_kb(tmp_path / "kb").root == kb.root
    report = kinofleet.neighbors(tmp_path / "kb", new_dir)
    assert report.vehicle == "newbie" and {n.name for n in report.neighbors} <= {"light", "heavy"}
    cli = CliRunner().invoke(app, ["neighbors", str(tmp_path / "kb"), str(new_dir), "--json"])
    assert cli.exit_code == 0, cli.output
    assert json.loads(cli.stdout) == json.loads(json.dumps(report.to_json()))

    heard: list[str] = []
    kf = kinofleet.adapt_vehicle(kb, new_dir, tmp_path / "kf", steps=12, batch=16, force=True, warn=heard.append)
    assert kf.record["method"] == "kinofleet" and kf.record["adaptation"]["settings"]["steps"] == 12
    assert any("pretraining kinofleet's fleet models" in w for w in heard)
    car = kinofleet.adapt_vehicle(kb, kinofleet.open_fleet(new_dir), tmp_path / "car", method="car", steps=5,
                                  batch=16, force=True, without=("GR",))  # fmt: skip
    a = car.record["adaptation"]
    assert a["steps_run"] == 5 and a["projections"] is None  # no gradient regulation: nothing projected
    for name in ("kf", "car"):
        assert math.isfinite(kinofleet.evaluate(tmp_path / name, new_dir).score.rollout_mse)


def test_bad_input_is_one_kinofleet_error_and_writes_nothing(small_fleet_dir, new_dir, tmp_path):
    with pytest.raises(KinofleetError, match="no vehicles"):
        kinofleet.simulate(tmp_path / "sim")
    with pytest.raises(KinofleetError, match="expected kinofleet or car"):
        kinofleet.adapt_vehicle(tmp_path / "kb", new_dir, tmp_path / "m", method="maml")
    with pytest.raises(KinofleetError, match="without: options of the paper's CAR; pass method='car'"):
        kinofleet.adapt_vehicle(tmp_path / "kb", new_dir, tmp_path / "m", without=("GR",))
    with pytest.raises(KinofleetError, match="pretrained: an option of kinofleet's method"):
        kinofleet.adapt_vehicle(tmp_path / "kb", new_dir, tmp_path / "m", method="car", pretrained=tmp_path)
    with pytest.raises(KinofleetError, match="trajectories: expected a positive count"):
        kinofleet.adapt_vehicle(tmp_path / "kb", new_dir, tmp_path / "m", trajectories=0)
    with pytest.raises(KinofleetError, match="has 3 trajectories, 4 asked for"):
        kinofleet.adapt_vehicle(tmp_path / "kb", new_dir, tmp_path / "m", trajectories=4)
    with pytest.raises(KinofleetError, match="ood_rule 'x'"):
        kinofleet.neighbors(tmp_path / "kb", new_dir, ood_rule="x")
    with pytest.raises(KinofleetError, match="steps: expected a positive count"):
        kinofleet.train(small_fleet_dir, "light", tmp_path / "m", steps=0)
    with pytest.raises(KinofleetError, match="no vehicle named 'nobody'"):
        kinofleet.train(small_fleet_dir, "nobody", tmp_path / "m")
    with pytest.raises(KinofleetError, match="not a model folder"):
        kinofleet.load_model(tmp_path / "m")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
