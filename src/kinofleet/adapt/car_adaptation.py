"""Rapid kinodynamics adaptation: CAR's third phase (paper §III-D, §IV-C; docs/protocol.md §7).

Given the new vehicle's mobility neighbours ``v_i`` with weights ``w_i`` (paper §III-C) and its
few trajectories ``D_new``, :func:`adapt` trains the new vehicle's kinodynamics model with

1. **weighted dataset aggregation (WD)** — :func:`aggregate`: from each neighbour's dataset a
   seeded random subset of trajectories whose size is proportional to its weight: the largest such
   aggregate that every neighbour's dataset can fill (the highest-weight neighbour gives all its
   trajectories, neighbour ``i`` a share ``w_i / w_1`` of that count). Each step draws one
   mini-batch per neighbour from its subset, sized by the neighbour's share of ``D_agg``;
2. **weighted loss (WL)** — ``L_train = sum_i w_i L_i`` with ``L_i`` the rollout MSE of neighbour
   ``i``'s mini-batch (:class:`WeightedBatchSampler` turns it into one per-window weight vector, so
   the mini-batches share one rollout);
3. **gradient regulation (GR)** — :class:`GradientProjector`, in the manner of Gradient Episodic
   Memory (Lopez-Paz & Ranzato 2017): one constraint gradient per new-vehicle trajectory (the
   gradient of its rollout loss), refreshed every 100 steps; a training gradient ``g`` that has a
   negative dot product with any constraint is replaced by the closest gradient that has none,
   ``min ||g~ - g||² s.t. G g~ >= 0``, through its dual, a non-negative least-squares problem
   (``scipy.optimize.nnls``).

The model starts from the highest-weight neighbour's model (warm start; keeping its
normalisation) or from scratch (``warm_start=False``), and trains 2000 steps with Adam from 1e-3
on a cosine decay (why these steps, schedule and batch: docs/decisions.md, 'Adaptation (paper
§III-D, docs/protocol.md §7)'). Each component can be switched off for the ablations of paper
Table III: MN (every fleet vehicle, uniform weights: :func:`uniform_neighbors`), WD (uniform
aggregation), WL (unweighted loss ``sum_i L_i / K``), GR (no projection). As in the paper,
``D_new`` is not a training target by default: it gives the constraints and, at each refresh,
the loss by which the best parameters are kept (``select_best``); ``new_data_weight > 0`` (beyond
the paper) adds it as one more mini-batch of the weighted loss.

    >>> neighbours = [NeighborData("train3", 0.7, fleet.transitions("train3")),
    ...               NeighborData("train5", 0.3, fleet.transitions("train5"))]     # doctest: +SKIP
    >>> result = adapt(neighbours, new.transitions("new1", [0, 1, 2]), seed=0,
    ...                initial_model=KinodynamicsModel.load(kb.model_dir("train3")))  # doctest: +SKIP
    >>> result.model.save("car-new1", record=result.record)                          # doctest: +SKIP
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from kinofleet.adapt.config import DEFAULT_BATCH, DEFAULT_STEPS, AdaptationConfig  # noqa: F401  (re-exported)
from kinofleet.adapt.gem import FlatAdam, GradientProjector
from kinofleet.data.transitions import Normalization, Transitions
from kinofleet.data.windows import WindowStore
from kinofleet.errors import KinofleetError
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel, rollout_sample_losses
from kinofleet.training import Evaluation, FitSettings, Task, cosine_schedule, fit, torch_seed


@dataclass(frozen=True)
class NeighborData:
    """One mobility neighbour: its name, weight (and distance) and its dataset's trajectories."""

    name: str
    weight: float
    trajectories: Sequence[Transitions]
    distance: float | None = None


@dataclass(frozen=True)
class AdaptationResult:
    model: KinodynamicsModel
    record: dict  # stored under "adaptation" in config.json


def uniform_neighbors(names: Sequence[str]) -> list[tuple[str, float]]:
    """The w/o-MN ablation: every fleet vehicle a neighbour with weight 1/K (fleet order)."""
    return [(n, 1.0 / len(names)) for n in names]


# --- weighted dataset aggregation -----------------------------------------------------------
def largest_remainder(total: int, shares: Sequence[float], minimum: int = 0) -> np.ndarray:
    """Integers summing to ``total``, proportional to ``shares`` (Hamilton's method); parts below
    ``minimum`` are raised to it, one unit at a time from the largest part."""
    shares = np.asarray(shares, dtype=np.float64)
    if total < minimum * len(shares):
        raise ValueError(f"cannot give {len(shares)} parts at least {minimum} each out of {total}")
    exact = shares / shares.sum() * total
    counts = np.floor(exact).astype(np.int64)
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[: total - counts.sum()]] += 1
    for i in np.flatnonzero(counts < minimum):
        while counts[i] < minimum:
            counts[int(np.argmax(counts))] -= 1
            counts[i] += 1
    return counts


def aggregation_counts(sizes: Sequence[int], weights: Sequence[float]) -> np.ndarray:
    """Trajectories taken from each neighbour: proportional to ``weights``, as many as fit.

    The aggregate size is ``T = min_i |D_i| / w_i`` (weights normalised): the largest one whose
    proportional shares every dataset can fill; ``n_i = round(w_i T)``, at least one. The
    highest-weight neighbour of equally sized datasets contributes all its trajectories.
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    total = float(np.min(sizes / w))  # the neighbour with the smallest |D_i| / w_i gives all its data
    return np.clip(np.round(w * total).astype(np.int64), 1, sizes)


def aggregate(sizes: Sequence[int], weights: Sequence[float], rng: np.random.Generator) -> list[np.ndarray]:
    """Weighted dataset aggregation (paper §III-D): the sorted trajectory indices drawn from each
    neighbour's dataset (without replacement, seeded), in numbers from :func:`aggregation_counts`."""
    counts = aggregation_counts(sizes, weights)
    return [np.sort(rng.choice(int(n), size=int(c), replace=False)) for n, c in zip(sizes, counts)]


class WeightedBatchSampler:
    """One mini-batch per neighbour per step, and the per-window weights of the weighted loss.

    Neighbour ``i`` owns windows ``[lo_i, hi_i)`` of the aggregated :class:`WindowStore`; each step
    draws ``b_i`` of them uniformly (with replacement). The loss ``sum_i c_i · mean_{j in batch i}
    l_j`` is the dot product of the per-window losses with ``weights`` (B,), ``c_i / b_i`` per
    window of neighbour ``i``. Index tensors are preallocated: one ``rand`` per step.
    """

    def __init__(
        self, ranges: Sequence[tuple[int, int]], batch_counts: Sequence[int], loss_coefs: Sequence[float], gen
    ) -> None:
        lo = np.concatenate([np.full(b, r[0]) for r, b in zip(ranges, batch_counts)])
        n = np.concatenate([np.full(b, r[1] - r[0]) for r, b in zip(ranges, batch_counts)])
        w = np.concatenate([np.full(b, c / b) for c, b in zip(loss_coefs, batch_counts)])
        self.lo = torch.as_tensor(lo, dtype=torch.int64)  # (B,)
        self.n = torch.as_tensor(n, dtype=torch.float64)  # (B,)
        self.weights = torch.as_tensor(w, dtype=torch.float32)  # (B,)
        self.batch_counts = list(int(b) for b in batch_counts)
        self.gen = gen
        self._u = torch.empty(len(lo), dtype=torch.float64)

    def sample(self) -> Tensor:
        """(B,) window indices: ``b_i`` uniform draws from neighbour ``i``'s range, neighbour after neighbour."""
        self._u.uniform_(generator=self.gen)
        return self.lo + (self._u * self.n).long()


def weighted_loss(sample_losses: Tensor, weights: Tensor) -> Tensor:
    """``sum_i c_i L_i`` from per-window losses (B,) and :attr:`WeightedBatchSampler.weights` (B,)."""
    return sample_losses @ weights


# --- adaptation -----------------------------------------------------------------------------
def _per_trajectory_losses(model: KinodynamicsModel, store: WindowStore, n_traj: int) -> Tensor:
    """Rollout loss of each trajectory (mean over its windows) of ``store``: (K,), with grad."""
    losses = rollout_sample_losses(model, *store.gather(torch.arange(len(store))))  # (W,)
    sums = torch.zeros(n_traj, dtype=losses.dtype).index_add(0, store.window_traj, losses)
    counts = torch.bincount(store.window_traj, minlength=n_traj).clamp(min=1)
    return sums / counts


def constraint_gradients(model: KinodynamicsModel, store: WindowStore, n_traj: int) -> tuple[Tensor, Tensor]:
    """One gradient per new-vehicle trajectory, ``(G (K, P), losses (K,))``, of the model in eval mode.

    Eval mode (BatchNorm running statistics, no dropout) is the model as it will be used, so the
    constraint is "do not increase the loss of the deployed model on D_new"; the model's mode and
    BatchNorm statistics are left unchanged.
    """
    was = model.training
    model.eval()
    params = [p for p in model.parameters() if p.requires_grad]
    try:
        with torch.enable_grad():
            losses = _per_trajectory_losses(model, store, n_traj)
            rows = []
            for k in range(n_traj):
                grads = torch.autograd.grad(losses[k], params, retain_graph=k < n_traj - 1)
                rows.append(torch.cat([g.reshape(-1) for g in grads]))
    finally:
        model.train(was)
    return torch.stack(rows), losses.detach()


@torch.no_grad()
def new_data_losses(model: KinodynamicsModel, store: WindowStore, n_traj: int) -> Tensor:
    was = model.training
    model.eval()
    try:
        return _per_trajectory_losses(model, store, n_traj)
    finally:
        model.train(was)


def adapt(
    neighbors: Sequence[NeighborData],
    new_trajectories: Sequence[Transitions],
    *,
    seed: int,
    config: AdaptationConfig = AdaptationConfig(),  # noqa: B008
    initial_model: KinodynamicsModel | None = None,
    model_config: KinodynamicsConfig | None = None,
    progress: Callable[[int], None] | None = None,
    threads: int | None = 1,
    on_checkpoint: Callable[[int, KinodynamicsModel], dict | None] | None = None,
) -> AdaptationResult:
    """Adapt a kinodynamics model to a new vehicle from its neighbours' data (paper §III-D).

    ``neighbors`` are sorted or not; the warm start uses ``initial_model`` (the highest-weight
    neighbour's model, chosen by the caller) unless ``config.warm_start`` is False, in which case a
    new model (``model_config``, default the paper's architecture for the data's state kind) is
    initialised with normalisation fitted on the aggregated data. ``new_trajectories`` (the few
    trajectories of the new vehicle, one constraint each) must be of the same state kind.
    Runs on ``threads`` torch threads (:func:`kinofleet.training.torch_threads`); deterministic for a
    given ``seed`` and thread count; the caller's global torch RNG is untouched. ``progress(n)``
    gets step counts; ``on_checkpoint(step, model)`` (research hook, e.g. a held-out score for a
    leave-one-vehicle-out curve) is called at every refresh point and what it returns is added to
    that point of the recorded curve.
    """
    t0 = time.perf_counter()
    neighbors = list(neighbors)
    new_trajectories = list(new_trajectories)
    _check_inputs(neighbors, new_trajectories, config, initial_model)
    k_nb = len(neighbors)
    weights = np.array([n.weight for n in neighbors], dtype=np.float64)
    weights = weights / weights.sum()
    uniform = np.full(k_nb, 1.0 / k_nb)

    # 1. weighted dataset aggregation; D_new is one more group, after the neighbours, if in the loss
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    sizes = [len(n.trajectories) for n in neighbors]
    chosen = aggregate(sizes, weights if config.weighted_aggregation else uniform, rng)
    agg = [[n.trajectories[i] for i in idx] for n, idx in zip(neighbors, chosen)]
    lam = config.new_data_weight
    groups = agg + [new_trajectories] if lam > 0 else agg
    flat_agg = [t for group in agg for t in group]
    norm = initial_model.normalization if config.warm_start else Normalization.fit(flat_agg)
    store = WindowStore.build([t for g in groups for t in g], norm, config.horizon)
    ranges = _group_ranges(store, [len(g) for g in groups])
    if any(hi <= lo for lo, hi in ranges[:k_nb]):
        empty = [n.name for n, (lo, hi) in zip(neighbors, ranges) if hi <= lo]
        raise KinofleetError(f"neighbour(s) {', '.join(empty)} have no {config.horizon}-step window in their data")
    if config.batch_size < len(groups):
        raise KinofleetError(f"--batch {config.batch_size} is smaller than the {len(groups)} mini-batches of a step")

    # 2. weighted loss: each group's mini-batch size and loss coefficient
    coefs = weights if config.weighted_loss else uniform
    batch_counts, loss_coefs = _batch_plan(config.batch_size, [hi - lo for lo, hi in ranges[:k_nb]], coefs, lam)

    # 3. gradient regulation: the new vehicle's trajectories, one constraint each
    new_store = WindowStore.build(new_trajectories, norm, config.horizon)
    projector = GradientProjector() if config.gradient_regulation else None

    def build(gen: torch.Generator) -> Task:
        if config.warm_start:
            model = copy.deepcopy(initial_model)
        else:  # initial weights from the seeded RNG
            state_dim = new_trajectories[0].states.shape[1]
            model = KinodynamicsModel(model_config or KinodynamicsConfig(state_dim=state_dim), norm)
        model.train()
        sampler = WeightedBatchSampler(ranges, batch_counts, loss_coefs, gen)

        def loss() -> Tensor:
            return weighted_loss(rollout_sample_losses(model, *store.gather(sampler.sample())), sampler.weights)

        refresh = RefreshPoint(model, new_store, len(new_trajectories), projector, config.steps, on_checkpoint)
        if config.projection == "update":  # GR acts on Adam's step
            opt = FlatAdam(model, config.lr, projector=projector)
            return Task(model, opt, refresh, loss=loss, grad=opt.grad)
        opt = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)
        return Task(model, opt, refresh, loss=loss, transform=None if projector is None else projector.project_)

    settings = FitSettings(
        steps=config.steps, eval_every=config.refresh_every, seed=torch_seed(seed, 3), batch_seed=torch_seed(seed, 4),
        threads=threads, schedule=cosine_schedule(config.lr, config.steps) if config.lr_schedule == "cosine" else None,
        evaluate_start=True, patience=config.patience, keep_best=config.select_best,
    )  # fmt: skip
    fitted = fit(build, settings, progress=progress)
    model, best, steps_run = fitted.module, fitted.best, fitted.steps_run
    model.eval()
    record = {
        "adaptation": {
            "method": "CAR (paper §III-D)",
            "seed": seed,
            "settings": config.to_json(),
            "ablations": {
                "WD": config.weighted_aggregation,
                "WL": config.weighted_loss,
                "GR": config.gradient_regulation,
                "warm_start": config.warm_start,
            },
            "warm_start_from": neighbors[int(np.argmax(weights))].name if config.warm_start else None,
            "neighbors": [
                {
                    "name": n.name,
                    "distance": n.distance,
                    "weight": float(w),
                    "loss_coefficient": float(c) * (1 - lam),
                    "trajectories_aggregated": [int(i) for i in idx],
                    "batch_windows": int(b),
                }
                for n, w, c, idx, b in zip(neighbors, weights, coefs, chosen, batch_counts)
            ],
            "new_trajectories": len(new_trajectories),
            "new_data_in_loss": None if lam == 0 else {"weight": lam, "batch_windows": int(batch_counts[-1])},
            "steps_run": steps_run,
            "best_step": best.step if config.select_best else steps_run,
            "best_new_loss": best.value,
            "projections": None
            if projector is None
            else {"checked": projector.checked, "projected": projector.projected},
            "wall_s": time.perf_counter() - t0,
            "curve": fitted.curve,
        }
    }
    return AdaptationResult(model, record)


def _group_ranges(store: WindowStore, group_sizes: Sequence[int]) -> list[tuple[int, int]]:
    """Window range ``[lo, hi)`` of each group of the store (its trajectories concatenated group by group)."""
    k = len(group_sizes)
    owner = np.repeat(np.arange(k), group_sizes)[store.window_traj.numpy()]
    bounds = np.searchsorted(owner, np.arange(k + 1))
    return [(int(bounds[i]), int(bounds[i + 1])) for i in range(k)]


def _batch_plan(batch_size: int, shares: Sequence[int], coefs: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Windows per mini-batch (by the neighbours' window ``shares``, at least one each) and loss
    coefficients; with ``lam > 0`` the neighbours share ``1 - lam`` of both and D_new the rest."""
    shares = np.asarray(shares, dtype=np.float64)
    if lam == 0:
        return largest_remainder(batch_size, shares, minimum=1), coefs
    n_new = min(batch_size - len(shares), max(1, round(lam * batch_size)))
    counts = np.append(largest_remainder(batch_size - n_new, shares, minimum=1), n_new)
    return counts, np.append((1 - lam) * coefs, lam)


class RefreshPoint:
    """CAR's evaluation every ``refresh_every`` steps (paper §III-D), as :func:`kinofleet.training.fit` calls it.

    Measures the loss of each new-vehicle trajectory (eval mode), the score by which the best
    parameters are kept, and, with gradient regulation, refreshes the projector's constraints
    with their gradients (not at the last step: no step follows). The curve point also records
    the mean training loss and the share of projected steps since the previous refresh, and what
    ``on_checkpoint(step, model)`` returns (run under a forked RNG: it cannot disturb dropout).
    """

    def __init__(self, model, new_store, n_new, projector, steps, on_checkpoint) -> None:
        self.model, self.new_store, self.n_new, self.projector = model, new_store, n_new, projector
        self.steps, self.on_checkpoint = steps, on_checkpoint
        self.projected = 0  # the projector's count at the previous refresh

    def __call__(self, step: int, losses: list[float]) -> Evaluation:
        model, projector = self.model, self.projector
        if projector is not None and step < self.steps:
            G, per_traj = constraint_gradients(model, self.new_store, self.n_new)
            projector.set_constraints(G)
        else:
            per_traj = new_data_losses(model, self.new_store, self.n_new)
        new_loss = float(per_traj.mean())
        point = {"step": step, "new_loss": new_loss, "new_losses": [float(x) for x in per_traj]}
        if losses:
            done = 0 if projector is None else projector.projected
            point["train_loss"] = sum(losses) / len(losses)
            point["projected_fraction"] = (done - self.projected) / len(losses)
            self.projected = done
        if self.on_checkpoint is not None:
            with torch.random.fork_rng(devices=[]):
                point.update(self.on_checkpoint(step, model) or {})
        model.train()
        return Evaluation(point, new_loss)


def _check_inputs(neighbors, new_trajectories, config: AdaptationConfig, initial_model) -> None:
    if not neighbors:
        raise KinofleetError("adaptation needs at least one mobility neighbour")
    if not new_trajectories:
        raise KinofleetError("adaptation needs at least one trajectory of the new vehicle")
    for n in neighbors:
        if not (math.isfinite(n.weight) and n.weight > 0):
            raise KinofleetError(f"neighbour {n.name!r}: weight must be a positive number, got {n.weight}")
        if not n.trajectories:
            raise KinofleetError(f"neighbour {n.name!r} has no trajectories")
    if config.steps < 1 or config.batch_size < 1 or config.refresh_every < 1:
        raise KinofleetError("--steps, --batch and the refresh interval must be positive")
    if not 0.0 <= config.new_data_weight < 1.0:
        raise KinofleetError(f"new-data loss weight must be in [0, 1), got {config.new_data_weight}")
    if config.projection not in ("gradient", "update"):
        raise KinofleetError(f"projection {config.projection!r}: expected gradient or update")
    if config.lr_schedule not in ("constant", "cosine"):
        raise KinofleetError(f"learning-rate schedule {config.lr_schedule!r}: expected constant or cosine")
    dims = {t.states.shape[1] for n in neighbors for t in n.trajectories} | {
        t.states.shape[1] for t in new_trajectories
    }
    if len(dims) != 1:
        raise KinofleetError("neighbour and new-vehicle trajectories mix paper and extended states")
    if config.warm_start:
        if initial_model is None:
            raise KinofleetError("a warm start needs the highest-weight neighbour's model (or use a cold start)")
        if initial_model.config.state_dim not in dims:
            raise KinofleetError(
                f"the warm-start model uses the {initial_model.config.state_kind} state; the data has "
                f"{dims.pop()} state features"
            )
