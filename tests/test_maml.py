"""MAML baseline: inner loop, meta-gradients against references, meta-training, fine-tuning, folders."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from kinofleet.baselines.maml import PROFILES, MAMLConfig, finetune, finetune_dir, finetune_split, meta_train, pretrain
from kinofleet.baselines.maml_functional import (
    RolloutLoss,
    adapted_query_loss,
    inner_adapt,
    meta_gradient,
    meta_learning_copy,
    meta_loss,
    split_state,
    task_loss,
)
from kinofleet.cli import app
from kinofleet.data.transitions import Normalization, Transitions
from kinofleet.data.windows import WindowStore
from kinofleet.errors import KinofleetError
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel, evaluate_loss, load_model

TINY_NET = KinodynamicsConfig(branch_widths=(4, 8), head_widths=(8, 4), dropout=0.0)
H = 4  # horizon of the hand-built batches


def _tiny_learner(seed: int = 0) -> RolloutLoss:
    """A tiny double-precision learner (no dropout, batch-statistics BatchNorm); the state scales
    1/dt of yaw rate and speed make the normalised next-state map a plain selection."""
    norm = Normalization(np.zeros(4), np.array([1, 1, 20, 20.0]), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = KinodynamicsModel(TINY_NET, norm)
    learner = RolloutLoss(meta_learning_copy(model)).double()
    learner.train()
    return learner


def _batch(gen: torch.Generator, *lead: int, b: int = 32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random normalised s0 (..., B, 4), actions (..., B, H, 2), targets (..., B, H, 6) in float64."""
    r = lambda *s: torch.randn(*lead, *s, generator=gen, dtype=torch.float64)  # noqa: E731
    return r(b, 4), r(b, H, 2), r(b, H, 6)


def _quick(**kw) -> MAMLConfig:
    """Small settings for the tests on the session's simulated two-vehicle fleet."""
    base = dict(
        meta_batch=2, support_windows=16, query_windows=16, meta_iterations=30, eval_every=10, inner_lr=0.05,
        bn_batches=4, bn_batch=64, finetune_steps=60, finetune_batch=32, finetune_eval_every=10,
        finetune_optimizer="adam", finetune_lr=3e-3, finetune_patience=100, horizon=8,
    )  # fmt: skip
    return MAMLConfig(**{**base, **kw})


# --- the functional core ---------------------------------------------------------------------
def test_one_inner_step_equals_a_hand_written_sgd_step():
    learner = _tiny_learner()
    params, buffers = split_state(learner)
    support = _batch(torch.Generator().manual_seed(1))
    adapted = inner_adapt(learner, params, buffers, support, steps=1, lr=0.05)
    # reference: ordinary autograd on the module itself, then p - lr * grad
    names = [k for k, _ in learner.named_parameters()]
    grads = torch.autograd.grad(learner(*support), [p for _, p in learner.named_parameters()])
    assert set(adapted) == set(names)
    for k, g in zip(names, grads):
        torch.testing.assert_close(adapted[k], params[k] - 0.05 * g, rtol=1e-12, atol=1e-12)
    # two steps are two such steps in sequence; the learner's own parameters are untouched
    twice = inner_adapt(learner, params, buffers, support, steps=2, lr=0.05)
    again = inner_adapt(learner, adapted, buffers, support, steps=1, lr=0.05)
    for k in names:
        torch.testing.assert_close(twice[k], again[k], rtol=1e-12, atol=1e-12)
        assert torch.equal(dict(learner.named_parameters())[k].detach(), params[k])


def test_second_order_meta_gradient_matches_finite_differences():
    learner = _tiny_learner(seed=3)
    params, buffers = split_state(learner)
    gen = torch.Generator().manual_seed(4)
    support, query = _batch(gen, 3), _batch(gen, 3)  # 3 tasks
    kw = {"steps": 2, "lr": 0.05}
    grads, value = meta_gradient(learner, params, buffers, support, query, **kw)

    def f(p):
        return float(meta_loss(learner, p, buffers, support, query, **kw))

    assert float(value) == pytest.approx(f(params), rel=1e-12)
    eps = 1e-7  # small: the ReLU kinks of the heads make wider differences unreliable
    for i in range(4):  # directional derivatives along random directions through every parameter
        v = {k: torch.randn(p.shape, generator=gen, dtype=torch.float64) for k, p in params.items()}
        plus = f({k: params[k] + eps * v[k] for k in params})
        minus = f({k: params[k] - eps * v[k] for k in params})
        fd = (plus - minus) / (2 * eps)
        analytic = sum(float((grads[k] * v[k]).sum()) for k in params)
        assert analytic == pytest.approx(fd, rel=1e-5, abs=1e-8), i
    # and entry by entry on one weight matrix
    k = "model.net.heads.fc1.weight"
    for idx in [(0, 0), (3, 5), (7, 2)]:
        e = torch.zeros_like(params[k])
        e[idx] = eps
        fd = (f({**params, k: params[k] + e}) - f({**params, k: params[k] - e})) / (2 * eps)
        assert float(grads[k][idx]) == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_first_order_drops_the_second_order_term():
    learner = _tiny_learner(seed=5)
    params, buffers = split_state(learner)
    gen = torch.Generator().manual_seed(6)
    support, query = _batch(gen, 2), _batch(gen, 2)
    kw = {"steps": 2, "lr": 0.2}
    fo, _ = meta_gradient(learner, params, buffers, support, query, first_order=True, **kw)
    so, _ = meta_gradient(learner, params, buffers, support, query, **kw)
    # reference: per task, the query gradient at the adapted parameters, taken as independent leaves
    ref = {k: torch.zeros_like(v) for k, v in params.items()}
    for t in range(2):
        sup = tuple(x[t] for x in support)
        qry = tuple(x[t] for x in query)
        adapted = {k: v.detach().requires_grad_() for k, v in inner_adapt(learner, params, buffers, sup, **kw).items()}
        g = torch.autograd.grad(task_loss(learner, adapted, buffers, qry), list(adapted.values()))
        for k, gk in zip(adapted, g):
            ref[k] += gk / 2
    for k in params:
        torch.testing.assert_close(fo[k], ref[k], rtol=1e-10, atol=1e-12)
    diff = sum(float((fo[k] - so[k]).pow(2).sum()) for k in params) ** 0.5
    norm = sum(float(so[k].pow(2).sum()) for k in params) ** 0.5
    assert diff > 1e-3 * norm  # the second-order term is there, and first order drops it


def test_tasks_are_vmapped_with_their_own_batch_statistics():
    """meta_loss over T tasks = the mean of each task's adapted query loss computed on its own
    (BatchNorm normalises each task by its own batch), and the original model keeps its stats."""
    learner = _tiny_learner(seed=7)
    params, buffers = split_state(learner)
    gen = torch.Generator().manual_seed(8)
    support, query = _batch(gen, 3), _batch(gen, 3)
    support[0][1] += 5.0  # task 1's states far from the others: pooled statistics would differ
    kw = {"steps": 1, "lr": 0.1}
    vm = float(meta_loss(learner, params, buffers, support, query, **kw))
    each = [
        float(
            adapted_query_loss(learner, params, buffers, tuple(x[t] for x in support), tuple(x[t] for x in query), **kw)
        )
        for t in range(3)
    ]
    assert vm == pytest.approx(np.mean(each), rel=1e-12)


def test_meta_learning_copy_is_the_model_in_training_mode():
    """Same parameters under the same names, same training-mode output (batch statistics), and
    neither the copy nor a rollout through it touches the original's running statistics."""
    norm = Normalization(np.zeros(4), np.ones(4), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6))
    model = KinodynamicsModel(TINY_NET, norm).double().train()
    twin = meta_learning_copy(model)
    assert [k for k, _ in twin.named_parameters()] == [k for k, _ in model.named_parameters()]
    s0, actions, _ = _batch(torch.Generator().manual_seed(9))
    before = copy.deepcopy(model.state_dict())
    out = twin.rollout_normalized(s0, actions)  # (B, H, 6)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    torch.testing.assert_close(out, model.rollout_normalized(s0, actions), rtol=1e-10, atol=1e-12)


# --- settings --------------------------------------------------------------------------------
def test_config_json_round_trip_and_validation():
    for cfg in PROFILES.values():
        assert MAMLConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    with pytest.raises(KinofleetError, match="'inner_steps': expected a positive integer"):
        MAMLConfig(inner_steps=0)
    with pytest.raises(KinofleetError, match="'meta_lr': expected a positive number"):
        MAMLConfig(meta_lr=float("nan"))
    with pytest.raises(KinofleetError, match="'finetune_optimizer': expected one of sgd, adam"):
        MAMLConfig(finetune_optimizer="rmsprop")
    with pytest.raises(KinofleetError, match="'finetune_holdout': expected a fraction"):
        MAMLConfig(finetune_holdout=1.0)
    with pytest.raises(KinofleetError, match=r"unknown MAML settings \['inner_stepz'\]"):
        MAMLConfig.from_json({"inner_stepz": 2})


def test_finetune_split_holds_out_tails_or_whole_trajectories():
    rng = np.random.default_rng(0)
    trajs = [Transitions(rng.normal(size=(n, 4)), rng.normal(size=(n, 2)), rng.normal(size=(n, 6))) for n in (100, 90)]
    train, val, desc = finetune_split(trajs, MAMLConfig(), np.random.default_rng(0))
    assert desc == {"held_out": "trajectory tails", "cut_transitions": [80, 72]}
    np.testing.assert_array_equal(train[0].states, trajs[0].states[:80])
    np.testing.assert_array_equal(val[1].targets, trajs[1].targets[72:])
    many = [trajs[0]] * 10
    train, val, desc = finetune_split(many, MAMLConfig(), np.random.default_rng(0))
    assert desc["held_out"] == "trajectories" and len(val) == 1 and len(train) == 9
    short = [Transitions(np.zeros((30, 4)), np.zeros((30, 2)), np.zeros((30, 6)))]
    with pytest.raises(KinofleetError, match="new trajectory 0: 30 transitions are too few"):
        finetune_split(short, MAMLConfig(), np.random.default_rng(0))


# --- meta-training and fine-tuning on simulated vehicles --------------------------------------
@pytest.fixture(scope="module")
def fleet_trajs(small_fleet) -> dict[str, list[Transitions]]:
    return {name: small_fleet.transitions(name) for name in small_fleet.names}


def _adapted_query_loss_of(model: KinodynamicsModel, fleet, config: MAMLConfig) -> float:
    """The meta-objective of a model on fixed seeded support/query windows of every vehicle."""
    norm, gen = model.normalization, torch.Generator().manual_seed(123)
    sup, qry = [], []
    for trajs in fleet.values():  # support: trajectory 0; query: the others
        s, q = WindowStore.build(trajs[:1], norm), WindowStore.build(trajs[1:], norm)
        sup.append(s.gather(torch.randint(len(s), (64,), generator=gen)))
        qry.append(q.gather(torch.randint(len(q), (128,), generator=gen)))
    stack = lambda bs: tuple(torch.stack(x) for x in zip(*bs))  # noqa: E731
    learner = RolloutLoss(meta_learning_copy(model)).eval()
    params, buffers = split_state(learner)
    with torch.no_grad():
        return float(meta_loss(learner, params, buffers, stack(sup), stack(qry), steps=1, lr=config.inner_lr))


@pytest.mark.slow
def test_meta_training_lowers_the_query_loss_deterministically(fleet_trajs):
    cfg = _quick(meta_lr=1e-2, meta_iterations=20, horizon=4)  # a short horizon keeps it fast
    state = torch.random.get_rng_state()
    start, _ = meta_train(fleet_trajs, seed=0, config=dataclasses.replace(cfg, meta_iterations=1))
    model, rec = meta_train(fleet_trajs, seed=0, config=cfg)
    assert torch.equal(torch.random.get_rng_state(), state)  # the caller's RNG untouched
    before, after = _adapted_query_loss_of(start, fleet_trajs, cfg), _adapted_query_loss_of(model, fleet_trajs, cfg)
    assert after < 0.95 * before, (before, after)  # measured: -8 %
    assert rec["kind"] == "maml-meta-training" and rec["iterations_run"] == 20 and rec["meta_batch"] == 2
    assert rec["val_trajectories"] == {"light": [], "heavy": []}  # 3 trajectories each: too few to hold out
    assert [p["iteration"] for p in rec["curve"]] == [10, 20]
    # an ordinary eval-mode model whose BatchNorm statistics were recomputed (not the initial ones)
    assert not model.training
    bn = model.net.heads.bn1
    assert not torch.allclose(bn.running_mean, torch.zeros_like(bn.running_mean))
    again, _ = meta_train(fleet_trajs, seed=0, config=dataclasses.replace(cfg, meta_iterations=1))
    for k, v in start.state_dict().items():
        assert torch.equal(v, again.state_dict()[k]), k


@pytest.mark.slow
def test_finetuning_on_three_trajectories_lowers_their_loss(fleet_trajs):
    cfg = _quick()
    init, _ = meta_train(fleet_trajs, seed=1, config=dataclasses.replace(cfg, meta_iterations=2))
    new = fleet_trajs["heavy"]
    store = WindowStore.build(new, init.normalization)
    state = torch.random.get_rng_state()
    model, rec = finetune(init, new, seed=0, config=cfg)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert evaluate_loss(model, store) < 0.9 * evaluate_loss(init, store)
    assert rec["best_val_loss"] < rec["initial_val_loss"] and rec["split"]["held_out"] == "trajectory tails"
    assert rec["steps_run"] == 60 and [p["step"] for p in rec["curve"]][:3] == [0, 10, 20]
    assert not model.training and model.normalization.to_json() == init.normalization.to_json()
    twin, _ = finetune(init, new, seed=0, config=cfg)
    assert all(torch.equal(v, twin.state_dict()[k]) for k, v in model.state_dict().items())


@pytest.mark.slow
def test_pretrain_and_finetune_dir_round_trip(small_fleet_dir, small_fleet, tmp_path):
    cfg = _quick(meta_iterations=5, finetune_steps=10)
    rec = pretrain(small_fleet_dir, tmp_path / "init", seed=0, config=cfg)
    model, meta = load_model(tmp_path / "init")
    assert meta["method"] == "maml" and meta["profile"] == "custom" and meta["maml"] == cfg.to_json()
    assert meta["data"]["vehicles"] == ["light", "heavy"] and meta["data"]["dataset"] == str(small_fleet_dir.resolve())
    assert meta["data"]["sha256"]["light"] == small_fleet.vehicle("light").sha256
    assert meta["metric_scales"] == rec["metric_scales"] and meta["training"] == json.loads(json.dumps(rec["training"]))
    new = small_fleet.transitions("light")
    ft = finetune_dir(tmp_path / "init", new, tmp_path / "ft", seed=0, data={"dataset": "x", "trajectories": [0, 1, 2]})
    tuned, meta2 = load_model(tmp_path / "ft")
    assert meta2["method"] == "maml" and meta2["training"]["kind"] == "maml-finetune"
    assert meta2["data"] == {"dataset": "x", "trajectories": [0, 1, 2]}
    assert meta2["meta_initialisation"]["weights_sha256"] == meta["weights"]["sha256"]
    assert meta2["metric_scales"] == meta["metric_scales"]
    # the saved model is the fine-tuned one, and both folders score with `kinofleet evaluate`
    direct, _ = finetune(model, new, seed=0, config=cfg)
    assert all(torch.equal(v, tuned.state_dict()[k]) for k, v in direct.state_dict().items())
    score = evaluate_model(tuned, new, small_fleet.metric_scales)
    for d in ("init", "ft"):
        r = CliRunner().invoke(
            app, ["evaluate", str(tmp_path / d), str(small_fleet_dir), "--vehicle", "light", "--json"]
        )
        assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["rollout_mse"] == pytest.approx(score.rollout_mse, rel=1e-6)
    assert ft["training"]["best_step"] == meta2["training"]["best_step"]


def test_bad_input_is_a_user_error(small_fleet_dir, small_fleet, fleet_trajs, tmp_path):
    with pytest.raises(KinofleetError, match="at least 2 training vehicles"):
        meta_train({"light": fleet_trajs["light"]}, seed=0, config=_quick())
    with pytest.raises(KinofleetError, match="at least 2 trajectories per vehicle"):
        meta_train({"light": fleet_trajs["light"][:1], "heavy": fleet_trajs["heavy"]}, seed=0, config=_quick())
    with pytest.raises(KinofleetError, match="unknown MAML profile 'fast'"):
        pretrain(small_fleet_dir, tmp_path / "x", profile="fast", seed=0)
    with pytest.raises(KinofleetError, match=f"^{small_fleet_dir}: MAML needs at least 2 training vehicles"):
        pretrain(small_fleet_dir, tmp_path / "x", seed=0, vehicles=["light"], config=_quick())
    # an ordinary (non-MAML) model folder is refused
    norm = Normalization.fit(fleet_trajs["light"])
    KinodynamicsModel(KinodynamicsConfig(), norm).save(tmp_path / "plain", record={"training": {"kind": "supervised"}})
    with pytest.raises(KinofleetError, match="plain/config.json: not a MAML meta-initialisation"):
        finetune_dir(tmp_path / "plain", fleet_trajs["light"], tmp_path / "out", seed=0)
    assert not (tmp_path / "out").exists()
    with pytest.raises(KinofleetError, match="MAML fine-tuning needs at least one trajectory"):
        finetune(KinodynamicsModel(KinodynamicsConfig(), norm), [], seed=0, config=_quick())
    ext = small_fleet.transitions("light", extended=True)
    with pytest.raises(KinofleetError, match="5 state features, the MAML model 4"):
        finetune(KinodynamicsModel(KinodynamicsConfig(), norm), ext, seed=0, config=_quick())
