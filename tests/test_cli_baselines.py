"""CLI of the baselines: `baseline maml|anycar`, `finetune`, and `evaluate` on their folders."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from conftest import assert_user_error, small_baseline_budgets
from kinofleet.cli import app


def _run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["maml", "anycar"])
def test_baseline_then_finetune_then_evaluate(adapt_dirs, tmp_path, method, monkeypatch):
    small_baseline_budgets(monkeypatch)  # what is written and how it is wired, on a few steps
    pre, tuned = tmp_path / "pre", tmp_path / "tuned"
    r = _run("baseline", method, adapt_dirs["fleet"], "--out", pre, "--profile", "quick")
    assert r.exit_code == 0, r.output
    assert json.loads((pre / "config.json").read_text())["method"] == method
    r = _run("finetune", pre, adapt_dirs["new"], "--trajectories", 3, "--out", tuned, "--no-estimate")
    assert r.exit_code == 0, r.output
    meta = json.loads((tuned / "config.json").read_text())
    assert meta["method"] == method and meta["data"]["trajectories"] == [0, 1, 2]
    r = _run("evaluate", tuned, adapt_dirs["test"], "--min-start", 100, "--json")
    assert r.exit_code == 0, r.output
    score = json.loads(r.stdout)
    assert score["method"] == method and score["min_start"] == 100 and score["rollout_mse"] > 0
    # 4 test trajectories of 398 transitions: windows from 100 to 382
    assert score["windows"] == 4 * (398 - 16 + 1 - 100)
    # fine-tuning a fine-tuned folder, or a plain model, is refused in one line
    assert_user_error(_run("finetune", tuned, adapt_dirs["new"], "--out", tmp_path / "again"), "not a")
    if method == "anycar":
        assert_user_error(_run("evaluate", tuned, adapt_dirs["test"], "--min-start", 5), "needs")


def test_baseline_bad_arguments_are_one_line_errors(small_fleet_dir, tmp_path):
    assert_user_error(_run("baseline", "reptile", small_fleet_dir, "--out", tmp_path / "x"), "expected maml or anycar")
    assert_user_error(
        _run("baseline", "maml", small_fleet_dir, "--out", tmp_path / "x", "--profile", "huge"), "--profile 'huge'"
    )
    assert not (tmp_path / "x").exists()


def test_fit_bicycle_then_evaluate(small_fleet_dir, tmp_path):
    """`fit bicycle` writes a bicycle folder the registry loads; `evaluate` scores it on the extended state."""
    out = tmp_path / "bike"
    r = _run("fit", "bicycle", small_fleet_dir, "--vehicle", "light", "--trajectories", 1, "--out", out)
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "config.json").read_text())
    assert meta["format"] == "kinofleet-bicycle-model" and meta["method"] == "bicycle"
    assert meta["state_kind"] == "extended" and meta["data"]["trajectories"] == [0]
    assert meta["metric_scales_source"] == str(small_fleet_dir)
    r = _run("evaluate", out, small_fleet_dir, "--vehicle", "light", "--json")
    assert r.exit_code == 0, r.output
    score = json.loads(r.stdout)
    assert score["method"] == "bicycle" and 0 < score["rollout_mse"] < 10
    assert_user_error(_run("fit", "pacejka", small_fleet_dir, "--out", tmp_path / "x"), "expected bicycle")
    assert_user_error(_run("fit", "bicycle", small_fleet_dir, "--out", out), "not empty")
    assert not (tmp_path / "x").exists()


def test_a_history_mlp_folder_is_scored_by_evaluate(small_fleet_dir, tmp_path):
    """The model study's class (format kinofleet-mlp-model) goes through the registry: saved, then scored
    by `evaluate` from its history on, on the extended state."""
    from kinofleet import methods
    from kinofleet.adapt.history_mlp import MLPTrainConfig
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.methods import NewVehicle, mlp
    from kinofleet.models.folders import load_folder
    from kinofleet.models.history_mlp import HistoryMLPConfig

    settings = mlp.Settings(model=HistoryMLPConfig(state_dim=5, hidden=(16, 16), history=3),
                            config=MLPTrainConfig(steps=10, batch_size=16, eval_every=5))  # fmt: skip
    out = tmp_path / "mlp"
    new = NewVehicle(FleetDataset.open(small_fleet_dir), "light", 3)
    methods.get("mlp").adapt(new, out, seed=0, settings=settings)
    loaded = load_folder(out)
    assert loaded.history == 3 and loaded.meta["method"] == "mlp"
    r = _run("evaluate", out, small_fleet_dir, "--vehicle", "light", "--json")
    assert r.exit_code == 0, r.output
    score = json.loads(r.stdout)
    assert score["method"] == "mlp" and score["min_start"] == 3 and score["state_kind"] == "extended"
    assert_user_error(_run("evaluate", out, small_fleet_dir, "--vehicle", "light", "--min-start", 1), "needs")
