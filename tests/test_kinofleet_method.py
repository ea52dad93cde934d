"""kinofleet's own method: the plain-MLP model class and the fleet-model adaptation (docs/protocol.md §12)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from kinofleet.adapt.group_training import Group, train_split
from kinofleet.adapt.pretrained_mlp import (
    LatentCondition,
    MethodConfig,
    Neighbour,
    PretrainConfig,
    adapt,
    adapt_together,
    pretrain_fleet_model,
    pretrain_vehicle_model,
    subset_conditions,
)
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import Normalization, next_state
from kinofleet.errors import KinofleetError
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig, load_plain_mlp

SMALL = PretrainConfig(width=32, steps=300, vehicle_steps=200, batch_size=64, subsets=4)


def _model(trajs, cond_dim=3, seed=0) -> PlainMLP:
    torch.manual_seed(seed)
    return PlainMLP(PlainMLPConfig(state_dim=trajs[0].states.shape[1], width=16, cond_dim=cond_dim),
                    Normalization.fit(trajs))  # fmt: skip


def test_rollout_equals_a_step_by_step_reference(small_fleet):
    trajs = small_fleet.transitions("light", extended=True)
    model = _model(trajs).eval()
    model.set_condition([0.5, -1.0, 2.0])
    tr = trajs[0]
    s0 = torch.tensor(tr.states[:7], dtype=torch.float32)  # (B, S)
    acts = torch.tensor(np.stack([tr.actions[i : i + 5] for i in range(7)]), dtype=torch.float32)  # (B, H, A)
    got = model.rollout(s0, acts)
    # reference: concatenate [s_n, u_n, c] at every step, three layers, denormalise, physical next state
    n = model.normalization
    f = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    s, ys = s0, []
    for h in range(5):
        x = torch.cat([(s - f(n.state_mean)) / f(n.state_std), (acts[:, h] - f(n.action_mean)) / f(n.action_std),
                       model.condition.expand(7, -1)], dim=1)  # fmt: skip
        y = model.out(F.gelu(model.fc2(F.gelu(model.fc1(x))))) * f(n.target_std) + f(n.target_mean)
        ys.append(y)
        s = next_state(y, extended=True)
    torch.testing.assert_close(got, torch.stack(ys, 1), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(model(s0, acts[:, 0]), ys[0], rtol=1e-4, atol=1e-5)
    # without autograd (scoring, control) the inference layout: the same numbers, contiguous
    with torch.no_grad():
        fast = model.rollout(s0, acts)
    assert fast.is_contiguous() and not fast.requires_grad and got.requires_grad
    torch.testing.assert_close(fast, got.detach(), rtol=1e-5, atol=1e-6)
    plain = _model(trajs, cond_dim=0).eval()  # no condition: layer 1's own bias
    with torch.no_grad():
        torch.testing.assert_close(plain.rollout(s0, acts), plain.rollout_normalized(
            (s0 - plain.state_mean) / plain.state_std, (acts - plain.action_mean) / plain.action_std
        ) * plain.target_std + plain.target_mean, rtol=1e-5, atol=1e-6)  # fmt: skip
    # the exported step (the ONNX step graph): the hand-built reference's first step, and exactly the
    # inference rollout's, with and without a condition; its module holds constants, not the model
    for m in (model, plain):
        step = m.export_step()
        with torch.no_grad():
            assert torch.equal(step(s0, acts[:, 0]), m.rollout(s0, acts[:, :1])[:, 0])
        assert not list(step.parameters())
    torch.testing.assert_close(model.export_step()(s0, acts[:, 0]), ys[0], rtol=1e-4, atol=1e-5)


def test_checkpoint_round_trip_keeps_weights_and_condition(small_fleet, tmp_path):
    trajs = small_fleet.transitions("heavy", extended=True)
    model = _model(trajs)
    model.set_condition([1.0, 2.0, 3.0])
    model.save(tmp_path / "m", record={"note": "x"})
    back, meta = load_plain_mlp(tmp_path / "m")
    assert meta["note"] == "x" and meta["model"]["cond_dim"] == 3
    s0 = torch.tensor(trajs[0].states[:4], dtype=torch.float32)
    acts = torch.tensor(np.stack([trajs[0].actions[i : i + 3] for i in range(4)]), dtype=torch.float32)
    torch.testing.assert_close(back.rollout(s0, acts), model.eval().rollout(s0, acts))
    assert back.condition.tolist() == [1.0, 2.0, 3.0]
    (tmp_path / "m" / "model.safetensors").write_bytes(b"junk")
    with pytest.raises(KinofleetError, match="sha256"):
        load_plain_mlp(tmp_path / "m")


def test_condition_of_the_wrong_length_is_refused(small_fleet):
    with pytest.raises(KinofleetError, match="2 values, the model takes 3"):
        _model(small_fleet.transitions("light", extended=True), cond_dim=3).set_condition([1.0, 2.0])


def test_latent_condition_and_subsets():
    z = np.arange(12, dtype=float).reshape(6, 2)
    lat = LatentCondition.fit(z)
    np.testing.assert_allclose(lat.vector(z), [0.0, 0.0], atol=1e-6)  # the fleet mean maps to the null vector
    np.testing.assert_allclose(lat.vector(z[:1]), (z[0] - z.mean(0)) / z.std(0), rtol=1e-6)
    bank = subset_conditions(lat, z, 3, 5, np.random.default_rng(0))
    assert bank.shape == (5, 2)
    # every row is the standardised mean of three distinct trajectories
    means = {tuple(np.round(lat.vector(z[list(c)]), 5)) for c in __import__("itertools").combinations(range(6), 3)}
    assert all(tuple(np.round(r, 5)) in means for r in bank)
    assert LatentCondition.from_json(json.loads(json.dumps(lat.to_json()))).mean.tolist() == lat.mean.tolist()


def test_method_config_is_checked():
    with pytest.raises(KinofleetError, match="start"):
        MethodConfig(start="scratch")
    with pytest.raises(KinofleetError, match="new_share"):
        MethodConfig(new_share=0.0)
    with pytest.raises(KinofleetError, match="rehearsal"):
        MethodConfig(new_share=0.5, rehearsal=False)
    with pytest.raises(KinofleetError, match="finetune"):
        MethodConfig(finetune="half")
    with pytest.raises(KinofleetError, match="schedule"):
        MethodConfig(schedule="step")
    with pytest.raises(KinofleetError, match="average"):
        MethodConfig(average=1.0)


@pytest.fixture(scope="module")
def fleet_setup(adapt_dirs):
    fleet = FleetDataset.open(adapt_dirs["fleet"])
    trajs = {n: fleet.transitions(n, extended=True) for n in fleet.names}
    rng = np.random.default_rng(0)
    # synthetic trajectory embeddings: one direction per vehicle plus noise (stands in for the encoder)
    emb = {n: np.eye(2)[i] + 0.05 * rng.standard_normal((len(trajs[n]), 2)) for i, n in enumerate(fleet.names)}
    model, rec = pretrain_fleet_model(trajs, emb, seed=0, config=SMALL)
    new = FleetDataset.open(adapt_dirs["new"]).transitions("mid", extended=True)
    test = FleetDataset.open(adapt_dirs["test"]).transitions("mid", extended=True)
    z_new = np.array([0.5, 0.5]) + 0.05 * rng.standard_normal((len(new), 2))
    neighbours = [Neighbour(n, w, trajs[n], emb[n], 0.1) for n, w in zip(fleet.names, (0.6, 0.4))]
    latent = LatentCondition.from_json(rec["conditioning"])
    return dict(fleet=fleet, trajs=trajs, embeddings=emb, model=model, rec=rec, new=new, test=test, z_new=z_new,
                neighbours=neighbours, latent=latent, scales=fleet.metric_scales)  # fmt: skip


def _adapt(s, seed=0, **kw):
    cfg = MethodConfig(**{"steps": 100, "batch_size": 64, **kw})
    return adapt(s["new"], s["neighbours"], s["model"], seed=seed, config=cfg, latent=s["latent"],
                 new_embeddings=s["z_new"])  # fmt: skip


def test_adaptation_improves_the_held_out_score_over_its_start(fleet_setup):
    s = fleet_setup
    start = s["model"]
    start.set_condition(s["latent"].vector(s["z_new"]))
    before = evaluate_model(start, s["test"], s["scales"]).rollout_mse_5d
    model, _ = _adapt(s)
    after = evaluate_model(model, s["test"], s["scales"]).rollout_mse_5d
    assert after < 0.9 * before, (before, after)
    head, _ = _adapt(s, finetune="head")  # head-only fine-tuning changes only the output layer
    for name, p in head.named_parameters():
        same = torch.equal(p, dict(start.named_parameters())[name])
        assert same == (not name.startswith("out."))


def test_record_is_complete_and_json(fleet_setup):
    _, rec = _adapt(fleet_setup, steps=20)
    a = json.loads(json.dumps(rec))["adaptation"]
    assert a["settings"]["steps"] == 20 and a["seed"] == 0 and a["conditioned"] is True
    assert a["new_trajectories"] == 3 and len(a["condition"]) == 2
    assert [g["name"] for g in a["groups"]] == ["new", "nb_light", "nb_heavy"]
    assert sum(g["batch_share"] for g in a["groups"]) == pytest.approx(1.0)
    assert [g["batch_share"] for g in a["groups"]] == pytest.approx([0.5, 0.3, 0.2])
    assert [n["weight"] for n in a["neighbors"]] == pytest.approx([0.6, 0.4])
    assert a["wall_s"] > 0 and isinstance(a["curve"], list)
    assert fleet_setup["rec"]["pretraining"]["vehicles"] == ["nb_light", "nb_heavy"]


def test_same_seed_same_model_other_seed_other_model(fleet_setup):
    a, _ = _adapt(fleet_setup, steps=15)
    b, _ = _adapt(fleet_setup, steps=15)
    c, _ = _adapt(fleet_setup, seed=1, steps=15)
    for (k, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(x, y), k
    assert any(not torch.equal(x, z) for x, z in zip(a.parameters(), c.parameters()))
    assert not any(torch.equal(x, y) for x, y in zip(a.parameters(), fleet_setup["model"].parameters()))


@pytest.mark.parametrize("kw", [{}, {"finetune": "head", "average": 0.9}])
def test_adaptations_trained_together_equal_each_trained_alone(fleet_setup, kw):
    """The estimate's folds and the full fit in one stacked run: each member's weights, condition and
    record exactly those of :func:`adapt` alone (same seed, so the same batches), though the members
    train on different trajectories under different conditions."""
    s = fleet_setup
    cfg = MethodConfig(steps=30, batch_size=64, **kw)
    sets = [(s["new"], s["z_new"]), ([s["new"][0], s["new"][2]], s["z_new"][[0, 2]]), (s["new"][1:], s["z_new"][1:])]
    together = adapt_together(sets, s["neighbours"], s["model"], seed=3, config=cfg, latent=s["latent"])
    for (trajs, z), (m, rec) in zip(sets, together):
        alone, rec_alone = adapt(trajs, s["neighbours"], s["model"], seed=3, config=cfg, latent=s["latent"],
                                 new_embeddings=z)  # fmt: skip
        for (k, x), y in zip(alone.state_dict().items(), m.state_dict().values()):
            assert torch.equal(x, y), k
        a, b = rec_alone["adaptation"], rec["adaptation"]
        assert a["condition"] == b["condition"] and a["groups"] == b["groups"] and a["curve"] == b["curve"]
    conditions = [tuple(r["adaptation"]["condition"]) for _, r in together]
    assert len(set(conditions)) == 3  # each member under its own condition
    # split over 2 and 3 threads (parts of 2 + 1 and 1 + 1 + 1 members, each on its own thread): the same
    for threads in (2, 3):
        split = adapt_together(
            sets, s["neighbours"], s["model"], seed=3, config=cfg, latent=s["latent"], threads=threads
        )
        for (m, rec), (m1, rec1) in zip(split, together):
            for (k, x), y in zip(m1.state_dict().items(), m.state_dict().values()):
                assert torch.equal(x, y), (threads, k)
            assert rec["adaptation"]["curve"] == rec1["adaptation"]["curve"]


def test_a_failure_on_a_training_thread_reaches_the_caller(fleet_setup):
    """One part of train_split fails (its conditions have the wrong width): the error is the caller's."""
    s = fleet_setup
    good = [Group("a", s["new"], np.zeros((1, s["model"].config.cond_dim)), 1.0)]
    bad = [Group("a", s["new"], np.zeros((1, s["model"].config.cond_dim + 1)), 1.0)]
    for parts in ([good, bad], [bad, good]):  # on the worker thread, then on the calling one
        models = [copy.deepcopy(s["model"]) for _ in parts]  # trained in place: not the shared fixture's
        with pytest.raises(KinofleetError, match="conditioning vectors must have"):
            train_split(models, parts, threads=2, seeds=[0, 0], steps=2, batch_size=8, lr=1e-3)
        # the good part ran to its end before the error reached here: its model is trained, the other not
        w0 = torch.cat([p.detach().flatten() for p in s["model"].parameters()])
        moved = [not torch.equal(torch.cat([p.detach().flatten() for p in m.parameters()]), w0) for m in models]
        assert moved == [parts[0] is good, parts[1] is good]
    with pytest.raises(KinofleetError, match="threads: expected a positive integer, got 0"):
        train_split([s["model"]], [good], threads=0, seeds=[0], steps=2, batch_size=8, lr=1e-3)


def test_weight_average_is_the_exponential_moving_average_of_the_iterates(fleet_setup):
    """The averaged model after N steps equals the EMA recurrence applied by hand to the plain run's
    iterates after steps 1..N (same seed, so the same batches), started from the initial weights."""
    s, d = fleet_setup, 0.7
    w0 = [p.detach().clone() for p in s["model"].parameters()]
    plain = [_adapt(s, steps=n, schedule="constant")[0] for n in (1, 2, 3)]  # a cosine run's rates depend on N
    iterates = [[p.detach().clone() for p in m.parameters()] for m in plain]
    expected = w0
    for w in iterates:
        expected = [d * e + (1 - d) * x for e, x in zip(expected, w)]
    averaged, rec = _adapt(s, steps=3, average=d, schedule="constant")
    for got, want in zip(averaged.parameters(), expected):
        torch.testing.assert_close(got.detach(), want, rtol=1e-5, atol=1e-6)
    assert rec["adaptation"]["settings"]["average"] == d
    # the checkpoints score the average too: a held-out score at step 3 is that of the returned model
    scored = []
    adapt(s["new"], s["neighbours"], s["model"], seed=0, config=MethodConfig(steps=3, batch_size=64, average=d, schedule="constant"),
          latent=s["latent"], new_embeddings=s["z_new"], checkpoints=[3],
          on_checkpoint=lambda step, m: scored.append(evaluate_model(m, s["test"], s["scales"]).rollout_mse))  # fmt: skip
    assert scored == [pytest.approx(evaluate_model(averaged, s["test"], s["scales"]).rollout_mse)]


def test_cosine_schedule_ends_closer_to_the_start_than_a_constant_rate(fleet_setup):
    s = fleet_setup
    w0 = torch.cat([p.detach().flatten() for p in s["model"].parameters()])
    moved = {}
    for schedule in ("constant", "cosine"):
        m, rec = _adapt(s, steps=40, schedule=schedule)
        moved[schedule] = float((torch.cat([p.detach().flatten() for p in m.parameters()]) - w0).norm())
        assert rec["adaptation"]["settings"]["schedule"] == schedule
    assert 0 < moved["cosine"] < moved["constant"]


def test_new_data_only_and_unconditioned_starts(fleet_setup):
    s = fleet_setup
    _, rec = _adapt(s, steps=5, new_share=1.0)
    assert [g["name"] for g in rec["adaptation"]["groups"]] == ["new"]
    null, rec = _adapt(s, steps=5, start="fleet-null")
    assert rec["adaptation"]["conditioned"] is False and not null.condition.any()
    vmodel, vrec = pretrain_vehicle_model(s["trajs"]["nb_light"], seed=0, config=SMALL)
    assert vmodel.config.cond_dim == 0 and vrec["pretraining"]["trajectories"] == 8
    m, _ = adapt(s["new"], s["neighbours"], vmodel, seed=0, config=MethodConfig(start="neighbor", steps=5))
    assert np.isfinite(evaluate_model(m, s["test"], s["scales"]).rollout_mse)
    with pytest.raises(KinofleetError, match="latent"):
        adapt(s["new"], s["neighbours"], s["model"], seed=0, config=MethodConfig(steps=1))


def test_configuration_conditioned_fleet_model(fleet_setup):
    s = fleet_setup
    rows = {"nb_light": np.array([[1.0, 0.75, 1.0]]), "nb_heavy": np.array([[3.0, 0.75, 1.0]])}
    cfg = PretrainConfig(width=16, steps=10, batch_size=32, condition="configuration")
    model, rec = pretrain_fleet_model(s["trajs"], rows, seed=0, config=cfg)
    assert rec["conditioning"]["mode"] == "configuration" and model.config.cond_dim == 3
    lat = LatentCondition.from_json(rec["conditioning"])
    nbs = [Neighbour(n.name, n.weight, n.trajectories, rows[n.name]) for n in s["neighbours"]]
    adapted, arec = adapt(s["new"], nbs, model, seed=0, config=MethodConfig(steps=3, condition="configuration"),
                          latent=lat, new_embeddings=np.array([[2.0, 0.75, 1.0]]))  # fmt: skip
    # the std floor keeps constant columns finite; the mid vehicle sits at the fleet mean: the null vector
    np.testing.assert_allclose(adapted.condition.numpy(), np.zeros(3), atol=1e-6)
    assert arec["adaptation"]["conditioned"] is True
    with pytest.raises(KinofleetError, match="condition"):
        PretrainConfig(condition="colour")


def test_the_fleet_models_budget_in_passes_over_its_windows(fleet_setup):
    """`kinofleet adapt`'s first-use budget: 2 passes over the fleet's windows at the batch, within the quick
    profile's 1,000 steps and the paper profile's 5,000 (its fleet: 8 x 400 trajectories of 385 windows)."""
    from kinofleet.methods.kinofleet import PROFILES

    first_use = PROFILES["fleet"]
    assert first_use.fleet_steps(8 * 100 * 385) == round(2 * 8 * 100 * 385 / 128) == 4812  # 100 trajectories each
    assert first_use.fleet_steps(8 * 10 * 385) == 1000 == PROFILES["quick"].steps  # 481 steps, raised to the least
    assert first_use.fleet_steps(8 * 400 * 385) == 5000 == PROFILES["paper"].steps  # at most the paper's budget
    assert PROFILES["paper"].fleet_steps(10) == 5000  # without passes: the steps as given
    # the budget reaches the training: 2 passes over the tiny fleet's windows at batch 32, at least 3 steps
    s = fleet_setup
    windows = sum(max(0, len(t) - 16 + 1) for ts in s["trajs"].values() for t in ts)
    cfg = PretrainConfig(width=16, steps=50, batch_size=32, passes=2.0, min_steps=3)
    _, rec = pretrain_fleet_model(s["trajs"], s["embeddings"], seed=0, config=cfg)
    assert rec["pretraining"]["steps_run"] == min(50, max(3, round(2 * windows / 32)))


@pytest.mark.slow
def test_pretrain_and_adapt_new_vehicle_end_to_end(small_fleet_dir, tmp_path):
    """The folder API the CLI calls: a tiny knowledge base, both fleet models, auto conditioning."""
    from conftest import write_fleet
    from kinofleet.adapt.new_vehicle import adapt_new_vehicle
    from kinofleet.adapt.pretrained_mlp import pretrain
    from kinofleet.data.vehicle import VehicleSpec
    from kinofleet.fleet.knowledge_base import KnowledgeBase, build_knowledge_base

    kb = build_knowledge_base(small_fleet_dir, tmp_path / "kb", profile="quick", max_iters=5, seed=0)
    fleet = FleetDataset.open(small_fleet_dir)
    out = pretrain(fleet, kb, tmp_path / "pre", seed=0, config=PretrainConfig(width=16, steps=5, batch_size=16,
                                                                                vehicle_models=False))  # fmt: skip
    assert (out / "fleet" / "config.json").is_file() and (out / "fleet-configuration" / "config.json").is_file()
    write_fleet(tmp_path / "new", (VehicleSpec.create("newbie", [2.0, 0.75, 1.2]),), 3, seed=1)
    new = FleetDataset.open(tmp_path / "new")
    cfg = MethodConfig(steps=3, batch_size=16, condition="auto")
    model, rec = adapt_new_vehicle(KnowledgeBase.open(tmp_path / "kb"), out, new, "newbie", seed=0, config=cfg,
                                   force=True, ood_rule="paper")  # fmt: skip
    assert rec["adaptation"]["settings"]["condition"] == "configuration"
    assert rec["vehicle"]["configuration"] == [2.0, 0.75, 1.2] and rec["data"]["trajectories"] == [0, 1, 2]
    assert set(rec["metric_scales"]) == {"dx", "dy", "dz", "roll", "pitch", "dyaw"}
    json.dumps(rec)
    model.save(tmp_path / "adapted", record=rec)
    back, meta = load_plain_mlp(tmp_path / "adapted")
    assert torch.equal(back.condition, model.condition) and meta["vehicle"]["name"] == "newbie"
    latent_cfg = MethodConfig(steps=2, batch_size=16, condition="latent")
    _, rec = adapt_new_vehicle(kb, out, new, "newbie", seed=0, config=latent_cfg, force=True, ood_rule="paper")
    assert rec["adaptation"]["settings"]["condition"] == "latent" and len(rec["adaptation"]["condition"]) > 3


def _estimate(per_fold: list[float]):
    from kinofleet.fleet.estimate import ErrorEstimate

    folds = [{"held_out": i, "windows": 10, "rollout_mse": m} for i, m in enumerate(per_fold)]
    return ErrorEstimate(float(np.mean(per_fold)), 0.0, 0.0, folds, None, 16, 2, 100)


def test_the_choice_rules_by_hand():
    """``adapt``'s rule takes the lowest mean (ties: the fleet model); the paired rules measured against it
    (benchmarks.ood_choice) leave the fleet model only for a candidate that beats it fold by fold (every fold /
    most folds), then take the lowest mean among those."""
    from benchmarks.ood_choice import RULES
    from kinofleet.methods.kinofleet import choose

    assert RULES["lowest"] is choose
    # the bicycle's mean is lower thanks to one fold; the scratch model wins two folds of three, the bicycle one
    est = {
        "fleet": _estimate([1.0, 1.0, 1.0]),
        "bicycle": _estimate([0.1, 1.2, 1.1]),
        "scratch": _estimate([0.9, 0.95, 1.3]),
    }
    assert est["bicycle"].rollout_mse < est["fleet"].rollout_mse < est["scratch"].rollout_mse
    assert choose(est) == "bicycle"
    assert RULES["majority"](est) == "scratch"  # the only one ahead on most folds, though its mean is worse
    assert RULES["every-fold"](est) == "fleet"
    # ahead everywhere: every rule takes the lower mean of the candidates that are
    est = {
        "fleet": _estimate([1.0, 1.0, 1.0]),
        "bicycle": _estimate([0.5, 0.9, 0.8]),
        "scratch": _estimate([0.2, 0.3, 0.99]),
    }
    assert {rule(est) for rule in RULES.values()} == {"scratch"}
    # a tie is no win, and the lowest estimate's ties go to the fleet model
    est = {"fleet": _estimate([1.0, 1.0]), "bicycle": _estimate([1.0, 1.0]), "scratch": _estimate([1.0, 1.0])}
    assert {rule(est) for rule in RULES.values()} == {"fleet"}


def test_fleet_free_candidates_are_the_same_on_one_thread_and_on_two(fleet_setup, monkeypatch):
    """The bicycle's fits (model and folds, a thread pool) and the scratch stack (train_split) over two
    threads: the same models, estimates and records as on one (the bicycle fits capped at a few
    evaluations: the full ones take about 15 s each here)."""
    from kinofleet.baselines import bicycle_fit
    from kinofleet.methods import kinofleet as kinofleet_method

    short = dict(starts=2, start_nfev=3, max_nfev=4, stride=8)
    monkeypatch.setattr(
        kinofleet_method, "fit_bicycle", lambda t, sc, **kw: bicycle_fit.fit_bicycle(t, sc, **kw, **short)
    )
    fleet_free_candidates = kinofleet_method.fleet_free_candidates
    s = fleet_setup
    cfg = MethodConfig(steps=5, batch_size=16)
    one, two = (fleet_free_candidates(s["new"], s["scales"], seed=0, config=cfg, threads=t) for t in (1, 2))
    assert set(one) == set(two) == {"bicycle", "scratch"}
    for name in one:
        (m1, r1, e1, f1), (m2, r2, e2, f2) = one[name], two[name]
        assert e1.to_json() == e2.to_json() and len(f1) == len(f2) == len(s["new"])
        for a, b in zip([m1, *f1], [m2, *f2]):
            if name == "scratch":
                for (k, x), y in zip(a.state_dict().items(), b.state_dict().values()):
                    assert torch.equal(x, y), (name, k)
            else:
                assert np.array_equal(a.x, b.x) and a.config == b.config
        assert _untimed(r1) == _untimed(r2)


def _untimed(record):
    """A record without its timings (``wall_s``, ``cpu_s``, at any depth)."""
    if isinstance(record, dict):
        return {k: _untimed(v) for k, v in record.items() if k not in ("wall_s", "cpu_s")}
    return [_untimed(v) for v in record] if isinstance(record, list) else record
