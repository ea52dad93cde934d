"""History MLP (kinofleet.models.history_mlp): history windows, rollout, checkpoints, training and fine-tuning."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kinofleet.adapt.history_mlp import MLPTrainConfig, finetune_history_mlp, train_history_mlp
from kinofleet.data.transitions import Normalization, Transitions, make_windows, next_state
from kinofleet.errors import KinofleetError
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.models.history_mlp import (
    HistoryMLP,
    HistoryMLPConfig,
    HistoryStore,
    history_window_rows,
    load_history_mlp,
    store_loss,
)

TINY = MLPTrainConfig(steps=80, batch_size=32, lr=3e-3, eval_every=20, patience=100, val_windows=256)


def _identity_norm(s_dim: int = 5) -> Normalization:
    return Normalization(np.zeros(s_dim), np.ones(s_dim), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6))


def _coded(n_rows: int, traj: int, s_dim: int = 5) -> Transitions:
    """Hand-built trajectory whose every number says where it is: 1000·traj + row."""
    code = 1000.0 * traj + np.arange(n_rows, dtype=float)
    return Transitions(
        states=np.repeat(code[:, None], s_dim, 1), actions=np.repeat(code[:, None], 2, 1) + 0.5,
        targets=np.repeat(code[:, None], 6, 1) + 0.25,
    )  # fmt: skip


def _model(k: int = 0, c: int = 0, s_dim: int = 5, seed: int = 0, norm=None, **kw) -> HistoryMLP:
    torch.manual_seed(seed)
    cfg = HistoryMLPConfig(state_dim=s_dim, hidden=(16, 16), history=k, condition_dim=c, **kw)
    cn = (np.full(c, 1.0), np.full(c, 2.0)) if c else None
    return HistoryMLP(cfg, norm or _identity_norm(s_dim), cn, np.arange(c, dtype=float) if c else None)


# --- history windows: never across a trajectory boundary, handled at the start -------------------
@pytest.mark.parametrize("k", [0, 1, 4])
def test_history_windows_stay_inside_their_trajectory(k):
    horizon = 5
    trajs = [_coded(12, 0), _coded(k + horizon - 1, 1), _coded(9, 2)]  # trajectory 1 is one row too short
    model = _model(k)
    store = HistoryStore.build(model, trajs, horizon)
    states, past, acts, targets, cond = store.gather(torch.arange(len(store)))
    assert cond is None
    expected = [(0, t) for t in range(k, 12 - horizon + 1)] + [(2, t) for t in range(k, 9 - horizon + 1)]
    assert len(store) == len(expected)
    for w, (traj, t) in enumerate(expected):
        base = 1000.0 * traj
        assert states[w, :, 0].tolist() == [base + r for r in range(t - k, t + 1)]  # rows t-K..t
        assert past[w, :, 0].tolist() == [base + r + 0.5 for r in range(t - k, t)]  # actions t-K..t-1
        assert acts[w, :, 0].tolist() == [base + r + 0.5 for r in range(t, t + horizon)]
        assert targets[w, :, 0].tolist() == [base + r + 0.25 for r in range(t, t + horizon)]
    assert store.window_traj.tolist() == [e[0] for e in expected]


def test_history_windows_follow_make_windows_order_from_min_start():
    trajs = [_coded(30, 0), _coded(25, 1)]
    rows = history_window_rows([30, 25], history=3, horizon=4, stride=2, min_start=6)
    assert [r.tolist() for r in rows] == [list(range(6, 27, 2)), list(range(6, 22, 2))]
    store = HistoryStore.build(_model(3), trajs, 4, stride=2, min_start=6)
    windows = make_windows(trajs, 4, 2, 6)
    assert np.array_equal(store.gather(torch.arange(len(store)))[3].numpy(), windows.targets)
    # min_start below K: the starts still leave K rows of history (no padding)
    assert history_window_rows([30], history=5, horizon=4, min_start=2)[0][0] == 5


def test_predict_windows_refuses_a_padded_history_and_scores_with_min_start():
    trajs = [_coded(40, 0, 4), _coded(40, 1, 4)]
    model = _model(4, s_dim=4)
    with pytest.raises(KinofleetError, match="history of 4 steps needed"):
        model.predict_windows(trajs, min_start=3)
    with pytest.raises(KinofleetError, match="needs the 4 transitions before a window"):
        model(torch.zeros(2, 4), torch.zeros(2, 2))
    pred = model.predict_windows(trajs, horizon=8, stride=3, min_start=10)
    assert pred.shape == (len(make_windows(trajs, 8, 3, 10)), 8, 6)
    score = evaluate_model(model, trajs, np.ones(6), horizon=8, stride=3, min_start=10)
    assert score.windows == pred.shape[0] and np.isfinite(score.rollout_mse)


# --- rollout ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(("k", "c", "s_dim"), [(0, 0, 4), (0, 3, 5), (2, 0, 5), (3, 2, 4)])
def test_rollout_equals_a_hand_unrolled_loop(k, c, s_dim):
    rng = np.random.default_rng(k + 10 * c)
    norm = Normalization(rng.normal(size=s_dim), rng.uniform(0.5, 2, s_dim), rng.normal(size=2),
                         rng.uniform(0.5, 2, 2), rng.normal(size=6), rng.uniform(0.01, 0.2, 6))  # fmt: skip
    model = _model(k, c, s_dim, norm=norm).eval()
    b, h = 7, 6
    s0, acts = torch.randn(b, s_dim), torch.randn(b, h, 2)
    hs, hu = torch.randn(b, k, s_dim), torch.randn(b, k, 2)
    cond = torch.randn(c) if c else None
    kw = {"history_states": hs, "history_actions": hu} if k else {}
    with torch.no_grad():
        got = model.rollout(s0, acts, condition=cond, **kw)
        # by hand, physical units, the transitions module's next_state and the plain network input
        states, actions, out = list(hs.unbind(1)) + [s0], list(hu.unbind(1)), []
        cvec = cond if c else None
        for step in range(h):
            actions.append(acts[:, step])
            s_win = torch.stack(states[-(k + 1) :], 1)
            u_win = torch.stack(actions[-(k + 1) :], 1)
            parts = [((s_win - model.state_mean) / model.state_std).flatten(1),
                     ((u_win - model.action_mean) / model.action_std).flatten(1)]  # fmt: skip
            if c:
                parts.append(((cvec - model.condition_mean) / model.condition_std).expand(b, -1))
            y = model.net(torch.cat(parts, 1)) * model.target_std + model.target_mean
            out.append(y)
            states.append(next_state(y, extended=s_dim == 5))
        want = torch.stack(out, 1)
    assert torch.allclose(got, want, atol=1e-5, rtol=1e-5)
    if k == 0:  # one step of forward() is the first step of the rollout
        bound = model if not c else model.with_condition(cond.numpy())
        assert torch.allclose(bound(s0, acts[:, 0]), want[:, 0], atol=1e-5)


def test_predict_windows_reads_the_history_from_the_data():
    rng = np.random.default_rng(0)
    tr = Transitions(rng.normal(size=(30, 5)), rng.normal(size=(30, 2)), rng.normal(size=(30, 6)))
    model = _model(2, 3).eval()
    pred = model.predict_windows([tr], horizon=4, min_start=5)
    for w, t in enumerate(range(5, 27)):
        y = model.rollout(torch.tensor(tr.states[t][None]), torch.tensor(tr.actions[t : t + 4][None]),
                          history_states=tr.states[t - 2 : t][None], history_actions=tr.actions[t - 2 : t][None])  # fmt: skip
        assert np.allclose(pred[w], y[0].detach().numpy(), atol=1e-5)


def test_conditioned_model_needs_a_condition():
    model = HistoryMLP(HistoryMLPConfig(condition_dim=2, hidden=(8,)), _identity_norm())
    with pytest.raises(KinofleetError, match="needs a condition"):
        model.rollout(torch.zeros(1, 5), torch.zeros(1, 3, 2))
    with pytest.raises(KinofleetError, match="2 finite numbers"):
        model.with_condition([1.0, 2.0, 3.0])
    with pytest.raises(KinofleetError, match="condition_dim 0"):
        _model(0).rollout(torch.zeros(1, 5), torch.zeros(1, 3, 2), condition=torch.zeros(2))


# --- checkpoints ------------------------------------------------------------------------------------
def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    rng = np.random.default_rng(1)
    trajs = [Transitions(rng.normal(size=(40, 4)), rng.normal(size=(40, 2)), rng.normal(size=(40, 6)))]
    model = _model(3, 2, s_dim=4, seed=5, norm=Normalization.fit(trajs), condition_names=("a", "b"))
    model.save(tmp_path / "m", record={"training": {"seed": 5}})
    meta = json.loads((tmp_path / "m" / "config.json").read_text())
    assert meta["format"] == "kinofleet-mlp-model" and meta["format_version"] == 1
    assert meta["history"] == 3 and meta["state_kind"] == "paper" and meta["condition"] == [0.0, 1.0]
    assert meta["model"]["condition_names"] == ["a", "b"] and meta["training"] == {"seed": 5}
    loaded, _ = load_history_mlp(tmp_path / "m")
    assert loaded.config == model.config and not loaded.training
    assert np.array_equal(loaded.predict_windows(trajs, min_start=3), model.predict_windows(trajs, min_start=3))


def test_damaged_checkpoints_are_one_line_errors(tmp_path):
    _model(1).save(tmp_path / "m")
    path = tmp_path / "m" / "config.json"
    meta = json.loads(path.read_text())
    path.write_text(json.dumps({**meta, "model": {**meta["model"], "history": 2}}))
    with pytest.raises(KinofleetError, match="has shape"):
        load_history_mlp(tmp_path / "m")
    path.write_text(json.dumps({**meta, "model": {**meta["model"], "hidden": "wide"}}))
    with pytest.raises(KinofleetError, match="field 'model' is malformed"):
        load_history_mlp(tmp_path / "m")
    path.write_text(json.dumps({**meta, "format_version": 9}))
    with pytest.raises(KinofleetError, match="config.json"):
        load_history_mlp(tmp_path / "m")


# --- training ---------------------------------------------------------------------------------------
def _fleet_trajs(small_fleet, extended=True):
    return {n: small_fleet.transitions(n, extended=extended) for n in small_fleet.names}


def test_training_lowers_the_loss_and_is_seeded(small_fleet):
    trajs = _fleet_trajs(small_fleet)["light"]
    cfg = HistoryMLPConfig(hidden=(32, 32), history=2)
    a = train_history_mlp(trajs[:2], trajs[2:], seed=3, model_config=cfg, config=TINY)
    b = train_history_mlp(trajs[:2], trajs[2:], seed=3, model_config=cfg, config=TINY)
    c = train_history_mlp(trajs[:2], trajs[2:], seed=4, model_config=cfg, config=TINY)
    curve = a.record["training"]["curve"]
    assert curve[-1]["train_loss"] < 0.7 * curve[0]["train_loss"]
    assert a.record["training"]["best_val_loss"] < curve[0]["val_loss"]
    for p, q in zip(a.model.state_dict().values(), b.model.state_dict().values()):
        assert torch.equal(p, q)
    assert any(not torch.equal(p, q) for p, q in zip(a.model.state_dict().values(), c.model.state_dict().values()))


def test_conditioned_fleet_model_and_fine_tuning_with_rehearsal(small_fleet):
    by = _fleet_trajs(small_fleet, extended=False)
    confs = {n: np.asarray(small_fleet.vehicle(n).spec.configuration) for n in small_fleet.names}
    train = [t for n in by for t in by[n][:2]]
    conds = [confs[n] for n in by for _ in by[n][:2]]
    cfg = HistoryMLPConfig(state_dim=4, hidden=(32,), condition_dim=3)
    result = train_history_mlp(train, seed=0, model_config=cfg, config=TINY, conditions=conds)
    fleet_model = result.model
    assert result.record["training"]["val_windows"] == 0 and result.record["training"]["steps_run"] == TINY.steps
    new, val = by["light"][:1], by["light"][2:]
    ft_cfg = TINY.replace(lr=3e-4, rehearsal_share=0.5)
    with pytest.raises(KinofleetError, match="rehearsal_conditions"):
        finetune_history_mlp(fleet_model, new, val, seed=0, config=ft_cfg, condition=confs["light"], rehearsal=train)
    tuned, rec = finetune_history_mlp(
        fleet_model, new, val, seed=0, config=ft_cfg, condition=confs["light"], rehearsal=train,
        rehearsal_conditions=conds,
    )  # fmt: skip
    assert rec["batch"] == {"new": 16, "rehearsal": 16} and rec["curve"][0]["step"] == 0
    assert np.allclose(tuned.condition, confs["light"]) and fleet_model.condition is None  # a copy was tuned
    bound = fleet_model.with_condition(confs["light"])
    val_store = HistoryStore.build(bound, val)
    idx = torch.arange(len(val_store))
    assert store_loss(tuned, val_store, idx) <= store_loss(bound, val_store, idx) + 1e-6  # never worse than start
    again, _ = finetune_history_mlp(
        fleet_model, new, val, seed=0, config=ft_cfg, condition=confs["light"], rehearsal=train,
        rehearsal_conditions=conds,
    )  # fmt: skip
    assert all(torch.equal(p, q) for p, q in zip(tuned.state_dict().values(), again.state_dict().values()))


def test_training_data_must_fit_the_model(small_fleet):
    trajs = _fleet_trajs(small_fleet)["light"]
    with pytest.raises(KinofleetError, match="4 state features, data has 5"):
        train_history_mlp(trajs, seed=0, model_config=HistoryMLPConfig(state_dim=4), config=TINY)
    with pytest.raises(KinofleetError, match="conditions must be given"):
        train_history_mlp(trajs, seed=0, model_config=HistoryMLPConfig(condition_dim=3), config=TINY)
    with pytest.raises(KinofleetError, match="hidden"):
        HistoryMLPConfig(hidden=())


def test_fine_tuning_only_some_layers_leaves_the_others_untouched(small_fleet):
    trajs = _fleet_trajs(small_fleet)["light"]
    base = train_history_mlp(trajs[:2], seed=0, model_config=HistoryMLPConfig(hidden=(16, 16)), config=TINY).model
    tuned, rec = finetune_history_mlp(base, trajs[2:], seed=1, config=TINY, trainable=("net.out",))
    assert rec["trainable"] == ["net.out"]
    for (name, p), q in zip(base.named_parameters(), tuned.parameters()):
        assert torch.equal(p, q) != name.startswith("net.out"), name
    assert all(q.requires_grad for q in tuned.parameters())
    with pytest.raises(KinofleetError, match="no parameter name starts with"):
        finetune_history_mlp(base, trajs[2:], seed=1, config=TINY, trainable=("head",))
