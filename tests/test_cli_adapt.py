"""`kinofleet train`, `evaluate` and `adapt`: behaviour, records and bad input (exit code 2)."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from conftest import assert_user_error, write_synthetic_fleet
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import make_windows
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.fleet import knowledge_base as kbm
from kinofleet.models import spread

runner = CliRunner()
TINY_TRAIN = ["--steps", "20", "--batch", "16"]


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def trained_model(small_fleet_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("model") / "light"
    r = _run("train", small_fleet_dir, "--vehicle", "light", "--out", out, *TINY_TRAIN, "--no-estimate")
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def new_dirs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("newveh")
    spec = (VehicleSpec.create("newbie", [2.0, 0.75, 1.2]),)
    write_synthetic_fleet(root / "new", spec, 3, seed=1)
    write_synthetic_fleet(root / "test", spec, 2, seed=2)
    return {"new": root / "new", "test": root / "test"}


@pytest.fixture(scope="module")
def tiny_kb(small_fleet_dir, tmp_path_factory) -> Path:
    """A knowledge base of the two-vehicle fleet: a barely trained encoder and two small models."""
    from kinofleet.fleet.vehicle_models import TrainConfig, train_fleet_models

    out = tmp_path_factory.mktemp("kb") / "kb"
    cfg = TrainConfig(steps=20, batch_size=16, eval_every=10)
    kbm.build_knowledge_base(
        small_fleet_dir, out, profile="quick", max_iters=20, seed=0,
        extra_stage=lambda ds, tmp: train_fleet_models(ds, tmp / "models", seed=0, config=cfg, workers=1),
    )  # fmt: skip
    return out


def test_train_records_the_model_and_evaluate_scores_it(trained_model, small_fleet_dir):
    meta = json.loads((trained_model / "config.json").read_text())
    assert meta["vehicle"]["name"] == "light" and meta["state_kind"] == "paper"
    assert meta["training"]["steps_run"] == 20 and meta["data"]["train_trajectories"]
    r = _run("evaluate", trained_model, small_fleet_dir, "--json")  # the model's own vehicle by default
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert {"rollout_mse", "rollout_mse_std", "horizon_position_error_m", "windows"} <= set(out)
    assert out["vehicle"] == "light" and out["windows"] == 3 * (198 - 15) and out["rollout_mse"] > 0
    assert out["metric_scales"] == meta["metric_scales"] and "recorded in the model" in out["metric_scales_source"]
    r = _run("evaluate", trained_model, small_fleet_dir, "--vehicle", "heavy")
    assert r.exit_code == 0 and "rollout MSE" in r.stdout and "heavy" in r.stdout


def test_evaluate_with_scales_from_another_dataset(trained_model, small_fleet_dir, new_dirs):
    r = _run("evaluate", trained_model, new_dirs["test"], "--scales", small_fleet_dir, "--json")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["vehicle"] == "newbie" and out["metric_scales_source"] == str(small_fleet_dir)


def test_train_extended_state(small_fleet_dir, tmp_path):
    out = tmp_path / "ext"
    r = _run("train", small_fleet_dir, "--vehicle", "heavy", "--out", out, "--state", "extended", "--trajectories", 2,
             "--no-estimate", *TINY_TRAIN)  # fmt: skip
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "config.json").read_text())
    assert meta["state_kind"] == "extended" and meta["model"]["state_dim"] == 5
    assert sorted(meta["data"]["train_trajectories"] + meta["data"]["val_trajectories"]) == [0, 1]


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--vehicle", "nosuch"], "no vehicle named 'nosuch'"),
        (["--vehicle", "light", "--trajectories", "9"], "has 3 trajectories, --trajectories asks for 9"),
        (["--vehicle", "light", "--state", "fancy"], "--state 'fancy'"),
        (["--vehicle", "light", "--steps", "0"], "--steps"),
    ],
)
def test_train_bad_input(small_fleet_dir, tmp_path, args, fragment):
    out = tmp_path / "m"
    assert_user_error(_run("train", small_fleet_dir, "--out", out, *args), fragment)
    assert not out.exists()


def test_train_refuses_a_non_empty_out(small_fleet_dir, tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "x").write_text("keep")
    assert_user_error(_run("train", small_fleet_dir, "--vehicle", "light", "--out", tmp_path / "m"), "not empty")


def test_evaluate_refuses_a_model_of_another_format_version(trained_model, small_fleet_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(trained_model, bad)
    meta = json.loads((bad / "config.json").read_text())
    meta["format_version"] = 2
    (bad / "config.json").write_text(json.dumps(meta))
    assert_user_error(_run("evaluate", bad, small_fleet_dir), "format_version 2 is not supported")


def test_evaluate_bad_input(trained_model, small_fleet_dir, tmp_path):
    assert_user_error(_run("evaluate", trained_model, small_fleet_dir, "--vehicle", "nosuch"), "no vehicle named")
    assert_user_error(_run("evaluate", tmp_path / "nomodel", small_fleet_dir), "does not exist")
    assert_user_error(_run("evaluate", trained_model, tmp_path / "nofleet"), "not a fleet dataset")
    (tmp_path / "afile").write_text("x")
    assert_user_error(_run("evaluate", trained_model, tmp_path / "afile"), "not a fleet dataset folder (it is a file)")
    # test trajectories too short for one window after the history: the dataset and vehicle are named
    assert_user_error(
        _run("evaluate", trained_model, small_fleet_dir, "--min-start", "100000"),
        f"{small_fleet_dir}: vehicle 'light': no trajectory has the 100018 logged steps one 16-step window after",
    )
    # a negative seed is refused when the arguments are parsed (numpy seeds are non-negative)
    r = _run("train", small_fleet_dir, "--vehicle", "light", "--out", tmp_path / "m", "--seed", "-1")
    said = " ".join(r.output.split())
    assert (
        r.exit_code == 2
        and "--seed" in said
        and "-1 is not in the range x>=0" in said
        and not (tmp_path / "m").exists()
    )


def test_evaluate_checks_the_metric_scales_recorded_in_the_model(trained_model, small_fleet_dir, tmp_path):
    for value in ("big", 0):
        bad = tmp_path / f"bad-{value}"
        shutil.copytree(trained_model, bad)
        meta = json.loads((bad / "config.json").read_text())
        meta["metric_scales"]["dx"] = value
        (bad / "config.json").write_text(json.dumps(meta))
        assert_user_error(
            _run("evaluate", bad, small_fleet_dir), f"{bad / 'config.json'}: field 'metric_scales' must map dx, dy"
        )


def test_adapt_refuses_a_new_dir_with_fewer_trajectories_than_asked(new_dirs, tmp_path):
    r = _run("adapt", tmp_path / "kb", new_dirs["new"], "--out", tmp_path / "m", "--trajectories", 5)
    assert_user_error(r, "has 3 trajectories, 5 asked for")
    r = _run("adapt", tmp_path / "kb", new_dirs["new"], "--out", tmp_path / "m", "--vehicle", "nosuch")
    assert_user_error(r, "no vehicle named 'nosuch'")
    r = _run("adapt", tmp_path / "kb", new_dirs["new"], "--out", tmp_path / "m", "--new-weight", 2)
    assert_user_error(r, "--new-weight")
    r = _run("adapt", tmp_path / "kb", new_dirs["new"], "--out", tmp_path / "m")
    assert_user_error(r, "is not a knowledge base")
    assert not (tmp_path / "m").exists()


@pytest.mark.slow
def test_adapt_end_to_end_records_neighbours_weights_and_trajectories(tiny_kb, new_dirs, tmp_path):
    out = tmp_path / "car"
    r = _run(
        "adapt", tiny_kb, new_dirs["new"], "--out", out, "--steps", 30, "--batch", 32, "--force", "--method", "paper"
    )
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "config.json").read_text())
    a = meta["adaptation"]
    assert a["steps_run"] == 30 and a["neighbors"] and abs(sum(n["weight"] for n in a["neighbors"]) - 1) < 1e-9
    assert {n["name"] for n in a["neighbors"]} <= {"light", "heavy"}
    assert a["warm_start_from"] == max(a["neighbors"], key=lambda n: n["weight"])["name"]
    assert meta["data"]["trajectories"] == [0, 1, 2] and meta["vehicle"]["name"] == "newbie"
    assert "threshold" in meta["identification"] and meta["knowledge_base"]["fingerprint"]
    # CAR's model carries the same held-out estimate (paper state: the coverage from the extended one)
    est = meta["estimate"]
    assert [f["fitted_on"] for f in est["folds"]] == [[1, 2], [0, 2], [0, 1]] and est["rollout_mse"] > 0
    assert set(est["coverage"]) == {"v", "yaw_rate", "v_lat"}
    assert f"{out}: estimated rollout MSE {est['rollout_mse']:.3f}" in " ".join(r.stdout.split())
    r = _run("evaluate", out, new_dirs["test"], "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["vehicle"] == "newbie" and json.loads(r.stdout)["estimate"] == est
    # ablations: all fleet vehicles with uniform weights, no projection, a cold start
    out2 = tmp_path / "abl"
    r = _run("adapt", tiny_kb, new_dirs["new"], "--out", out2, "--steps", 10, "--batch", 32, "--no-mn", "--no-gr",
             "--cold-start", "--no-wd", "--no-wl", "--trajectories", 2, "--new-weight", 0.25, "--method", "paper",
             "--no-estimate")  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "estimate" not in json.loads((out2 / "config.json").read_text())
    a = json.loads((out2 / "config.json").read_text())["adaptation"]
    assert [(n["name"], n["weight"]) for n in a["neighbors"]] == [("light", 0.5), ("heavy", 0.5)]
    assert a["projections"] is None and a["warm_start_from"] is None and a["mobility_neighbors"] is False
    assert a["new_data_in_loss"]["weight"] == 0.25 and a["new_trajectories"] == 2


def _flag_every_vehicle(monkeypatch) -> None:
    """The paper's rule with every centroid beyond its threshold: every new vehicle is out of distribution."""
    import kinofleet.fleet.neighbors as nb

    real = nb.identify

    def ood(*args, **kwargs):
        res = real(*args, **kwargs)
        far = {k: res.threshold + 1.0 + i for i, k in enumerate(res.distances)}
        return nb.NeighborResult([], res.threshold, res.pca_dim, True, far, mode=res.mode, vehicle=res.vehicle)

    monkeypatch.setattr(nb, "identify", ood)


@pytest.mark.slow
def test_adapt_refuses_an_out_of_distribution_vehicle_unless_forced(tiny_kb, new_dirs, tmp_path, monkeypatch):
    _flag_every_vehicle(monkeypatch)
    # the paper's CAR refuses it in one line under the paper's rule, and kinofleet's method with --strict
    for method, strict, hint in (("paper", [], "Pass --force"), ("kinofleet", ["--strict"], "Without --strict")):
        r = _run("adapt", tiny_kb, new_dirs["new"], "--out", tmp_path / "m", "--steps", 5, "--batch", 16,
                 "--method", method, "--ood-rule", "paper", *strict)  # fmt: skip
        assert_user_error(r, "is out of distribution")
        assert "paper rule: nearest training centroid" in r.stderr and hint in r.stderr
        assert not (tmp_path / "m").exists()
    r = _run("adapt", tiny_kb, new_dirs["new"], "--out", tmp_path / "m", "--steps", 5, "--batch", 16, "--force",
             "--method", "paper", "--ood-rule", "paper")  # fmt: skip
    assert r.exit_code == 0, r.output
    a = json.loads((tmp_path / "m" / "config.json").read_text())["adaptation"]
    assert a["forced_out_of_distribution"] is True and a["neighbors"][0]["name"] == "light"  # the nearer one


@pytest.mark.slow
def test_adapt_out_of_distribution_writes_the_best_candidate_with_a_warning(tiny_kb, new_dirs, tmp_path, monkeypatch):
    """kinofleet's method does not refuse: it writes the candidate with the lowest held-out estimate, exit 0."""
    from conftest import small_baseline_budgets
    from kinofleet.adapt.pretrained_mlp import PretrainConfig
    from kinofleet.methods import kinofleet as kinofleet_method
    from kinofleet.models.folders import load_folder

    monkeypatch.setitem(kinofleet_method.PROFILES, "fleet", PretrainConfig(steps=20, batch_size=16))
    small_baseline_budgets(monkeypatch)
    _flag_every_vehicle(monkeypatch)
    kb = tmp_path / "kb"
    shutil.copytree(tiny_kb, kb)
    out = tmp_path / "m"
    # out of distribution the estimates are made even with --no-estimate: the choice needs them
    r = _run("adapt", kb, new_dirs["new"], "--out", out, "--steps", 12, "--batch", 16, "--ood-rule", "paper",
             "--no-estimate")  # fmt: skip
    assert r.exit_code == 0, r.output
    warning = [line for line in r.stderr.splitlines() if line.startswith("warning: newbie is out of distribution")]
    assert len(warning) == 1 and "paper rule: nearest training centroid" in warning[0]
    assert "--strict refuses such a vehicle" in warning[0]
    assert "newbie is out of distribution: also fitting a bicycle model and a plain MLP" in r.stderr  # while it works
    meta = json.loads((out / "config.json").read_text())
    choice = meta["choice"]
    cands = {c["name"]: c["estimate"] for c in choice["candidates"]}
    assert list(cands) == ["fleet", "bicycle", "scratch"]
    for est in cands.values():  # each candidate estimated the same way: each trajectory held out once
        assert est["method"] == "leave-one-trajectory-out" and [f["held_out"] for f in est["folds"]] == [0, 1, 2]
    best = min(cands, key=lambda c: cands[c]["rollout_mse"])
    assert choice["chosen"] == best and meta["estimate"] == cands[best] and meta["method"] == "kinofleet"
    assert f"estimated rollout MSE {cands[best]['rollout_mse']:.3f}" in warning[0]
    assert meta["format"] == ("kinofleet-bicycle-model" if best == "bicycle" else "kinofleet-plain-mlp-model")
    assert meta["out_of_distribution"]["out_of_distribution"] is True and meta["data"]["trajectories"] == [0, 1, 2]
    # the spread's rule is the one chosen for that kind of model by leave-one-vehicle-out
    assert (meta["spread"]["blend"], meta["spread"]["scale"]) == kinofleet_method.SPREAD_RULES[best]
    assert len(meta["spread"]["inner_std"]) == 16
    load_folder(out)  # the written folder loads by its format and scores
    r = _run("evaluate", out, new_dirs["test"], "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["estimate"] == cands[best], r.output
    assert meta["out_of_distribution"]["forced"] is False  # nothing was forced: the candidates were weighed
    # a candidate made without the fleet writes its own format, with its own fold models as members
    real = kinofleet_method.fleet_free_candidates

    def bicycle_wins(*args, **kwargs):
        out = real(*args, **kwargs)
        m, rec, est, folds = out["bicycle"]
        return {**out, "bicycle": (m, rec, dataclasses.replace(est, rollout_mse=0.0), folds)}

    monkeypatch.setattr(kinofleet_method, "fleet_free_candidates", bicycle_wins)
    r = _run("adapt", kb, new_dirs["new"], "--out", tmp_path / "b", "--steps", 12, "--batch", 16, "--ood-rule", "paper")
    assert r.exit_code == 0 and "wrote the bicycle model fitted without the fleet" in r.stderr, r.output
    meta = json.loads((tmp_path / "b" / "config.json").read_text())
    assert meta["format"] == "kinofleet-bicycle-model" and meta["choice"]["chosen"] == "bicycle"
    assert (meta["spread"]["blend"], meta["spread"]["scale"]) == kinofleet_method.SPREAD_RULES["bicycle"]
    assert meta["method"] == "kinofleet" and meta["spread"]["members"] == 3
    assert json.loads((tmp_path / "b" / "members" / "2" / "config.json").read_text())["format"] == meta["format"]
    sm = spread.load_spread(tmp_path / "b")
    std = sm.pose_std(torch.zeros(4, 5), torch.zeros(4, 16, 2))
    assert std.shape == (4, 16, 3) and torch.isfinite(std).all()
    r = _run("evaluate", tmp_path / "b", new_dirs["test"], "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["spread"]["members"] == 3, r.output
    # --force: the fine-tuned fleet model regardless, no candidates; --strict with --force is a contradiction
    r = _run("adapt", kb, new_dirs["new"], "--out", tmp_path / "f", "--steps", 12, "--batch", 16, "--ood-rule",
             "paper", "--force", "--no-estimate")  # fmt: skip
    assert r.exit_code == 0 and "fine-tuned from the fleet anyway (--force)" in r.stderr, r.output
    meta = json.loads((tmp_path / "f" / "config.json").read_text())
    assert meta["choice"] == {"chosen": "fleet", "candidates": None, "reason": "--force"} and "estimate" not in meta
    assert meta["out_of_distribution"]["forced"] is True
    assert_user_error(
        _run("adapt", kb, new_dirs["new"], "--out", tmp_path / "x", "--force", "--strict"), "contradict each other"
    )
    assert_user_error(_run("adapt", kb, new_dirs["new"], "--out", tmp_path / "x", "--strict", "--method", "paper"),
                      "refuses an out-of-distribution vehicle already")  # fmt: skip
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_adapt_needs_the_knowledge_base_models(small_fleet_dir, new_dirs, tmp_path):
    kb = tmp_path / "kb"
    kbm.build_knowledge_base(small_fleet_dir, kb, profile="quick", max_iters=5, seed=0)
    r = _run("adapt", kb, new_dirs["new"], "--out", tmp_path / "m", "--steps", 5, "--force", "--method", "paper")
    assert_user_error(r, "no kinodynamics model for light, heavy")


@pytest.mark.slow
def test_adapt_default_is_kinofleets_method(tiny_kb, new_dirs, tmp_path, monkeypatch):
    """The default `adapt` pretrains the KB's fleet models on first use, adapts them and records the neighbours."""
    from kinofleet.adapt.pretrained_mlp import PretrainConfig
    from kinofleet.methods import kinofleet as kinofleet_method

    monkeypatch.setitem(kinofleet_method.PROFILES, "fleet", PretrainConfig(steps=20, batch_size=16))
    kb = tmp_path / "kb"
    shutil.copytree(tiny_kb, kb)
    out = tmp_path / "kf"
    r = _run("adapt", kb, new_dirs["new"], "--out", out, "--steps", 12, "--batch", 16, "--force")
    assert r.exit_code == 0, r.output
    assert "pretraining kinofleet's fleet models" in r.stderr and (kb / "kinofleet" / "fleet").is_dir()
    meta = json.loads((out / "config.json").read_text())
    assert meta["format"] == "kinofleet-plain-mlp-model" and meta["method"] == "kinofleet"
    a = meta["adaptation"]
    assert a["settings"]["steps"] == 12 and a["settings"]["condition"] == "configuration"  # newbie's is known
    assert {n["name"] for n in a["neighbors"]} <= {"light", "heavy"} and meta["data"]["trajectories"] == [0, 1, 2]
    # the held-out error estimate: one fold per trajectory, printed in one line and recorded
    est = meta["estimate"]
    assert est["method"] == "leave-one-trajectory-out" and [f["held_out"] for f in est["folds"]] == [0, 1, 2]
    assert est["rollout_mse"] > 0 and set(est["coverage"]) == {"v", "yaw_rate", "v_lat"}
    assert f"{out}: estimated rollout MSE {est['rollout_mse']:.3f}" in " ".join(r.stdout.split())
    r = _run("evaluate", out, new_dirs["test"], "--json")
    assert r.exit_code == 0, r.output
    score = json.loads(r.stdout)
    assert score["method"] == "kinofleet" and score["state_kind"] == "extended" and score["rollout_mse"] > 0
    assert score["estimate"] == est
    # the fold models are kept as the members of the model's predictive spread, which evaluate scores
    assert meta["spread"]["members"] == 3 and [json.loads((out / "members" / str(i) / "config.json").read_text())[
        "held_out_trajectory"] for i in range(3)] == [0, 1, 2]  # fmt: skip
    sp = score["spread"]
    assert 0.0 <= sp["coverage_90"] <= 1.0 and math.isfinite(sp["nll"]) and sp["windows"] == score["windows"]
    sm = spread.load_spread(out)
    w = make_windows(FleetDataset.open(new_dirs["test"]).transitions("newbie", extended=True), 16, 8)
    mean, std = sm.rollout_spread(torch.as_tensor(w.state0), torch.as_tensor(w.actions))
    assert mean.shape == (len(w.state0), 16, 6) and std.shape == (len(w.state0), 16, 3)
    sp_meta = meta["spread"]
    base = np.sqrt(spread.BLEND * np.asarray(sp_meta["inner_std"]) ** 2
                   + (1 - spread.BLEND) * np.asarray(sp_meta["residual_std"]) ** 2)  # fmt: skip
    floor = sp_meta["scale"] * base  # the blended base, widened, never narrowed
    assert (sp_meta["scale"], sp_meta["blend"]) == (spread.SCALE, spread.BLEND)
    assert (std.numpy() >= floor - 1e-6).all()
    r = _run("evaluate", out, new_dirs["test"])
    assert r.exit_code == 0 and "estimated when made" in r.stdout, r.output
    ratio = score["rollout_mse"] / est["rollout_mse"]
    assert f"{est['rollout_mse']:.4f} ({ratio:.2f}x)" in r.stdout
    # a second adaptation reuses the pretrained models; --no-estimate records none
    r = _run("adapt", kb, new_dirs["new"], "--out", tmp_path / "kf2", "--steps", 3, "--batch", 16, "--force",
             "--no-estimate")  # fmt: skip
    assert r.exit_code == 0 and "pretraining" not in r.stderr, r.output
    assert "estimate" not in json.loads((tmp_path / "kf2" / "config.json").read_text())
    # the model and its folds on one thread instead of the default two: the same files, byte for byte
    r = _run("adapt", kb, new_dirs["new"], "--out", tmp_path / "kf1", "--steps", 12, "--batch", 16, "--force",
             "--threads", 1)  # fmt: skip
    assert r.exit_code == 0, r.output
    for f in ("model.safetensors", *(f"members/{i}/model.safetensors" for i in range(3))):
        assert (tmp_path / "kf1" / f).read_bytes() == (out / f).read_bytes(), f
    assert_user_error(_run("adapt", kb, new_dirs["new"], "--out", tmp_path / "x", "--threads", 0), "--threads")
    assert_user_error(_run("adapt", kb, new_dirs["new"], "--out", tmp_path / "x", "--threads", 2, "--method", "paper"),
                      "--threads")  # fmt: skip
    assert_user_error(_run("adapt", kb, new_dirs["new"], "--out", tmp_path / "x", "--no-gr"), "--method paper")
    assert_user_error(
        _run("adapt", kb, new_dirs["new"], "--out", tmp_path / "x", "--method", "maml"), "expected kinofleet or paper"
    )
    assert not (tmp_path / "x").exists()
