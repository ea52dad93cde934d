"""Kinodynamics model (paper §IV-C): rollout maths, head-to-column mapping, training, checkpoints."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from kinofleet.data.files import CONFIG_FILE, WEIGHTS_FILE
from kinofleet.data.transitions import Normalization, make_windows, next_state
from kinofleet.data.windows import WindowStore, split_trajectories
from kinofleet.errors import KinofleetError
from kinofleet.fleet.vehicle_models import TrainConfig, train_fleet_models, train_model
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel, load_model, rollout_sample_losses
from kinofleet.training import BestWeights, flat_grad_buffer


def _model(trajs, seed=0, **cfg) -> KinodynamicsModel:
    torch.manual_seed(seed)
    extended = trajs[0].states.shape[1] == 5
    return KinodynamicsModel(KinodynamicsConfig.for_state(extended, **cfg), Normalization.fit(trajs))


@pytest.mark.parametrize("extended", [False, True])
def test_next_state_map_equals_next_state(small_fleet, extended):
    trajs = small_fleet.transitions("light", extended=extended)
    model = _model(trajs)
    y = torch.as_tensor(np.concatenate([t.targets for t in trajs]), dtype=torch.float32)
    s_n = torch.addmm(model.next_state_bias, model.normalize_target(y), model.next_state_weight)
    expected = next_state(y.double(), extended=extended)
    np.testing.assert_allclose((s_n * model.state_std + model.state_mean).double(), expected, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("extended", [False, True])
def test_rollout_fed_with_true_targets_reproduces_true_states(small_fleet, extended, monkeypatch):
    trajs = small_fleet.transitions("heavy", extended=extended)
    model = _model(trajs).eval()
    w = make_windows(trajs, 16, stride=7)
    true_y = model.normalize_target(torch.as_tensor(w.targets, dtype=torch.float32))  # (W, H, 6)
    seen: list[torch.Tensor] = []
    branch = model.net.state_branch

    class Recorder(torch.nn.Module):
        def forward(self, s):
            seen.append(s.detach().clone())
            return branch(s)

    steps = iter(range(16))
    monkeypatch.setattr(model.net, "state_branch", Recorder())
    monkeypatch.setattr(model.net.heads, "step", lambda z, fused: true_y[:, next(steps)])  # an oracle head
    out = model.rollout(torch.as_tensor(w.state0, dtype=torch.float32), torch.as_tensor(w.actions, dtype=torch.float32))
    states = torch.stack(seen, dim=1) * model.state_std + model.state_mean  # (W, H, S) physical
    np.testing.assert_allclose(states.numpy(), w.states, rtol=1e-5, atol=2e-4)
    np.testing.assert_allclose(out.numpy(), w.targets, rtol=1e-5, atol=1e-5)


def test_heads_map_to_the_right_target_columns(small_fleet):
    model = _model(small_fleet.transitions("light")).eval()
    heads = model.net.heads
    with torch.no_grad():
        for lin in (heads.out_translation_yaw, heads.out_roll_pitch):
            lin.weight.zero_()
        heads.out_translation_yaw.bias.copy_(torch.tensor([1.0, 2.0, 3.0, 4.0]))  # dx, dy, dz, dyaw
        heads.out_roll_pitch.bias.copy_(torch.tensor([5.0, 6.0]))  # roll, pitch
        y = model.net(torch.randn(3, 4), torch.randn(3, 2))
    # target order dx, dy, dz, roll, pitch, dyaw
    np.testing.assert_array_equal(y.numpy(), np.tile([1.0, 2.0, 3.0, 5.0, 6.0, 4.0], (3, 1)))


@pytest.mark.parametrize("training", [False, True])
def test_fused_heads_equal_the_two_separate_heads(small_fleet, training):
    model = _model(small_fleet.transitions("light"), dropout=0.0)
    heads = model.net.heads
    with torch.no_grad():  # non-trivial BatchNorm statistics and affine parameters
        for bn in (heads.bn1, heads.bn2):
            bn.running_mean.normal_()
            bn.running_var.uniform_(0.5, 2.0)
            bn.weight.normal_()
            bn.bias.normal_()
    heads.train(training)
    z = torch.randn(64, 32)
    ty, rp = heads.forward_separately(z)
    y = heads(z)
    np.testing.assert_allclose(y[:, [0, 1, 2, 5]].detach(), ty.detach(), atol=1e-5)
    np.testing.assert_allclose(y[:, [3, 4]].detach(), rp.detach(), atol=1e-5)


def test_window_store_gathers_the_same_windows_as_make_windows(small_fleet):
    trajs = small_fleet.transitions("light")
    norm = Normalization.fit(trajs)
    store = WindowStore.build(trajs, norm, 16)
    w = make_windows(trajs, 16)
    assert len(store) == len(w)
    idx = torch.tensor([0, 5, len(w) - 1])
    s0, a, y = store.gather(idx)
    np.testing.assert_allclose(s0.numpy() * norm.state_std + norm.state_mean, w.state0[idx], atol=1e-4)
    np.testing.assert_allclose(a.numpy() * norm.action_std + norm.action_mean, w.actions[idx], atol=1e-5)
    np.testing.assert_allclose(y.numpy() * norm.target_std + norm.target_mean, w.targets[idx], atol=1e-5)


def test_flat_grad_buffer_holds_the_gradient(small_fleet):
    trajs = small_fleet.transitions("light")
    model = _model(trajs).eval()  # no dropout: both passes see the same function
    store = WindowStore.build(trajs, model.normalization)
    batch = store.gather(torch.arange(8))
    buf = flat_grad_buffer(model)
    for _ in range(2):  # accumulation stays in the buffer across zeroing
        buf.zero_()
        rollout_sample_losses(model, *batch).mean().backward()
    model.zero_grad(set_to_none=True)
    ref = torch.autograd.grad(rollout_sample_losses(model, *batch).mean(), list(model.parameters()))
    np.testing.assert_allclose(buf.numpy(), torch.cat([g.reshape(-1) for g in ref]).numpy(), rtol=1e-4, atol=1e-7)


def test_split_is_seeded_and_disjoint():
    tr, val = split_trajectories(20, 0.1, np.random.default_rng(0))
    assert len(val) == 2 and sorted(tr + val) == list(range(20))
    assert split_trajectories(20, 0.1, np.random.default_rng(0)) == (tr, val)
    assert split_trajectories(1, 0.1, np.random.default_rng(0)) == ([0], [])


def test_training_lowers_the_validation_loss_and_is_deterministic(small_fleet):
    trajs = small_fleet.transitions("heavy")
    cfg = TrainConfig(steps=60, batch_size=32, eval_every=20, patience=100)
    a = train_model(trajs[:2], trajs[2:], seed=3, config=cfg)
    b = train_model(trajs[:2], trajs[2:], seed=3, config=cfg)
    curve = a.record["training"]["curve"]
    assert [p["step"] for p in curve] == [20, 40, 60]
    assert min(p["val_loss"] for p in curve) < 1.0  # normalised units: better than predicting the mean
    assert curve[-1]["train_loss"] < curve[0]["train_loss"]
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not a.model.training


def test_early_stopping_keeps_the_best_evaluation(small_fleet):
    trajs = small_fleet.transitions("heavy")
    cfg = TrainConfig(steps=400, batch_size=16, eval_every=10, patience=2, lr=0.05)
    rec = train_model(trajs[:1], trajs[1:], seed=0, config=cfg).record["training"]
    vals = {p["step"]: p["val_loss"] for p in rec["curve"]}
    assert rec["best_val_loss"] == min(vals.values()) and vals[rec["best_step"]] == rec["best_val_loss"]
    assert rec["steps_run"] == rec["best_step"] + 2 * 10  # stopped after two evaluations without improvement


def test_save_load_round_trip(small_fleet, tmp_path):
    trajs = small_fleet.transitions("light", extended=True)
    model = _model(trajs).eval()
    model.save(tmp_path / "m", record={"training": {"note": "x"}})
    meta = json.loads((tmp_path / "m" / CONFIG_FILE).read_text())
    assert meta["format_version"] == 1 and meta["state_kind"] == "extended" and meta["training"] == {"note": "x"}
    assert meta["state_names"][-1] == "v_lat" and meta["normalization"]["state_mean"]
    loaded, meta2 = load_model(tmp_path / "m")
    assert loaded.config == model.config and meta2 == meta
    s0, acts = torch.randn(5, 5), torch.randn(5, 16, 2)
    assert torch.equal(loaded.rollout(s0, acts), model.rollout(s0, acts))


def _saved(small_fleet, tmp_path):
    model = _model(small_fleet.transitions("light"))
    return model.save(tmp_path / "m")


def test_a_model_folder_appears_complete_and_identical_models_have_identical_files(small_fleet, tmp_path):
    """save_model_folder writes both files in a temporary sibling folder renamed into place (a kill
    leaves no weights without config.json); the same model saved twice gives the same bytes."""
    model = _model(small_fleet.transitions("light"))
    (tmp_path / "empty").mkdir()
    for name in ("a", "empty"):
        d = model.save(tmp_path / name)
        assert sorted(p.name for p in d.iterdir()) == [CONFIG_FILE, WEIGHTS_FILE]
        assert d.stat().st_mode & 0o777 == 0o777 & ~_umask()
    model.save(tmp_path / "a")  # over an existing model folder: replaced in place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "empty"]  # no temporary left behind
    # safetensors orders metadata entries by a per-map random hash: 8 saves would show two orders
    blobs = {model.save(tmp_path / f"s{i}").joinpath(WEIGHTS_FILE).read_bytes() for i in range(8)}
    assert len(blobs | {(tmp_path / "a" / WEIGHTS_FILE).read_bytes()}) == 1
    KinodynamicsModel.load(tmp_path / "a")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_model_of_another_format_version_is_refused(small_fleet, tmp_path):
    d = _saved(small_fleet, tmp_path)
    meta = json.loads((d / CONFIG_FILE).read_text())
    meta["format_version"] = 99
    (d / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(KinofleetError, match="format_version 99 is not supported"):
        KinodynamicsModel.load(d)


@pytest.mark.parametrize(
    "damage, fragment",
    [
        (lambda d: (d / CONFIG_FILE).unlink(), "config.json: missing"),
        (lambda d: (d / CONFIG_FILE).write_text("{"), "not valid JSON"),
        (lambda d: (d / CONFIG_FILE).write_text('{"format": "other"}'), "field 'format' must be"),
        (lambda d: (d / WEIGHTS_FILE).unlink(), "missing weights file"),
        (lambda d: (d / WEIGHTS_FILE).write_bytes(b"junk"), "sha256 differs"),
        # hand-edited config.json: the field is named, never an error from inside torch at run time
        (
            lambda d: _edit(d, "model", "dropout", "x"),
            r"field 'model' is malformed \(dropout must be a number in \[0, 1\)",
        ),
        (lambda d: _edit(d, "model", "dropout", 5), r"field 'model' is malformed \(dropout must be"),
        (lambda d: _edit(d, "model", "head_widths", None), "head_widths must be two positive integers, got None"),
        (lambda d: _edit(d, "model", "branch_widths", [8]), r"branch_widths must be two positive integers, got \(8,\)"),
        (lambda d: _edit(d, "model", "state_dim", "4"), "state_dim must be 4 .* or 5 .*, got '4'"),
        (
            lambda d: _edit(d, "normalization", "state_std", [0, 1, 1, 1]),
            "field 'normalization' is malformed .*state_std must be a list of positive finite numbers",
        ),  # fmt: skip
        (
            lambda d: _edit(d, "normalization", "state_mean", [0.0, 1.0]),
            "fields 'model' and 'normalization' do not fit",
        ),
    ],
)
def test_damaged_model_folders_are_user_errors(small_fleet, tmp_path, damage, fragment):
    d = _saved(small_fleet, tmp_path)
    damage(d)
    with pytest.raises(KinofleetError, match=fragment):
        KinodynamicsModel.load(d)


def _edit(d, section: str, key: str, value) -> None:
    meta = json.loads((d / CONFIG_FILE).read_text())
    meta[section][key] = value
    (d / CONFIG_FILE).write_text(json.dumps(meta))


def test_missing_model_folder(tmp_path):
    with pytest.raises(KinofleetError, match="does not exist"):
        KinodynamicsModel.load(tmp_path / "nope")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(KinofleetError, match="not a kinodynamics model folder \\(it is a file\\)"):
        KinodynamicsModel.load(tmp_path / "afile")


@pytest.mark.slow
def test_fleet_models_are_identical_for_any_worker_count_and_a_killed_worker(small_fleet, tmp_path, monkeypatch):
    from kinofleet.backends import FAULTS_ENV

    cfg = TrainConfig(steps=20, batch_size=16, eval_every=10)
    r1 = train_fleet_models(small_fleet, tmp_path / "w1", seed=1, workers=1, config=cfg)
    r2 = train_fleet_models(small_fleet, tmp_path / "w2", seed=1, workers=2, config=cfg)
    assert list(r1) == list(r2) == small_fleet.names
    # the worker training "heavy" dies on its first attempt: it is retried, and the models are the same
    monkeypatch.setenv(FAULTS_ENV, json.dumps([{"unit": "vehicle heavy (model training)", "mode": "exit"}]))
    r3 = train_fleet_models(small_fleet, tmp_path / "w3", seed=1, workers=2, config=cfg)
    assert list(r3) == small_fleet.names
    # ... and one that dies every time is named, after its retries
    monkeypatch.setenv(FAULTS_ENV, json.dumps([{"unit": "vehicle heavy (model training)", "mode": "exit", "runs": 9}]))
    with pytest.raises(KinofleetError, match=r"^vehicle heavy \(model training\) failed after 3 attempts: its worker"):
        train_fleet_models(small_fleet, tmp_path / "w4", seed=1, workers=2, config=cfg)
    for name in small_fleet.names:
        # exactly equal values (a bytewise comparison would also tell -0.0 from +0.0, which differ
        # between an in-process and a worker-process run without any numerical difference)
        from safetensors.numpy import load_file

        w1, w2, w3 = (load_file(str(tmp_path / w / name / WEIGHTS_FILE)) for w in ("w1", "w2", "w3"))
        assert w1.keys() == w2.keys() == w3.keys()
        assert all(np.array_equal(w1[k], w2[k]) and np.array_equal(w1[k], w3[k]) for k in w1)
        meta = json.loads((tmp_path / "w1" / name / CONFIG_FILE).read_text())
        assert meta["vehicle"]["name"] == name and meta["data"]["val_trajectories"]
        assert set(meta["metric_scales"]) == {"dx", "dy", "dz", "roll", "pitch", "dyaw"}
    # different vehicles get different seeds
    assert r1["light"]["training"]["vehicle_seed"] != r1["heavy"]["training"]["vehicle_seed"]


def test_best_weights_keeps_the_best_state_and_counts_patience():
    net = torch.nn.Linear(2, 1)
    best = BestWeights(patience=2)
    for step, (loss, w) in enumerate([(3.0, 1.0), (2.0, 2.0), (2.5, 3.0), (2.0, 4.0)], start=1):
        torch.nn.init.constant_(net.weight, w)
        best.update(step, loss, net)
    # 2.0 at step 2 is the best; a tie (step 4) is not an improvement, so two evaluations since
    assert (best.step, best.value, best.since, best.exhausted) == (2, 2.0, 2, True)
    assert best.restore(net) and torch.equal(net.weight, torch.full((1, 2), 2.0))
    # the kept state is a copy: training after the best step does not change it
    torch.nn.init.constant_(net.weight, 9.0)
    assert torch.equal(best.state["weight"], torch.full((1, 2), 2.0))

    up = BestWeights(maximize=True, min_delta=0.1)  # e.g. the encoder's separation
    assert up.update(1, 0.5, net) and not up.update(2, 0.55, net) and up.update(3, 0.7, net)
    assert (up.step, up.value, up.exhausted) == (3, 0.7, False)  # no patience: never exhausted

    nan_start = BestWeights(patience=1)
    nan_start.update(0, float("nan"), net, force=True)  # a fine-tuning's start is kept whatever its score
    assert not nan_start.update(1, float("nan"), net) and nan_start.exhausted and nan_start.step == 0
    assert nan_start.restore(net)

    scores_only = BestWeights(keep_weights=False)
    assert scores_only.update(5, 1.0, net) and scores_only.step == 5 and not scores_only.restore(net)
    assert not BestWeights().restore(net)  # nothing evaluated: nothing to restore
