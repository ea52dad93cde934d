"""AnyCar baseline (docs/protocol.md §9): causal queries, history handling, window order, training, fine-tuning, checkpoints."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from kinofleet.baselines.anycar import PROFILES, finetune_dir, finetune_split, pretrain, store_loss
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import CONFIG_FILE, WEIGHTS_FILE
from kinofleet.data.transitions import Normalization, Transitions, make_windows
from kinofleet.errors import KinofleetError
from kinofleet.fleet.evaluate import evaluate_model, score_predictions
from kinofleet.models.anycar import FORMAT, AnyCarConfig, AnyCarModel, HistoryWindowStore, load_anycar
from kinofleet.training import warmup_schedule

TINY = AnyCarConfig(
    history=10, horizon=16, width=16, heads=2, mlp=32, steps=150, batch_size=32, warmup_steps=20, eval_every=50,
    val_fraction=0.3, val_windows=256, finetune_steps=60, finetune_batch_size=32, finetune_eval_every=10,
    finetune_patience=3, finetune_val_windows=256,
)  # fmt: skip


def _model(trajs, config: AnyCarConfig = TINY, seed: int = 0) -> AnyCarModel:
    torch.manual_seed(seed)
    return AnyCarModel(config, Normalization.fit(trajs)).eval()


def _same_weights(a, b) -> bool:
    """Tensor-by-tensor equality of two model folders (the safetensors header order may differ)."""
    from safetensors.torch import load_file

    ta, tb = load_file(a / WEIGHTS_FILE), load_file(b / WEIGHTS_FILE)
    return ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)


def _random_inputs(cfg: AnyCarConfig, b: int = 5, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, cfg.history, cfg.state_dim + 6, generator=g)  # (B, K, S+6)
    u = torch.randn(b, cfg.history, 2, generator=g)  # (B, K, A)
    fu = torch.randn(b, cfg.horizon, 2, generator=g)  # (B, H, A)
    return x, u, fu


@pytest.fixture(scope="module")
def pretrained(small_fleet_dir, tmp_path_factory):
    """A tiny AnyCar pre-trained on vehicle 'light' of the small fleet (copied, so tests may alter it)."""
    root = tmp_path_factory.mktemp("anycar")
    fleet = root / "fleet"
    shutil.copytree(small_fleet_dir, fleet)
    before = torch.random.get_rng_state()
    record = pretrain(fleet, root / "model", seed=0, vehicles=["light"], config=TINY)
    assert torch.equal(torch.random.get_rng_state(), before)  # caller's global RNG untouched
    return {"fleet": fleet, "model": root / "model", "record": record, "root": root}


# --- the network ------------------------------------------------------------------------------
def test_folded_key_value_projection_equals_plain_transformer():
    model = _model([Transitions(np.random.default_rng(0).normal(size=(40, 4)), np.ones((40, 2)), np.ones((40, 6)))])
    x, u, fu = _random_inputs(TINY)
    with torch.no_grad():
        fast = model.net(x, u, fu)  # (B, H, 6)
        ref = model.net.forward_reference(x, u, fu)
    assert fast.shape == (5, 16, 6)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    # gradients agree too (the fold is the same function, not an approximation)
    g_fast = torch.autograd.grad(model.net(x, u, fu).square().sum(), list(model.net.parameters()))
    g_ref = torch.autograd.grad(model.net.forward_reference(x, u, fu).square().sum(), list(model.net.parameters()))
    for a, b in zip(g_fast, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_history_tokens_are_interleaved_state_then_action():
    """The plain reference orders memory as x_0, u_0, x_1, u_1, ...: swapping two positional
    encodings of a state token and its action token must change the output (positions matter)."""
    model = _model([Transitions(np.zeros((40, 4)), np.zeros((40, 2)), np.zeros((40, 6)))])
    x, u, fu = _random_inputs(TINY)
    with torch.no_grad():
        base = model.net(x, u, fu)
        pos = model.net.history_pos
        pos[[0, 1]] = pos[[1, 0]]
        swapped = model.net(x, u, fu)
    assert not torch.allclose(base, swapped)


def test_a_query_cannot_attend_to_later_queries():
    model = _model([Transitions(np.zeros((40, 4)), np.zeros((40, 2)), np.zeros((40, 6)))])
    x, u, fu = _random_inputs(TINY)
    with torch.no_grad():
        base = model.net(x, u, fu)
        for j in (0, 5, 15):
            changed = fu.clone()
            changed[:, j] += 3.0  # a different future action at step j
            out = model.net(x, u, changed)
            torch.testing.assert_close(out[:, :j], base[:, :j], rtol=0, atol=1e-6)  # earlier steps unchanged
            assert (out[:, j:] - base[:, j:]).abs().amax(dim=(0, 2)).min() > 1e-4  # step j and later change
        # fewer queries give the same first predictions (what predict_windows relies on for horizon < H)
        torch.testing.assert_close(model.net(x, u, fu[:, :7]), base[:, :7], rtol=1e-5, atol=1e-6)


# --- history and windows ---------------------------------------------------------------------
def test_history_longer_than_available_is_an_error(small_fleet):
    trajs = small_fleet.transitions("light")
    model = _model(trajs)
    with pytest.raises(KinofleetError, match="history of 10 steps needed, window starts at 9"):
        model.predict_windows(trajs, min_start=9)
    with pytest.raises(KinofleetError, match="history of 10 steps needed, window starts at 0"):
        evaluate_model(model, trajs, small_fleet.metric_scales)  # the evaluator's default min_start=0
    tr = trajs[0]
    with pytest.raises(KinofleetError, match="history of 10 steps needed, got 9"):
        model.predict(tr.states[None, :9], tr.actions[None, :9], tr.targets[None, :9], tr.actions[None, 9:25])
    # a trajectory too short for one window after its history gives no window (as make_windows skips it)
    short = Transitions(tr.states[:25], tr.actions[:25], tr.targets[:25])  # 10 + 16 = 26 rows needed
    assert model.predict_windows([short, tr]).shape == model.predict_windows([tr]).shape


def test_predict_windows_matches_predict_in_make_windows_order(small_fleet):
    trajs = small_fleet.transitions("heavy")
    model = _model(trajs, seed=3)
    k, h, stride, min_start = TINY.history, 16, 3, 12
    hs, ha, ht, fa = [], [], [], []
    for tr in trajs:  # hand-gathered windows, trajectory by trajectory, start by start
        for t in range(min_start, len(tr) - h + 1, stride):
            hs.append(tr.states[t - k : t])
            ha.append(tr.actions[t - k : t])
            ht.append(tr.targets[t - k : t])
            fa.append(tr.actions[t : t + h])
    with torch.no_grad():
        expected = model.predict(np.stack(hs), np.stack(ha), np.stack(ht), np.stack(fa)).double().numpy()
    got = model.predict_windows(trajs, horizon=h, stride=stride, min_start=min_start, chunk=7)
    windows = make_windows(trajs, h, stride, min_start)
    assert got.shape == expected.shape == windows.targets.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    # the evaluator scores through predict_windows
    scales = small_fleet.metric_scales
    score = evaluate_model(model, trajs, scales, stride=stride, min_start=min_start)
    assert score.rollout_mse == pytest.approx(
        score_predictions(expected, windows.targets, scales).rollout_mse, rel=1e-6
    )
    # a shorter horizon predicts the first steps of the longer one, and its own make_windows windows
    with torch.no_grad():
        short = model.predict(np.stack(hs), np.stack(ha), np.stack(ht), np.stack(fa)[:, :5]).double().numpy()
    np.testing.assert_allclose(short, expected[:, :5], rtol=1e-5, atol=1e-6)
    got5 = model.predict_windows(trajs, horizon=5, stride=stride, min_start=min_start)
    assert got5.shape == make_windows(trajs, 5, stride, min_start).targets.shape


def test_history_window_store_gathers_the_rows_before_each_window(small_fleet):
    trajs = small_fleet.transitions("light")
    model = _model(trajs)
    store = HistoryWindowStore.build(model, trajs, 16)
    hist, fut_u, tgt = store.gather(torch.tensor([0, len(store) - 1]))
    n = model.normalization
    tr = trajs[-1]
    t = len(tr) - 16  # the last window of the last trajectory
    row = np.concatenate([tr.states[t - 1], tr.targets[t - 1], tr.actions[t - 1]])
    mean = np.concatenate([n.state_mean, n.target_mean, n.action_mean])
    std = np.concatenate([n.state_std, n.target_std, n.action_std])
    np.testing.assert_allclose(hist[1, -1].numpy(), (row - mean) / std, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tgt[1].numpy(), (tr.targets[t:] - n.target_mean) / n.target_std, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fut_u[0].numpy(), (trajs[0].actions[10:26] - n.action_mean) / n.action_std, rtol=1e-5)


def test_finetune_split_holds_out_without_target_overlap(small_fleet):
    trajs = small_fleet.transitions("light")  # 3 trajectories: time split
    order, train_r, val_r, kind = finetune_split(trajs, TINY, seed=0)
    assert order == [0, 1, 2] and kind.startswith("time")
    for tr, (lo, hi), (vlo, vhi) in zip(trajs, train_r, val_r):
        n_win = len(tr) - 16 - 10 + 1
        assert vhi == len(tr) - 16 and vhi - vlo + 1 == round(0.2 * n_win)
        assert lo == 10 and hi + 16 - 1 < vlo  # the last training target comes before the first held-out one
    many = trajs * 4  # 12 trajectories: whole ones are held out
    order, train_r, val_r, kind = finetune_split(many, TINY, seed=0)
    n_val = sum(1 for r in val_r if r[0] <= r[1])
    assert sorted(order) == list(range(12)) and n_val == 1 and kind.startswith("trajectories")
    assert all((a[0] <= a[1]) != (b[0] <= b[1]) for a, b in zip(train_r, val_r))  # each in exactly one set


def test_learning_rate_warms_up_then_follows_cosine():
    cfg = TINY.replace(steps=120, warmup_steps=20)

    def _lr_factor(step, cfg):
        return warmup_schedule(1.0, cfg.steps, cfg.warmup_steps, cfg.schedule)(step)

    assert _lr_factor(1, cfg) == pytest.approx(1 / 20) and _lr_factor(20, cfg) == pytest.approx(1.0)
    assert _lr_factor(70, cfg) == pytest.approx(0.5)  # halfway through the decay
    assert _lr_factor(120, cfg) == pytest.approx(0.0, abs=1e-12)
    assert _lr_factor(70, cfg.replace(schedule="constant")) == 1.0
    assert _lr_factor(45, cfg) == pytest.approx(0.5 * (1 + math.cos(math.pi * 25 / 100)))


# --- training ----------------------------------------------------------------------------------
def test_pretraining_lowers_the_loss_and_records_its_data(pretrained, small_fleet_dir):
    rec = pretrained["record"]
    model, meta = load_anycar(pretrained["model"])
    fleet = FleetDataset.open(pretrained["fleet"])
    trajs = fleet.transitions("light")
    store = HistoryWindowStore.build(model, trajs, 16)
    fresh = AnyCarModel(TINY, model.normalization)  # an untrained net of the same shape
    idx = torch.arange(len(store))
    assert store_loss(model, store, idx) < 0.6 * store_loss(fresh, store, idx)
    tr = rec["training"]
    assert meta["format"] == FORMAT and meta["method"] == "anycar" and tr["kind"] == "pretraining"
    assert tr["steps_run"] == 150 and [c["step"] for c in tr["curve"]] == [50, 100, 150]
    assert tr["curve"][-1]["train_loss"] < tr["curve"][0]["train_loss"] and tr["wall_s"] > 0
    assert rec["data"]["dataset"] == str(pretrained["fleet"].resolve()) and rec["data"]["vehicles"] == ["light"]
    assert rec["data"]["sha256"] == {"light": fleet.vehicle("light").sha256}
    assert rec["metric_scales"] == dict(zip(("dx", "dy", "dz", "roll", "pitch", "dyaw"), fleet.metric_scales.tolist()))


@pytest.mark.slow
def test_pretraining_is_deterministic_for_a_seed(pretrained, tmp_path):
    pretrain(pretrained["fleet"], tmp_path / "again", seed=0, vehicles=["light"], config=TINY)
    assert _same_weights(tmp_path / "again", pretrained["model"])
    pretrain(pretrained["fleet"], tmp_path / "other", seed=1, vehicles=["light"], config=TINY.replace(steps=5))
    assert not _same_weights(tmp_path / "other", pretrained["model"])


def test_finetuning_on_three_trajectories_lowers_their_loss_and_round_trips(pretrained, small_fleet):
    new = small_fleet.transitions("heavy")  # a vehicle the model never saw
    out = pretrained["root"] / "tuned"
    base, _ = load_anycar(pretrained["model"])
    before = torch.random.get_rng_state()
    rec = finetune_dir(pretrained["model"], new, out, seed=0, data={"vehicle": "heavy", "trajectories": [0, 1, 2]})
    assert torch.equal(torch.random.get_rng_state(), before)
    ft = rec["finetuning"]
    assert ft["best_val_loss"] < ft["val_loss_start"] and ft["batch"] == {"new": 16, "rehearsal": 16}
    tuned, meta = load_anycar(out)
    store = HistoryWindowStore.build(tuned, new, 16)
    idx = torch.arange(len(store))
    assert store_loss(tuned, store, idx) < store_loss(base, store, idx)
    assert meta["data"] == {"vehicle": "heavy", "trajectories": [0, 1, 2]} and meta["method"] == "anycar"
    assert meta["rehearsal"]["vehicles"] == ["light"] and meta["metric_scales"] == pretrained["record"]["metric_scales"]
    # save/load round-trips exactly
    again = out.parent / "tuned-copy"
    tuned.save(again, record={"method": "anycar"})
    reloaded, _ = load_anycar(again)
    for k, v in tuned.state_dict().items():
        assert torch.equal(v, reloaded.state_dict()[k])
    np.testing.assert_array_equal(reloaded.predict_windows(new, stride=5), tuned.predict_windows(new, stride=5))
    # fine-tuning again from the same folder and seed gives the same weights; a fine-tuned folder is refused
    finetune_dir(pretrained["model"], new, out.parent / "tuned-2", seed=0)
    assert _same_weights(out.parent / "tuned-2", out)
    with pytest.raises(KinofleetError, match="not a pre-trained AnyCar model"):
        finetune_dir(out, new, out.parent / "tuned-3", seed=0)
    # the epoch cap: at most finetune_epochs passes over the new training windows
    capped = finetune_dir(pretrained["model"], new, out.parent / "tuned-4", seed=0, settings={"finetune_epochs": 0.5})
    c = capped["finetuning"]
    assert c["max_steps"] == math.ceil(0.5 * c["train_windows"] / 16) == c["steps_run"] < ft["max_steps"] == 60


def test_finetuning_refuses_a_changed_or_missing_rehearsal_fleet(pretrained, small_fleet, tmp_path):
    new = small_fleet.transitions("heavy")
    model_copy = tmp_path / "model"
    shutil.copytree(pretrained["model"], model_copy)
    meta = json.loads((model_copy / CONFIG_FILE).read_text())
    meta["data"]["sha256"]["light"] = "0" * 64
    (model_copy / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(KinofleetError, match="'light' changed since pre-training"):
        finetune_dir(model_copy, new, tmp_path / "out", seed=0)
    meta["data"]["dataset"] = str(tmp_path / "gone")
    (model_copy / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(KinofleetError, match="pre-training fleet .* is missing"):
        finetune_dir(model_copy, new, tmp_path / "out", seed=0)
    assert not (tmp_path / "out").exists()


# --- bad input ---------------------------------------------------------------------------------
def test_bad_input_raises_kinofleet_error(pretrained, small_fleet, tmp_path):
    with pytest.raises(KinofleetError, match="multiple of 'heads'"):
        AnyCarConfig(width=30, heads=4)
    with pytest.raises(KinofleetError, match="'history': expected a positive integer"):
        AnyCarConfig(history=0)
    with pytest.raises(KinofleetError, match="'schedule'"):
        AnyCarConfig(schedule="linear")
    with pytest.raises(KinofleetError, match="--profile"):
        pretrain(pretrained["fleet"], tmp_path / "x", profile="huge", seed=0)
    with pytest.raises(KinofleetError, match="no vehicle named 'nope'"):
        pretrain(pretrained["fleet"], tmp_path / "x", seed=0, vehicles=["nope"], config=TINY)
    with pytest.raises(KinofleetError, match="not an AnyCar model folder"):
        load_anycar(tmp_path / "missing")
    model, _ = load_anycar(pretrained["model"])
    ext = small_fleet.transitions("light", extended=True)
    with pytest.raises(KinofleetError, match="paper state needs 4 features"):
        model.predict_windows(ext)
    with pytest.raises(KinofleetError, match="1 to 16 steps"):
        model.predict_windows(small_fleet.transitions("light"), horizon=17)
    bad = tmp_path / "bad"
    shutil.copytree(pretrained["model"], bad)
    meta = json.loads((bad / CONFIG_FILE).read_text())
    meta["config"]["history"] = -3
    (bad / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(KinofleetError, match=r"config.json: field 'config'.*'history'"):
        load_anycar(bad)
    meta["config"]["history"] = 10
    meta["format"] = "kinofleet-kinodynamics-model"
    (bad / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(KinofleetError, match="field 'format' must be 'kinofleet-anycar-model'"):
        load_anycar(bad)
    meta["format"] = FORMAT
    (bad / CONFIG_FILE).write_text(json.dumps(meta))
    (bad / WEIGHTS_FILE).write_bytes((bad / WEIGHTS_FILE).read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(KinofleetError, match="sha256 differs"):
        load_anycar(bad)
    with pytest.raises(KinofleetError, match="not fine-tuning settings"):
        finetune_dir(pretrained["model"], small_fleet.transitions("heavy"), tmp_path / "o", seed=0, settings={"lr": 1})


def test_profiles_are_valid_and_round_trip_through_json():
    for name, cfg in PROFILES.items():
        assert AnyCarConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg, name
    assert PROFILES["paper"].history == 100 and PROFILES["paper"].horizon == 16
    assert PROFILES["quick"].history < PROFILES["paper"].history
