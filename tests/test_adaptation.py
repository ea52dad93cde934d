"""Rapid adaptation (paper §III-D): GEM projection against the maths, weighted aggregation and
loss against hand computations, determinism, and adaptation beating the nearest neighbour."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from kinofleet.adapt.car_adaptation import (
    AdaptationConfig,
    NeighborData,
    WeightedBatchSampler,
    adapt,
    aggregate,
    aggregation_counts,
    largest_remainder,
    uniform_neighbors,
    weighted_loss,
)
from kinofleet.adapt.gem import FlatAdam, GradientProjector
from kinofleet.data.transitions import Normalization
from kinofleet.data.windows import WindowStore
from kinofleet.errors import KinofleetError
from kinofleet.fleet.vehicle_models import TrainConfig, train_model
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel, rollout_sample_losses


# --- gradient projection ----------------------------------------------------------------------
def qp_by_active_sets(g: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Brute-force reference: ``argmin ||x - g||² s.t. G x >= 0`` by enumerating active sets.

    For each subset S of constraints, the projection onto ``{G_S x = 0}`` is a candidate; the
    optimum is the feasible candidate closest to g (KKT: some active set gives it exactly).
    """
    best, best_d = None, np.inf
    k = len(G)
    for r in range(k + 1):
        for s in itertools.combinations(range(k), r):
            if s:
                gs = G[list(s)]
                lam = np.linalg.lstsq(gs @ gs.T, gs @ g, rcond=None)[0]
                x = g - gs.T @ lam
            else:
                x = g.copy()
            if (G @ x >= -1e-9 * np.linalg.norm(G) * np.linalg.norm(g)).all():
                d = np.linalg.norm(x - g)
                if d < best_d - 1e-12:
                    best, best_d = x, d
    return best


def _tg(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


def test_no_conflict_leaves_the_gradient_unchanged():
    rng = np.random.default_rng(0)
    G = rng.normal(size=(3, 10))
    g = G.T @ np.linalg.solve(G @ G.T, np.array([0.5, 1.0, 2.0])) + 0.01 * rng.normal(size=10)
    assert (G @ g > 0).all()  # no conflict by construction (G g ~ [0.5, 1, 2])
    proj = GradientProjector(G)
    gt = _tg(g)
    out = proj.project(gt)
    assert out is gt
    before = gt.clone()
    assert proj.project_(gt) is False and torch.equal(gt, before)


def test_one_constraint_equals_the_closed_form():
    rng = np.random.default_rng(1)
    for _ in range(20):
        c, g = rng.normal(size=7), rng.normal(size=7)
        if g @ c >= 0:
            g = g - 2 * (g @ c) / (c @ c) * c  # reflect so that it conflicts
        expected = g - (g @ c) / (c @ c) * c
        out = GradientProjector(c[None]).project(_tg(g)).numpy()
        np.testing.assert_allclose(out, expected, atol=1e-10)
        assert abs(out @ c) < 1e-9


@pytest.mark.parametrize("k, p", [(2, 5), (3, 8), (3, 50), (4, 6), (5, 12)])
def test_projection_equals_brute_force_qp_and_satisfies_every_constraint(k, p):
    rng = np.random.default_rng(100 * k + p)
    conflicts = 0
    for _ in range(30):
        G = rng.normal(size=(k, p))
        g = rng.normal(size=p) - 0.5 * G.sum(0)  # biased towards conflicts
        proj = GradientProjector(G)
        out = proj.project(_tg(g)).numpy()
        assert (G @ out >= -1e-9 * np.linalg.norm(G) * np.linalg.norm(g)).all()
        np.testing.assert_allclose(out, qp_by_active_sets(g, G), atol=1e-8)
        conflicts += bool((G @ g < 0).any())
    assert conflicts >= 10  # the cases exercise the projection, not just the pass-through


def test_projection_handles_dependent_and_zero_constraints():
    rng = np.random.default_rng(7)
    c = rng.normal(size=9)
    G = np.stack([c, 2 * c, np.zeros(9)])  # rank one
    g = -c + 0.1 * rng.normal(size=9)
    out = GradientProjector(G).project(_tg(g)).numpy()
    np.testing.assert_allclose(out, g - (g @ c) / (c @ c) * c, atol=1e-10)
    zero = GradientProjector(np.zeros((2, 9)))
    np.testing.assert_array_equal(zero.project(_tg(g)).numpy(), g)


def test_project_in_place_on_float32_and_counts():
    rng = np.random.default_rng(3)
    G = rng.normal(size=(3, 40))
    proj = GradientProjector(torch.as_tensor(G, dtype=torch.float32))
    g = torch.as_tensor(-G.sum(0), dtype=torch.float32)
    ptr = g.data_ptr()
    assert proj.project_(g) is True and g.data_ptr() == ptr and g.dtype == torch.float32
    assert (G @ g.double().numpy() >= -1e-5 * np.linalg.norm(G) * np.linalg.norm(g.numpy())).all()
    assert (proj.checked, proj.projected) == (1, 1)


# --- weighted aggregation and loss ----------------------------------------------------------
def test_largest_remainder_is_proportional_and_exact():
    assert largest_remainder(10, [0.5, 0.3, 0.2]).tolist() == [5, 3, 2]
    assert largest_remainder(256, [1, 1, 1]).sum() == 256
    counts = largest_remainder(100, [0.98, 0.01, 0.01], minimum=1)
    assert counts.sum() == 100 and counts.min() >= 1
    assert np.abs(largest_remainder(257, [0.6, 0.4]) - np.array([0.6, 0.4]) * 257).max() < 1


def test_aggregation_counts_follow_the_weights_and_fit_the_datasets():
    assert aggregation_counts([400, 400, 400], [0.5, 0.3, 0.2]).tolist() == [400, 240, 160]
    assert aggregation_counts([400, 400], [3.0, 1.0]).tolist() == [400, 133]  # unnormalised weights
    assert aggregation_counts([100, 400], [0.5, 0.5]).tolist() == [100, 100]  # smaller dataset caps
    assert aggregation_counts([400, 50], [0.8, 0.2]).tolist() == [200, 50]
    assert aggregation_counts([10, 10, 10], [0.98, 0.01, 0.01]).tolist() == [10, 1, 1]


def test_aggregate_draws_distinct_random_subsets_uniformly():
    sizes, weights = [40, 40, 20], [0.5, 0.3, 0.2]
    hits = [np.zeros(n) for n in sizes]
    reps = 400
    for seed in range(reps):
        chosen = aggregate(sizes, weights, np.random.default_rng(seed))
        assert [len(c) for c in chosen] == [40, 24, 16]
        for c, n, h in zip(chosen, sizes, hits):
            assert len(np.unique(c)) == len(c) and c.min() >= 0 and c.max() < n
            h[c] += 1
    # every trajectory of neighbour 2 is drawn with probability 24/40 (binomial sampling error)
    p = 24 / 40
    assert np.abs(hits[1] / reps - p).max() < 4 * np.sqrt(p * (1 - p) / reps)
    assert (
        aggregate(sizes, weights, np.random.default_rng(1))[1].tolist()
        != aggregate(sizes, weights, np.random.default_rng(2))[1].tolist()
    )


def test_sampler_draws_windows_in_proportion_to_the_weights():
    ranges = [(0, 1000), (1000, 1600), (1600, 2000)]  # window counts 1000 : 600 : 400
    shares = np.array([1000, 600, 400], dtype=float)
    counts = largest_remainder(256, shares, minimum=1)
    gen = torch.Generator().manual_seed(0)
    sampler = WeightedBatchSampler(ranges, counts, [0.5, 0.3, 0.2], gen)
    draws = torch.cat([sampler.sample() for _ in range(500)]).numpy()
    owner = np.searchsorted([1000, 1600], draws, side="right")
    frac = np.bincount(owner, minlength=3) / len(draws)
    np.testing.assert_allclose(frac, shares / shares.sum(), atol=0.005)
    # uniform inside each neighbour's range (chi-square-like check on 10 bins of neighbour 1)
    inside = draws[owner == 1] - 1000
    bins = np.bincount(inside * 10 // 600, minlength=10)
    assert np.abs(bins / bins.sum() - 0.1).max() < 0.01
    assert draws.min() >= 0 and draws.max() < 2000


def test_weighted_loss_equals_the_hand_computed_sum():
    gen = torch.Generator().manual_seed(1)
    counts = [5, 3, 2]
    sampler = WeightedBatchSampler([(0, 50), (50, 80), (80, 100)], counts, [0.6, 0.3, 0.1], gen)
    losses = torch.rand(10, generator=gen)
    by_hand = 0.6 * losses[:5].mean() + 0.3 * losses[5:8].mean() + 0.1 * losses[8:].mean()
    assert float(weighted_loss(losses, sampler.weights)) == pytest.approx(float(by_hand), rel=1e-6)


def test_weighted_loss_of_a_model_equals_the_per_neighbour_rollout_losses(small_fleet):
    """With the model in eval mode (no batch coupling), sum_i w_i L_i over separate rollouts."""
    trajs = {n: small_fleet.transitions(n) for n in small_fleet.names}
    flat = trajs["light"] + trajs["heavy"]
    norm = Normalization.fit(flat)
    torch.manual_seed(0)
    model = KinodynamicsModel(KinodynamicsConfig(), norm).eval()
    store = WindowStore.build(flat, norm)
    n_light = int((store.window_traj < len(trajs["light"])).sum())
    sampler = WeightedBatchSampler([(0, n_light), (n_light, len(store))], [6, 4], [0.7, 0.3], torch.Generator())
    windows = sampler.sample()
    with torch.no_grad():
        joint = weighted_loss(rollout_sample_losses(model, *store.gather(windows)), sampler.weights)
        l_light = rollout_sample_losses(model, *store.gather(windows[:6])).mean()
        l_heavy = rollout_sample_losses(model, *store.gather(windows[6:])).mean()
    assert float(joint) == pytest.approx(float(0.7 * l_light + 0.3 * l_heavy), rel=1e-5)
    assert (windows[:6] < n_light).all() and (windows[6:] >= n_light).all()


def test_uniform_neighbors_for_the_mn_ablation():
    assert uniform_neighbors(["a", "b", "c", "d"]) == [("a", 0.25), ("b", 0.25), ("c", 0.25), ("d", 0.25)]


# --- adaptation -------------------------------------------------------------------------------
def _tiny_adaptation(small_fleet, seed: int, **cfg):
    light = small_fleet.transitions("light")
    heavy = small_fleet.transitions("heavy")
    norm = Normalization.fit(light)
    torch.manual_seed(123)
    init = KinodynamicsModel(KinodynamicsConfig(), norm)
    config = AdaptationConfig(**{"steps": 12, "batch_size": 32, "refresh_every": 5, **cfg})
    neighbours = [NeighborData("light", 0.7, light[:2], 0.01), NeighborData("heavy", 0.3, heavy[:2], 0.05)]
    return adapt(neighbours, heavy[2:], seed=seed, config=config, initial_model=init)


def test_same_seed_same_adapted_weights(sim_fleet):
    """On MuJoCo data (slow): on the synthetic fleet 12 steps never beat the start, so every seed keeps it."""
    a = _tiny_adaptation(sim_fleet, 5)
    b = _tiny_adaptation(sim_fleet, 5)
    c = _tiny_adaptation(sim_fleet, 6)
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    rec = a.record["adaptation"]
    assert rec["steps_run"] == 12 and rec["warm_start_from"] == "light"
    assert [n["name"] for n in rec["neighbors"]] == ["light", "heavy"]
    assert [p["step"] for p in rec["curve"]] == [0, 5, 10, 12]
    assert rec["projections"]["checked"] == 12


def test_ablation_switches_change_what_they_should(small_fleet):
    no_wd = _tiny_adaptation(small_fleet, 0, weighted_aggregation=False).record["adaptation"]
    wd = _tiny_adaptation(small_fleet, 0).record["adaptation"]
    assert [len(n["trajectories_aggregated"]) for n in wd["neighbors"]] == [2, 1]
    assert [len(n["trajectories_aggregated"]) for n in no_wd["neighbors"]] == [2, 2]
    no_wl = _tiny_adaptation(small_fleet, 0, weighted_loss=False).record["adaptation"]
    assert [n["loss_coefficient"] for n in no_wl["neighbors"]] == [0.5, 0.5]
    assert [n["loss_coefficient"] for n in wd["neighbors"]] == pytest.approx([0.7, 0.3])
    no_gr = _tiny_adaptation(small_fleet, 0, gradient_regulation=False).record["adaptation"]
    assert no_gr["projections"] is None
    cold = _tiny_adaptation(small_fleet, 0, warm_start=False).record["adaptation"]
    assert cold["warm_start_from"] is None


def test_bad_adaptation_input_is_a_user_error(small_fleet):
    light = small_fleet.transitions("light")
    with pytest.raises(KinofleetError, match="at least one mobility neighbour"):
        adapt([], light, seed=0, config=AdaptationConfig(warm_start=False))
    with pytest.raises(KinofleetError, match="weight must be a positive"):
        adapt([NeighborData("a", 0.0, light)], light, seed=0, config=AdaptationConfig(warm_start=False))
    with pytest.raises(KinofleetError, match="warm start needs"):
        adapt([NeighborData("a", 1.0, light)], light, seed=0)
    ext = small_fleet.transitions("light", extended=True)
    with pytest.raises(KinofleetError, match="mix paper and extended"):
        adapt([NeighborData("a", 1.0, light)], ext, seed=0, config=AdaptationConfig(warm_start=False))


@pytest.mark.slow
def test_adapted_model_beats_the_untouched_nearest_neighbour(adapt_dirs):
    """Seeded, bounded: neighbour models of a light and a heavy vehicle, a new vehicle between them."""
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.fleet.evaluate import evaluate_model

    fleet, new, test = (FleetDataset.open(adapt_dirs[k]) for k in ("fleet", "new", "test"))
    scales = fleet.metric_scales
    test_trajs = test.transitions("mid")
    cfg = TrainConfig(steps=200, batch_size=64, eval_every=50)
    models = {
        n: train_model(fleet.transitions(n)[:7], fleet.transitions(n)[7:], seed=0, config=cfg).model
        for n in fleet.names
    }
    nearest = "nb_heavy"  # weights as an identification would give them: the heavy one a little nearer
    neighbours = [
        NeighborData("nb_heavy", 0.6, fleet.transitions("nb_heavy"), 0.02),
        NeighborData("nb_light", 0.4, fleet.transitions("nb_light"), 0.025),
    ]
    result = adapt(
        neighbours, new.transitions("mid"), seed=0, config=AdaptationConfig(steps=200, batch_size=64),
        initial_model=models[nearest],
    )  # fmt: skip
    car = evaluate_model(result.model, test_trajs, scales).rollout_mse
    untouched = evaluate_model(models[nearest], test_trajs, scales).rollout_mse
    assert car < 0.95 * untouched, (car, untouched)  # measured: 0.228 vs 0.267
    rec = result.record["adaptation"]
    assert rec["projections"]["projected"] > 0  # the gradient regulation was active
    assert rec["best_new_loss"] <= rec["curve"][0]["new_loss"]


def test_flat_adam_equals_torch_adam_and_projects_the_update():
    import copy

    torch.manual_seed(0)
    norm = Normalization(*(np.zeros(4), np.ones(4), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6)))
    a = KinodynamicsModel(KinodynamicsConfig(dropout=0.0), norm).eval()
    b = copy.deepcopy(a)
    flat = FlatAdam(a, 1e-3)
    ref = torch.optim.Adam(b.parameters(), 1e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(10):
        s, u = torch.randn(16, 4, generator=gen), torch.randn(16, 16, 2, generator=gen)
        flat.grad.zero_()
        a.rollout_normalized(s, u).pow(2).mean().backward()
        flat.step()
        ref.zero_grad()
        b.rollout_normalized(s, u).pow(2).mean().backward()
        ref.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        np.testing.assert_allclose(pa.detach(), pb.detach(), atol=1e-5)
    # with a projector, the step taken has a non-negative dot product with every constraint
    G = torch.randn(3, len(flat.params), generator=gen, dtype=torch.float64)
    flat.grad.copy_(-G.sum(0).float())  # a gradient that conflicts with the constraints
    before = flat.params.clone()
    flat.projector = GradientProjector(G)
    assert flat.step() is True
    update = (before - flat.params).double() / flat.param_groups[0]["lr"]  # the direction actually subtracted
    assert (G @ update >= -1e-4 * G.norm() * update.norm()).all()


def test_cosine_schedule_and_update_projection_run(small_fleet):
    rec = _tiny_adaptation(small_fleet, 0, lr_schedule="cosine", projection="update").record["adaptation"]
    assert rec["steps_run"] == 12 and rec["projections"]["checked"] == 12
    with pytest.raises(KinofleetError, match="schedule"):
        _tiny_adaptation(small_fleet, 0, lr_schedule="linear")


def test_new_data_in_the_loss_extension(small_fleet):
    rec = _tiny_adaptation(small_fleet, 0, new_data_weight=0.25).record["adaptation"]
    assert rec["new_data_in_loss"] == {"weight": 0.25, "batch_windows": 8}  # 0.25 x 32 windows
    assert sum(n["batch_windows"] for n in rec["neighbors"]) == 24
    assert [n["loss_coefficient"] for n in rec["neighbors"]] == pytest.approx([0.75 * 0.7, 0.75 * 0.3])
    assert _tiny_adaptation(small_fleet, 0).record["adaptation"]["new_data_in_loss"] is None
    with pytest.raises(KinofleetError, match="new-data loss weight"):
        _tiny_adaptation(small_fleet, 0, new_data_weight=1.0)
