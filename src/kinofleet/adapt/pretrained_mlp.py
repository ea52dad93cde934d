"""kinofleet's own adaptation method (beyond the paper): a fleet-wide plain MLP, fine-tuned on the new vehicle.

The paper's CAR (:mod:`kinofleet.adapt.car`, ``--method paper``) adapts the highest-weight neighbour's
model without ever training on the new vehicle's data; where no neighbour has the new vehicle's
dynamics it cannot move far (docs/protocol.md §12). This method keeps CAR's mobility neighbours
and their weights (paper §III-C, docs/protocol.md §5) and changes what is adapted and how:

1. **pretraining** (:func:`pretrain`, once per fleet): fleet-wide :class:`~kinofleet.models.plain_mlp.PlainMLP`
   models on the extended state (with ``v_lat``), one conditioned on the vehicle's configuration
   ``(alpha_m, mu_f, alpha_s)`` and one on the mobility latent of its trajectories (the knowledge
   base's encoder, :class:`kinofleet.fleet.encoder_training.TrajectoryEmbedder`; each training window sees
   the standardised mean embedding of a random 3-trajectory subset of its vehicle). The condition
   is replaced by the null vector with probability ``null_prob``, so the models also work
   unconditioned. Optionally one plain MLP per fleet vehicle (the ``neighbor`` start);
2. **adaptation** (:func:`adapt`): start from the fleet model with the new vehicle's condition
   (``condition="auto"``: its configuration when known, else its latent), then fine-tune all
   parameters on batches of which half (``new_share``) are windows of the new trajectories and half
   a rehearsal of the neighbours' data, sampled in proportion to their weights (CAR's weighted
   aggregation; each neighbour under its own condition), with the 16-step rollout loss and Adam
   from 1e-3 on a half-cosine decay to 0 over 2400 steps (1200 on the quick profile's small fleet).

Every default of :class:`MethodConfig` was chosen by leave-one-vehicle-out on the training fleet
(``python -m benchmarks.lovo_method``), never on a new vehicle's test data. Why, with the numbers:
docs/decisions.md, "kinofleet's method (issue 13)", "kinofleet's fine-tuning schedule and step
count (issue 13)" and "kinofleet's method: figures moved from its docstring (issue 21)".

A knowledge base and a new vehicle's dataset in, a model out: :mod:`kinofleet.adapt.new_vehicle`.

    >>> kb = KnowledgeBase.open("kb"); fleet = FleetDataset.open(kb.fleet_path)    # doctest: +SKIP
    >>> pretrain(fleet, kb, "method-models", seed=0)                                 # doctest: +SKIP
    >>> model, record = adapt_new_vehicle(kb, "method-models", new, "new1", seed=0)   # doctest: +SKIP
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from kinofleet.adapt.group_training import Group, train_groups, train_split
from kinofleet.data.transitions import Normalization, Transitions
from kinofleet.data.windows import HORIZON
from kinofleet.errors import KinofleetError
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig, load_plain_mlp
from kinofleet.training import torch_seed, torch_threads

FLEET_MODEL = "fleet"  # sub-folder of the pretrained folder holding the fleet-wide model (latent-conditioned)
CONDITIONS = ("latent", "configuration")  # what a fleet model is conditioned on
VEHICLE_MODELS = "vehicles"  # sub-folder with one plain MLP per fleet vehicle (optional)
LATENT_MODE = "unconditional"  # encoder mode of the conditioning latent: needs trajectories only


@dataclass(frozen=True)
class PretrainConfig:
    """Settings of :func:`pretrain` (recorded in the models)."""

    width: int = 128  # hidden width of the plain MLP (two layers)
    steps: int = 1000  # fleet model: Adam steps, cosine decay
    passes: float = 0.0  # > 0: the fleet model's steps are this many passes over its windows, within [min_steps, steps]
    min_steps: int = 1000  # the least steps ``passes`` may give
    vehicle_steps: int = 500  # per-vehicle models
    batch_size: int = 128
    lr: float = 1e-3
    horizon: int = HORIZON
    null_prob: float = 0.2  # share of windows whose condition is the null vector
    subset_size: int = 3  # trajectories per conditioning subset (the few a new vehicle brings)
    subsets: int = 16  # conditioning subsets drawn per vehicle
    vehicle_models: bool = False  # also train one plain MLP per fleet vehicle (the neighbor start)
    condition: str = "latent"  # latent (trajectory embeddings) | configuration (alpha_m, mu_f, alpha_s)

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise KinofleetError(f"pretraining condition {self.condition!r}: expected one of {', '.join(CONDITIONS)}")

    def to_json(self) -> dict:
        return asdict(self)

    def fleet_steps(self, windows: int) -> int:
        """The fleet model's Adam steps for a fleet of ``windows`` training windows: ``steps``, or with
        ``passes`` that many passes over them at ``batch_size``, within ``[min_steps, steps]``."""
        if self.passes <= 0:
            return self.steps
        return int(min(self.steps, max(self.min_steps, round(self.passes * windows / self.batch_size))))


@dataclass(frozen=True)
class MethodConfig:
    """The adaptation recipe (defaults chosen by leave-one-vehicle-out, docs/results/lovo-method)."""

    start: str = "fleet"  # fleet (fleet-wide model, conditioned) | fleet-null (unconditioned) | neighbor
    new_share: float = 0.5  # share of every batch drawn from the new trajectories
    rehearsal: bool = True  # the rest from the neighbours' data, in proportion to their weights
    steps: int = 2400
    lr: float = 1e-3
    schedule: str = "cosine"  # learning rate: constant | cosine (half cosine to 0 at the last step)
    average: float = 0.0  # EMA decay of the fine-tuned weights (0: off): the result is the average
    batch_size: int = 128
    finetune: str = "all"  # all parameters | head (output layer only)
    horizon: int = HORIZON
    condition: str = "auto"  # which fleet model: latent | configuration | auto (configuration if known)

    def __post_init__(self) -> None:
        if self.condition not in (*CONDITIONS, "auto"):
            raise KinofleetError(f"method condition {self.condition!r}: expected one of {', '.join(CONDITIONS)}")
        if self.start not in ("fleet", "fleet-null", "neighbor"):
            raise KinofleetError(f"method start {self.start!r}: expected fleet, fleet-null or neighbor")
        if self.finetune not in ("all", "head"):
            raise KinofleetError(f"method finetune {self.finetune!r}: expected all or head")
        if not 0.0 < self.new_share <= 1.0:
            raise KinofleetError(f"method new_share must be in (0, 1], got {self.new_share}")
        if self.new_share < 1.0 and not self.rehearsal:
            raise KinofleetError("method new_share below 1 needs rehearsal of the neighbours' data")
        if self.schedule not in ("constant", "cosine"):
            raise KinofleetError(f"method schedule {self.schedule!r}: expected constant or cosine")
        if not 0.0 <= self.average < 1.0:
            raise KinofleetError(f"method average (an EMA decay) must be in [0, 1), got {self.average}")
        if self.steps < 0 or self.batch_size < 2 or not self.lr > 0:
            raise KinofleetError("method steps must be >= 0, batch_size >= 2 and lr positive")

    def to_json(self) -> dict:
        return asdict(self)


# --- conditioning: the mobility latent of a vehicle's trajectories --------------------------
@dataclass(frozen=True)
class LatentCondition:
    """Standardisation of trajectory-mean embeddings into conditioning vectors (fitted on the fleet)."""

    mean: np.ndarray  # (D,)
    std: np.ndarray  # (D,)
    mode: str = LATENT_MODE

    @classmethod
    def fit(cls, embeddings: np.ndarray) -> LatentCondition:
        return cls(embeddings.mean(0), np.maximum(embeddings.std(0), 1e-6))

    def vector(self, embeddings: np.ndarray) -> np.ndarray:
        """(n, D) trajectory embeddings -> (D,) conditioning vector of their vehicle."""
        return ((np.asarray(embeddings).mean(0) - self.mean) / self.std).astype(np.float32)

    def to_json(self) -> dict:
        return {"mode": self.mode, "mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> LatentCondition:
        return cls(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64), d["mode"])


def subset_conditions(
    latent: LatentCondition, embeddings: np.ndarray, subset_size: int, count: int, rng: np.random.Generator
) -> np.ndarray:
    """(count, D) conditioning vectors of random ``subset_size``-trajectory subsets of one vehicle."""
    n = len(embeddings)
    k = min(subset_size, n)
    return np.stack([latent.vector(embeddings[rng.choice(n, k, replace=False)]) for _ in range(count)])


# --- pretraining on the fleet ---------------------------------------------------------------
def fleet_condition_bank(
    embeddings: dict[str, np.ndarray], config: PretrainConfig, seed: int
) -> tuple[LatentCondition, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``(latent, subset conditions per vehicle (K, D), full-data condition per vehicle (1, D))``."""
    latent = LatentCondition.fit(np.concatenate(list(embeddings.values())))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 12]))
    bank = {n: subset_conditions(latent, z, config.subset_size, config.subsets, rng) for n, z in embeddings.items()}
    full = {n: latent.vector(z)[None] for n, z in embeddings.items()}
    return latent, bank, full


def pretrain_fleet_model(
    trajectories: dict[str, Sequence[Transitions]],
    embeddings: dict[str, np.ndarray],
    *,
    seed: int,
    config: PretrainConfig = PretrainConfig(),  # noqa: B008
    threads: int | None = 1,
) -> tuple[PlainMLP, dict]:
    """The fleet-wide conditioned model from each vehicle's (extended-state) trajectories and condition rows.

    ``embeddings[name]`` (n, D): the vehicle's trajectory embeddings (``config.condition`` latent;
    each window sees the standardised mean of a random ``subset_size`` of them) or its
    configuration as one row (``configuration``).
    """
    t0 = time.perf_counter()
    names = list(trajectories)
    latent, bank, _ = fleet_condition_bank({n: embeddings[n] for n in names}, config, seed)
    if config.condition == "configuration":  # one row per vehicle: its configuration
        latent = LatentCondition(latent.mean, latent.std, "configuration")
    flat = [t for n in names for t in trajectories[n]]
    norm = Normalization.fit(flat)
    sizes = [sum(max(0, len(t) - config.horizon + 1) for t in trajectories[n]) for n in names]
    groups = [Group(n, trajectories[n], bank[n], s) for n, s in zip(names, sizes)]
    steps = config.fleet_steps(sum(sizes))
    with torch.random.fork_rng(devices=[]), torch_threads(threads):
        torch.manual_seed(torch_seed(seed, 10))
        model = PlainMLP(PlainMLPConfig(state_dim=flat[0].states.shape[1], width=config.width,
                                        cond_dim=latent.mean.shape[0]), norm)  # fmt: skip
        curve = train_groups(model, groups, steps=steps, batch_size=config.batch_size, lr=config.lr,
                             seed=seed, horizon=config.horizon, cosine=True, null_prob=config.null_prob,
                             checkpoints=[steps])  # fmt: skip
    record = {
        "pretraining": {
            "kind": "fleet", "seed": seed, "settings": config.to_json(), "steps_run": steps, "vehicles": names,
            "trajectories": {n: len(trajectories[n]) for n in names},
            "final_train_loss": curve[-1].get("train_loss"), "wall_s": time.perf_counter() - t0,
        },
        "conditioning": latent.to_json(),
    }  # fmt: skip
    return model, record


def pretrain_vehicle_model(
    trajectories: Sequence[Transitions],
    *,
    seed: int,
    config: PretrainConfig = PretrainConfig(),  # noqa: B008
    threads: int | None = 1,
) -> tuple[PlainMLP, dict]:
    """One vehicle's unconditioned plain MLP from its own (extended-state) trajectories."""
    t0 = time.perf_counter()
    norm = Normalization.fit(trajectories)
    with torch.random.fork_rng(devices=[]), torch_threads(threads):
        torch.manual_seed(torch_seed(seed, 13))
        model = PlainMLP(PlainMLPConfig(state_dim=trajectories[0].states.shape[1], width=config.width), norm)
        curve = train_groups(model, [Group("self", trajectories, np.zeros((1, 0)), 1.0)],
                             steps=config.vehicle_steps, batch_size=config.batch_size, lr=config.lr, seed=seed,
                             horizon=config.horizon, cosine=True, checkpoints=[config.vehicle_steps])  # fmt: skip
    rec = {"kind": "vehicle", "seed": seed, "settings": config.to_json(), "trajectories": len(trajectories),
           "final_train_loss": curve[-1].get("train_loss"), "wall_s": time.perf_counter() - t0}  # fmt: skip
    return model, {"pretraining": rec}


# --- adaptation -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Neighbour:
    """A mobility neighbour for :func:`adapt`: name, weight, trajectories (extended state) and embeddings."""

    name: str
    weight: float
    trajectories: Sequence[Transitions]
    embeddings: np.ndarray | None = None  # (n, D) trajectory embeddings, for a conditioned model
    distance: float | None = None


def adapt(
    new_trajectories: Sequence[Transitions],
    neighbours: Sequence[Neighbour],
    start_model: PlainMLP,
    *,
    seed: int,
    config: MethodConfig = MethodConfig(),  # noqa: B008
    latent: LatentCondition | None = None,
    new_embeddings: np.ndarray | None = None,
    checkpoints: Sequence[int] = (),
    on_checkpoint: Callable[[int, PlainMLP], dict | None] | None = None,
    threads: int | None = 1,
    condition: np.ndarray | None = None,
    old_trajectories: Sequence[Transitions] = (),
    old_weight: float = 0.0,
) -> tuple[PlainMLP, dict]:
    """Fine-tune a copy of ``start_model`` to the vehicle of ``new_trajectories`` (see the module doc).

    A conditioned ``start_model`` (the fleet model) needs ``latent`` and ``new_embeddings`` (the
    new trajectories' embeddings) unless ``config.start`` is ``fleet-null``; rehearsed neighbours
    are then conditioned on their own ``embeddings``. ``checkpoints``/``on_checkpoint`` record a
    held-out curve (leave-one-vehicle-out). Deterministic for a ``seed`` and thread count; the
    caller's torch RNG is untouched. Returns ``(adapted model, record)``.

    An update of an adapted model (``kinofleet adapt --from``, :mod:`kinofleet.adapt.update`) gives
    its ``condition`` (C,) as is (instead of ``new_embeddings``) and the vehicle's earlier
    ``old_trajectories``: the vehicle's share of each batch (``config.new_share``) is then split
    new : old = 1 : ``old_weight`` (0: the new trajectories alone).
    """
    t0 = time.perf_counter()
    plan = _plan(new_trajectories, neighbours, start_model, config, latent, new_embeddings, condition,
                 old_trajectories, old_weight)  # fmt: skip
    with torch.random.fork_rng(devices=[]), torch_threads(threads):
        model = copy.deepcopy(start_model)
        model.set_condition(plan.condition[0])
        params = model.head_parameters() if config.finetune == "head" else None
        curve = train_groups(model, plan.groups, steps=config.steps, batch_size=config.batch_size, lr=config.lr,
                             seed=seed, horizon=config.horizon, cosine=config.schedule == "cosine", params=params,
                             average=config.average, checkpoints=checkpoints, on_checkpoint=on_checkpoint)  # fmt: skip
    return model, plan.record(seed, config, neighbours, curve, time.perf_counter() - t0)


def adapt_together(
    new_sets: Sequence[tuple[Sequence[Transitions], np.ndarray | None]],
    neighbours: Sequence[Neighbour],
    start_model: PlainMLP | Sequence[PlainMLP],
    *,
    seed: int,
    config: MethodConfig = MethodConfig(),  # noqa: B008
    latent: LatentCondition | None = None,
    threads: int | None = 1,
    condition: np.ndarray | None = None,
    old_trajectories: Sequence[Transitions] = (),
    old_weight: float = 0.0,
) -> list[tuple[PlainMLP, dict]]:
    """:func:`adapt` to each ``(new trajectories, their embeddings)`` of ``new_sets`` (e.g. all trajectories
    and the leave-one-out folds of an estimate), trained together
    (:func:`~kinofleet.adapt.group_training.train_together`): each model and record as :func:`adapt`
    gives them one by one, in one batched run (its wall time in every record). ``start_model``: one
    for all, or one per set (of one architecture); ``threads``: the sets split over that many threads,
    each stack on one torch thread (:func:`~kinofleet.adapt.group_training.train_split`: the same
    models on any count; None: one stack on torch's threads as they are); the other arguments as
    :func:`adapt`'s, the same for every set."""
    t0 = time.perf_counter()
    starts = [start_model] * len(new_sets) if isinstance(start_model, PlainMLP) else list(start_model)
    if len(starts) != len(new_sets):
        raise ValueError("adapt_together needs one start model, or one per set")
    plans = [_plan(t, neighbours, st, config, latent, z, condition, old_trajectories, old_weight)
             for (t, z), st in zip(new_sets, starts)]  # fmt: skip
    with torch.random.fork_rng(devices=[]):
        models = [copy.deepcopy(st) for st in starts]
        for m, p in zip(models, plans):
            m.set_condition(p.condition[0])
        head = starts[0].head_parameter_names() if config.finetune == "head" else None
        curves = train_split(models, [p.groups for p in plans], threads=threads, steps=config.steps,
                             batch_size=config.batch_size, lr=config.lr, seeds=[seed] * len(plans),
                             horizon=config.horizon, cosine=config.schedule == "cosine", trainable=head,
                             average=config.average)  # fmt: skip
    wall = time.perf_counter() - t0
    return [(m, p.record(seed, config, neighbours, c, wall)) for m, p, c in zip(models, plans, curves)]


@dataclass(frozen=True)
class _Plan:
    """What one adaptation trains on: its batch groups, the new vehicle's condition (1, C) and the
    neighbours' normalised weights."""

    groups: list[Group]
    condition: np.ndarray
    conditioned: bool
    weights: np.ndarray
    new_count: int

    def record(self, seed: int, config: MethodConfig, neighbours: Sequence[Neighbour], curve: list, wall: float):
        return {
            "adaptation": {
                "method": "kinofleet (fleet-wide plain MLP, fine-tuned with rehearsal)",
                "seed": seed,
                "settings": config.to_json(),
                "conditioned": self.conditioned,
                "condition": self.condition[0].tolist(),
                "new_trajectories": self.new_count,
                "groups": [{"name": g.name, "batch_share": g.share} for g in self.groups],
                "neighbors": [
                    {"name": n.name, "weight": float(w), "distance": n.distance}
                    for n, w in zip(neighbours, self.weights)
                ],
                "wall_s": wall,
                "curve": curve,
            }
        }


def _plan(new_trajectories, neighbours, start_model, config, latent, new_embeddings, condition, old_trajectories,
          old_weight) -> _Plan:  # fmt: skip
    """The batch groups of one :func:`adapt` (arguments as there), checked."""
    new_trajectories, neighbours = list(new_trajectories), list(neighbours)
    if not new_trajectories:
        raise KinofleetError("adaptation needs at least one trajectory of the new vehicle")
    if config.rehearsal and not neighbours:
        raise KinofleetError("rehearsal needs at least one mobility neighbour")
    c_dim = start_model.config.cond_dim
    conditioned = c_dim > 0 and config.start != "fleet-null"
    if conditioned and (latent is None or (new_embeddings is None and condition is None)):
        raise KinofleetError("a conditioned start model needs the latent standardisation and the new embeddings")
    if not (math.isfinite(old_weight) and old_weight >= 0.0):
        raise KinofleetError(f"the old data's weight must be non-negative, got {old_weight}")
    null = np.zeros((1, c_dim), dtype=np.float32)
    if condition is not None:  # (1, C): the condition of the model being updated
        cond_new = np.asarray(condition, dtype=np.float32).reshape(1, -1)
    else:
        cond_new = latent.vector(new_embeddings)[None] if conditioned else null
    old_trajectories = list(old_trajectories) if old_weight > 0 else []
    new_part = config.new_share / (1.0 + old_weight) if old_trajectories else config.new_share
    groups = [Group("new", new_trajectories, cond_new, new_part)]
    if old_trajectories:  # the same vehicle's earlier data, under the same condition
        groups.append(Group("old", old_trajectories, cond_new, config.new_share - new_part))
    weights = np.array([n.weight for n in neighbours], dtype=np.float64)
    if config.rehearsal and config.new_share < 1.0:
        if not (np.isfinite(weights).all() and (weights > 0).all()):
            raise KinofleetError(f"neighbour weights must be positive, got {weights.tolist()}")
        weights = weights / weights.sum()
        for n, w in zip(neighbours, weights):
            if conditioned and n.embeddings is None:
                raise KinofleetError(f"neighbour {n.name!r} has no embeddings for the conditioned model")
            c = latent.vector(n.embeddings)[None] if conditioned else null
            groups.append(Group(n.name, n.trajectories, c, (1.0 - config.new_share) * float(w)))
    return _Plan(groups, cond_new, conditioned, weights, len(new_trajectories))


def train_from_scratch(
    new_trajectories: Sequence[Transitions],
    *,
    seed: int,
    config: MethodConfig = MethodConfig(),  # noqa: B008
    width: int = PretrainConfig.width,
    threads: int | None = 1,
) -> tuple[PlainMLP, dict]:
    """The method's recipe without the fleet: a new, unconditioned plain MLP (normalised on the new
    trajectories) trained on them alone with ``config``'s steps, batch, learning rate and schedule.

    The fleet-free candidate that ``kinofleet adapt`` weighs against the fine-tuned fleet model for
    an out-of-distribution vehicle (:mod:`kinofleet.methods.kinofleet`). Deterministic for a ``seed``.
    """
    return train_from_scratch_together([new_trajectories], seed=seed, config=config, width=width, threads=threads)[0]


def train_from_scratch_together(
    new_sets: Sequence[Sequence[Transitions]],
    *,
    seed: int,
    config: MethodConfig = MethodConfig(),  # noqa: B008
    width: int = PretrainConfig.width,
    threads: int | None = 1,
) -> list[tuple[PlainMLP, dict]]:
    """:func:`train_from_scratch` on each set of ``new_sets`` (e.g. an estimate's folds), trained together."""
    new_sets = [list(t) for t in new_sets]
    if not all(new_sets):
        raise KinofleetError("training from scratch needs at least one trajectory of the new vehicle")
    starts = []
    for trajs in new_sets:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(torch_seed(seed, 14))
            starts.append(PlainMLP(PlainMLPConfig(state_dim=trajs[0].states.shape[1], width=width),
                                   Normalization.fit(trajs)))  # fmt: skip
    recipe = replace(config, start="fleet-null", new_share=1.0, rehearsal=False, condition="latent", finetune="all")
    out = adapt_together([(t, None) for t in new_sets], [], starts, seed=seed, config=recipe, threads=threads)
    for _, record in out:
        record["adaptation"]["method"] = "plain MLP from scratch on the new trajectories alone (no fleet)"
    return out


# --- folders: what the CLI calls ------------------------------------------------------------
def fleet_model_folder(condition: str) -> str:
    """Sub-folder of a :func:`pretrain` folder with the fleet model conditioned on ``condition``."""
    return FLEET_MODEL if condition == "latent" else f"{FLEET_MODEL}-{condition}"


def configuration_rows(kb, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Each fleet vehicle's configuration as a (1, 3) row (the ``configuration`` condition)."""
    rows = {}
    for n in names:
        c = kb.vehicle_configuration(n)
        if c is None:
            raise KinofleetError(f"{kb.root}: fleet vehicle {n!r} has no configuration to condition on")
        rows[n] = np.asarray(c, dtype=np.float64)[None]
    return rows


def kb_embeddings(kb) -> dict[str, np.ndarray]:
    """Per-vehicle trajectory embeddings (n, D) of the knowledge base's fleet in :data:`LATENT_MODE`."""
    arrays = kb.embeddings()
    z, owner = arrays[LATENT_MODE], arrays["vehicle"]
    return {name: z[owner == i].astype(np.float64) for i, name in enumerate(kb.fleet_vehicles)}


def pretrain(
    fleet,
    kb,
    out_dir: str | Path,
    *,
    seed: int,
    config: PretrainConfig = PretrainConfig(),  # noqa: B008
    threads: int | None = 1,
) -> Path:
    """Train the fleet-wide models (and per-vehicle models) of ``fleet`` into ``out_dir``.

    ``fleet/``: conditioned on the mobility latent (always); ``fleet-configuration/``: conditioned
    on the configuration (when every fleet vehicle has one); ``vehicles/NAME/`` with
    ``config.vehicle_models``. ``config.condition`` is ignored (both are trained).
    """
    out_dir = Path(out_dir)
    trajs = {n: fleet.transitions(n, extended=True) for n in fleet.names}
    emb = kb_embeddings(kb)
    missing = [n for n in fleet.names if n not in emb]
    if missing:
        raise KinofleetError(f"{kb.root}: no embeddings of fleet vehicle(s) {', '.join(missing)}")
    jobs = [("latent", emb)]
    if all(kb.vehicle_configuration(n) is not None for n in fleet.names):
        jobs.append(("configuration", configuration_rows(kb, fleet.names)))
    for condition, rows in jobs:
        cfg = replace(config, condition=condition)
        model, rec = pretrain_fleet_model(trajs, rows, seed=seed, config=cfg, threads=threads)
        model.save(out_dir / fleet_model_folder(condition), record=rec)
    if config.vehicle_models:
        for n in fleet.names:
            m, r = pretrain_vehicle_model(trajs[n], seed=seed, config=config, threads=threads)
            m.save(out_dir / VEHICLE_MODELS / n, record={**r, "vehicle": n})
    return out_dir


def load_pretrained(folder: str | Path, condition: str = "latent") -> tuple[PlainMLP, LatentCondition]:
    """The fleet model of a :func:`pretrain` folder conditioned on ``condition``, and its standardisation."""
    model, meta = load_plain_mlp(Path(folder) / fleet_model_folder(condition))
    try:
        latent = LatentCondition.from_json(meta["conditioning"])
    except (KeyError, TypeError, ValueError) as e:
        raise KinofleetError(
            f"{Path(folder) / fleet_model_folder(condition) / 'config.json'}: field 'conditioning' is malformed ({e})"
        ) from None
    return model, latent
