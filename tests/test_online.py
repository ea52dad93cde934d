"""Online adaptation while driving (kinofleet.control.online, kinofleet.adapt.online): the buffer is the
dataset's transitions, updates start and swap on the drive-time schedule, learning accumulates with
rehearsal, and a simulated drive with it is reproducible."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from kinofleet.adapt.group_training import Group
from kinofleet.adapt.online import OnlineFineTune, OnlineRecipe
from kinofleet.control.online import BackgroundUpdates, OnlineConfig, TransitionBuffer
from kinofleet.data.schema import FLOAT_COLUMNS
from kinofleet.data.transitions import Normalization, trajectory_transitions
from kinofleet.errors import KinofleetError
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig

TINY = OnlineRecipe(steps=4, batch_size=16, horizon=4)


def _poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth drive's poses (n, 6) and the commands between them (n-1, 2)."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.05, n))
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1) * 0.2, axis=0)
    poses = np.column_stack([xy, np.full(n, 0.1), rng.normal(0, 0.01, (n, 2)), yaw])
    return poses, np.column_stack([rng.uniform(-1, 1, n - 1), rng.uniform(2, 5, n - 1)])


def _rows(poses: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Logged rows (FLOAT_COLUMNS) of the drive: row k holds pose k and the command from k to k+1."""
    rows = np.zeros((len(poses), len(FLOAT_COLUMNS)))
    rows[:, 1:7] = poses
    rows[:-1, 13:15] = actions
    return rows


def _learner(rehearsal=(), seed: int = 0) -> OnlineFineTune:
    torch.manual_seed(seed)
    poses, actions = _poses(200, seed=5)
    trajs = [trajectory_transitions(_rows(poses, actions), extended=True)]
    model = PlainMLP(PlainMLPConfig(state_dim=5, width=16, cond_dim=2), Normalization.fit(trajs))
    return OnlineFineTune(model, np.array([0.3, -0.2]), list(rehearsal), recipe=TINY, seed=seed)


def test_the_buffer_holds_the_datasets_transitions_of_the_last_seconds():
    poses, actions = _poses(80)
    buf = TransitionBuffer(2.0, extended=True)
    for k in range(len(poses)):
        buf.observe(poses[k], actions[k - 1] if k else None)
    s, a, y = buf.transitions()
    ref = trajectory_transitions(_rows(poses, actions)[-42:], extended=True)  # 2 s = 40 steps, +2 poses
    assert len(s) == 40
    np.testing.assert_allclose(s, ref.states, atol=1e-12)
    np.testing.assert_allclose(a, ref.actions, atol=0)
    np.testing.assert_allclose(y, ref.targets, atol=1e-12)
    short = TransitionBuffer(2.0, extended=False)  # not full yet: everything since the start
    for k in range(10):
        short.observe(poses[k], actions[k - 1] if k else None)
    ref = trajectory_transitions(_rows(poses[:10], actions[:9]), extended=False)
    np.testing.assert_allclose(short.transitions()[0], ref.states, atol=1e-12)


def test_updates_start_and_swap_on_the_drive_time_schedule():
    """The first fine-tune once min_s is buffered, one every period; each one's weights from one period later."""
    poses, actions = _poses(120)
    learner = _learner()
    first = learner.initial_predictor()
    with BackgroundUpdates(learner, OnlineConfig(period_s=1.0, buffer_s=3.0, min_s=1.5, nice=0), extended=True) as up:
        swapped = {}
        for k in range(len(poses)):
            up.observe(poses[k], actions[k - 1] if k else None)
            if (p := up.poll(k)) is not None:
                swapped[k] = p
        rep = up.report()
    assert [u["start_step"] for u in rep["updates"]] == [30, 50, 70, 90, 110]  # 1.5 s buffered, then every 20 steps
    assert sorted(swapped) == [50, 70, 90, 110] and rep["updates_swapped"] == 4
    assert all(u["swap_step"] == u["start_step"] + 20 for u in rep["updates"][:4])
    # every swapped model differs from the start and from the one before (learning accumulates)
    s0, acts = torch.zeros(3, 5) + 1.0, torch.zeros(3, 4, 2) + 0.5
    outs = [first.rollout(s0, acts)] + [swapped[k].rollout(s0, acts) for k in sorted(swapped)]
    assert all(not torch.allclose(a, b) for a, b in zip(outs, outs[1:]))


def test_an_update_is_deterministic_and_rehearses_the_fleet():
    poses, actions = _poses(100, seed=1)
    tr = trajectory_transitions(_rows(poses, actions), extended=True)
    other = trajectory_transitions(_rows(*_poses(100, seed=2)), extended=True)
    rehearse = [Group("fleet_a", [other], np.array([[1.0, 1.0]], np.float32), 1.0)]
    a = _learner(rehearse).update(tr.states, tr.actions, tr.targets)
    b = _learner(rehearse).update(tr.states, tr.actions, tr.targets)
    c = _learner().update(tr.states, tr.actions, tr.targets)
    assert all(np.array_equal(a[k], b[k]) for k in a)  # same seed, same buffer: the same weights
    assert any(not np.array_equal(a[k], c[k]) for k in a)  # the rehearsal data is in the batches
    with pytest.raises(KinofleetError, match="need more than"):
        _learner().update(tr.states[:3], tr.actions[:3], tr.targets[:3])
    # a cosine update (the rate decaying to 0 over its steps) moves the weights less than a constant one
    start = {k: v.detach().numpy().copy() for k, v in _learner().model.state_dict().items()}
    cos = _learner()
    cos.recipe = replace(TINY, cosine=True)
    d = cos.update(tr.states, tr.actions, tr.targets)
    moved = lambda w: sum(float(np.abs(w[k] - start[k]).sum()) for k in start)  # noqa: E731
    assert 0 < moved(d) < moved(c) and cos.describe()["recipe"]["cosine"] is True


def test_online_settings_refuse_nonsense():
    for bad in ({"period_s": 0.0}, {"buffer_s": -1.0}, {"min_s": 40.0}):
        with pytest.raises(KinofleetError):
            OnlineConfig(**bad)


@pytest.mark.slow
def test_a_drive_that_learns_is_reproducible_and_swaps_on_schedule():
    """Two drives with the same seeds give the same log (whatever the machine's speed), the models
    swapped in when the schedule says; a payload changes the drive from its loading on, not before."""
    from kinofleet.control.drive import LOG_COLUMNS, DriveConfig, drive
    from kinofleet.control.mppi import MPPIConfig
    from kinofleet.control.paths import make_path
    from kinofleet.data.vehicle import VehicleSpec
    from kinofleet.sim.scenarios import Payload, Scenario

    spec, path = VehicleSpec.create("v", [1.0, 0.75, 1.0]), make_path("oval", size=4.0)
    cfg = DriveConfig(speed=3.0, max_time_s=2.0, mppi=MPPIConfig(samples=32, horizon=6))
    keep = [i for i, c in enumerate(LOG_COLUMNS) if c != "control_ms"]
    online = OnlineConfig(period_s=0.4, buffer_s=5.0, min_s=0.4, nice=0)

    def run():
        learner = _learner()
        with BackgroundUpdates(learner, online, extended=True) as up:
            return drive(learner.initial_predictor(), spec, path, cfg, online=up)

    a, b = run(), run()
    np.testing.assert_array_equal(a.log[:, keep], b.log[:, keep])
    o = a.summary["online"]
    done = [u for u in o["updates"] if "swap_step" in u]
    assert len(done) >= 3 and o["swap_steps"] == [u["swap_step"] for u in done]
    assert all(u["swap_step"] == u["start_step"] + 8 for u in done)
    assert o["updates"][0]["start_step"] == 8  # 0.4 s of commands buffered
    static = _learner().initial_predictor()
    base = drive(static, spec, path, cfg)
    assert np.abs(a.log[-1, 1:3] - base.log[-1, 1:3]).max() > 1e-4  # the swapped models drove
    loaded = drive(static, spec, path, cfg, scenario=Scenario("payload", Payload(1.0, 3.5, (-0.1, 0.0, 0.06))))
    np.testing.assert_array_equal(loaded.log[:21, keep], base.log[:21, keep])  # the same until it is loaded at step 20
    assert np.abs(loaded.log[-1, 1:3] - base.log[-1, 1:3]).max() > 1e-3
    assert loaded.summary["scenario"]["payload"]["mass_kg"] == 3.5 and loaded.summary["laps_after_change"]


@pytest.mark.slow
def test_learners_continue_an_adapted_model_or_start_from_the_fleet_prior(small_fleet_dir, tmp_path):
    """From a model folder: its weights, recorded condition and neighbours (rehearsed); from a knowledge
    base: the fleet model at the fleet's mean condition (or a known configuration), every vehicle alike."""
    from conftest import tiny_kb_and_pretrained, write_synthetic_fleet
    from kinofleet.adapt.online import learner_from_fleet, learner_from_model
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.data.vehicle import VehicleSpec
    from kinofleet.methods import NewVehicle
    from kinofleet.methods import kinofleet as method
    from kinofleet.models.plain_mlp import load_plain_mlp

    kb, pre = tiny_kb_and_pretrained(small_fleet_dir, tmp_path)
    write_synthetic_fleet(tmp_path / "new", (VehicleSpec.create("newbie", [2.0, 0.75, 1.2]),), 3, seed=1)
    new = NewVehicle(FleetDataset.open(tmp_path / "new"), "newbie", 3, kb=kb, pretrained=pre)
    settings = method.Settings(config=method.MethodConfig(steps=8, batch_size=16), force=True, estimate=False)
    method.adapt(new, tmp_path / "model", seed=0, settings=settings)
    model, meta = load_plain_mlp(tmp_path / "model")
    a = meta["adaptation"]
    learner = learner_from_model(tmp_path / "model", kb, recipe=TINY)
    np.testing.assert_allclose(learner.condition, a["condition"], atol=1e-6)
    assert [g.name for g in learner.rehearsal] == [n["name"] for n in a["neighbors"]]
    s0, acts = torch.zeros(2, 5) + 1.0, torch.zeros(2, 4, 2) + 0.5
    model.set_condition(np.asarray(a["condition"], np.float32))
    assert torch.allclose(learner.initial_predictor().rollout(s0, acts), model.rollout(s0, acts), atol=1e-6)
    tr = FleetDataset.open(tmp_path / "new").transitions("newbie", extended=True)[0]
    updated = learner.predictor(learner.update(tr.states, tr.actions, tr.targets))
    assert not torch.allclose(updated.rollout(s0, acts), model.rollout(s0, acts))
    prior = learner_from_fleet(kb, pre, recipe=TINY)
    assert sorted(g.name for g in prior.rehearsal) == sorted(kb.fleet_vehicles)
    assert np.allclose([g.share for g in prior.rehearsal], 1 / len(kb.fleet_vehicles))
    assert not prior.condition.any()  # the standardised latent's mean: the average vehicle
    # a known configuration: the configuration-conditioned fleet model (the synthetic fleet's vehicles have one)
    from kinofleet.adapt.pretrained_mlp import load_pretrained

    _, latent = load_pretrained(pre, "configuration")
    known = learner_from_fleet(kb, pre, configuration=[2.0, 0.75, 1.2], recipe=TINY)
    np.testing.assert_allclose(known.condition, latent.vector(np.array([[2.0, 0.75, 1.2]])), atol=1e-6)
    assert "fleet-configuration" in known.start


def test_online_targets_over_controller_seeds_are_medians_with_a_count():
    """Each target measured per controller seed, the figure their median (a failed drive: not measured
    on that seed), the worst step the maximum over every drive, and how many seeds it holds on."""
    from kinofleet.experiments.online import targets

    def row(scenario, kind, seed, laps, failure=None, step=10.0):
        return {"scenario": scenario, "row": kind, "seed": seed, "laps": laps, "failure": failure, "max_step_ms": step}

    rows = []
    for seed, (online2, static2, ref2) in enumerate(((0.10, 0.20, 0.09), (0.12, 0.15, 0.10), (0.30, 0.40, None))):
        ref = row("payload", "reference", seed, [0.1, ref2] if ref2 else [0.1], "spun" if ref2 is None else None)
        rows += [row("payload", "static", seed, [0.2, static2]), row("payload", "online", seed, [0.2, online2]), ref]
        rows += [row("prior", "static", seed, [0.2] * 3), row("prior", "online", seed, [0.2, 0.1, 0.04 * (seed + 1)]),
                 row("prior", "reference", seed, [0.1, 0.1, 0.1], step=60.0 if seed == 2 else 5.0)]  # fmt: skip
    t = {x["target"].split(",")[0]: x for x in targets(rows)}
    on_ref = t["payload: online / reference"]
    assert on_ref["per_seed"][:2] == pytest.approx([0.10 / 0.09, 1.2]) and on_ref["per_seed"][2] is None
    assert on_ref["ratio"] == pytest.approx(np.median([0.10 / 0.09, 1.2])) and on_ref["holding"] == 2
    on_static = t["payload: online / static"]
    assert on_static["per_seed"] == pytest.approx([0.5, 0.8, 0.75]) and on_static["ratio"] == pytest.approx(0.75)
    assert on_static["holds"] is False and on_static["holding"] == 1
    prior = t["prior: online / reference"]
    assert prior["per_seed"] == pytest.approx([0.4, 0.8, 1.2]) and prior["holding"] == 3 and prior["holds"] is True
    worst = t["worst control step (ms"]
    assert worst["ratio"] == 60.0 and worst["holds"] is False and worst["holding"] == 2
    # one seed: the figures as before, no per-seed fields
    single = targets([r for r in rows if r["seed"] == 0])
    assert all("per_seed" not in x for x in single) and single[1]["ratio"] == pytest.approx(0.5)
