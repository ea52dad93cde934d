"""The held-out error estimate of `train`, `finetune` (MAML, AnyCar) and `fit bicycle` (issue 22),
and the K-fold by trajectory groups it uses on many trajectories (kinofleet.fleet.estimate.k_fold).

Each command's estimate is checked against a reference made the ordinary way: the same command run
on a dataset holding only one fold's fitted trajectories (``--no-estimate``), scored on the fold's
held-out ones as the estimate scores them (windows from 100, every 4th).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import SMALL_FLEET, shared_dir, small_baseline_budgets, write_synthetic_fleet
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset, NewVehicle, add_vehicles
from kinofleet.data.transitions import Transitions, read_metric_scales
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.fleet.envelope import envelope
from kinofleet.fleet.estimate import ErrorEstimate, group_method, k_fold, leave_one_out, trajectory_groups
from kinofleet.methods.base import pretraining_envelope
from kinofleet.models.folders import load_folder
from kinofleet.models.scoring import evaluate_model
from test_estimate import _Scaled, _traj  # the synthetic trajectories and fold models of the estimate's own tests

TINY_TRAIN = ["--steps", "20", "--batch", "16"]
NEWBIE = VehicleSpec.create("newbie", [2.0, 0.75, 1.2])


def _run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _meta(folder: Path) -> dict:
    return json.loads((folder / "config.json").read_text())


def _subset(src: Path, vehicle: str, indices: list[int], dst: Path) -> Path:
    """A dataset holding only trajectories ``indices`` of ``vehicle`` of ``src`` (its rows, unchanged)."""
    ds = FleetDataset.open(src)
    rows = ds.trajectories(vehicle, indices)
    add_vehicles(dst, [NewVehicle(ds.vehicle(vehicle).spec, np.concatenate(rows), tuple(len(r) for r in rows),
                                  {"kind": "subset", "of": str(src), "trajectories": indices})])  # fmt: skip
    sub = FleetDataset.open(dst)
    for a, b in zip(sub.transitions(vehicle), ds.transitions(vehicle, indices)):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.targets, b.targets)
    return dst


def _assert_fold_is(fold: dict, model, held: list[Transitions], scales) -> None:
    """The fold's figures are ``model``'s score on its held-out trajectories (windows from 100, every 4th)."""
    s = evaluate_model(model, held, scales, horizon=16, stride=4, min_start=100)
    assert fold["windows"] == s.windows
    assert fold["rollout_mse"] == pytest.approx(s.rollout_mse, rel=1e-9)
    assert fold["rollout_mse_5d"] == pytest.approx(s.rollout_mse_5d, rel=1e-9)
    assert fold["position_error_m"] == pytest.approx(s.horizon_position_error_m, rel=1e-9)


def _assert_line_printed(out: Path, stdout: str, est: dict) -> None:
    assert f"{out}: {ErrorEstimate.from_json(est).line()}" in " ".join(stdout.split())


def _steady(doc):
    """A record without what differs between identical runs (wall times)."""
    if isinstance(doc, dict):
        return {k: _steady(v) for k, v in doc.items() if not k.startswith("wall_s") and k != "steps_per_s"}
    return [_steady(v) for v in doc] if isinstance(doc, list) else doc


# --- the grouping and the shared loop (no fits) ------------------------------------------------
def test_trajectory_groups_are_at_most_three_contiguous_ones():
    assert trajectory_groups(2) == [[0], [1]] and trajectory_groups(3) == [[0], [1], [2]]
    assert trajectory_groups(4) == [[0, 1], [2], [3]]
    assert trajectory_groups(7) == [[0, 1, 2], [3, 4], [5, 6]]
    for n in (5, 40, 400):
        groups = trajectory_groups(n)
        assert len(groups) == 3 and sum(groups, []) == list(range(n))  # each once, in order
        assert max(map(len, groups)) - min(map(len, groups)) <= 1
    assert [len(g) for g in trajectory_groups(400)] == [134, 133, 133]
    assert trajectory_groups(10, folds=5) == [[0, 1], [2, 3], [4, 5], [6, 7], [8, 9]]
    assert group_method(trajectory_groups(3)) == "leave-one-trajectory-out"
    assert group_method(trajectory_groups(400)) == "3-fold by trajectory"
    with pytest.raises(ValueError, match="at least 2 folds"):
        trajectory_groups(5, folds=1)


def test_k_fold_on_up_to_three_trajectories_is_leave_one_out():
    trajs = [_traj(160, 0), _traj(200, 1), _traj(60, 2)]
    ones = np.ones(6)

    def fit(idx):
        return _Scaled(1.0 + 0.1 * sum(idx))

    assert k_fold(fit, trajs, ones) == leave_one_out(fit, trajs, ones)
    assert k_fold(fit, trajs[:2], ones) == leave_one_out(fit, trajs[:2], ones)


def test_k_fold_holds_each_group_out_once_and_pools_its_windows():
    # 7 trajectories: groups [0, 1, 2], [3, 4], [5, 6]; trajectory 1 is scored from 0 (too short for a
    # window after 100), trajectory 4 not at all (too short for one window)
    trajs = [_traj(200, 0), _traj(60, 1), _traj(180, 2), _traj(150, 3), _traj(10, 4), _traj(220, 5), _traj(130, 6)]
    ones = np.ones(6)
    calls = []

    def fit(idx):
        calls.append(list(idx))
        return _Scaled(1.0 + 0.05 * sum(idx))

    est = k_fold(fit, trajs, ones)
    assert calls == [[3, 4, 5, 6], [0, 1, 2, 5, 6], [0, 1, 2, 3, 4]]
    assert est.method == "3-fold by trajectory" and "(3-fold by trajectory, 7 trajectories)" in est.line()
    assert [f["held_out"] for f in est.folds] == [[0, 1, 2], [3, 4], [5, 6]]
    assert [f["min_start"] for f in est.folds] == [[100, 0, 100], [100, None], [100, 100]]
    # by hand: the first fold's windows are those of 0 and 2 from 100 and of 1 from 0, pooled
    model = _Scaled(1.0 + 0.05 * sum([3, 4, 5, 6]))
    late = evaluate_model(model, [trajs[0], trajs[2]], ones, stride=4, min_start=100)
    early = evaluate_model(model, [trajs[1]], ones, stride=4, min_start=0)
    first = est.folds[0]
    assert first["windows"] == late.windows + early.windows
    assert first["rollout_mse"] == pytest.approx(
        (late.windows * late.rollout_mse + early.windows * early.rollout_mse) / first["windows"], rel=1e-12
    )
    # a fold of one start is one evaluate_model call on the group
    _assert_fold_is(est.folds[2], _Scaled(1.0 + 0.05 * sum([0, 1, 2, 3, 4])), trajs[5:], ones)
    w = np.array([f["windows"] for f in est.folds], dtype=float)
    assert est.rollout_mse == pytest.approx(float(w @ [f["rollout_mse"] for f in est.folds] / w.sum()), rel=1e-12)
    assert ErrorEstimate.from_json(json.loads(json.dumps(est.to_json()))) == est
    # a model with a history (AnyCar's): a short trajectory is scored from it, or not at all
    calls.clear()
    est = k_fold(fit, [_traj(200, 0), _traj(80, 1), _traj(60, 2), _traj(150, 3)], ones, history=50)
    assert [f["held_out"] for f in est.folds] == [[0, 1], [3]] and calls == [[2, 3], [0, 1, 2]]
    assert [f["min_start"] for f in est.folds] == [[100, 50], [100]]
    with pytest.raises(KinofleetError, match="needs at least 2"):
        k_fold(fit, trajs[:1], ones)


def test_the_pretraining_envelope_is_its_fleet_where_at_hand(small_fleet_dir, small_fleet, tmp_path):
    data = {
        "dataset": str(small_fleet_dir),
        "vehicles": ["light"],
        "sha256": {"light": small_fleet.vehicle("light").sha256},
    }
    (tmp_path / "config.json").write_text(json.dumps({"data": data}))
    assert pretraining_envelope(tmp_path) == envelope(small_fleet.transitions("light", extended=True))
    for changed in ({"sha256": {"light": "0" * 64}}, {"dataset": str(tmp_path / "moved")}, {"vehicles": ["gone"]}):
        (tmp_path / "config.json").write_text(json.dumps({"data": {**data, **changed}}))
        assert pretraining_envelope(tmp_path) is None
    (tmp_path / "config.json").write_text("{}")
    assert pretraining_envelope(tmp_path) is None


def test_reproduce_cells_keep_the_estimate_off(small_fleet):
    """`reproduce` runs no estimate for its scratch, MAML, AnyCar and bicycle cells (no slower, same output)."""
    from kinofleet import methods
    from kinofleet.methods.base import CellInputs

    inputs = CellInputs(SimpleNamespace(metric_scales=np.ones(6)), small_fleet, Path("kb-simple"), Path("m"))
    params = {"new": {"scratch_trajectories": 3}, "steps": 20, "trajectories": 3}
    for kind in ("scratch", "maml", "anycar", "bicycle"):
        method = methods.get(kind)
        _, settings = method.cell("light", params, inputs)
        assert not (settings or method.Settings()).estimate, kind


# --- the commands -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def four_dir(tmp_path_factory) -> Path:
    """One synthetic vehicle, 4 trajectories of 10 s: 3 folds of groups [0, 1], [2], [3] (read-only)."""
    return (
        shared_dir(tmp_path_factory, "four", lambda d: write_synthetic_fleet(d / "fleet", SMALL_FLEET[:1], 4)) / "fleet"
    )


@pytest.fixture(scope="module")
def newbie_dir(tmp_path_factory) -> Path:
    """A new vehicle's 3 synthetic trajectories of 10 s (read-only)."""
    return (
        shared_dir(tmp_path_factory, "newbie", lambda d: write_synthetic_fleet(d / "new", (NEWBIE,), 3, seed=1)) / "new"
    )


def test_train_estimates_by_three_folds_of_trajectory_groups(four_dir, tmp_path):
    out, plain = tmp_path / "model", tmp_path / "plain"
    r = _run("train", four_dir, "--vehicle", "light", "--out", out, *TINY_TRAIN)
    assert r.exit_code == 0, r.output
    meta = _meta(out)
    est = meta["estimate"]
    assert est["method"] == "3-fold by trajectory" and est["coverage"] is not None
    assert [f["held_out"] for f in est["folds"]] == [[0, 1], [2], [3]]
    assert [f["fitted_on"] for f in est["folds"]] == [[2, 3], [0, 1, 3], [0, 1, 2]]
    _assert_line_printed(out, r.stdout, est)
    # reference: the first fold trained the ordinary way on a dataset of trajectories 2 and 3 alone
    sub = _subset(four_dir, "light", [2, 3], tmp_path / "sub")
    r = _run("train", sub, "--vehicle", "light", "--out", tmp_path / "ref", "--no-estimate", *TINY_TRAIN)
    assert r.exit_code == 0, r.output
    ds = FleetDataset.open(four_dir)
    scales = read_metric_scales(meta["metric_scales"], "config.json")
    assert np.array_equal(scales, ds.metric_scales)
    _assert_fold_is(est["folds"][0], load_folder(tmp_path / "ref").model, ds.transitions("light", [0, 1]), scales)
    # --no-estimate: the same model and record, without the estimate or its line
    r = _run("train", four_dir, "--vehicle", "light", "--out", plain, "--no-estimate", *TINY_TRAIN)
    assert r.exit_code == 0, r.output
    assert "estimate" not in _meta(plain) and "estimated rollout MSE" not in r.stdout
    assert _steady({k: v for k, v in meta.items() if k != "estimate"}) == _steady(_meta(plain))
    # evaluate shows it
    r = _run("evaluate", out, four_dir, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["estimate"] == est
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def _pretrained(tmp_path_factory, small_fleet_dir, method: str) -> Path:
    """A barely pretrained MAML or AnyCar folder of the two-vehicle fleet, fine-tuning 10 steps (read-only)."""
    from kinofleet.baselines import anycar, maml

    def build(root: Path) -> None:
        if method == "maml":
            cfg = dataclasses.replace(maml.PROFILES["quick"], meta_iterations=2, eval_every=1, bn_batches=2,
                                      bn_batch=64, val_query_windows=64, finetune_steps=10, finetune_eval_every=5)  # fmt: skip
            maml.pretrain(small_fleet_dir, root / "pre", seed=0, config=cfg)
        else:
            cfg = dataclasses.replace(anycar.PROFILES["quick"], steps=20, warmup_steps=5, eval_every=10,
                                      finetune_steps=10, finetune_eval_every=5)  # fmt: skip
            anycar.pretrain(small_fleet_dir, root / "pre", seed=0, config=cfg)

    return shared_dir(tmp_path_factory, f"estimate-{method}", build) / "pre"


@pytest.mark.parametrize("method", ["maml", "anycar"])
def test_finetune_estimates_by_leaving_one_trajectory_out(method, small_fleet_dir, newbie_dir, tmp_path_factory,
                                                          tmp_path):  # fmt: skip
    pre = _pretrained(tmp_path_factory, small_fleet_dir, method)
    out, plain = tmp_path / "tuned", tmp_path / "plain"
    r = _run("finetune", pre, newbie_dir, "--trajectories", 3, "--out", out)
    assert r.exit_code == 0, r.output
    meta = _meta(out)
    est = meta["estimate"]
    assert est["method"] == "leave-one-trajectory-out"
    assert [(f["held_out"], f["fitted_on"], f["min_start"]) for f in est["folds"]] == [
        (0, [1, 2], 100), (1, [0, 2], 100), (2, [0, 1], 100)]  # fmt: skip
    # the pretraining fleet is at hand: its driving envelope's coverage is recorded
    assert set(est["coverage"]) == {"v", "yaw_rate", "v_lat"}
    _assert_line_printed(out, r.stdout, est)
    # reference: the second fold fine-tuned the ordinary way on a dataset of trajectories 0 and 2 alone
    sub = _subset(newbie_dir, "newbie", [0, 2], tmp_path / "sub")
    r = _run("finetune", pre, sub, "--trajectories", 2, "--out", tmp_path / "ref", "--no-estimate")
    assert r.exit_code == 0, r.output
    scales = read_metric_scales(meta["metric_scales"], "config.json")  # the pretraining fleet's
    held = FleetDataset.open(newbie_dir).transitions("newbie", [1])
    _assert_fold_is(est["folds"][1], load_folder(tmp_path / "ref").model, held, scales)
    r = _run("finetune", pre, newbie_dir, "--trajectories", 3, "--out", plain, "--no-estimate")
    assert r.exit_code == 0, r.output
    assert "estimate" not in _meta(plain) and "estimated rollout MSE" not in r.stdout
    assert _steady({k: v for k, v in meta.items() if k != "estimate"}) == _steady(_meta(plain))


def test_fit_bicycle_estimates_by_leaving_one_trajectory_out(small_fleet_dir, tmp_path, monkeypatch):
    small_baseline_budgets(monkeypatch)  # a few evaluations a fit
    out, plain = tmp_path / "bike", tmp_path / "plain"
    r = _run("fit", "bicycle", small_fleet_dir, "--vehicle", "light", "--out", out)
    assert r.exit_code == 0, r.output
    meta = _meta(out)
    est = meta["estimate"]
    assert est["method"] == "leave-one-trajectory-out" and est["coverage"] is not None  # of NEW_DIR's fleet
    assert [(f["held_out"], f["fitted_on"]) for f in est["folds"]] == [(0, [1, 2]), (1, [0, 2]), (2, [0, 1])]
    _assert_line_printed(out, r.stdout, est)
    # reference: the last fold fitted the ordinary way on trajectories 0 and 1 alone, in the same scales
    sub = _subset(small_fleet_dir, "light", [0, 1], tmp_path / "sub")
    r = _run("fit", "bicycle", sub, "--trajectories", 2, "--scales", small_fleet_dir, "--out", tmp_path / "ref",
             "--no-estimate")  # fmt: skip
    assert r.exit_code == 0, r.output
    ds = FleetDataset.open(small_fleet_dir)
    ref = load_folder(tmp_path / "ref").model
    _assert_fold_is(est["folds"][2], ref, ds.transitions("light", [2], extended=True), ds.metric_scales)
    r = _run("fit", "bicycle", small_fleet_dir, "--vehicle", "light", "--out", plain, "--no-estimate")
    assert r.exit_code == 0, r.output
    assert "estimate" not in _meta(plain) and "estimated rollout MSE" not in r.stdout
    r = _run("evaluate", out, small_fleet_dir, "--vehicle", "light", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["estimate"] == est
    # one trajectory: nothing to hold out, so no estimate
    r = _run("fit", "bicycle", small_fleet_dir, "--vehicle", "light", "--trajectories", 1, "--out", tmp_path / "one")
    assert r.exit_code == 0 and "estimate" not in _meta(tmp_path / "one")
