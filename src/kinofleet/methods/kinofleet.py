"""kinofleet's own method, the default of ``kinofleet adapt`` (beyond the paper; docs/adaptation.md).

A fleet-wide plain MLP on the extended state, conditioned on the vehicle (its configuration where
known, else the mobility latent of its trajectories), pretrained once per knowledge base; for a new
vehicle it starts from the fleet model with the new vehicle's condition and fine-tunes on the few
new trajectories, rehearsing CAR's mobility neighbours' data in proportion to their weights
(:mod:`kinofleet.adapt.pretrained_mlp`). Every default was chosen by leave-one-vehicle-out on the
training fleet (docs/results/lovo-method/results.md); why: docs/decisions.md, "kinofleet's method (issue 13)".
"""

from __future__ import annotations

import hashlib
import math
import shutil
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinofleet.adapt.new_vehicle import adapt_new_vehicle
from kinofleet.adapt.pretrained_mlp import (
    MethodConfig,
    PretrainConfig,
    fleet_model_folder,
    pretrain,
    train_from_scratch_together,
)
from kinofleet.adapt.update import DEFAULT_OLD_WEIGHT, recorded_recipe, update_model
from kinofleet.baselines.bicycle_fit import fit_bicycle
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import CONFIG_FILE, read_json_or_empty, temp_dir_for
from kinofleet.errors import KinofleetError
from kinofleet.fleet import ood
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import (
    ErrorEstimate,
    fitted_beforehand,
    fitted_with_estimate,
    leave_one_out,
    leave_one_out_sets,
)
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle, Pretraining, check_model_out, write_folder
from kinofleet.models import spread
from kinofleet.models.bicycle import FORMAT as BICYCLE_FORMAT
from kinofleet.models.plain_mlp import FORMAT, PlainMLP, load_plain_mlp
from kinofleet.training import check_threads

name = "kinofleet"
formats = (FORMAT, BICYCLE_FORMAT)  # a bicycle folder when it wins out of distribution
PRETRAINED = "kinofleet"  # the pretraining folder inside a knowledge base (made on first use)
QUICK_STEPS = 1200  # the quick profile's adaptation steps (its fleet has 10 trajectories a vehicle)
# the predictive spread's (blend, scale) for each kind of written model, each chosen by leave-one-vehicle-out
# on the training fleet (python -m benchmarks.spread_rules; docs/decisions.md, "Predictive spread")
SPREAD_RULES = {"fleet": (spread.BLEND, spread.SCALE), "scratch": (1.0, 2.0), "bicycle": (0.8, 1.0)}


def _record_spread(record: dict, members: list, new: NewVehicle, model) -> None:
    """The predictive spread of ``model`` from its estimate's fold models (``members``), into ``record``,
    with the rule of the kind of model it is (:data:`SPREAD_RULES`)."""
    if "estimate" in record and len(members) >= 2:
        blend, scale = SPREAD_RULES[(record.get("choice") or {}).get("chosen", "fleet")]
        tables = spread.from_folds(
            members, new.transitions(extended=True), record["estimate"], model=model, blend=blend, scale=scale
        )
        record["spread"] = tables.to_json()


def _pretrain_kb(kb_dir: Path, out_dir: Path, *, profile: str, seed: int, progress=None) -> dict:
    """The fleet-wide models of the knowledge base ``kb_dir`` (its fleet and embeddings) into ``out_dir``."""
    kb = KnowledgeBase.open(kb_dir)
    pretrain(FleetDataset.open(kb.fleet_path), kb, out_dir, seed=seed, config=PROFILES[profile])
    if progress is not None:
        progress(PROFILES[profile].steps)
    steps = (
        read_json_or_empty(Path(out_dir) / fleet_model_folder("latent") / CONFIG_FILE)
        .get("pretraining", {})
        .get("steps_run")
    )
    return {"training": {"steps_run": steps, "profile": profile, "seed": seed}}


# pre-training budgets, chosen by leave-one-vehicle-out on the training fleet (docs/decisions.md): 1,000 steps
# on the quick profile's fleet (10 trajectories a vehicle: about 4 passes over its windows), 5,000 on the paper
# profile's (400 a vehicle: half a pass; 20,000 were better on held-out training vehicles but worse on the
# out-of-distribution new vehicles, not adopted). `kinofleet adapt`'s first-use pretraining ("fleet") takes 2
# passes over whatever fleet it has, within those two budgets.
PROFILES = {
    "quick": PretrainConfig(),
    "paper": PretrainConfig(steps=5000),
    "fleet": PretrainConfig(steps=5000, passes=2.0, min_steps=1000),
}
# adaptation recipes, chosen the same way (docs/decisions.md): `MethodConfig()` is the paper size's and
# `kinofleet adapt`'s default; a reproduce cell runs its profile's (the recipe is in the cell's key)
ADAPTATION = {"quick": MethodConfig(steps=QUICK_STEPS), "paper": MethodConfig()}
pretraining = Pretraining(
    label="kinofleet fleet models",
    profiles=PROFILES,
    steps=lambda profile: PROFILES[profile].steps,
    run=_pretrain_kb,
    inputs="kb",
)


@dataclass(frozen=True)
class Settings:
    config: MethodConfig = MethodConfig()  # noqa: RUF009 (frozen)
    force: bool = False  # out of distribution: fine-tune from the fleet anyway (no fleet-free candidates)
    strict: bool = False  # out of distribution: refuse (OutOfDistributionError, exit 2), as the paper does
    ood_rule: str = ood.DEFAULT_RULE  # the out-of-distribution rule (kinofleet.fleet.ood)
    estimate: bool = True  # record a held-out error estimate (leave one trajectory out: one adaptation per fold)
    threads: int = 1  # the model and its folds split over this many threads (the same models on any count)

    def __post_init__(self) -> None:
        check_threads(self.threads, "--threads")
        if self.force and self.strict:
            raise KinofleetError("--force and --strict contradict each other: give one")


# the candidates weighed for an out-of-distribution vehicle, by held-out estimate (docs/decisions.md)
CANDIDATES = {
    "fleet": "fleet model fine-tuned with rehearsal",
    "bicycle": "bicycle model fitted without the fleet",
    "scratch": "plain MLP trained from scratch without the fleet",
}
SHORT = {"fleet": "fine-tuned from the fleet", "bicycle": "for the bicycle", "scratch": "from scratch"}


def choose(estimates: Mapping[str, ErrorEstimate]) -> str:
    """The candidate (a key of :data:`CANDIDATES`) an out-of-distribution vehicle gets: the lowest
    leave-one-trajectory-out estimate of the rollout MSE (ties: the fleet model). Paired rules (leave the fleet
    model only for a candidate that beats it on every fold, or on most folds) were measured against it on two
    probe seeds and did not do better (docs/decisions.md, 'The out-of-distribution verdict informs')."""
    return min(CANDIDATES, key=lambda c: estimates[c].rollout_mse)  # ties: the fleet model (first)


def ensure_pretrained(kb: KnowledgeBase, *, seed: int = 0, announce: Callable[[str], None] | None = None) -> Path:
    """``KB_DIR/kinofleet``: the knowledge base's pretrained fleet models, trained (atomically) on first use."""
    folder = Path(kb.root) / PRETRAINED
    if not folder.is_dir():
        if announce is not None:
            announce(f"pretraining kinofleet's fleet models into {folder} (once per knowledge base)")
        tmp = temp_dir_for(folder)  # one per process
        try:
            _pretrain_kb(Path(kb.root), tmp, profile="fleet", seed=seed)
            tmp.rename(folder)
        except OSError:  # another process finished the same (seeded, identical) pretraining first
            if not folder.is_dir():
                raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)  # gone after the rename; a failed run leaves no half folder
    return folder


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Adapt the pretrained fleet model to ``new`` (needs ``new.kb``; ``new.pretrained`` or the KB's own,
    pretrained on first use once the vehicle is known not to be refused; ``warn`` hears of it).

    An out-of-distribution vehicle is not an error (unless ``strict``): the fine-tuned fleet model,
    a bicycle model fitted without the fleet and a plain MLP trained from scratch are each estimated
    by leaving one trajectory out, the lowest estimated rollout MSE is written, and ``warn`` hears one
    line with the verdict's evidence, the chosen model and the estimates (``force``: the fleet model
    regardless). The record's ``choice`` keeps all of it.
    """
    s = settings or Settings()
    if new.kb is None:
        raise KinofleetError("kinofleet's method adapts from a knowledge base (make one with kinofleet build-kb)")
    kb = new.kb
    pretrained = new.pretrained if new.pretrained is not None else (lambda: ensure_pretrained(kb, announce=warn))
    can_estimate = new.trajectories >= 2
    members: list = []
    model, record = adapt_new_vehicle(
        new.kb, pretrained, new.dataset, new.vehicle, trajectories=new.trajectories, seed=seed, config=s.config,
        force=not s.strict, ood_rule=s.ood_rule, estimate=s.estimate and can_estimate,
        estimate_if_out=can_estimate and not s.force, fold_models=members, threads=s.threads,
    )  # fmt: skip
    record["method"] = name
    verdict = record["out_of_distribution"]
    verdict["forced"] = bool(verdict["out_of_distribution"] and s.force)  # kept the fleet model regardless
    if verdict["out_of_distribution"]:
        model, record, members = _out_of_distribution(new, model, record, members, seed=seed, settings=s, warn=warn)
    _record_spread(record, members, new, model)

    def write(folder: Path) -> None:  # the model with its members, complete or not at all
        model.save(folder, record=record)
        if "spread" in record:
            spread.save_members(folder, members, [f["held_out"] for f in record["estimate"]["folds"]])

    write_folder(out_dir, write)
    if progress is not None:
        progress(s.config.steps)
    a = record.get("adaptation", {})
    summary = {
        "neighbors": [
            {"name": n["name"], "distance": n.get("distance"), "weight": n["weight"]} for n in a.get("neighbors", [])
        ],
        "adaptation": {k: v for k, v in a.items() if k not in ("curve", "neighbors")},
        "estimate": record.get("estimate"),
        **({"choice": _brief(record["choice"])} if "choice" in record else {}),
    }
    return Adapted(model, record, summary)


def _brief(choice: dict) -> dict:
    """A choice without the estimates' folds (what a reproduce cell keeps)."""
    cands = choice["candidates"]
    return {**choice, "candidates": None if cands is None else [
        {"name": c["name"], "rollout_mse": c["estimate"]["rollout_mse"]} for c in cands]}  # fmt: skip


def fleet_free_candidates(
    trajectories, scales, *, seed: int, config: MethodConfig, envelope=None, threads: int = 1
) -> dict:
    """``{name: (model, record, estimate, fold models)}`` of the models made without the fleet from the
    (extended-state) ``trajectories``: the bicycle fit and the plain MLP from scratch (``config``'s recipe),
    each with its leave-one-trajectory-out estimate in ``scales`` (the coverage of ``envelope``, the
    fleet's); each candidate's model and folds over ``threads`` threads (the same models on any count)."""
    trajs = list(trajectories)

    def bicycle(indices):
        fit = fit_bicycle([trajs[i] for i in indices], scales, seed=seed)
        fit.model.metric_scales = np.asarray(scales, dtype=np.float64)
        return fit.model, fit.record

    out = {}
    # the bicycle on all trajectories and on each fold's, the fits (numpy, seeded) over ``threads`` threads
    sets = [tuple(range(len(trajs))), *leave_one_out_sets(len(trajs))]
    if threads > 1:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            fits = list(pool.map(bicycle, sets))  # in order; an error reaches here once every fit has stopped
    else:
        fits = [bicycle(s) for s in sets]
    (model, rec), folds = fits[0], []
    fold_models = fitted_beforehand({s: m for s, (m, _) in zip(sets[1:], fits[1:])}, folds)
    out["bicycle"] = (model, rec, leave_one_out(fold_models, trajs, scales, fleet_envelope=envelope), folds)
    # the plain MLP from scratch: on all trajectories and on each fold's, trained together
    folds = []
    model, rec, est = fitted_with_estimate(
        lambda sets: train_from_scratch_together([[trajs[j] for j in r] for r in sets], seed=seed, config=config,
                                                 threads=threads),
        trajs, scales, keep=folds, fleet_envelope=envelope,
    )  # fmt: skip
    out["scratch"] = (model, rec, est, folds)
    return out


def _out_of_distribution(new: NewVehicle, model, record: dict, members: list, *, seed: int, settings: Settings,
                         warn) -> tuple:  # fmt: skip
    """The most accurate model by held-out estimate for an out-of-distribution vehicle: (model, record, fold models)."""
    verdict = record["out_of_distribution"]
    evidence = ood.Verdict(**{k: verdict[k] for k in ("rule", "statistic", "threshold", "out_of_distribution",
                                                      "evidence")}).describe()  # fmt: skip
    head = f"warning: {new.vehicle} is out of distribution for the fleet ({evidence})"
    if settings.force or "estimate" not in record:
        why = "--force" if settings.force else "with one trajectory no held-out estimate can weigh a fleet-free model"
        record["choice"] = {"chosen": "fleet", "candidates": None, "reason": why}
        if warn is not None:
            warn(f"{head}; fine-tuned from the fleet anyway ({why})")
        return model, record, members
    kb = new.kb
    if warn is not None:  # a progress note before the candidates' fits (bicycle fits take tens of seconds each)
        fits_left = 2 * (len(record["estimate"]["folds"]) + 1)
        warn(f"{new.vehicle} is out of distribution: also fitting a bicycle model and a plain MLP without the "
             f"fleet, each with its held-out estimate ({fits_left} more fits)")  # fmt: skip
    env = fleet_envelope(FleetDataset.open(kb.fleet_path))
    fits = fleet_free_candidates(new.transitions(extended=True), kb.metric_scales, seed=seed, config=settings.config,
                                 envelope=env, threads=settings.threads)  # fmt: skip
    models = {"fleet": model, **{c: m for c, (m, _, _, _) in fits.items()}}
    estimates = {"fleet": ErrorEstimate.from_json(record["estimate"]), **{c: e for c, (_, _, e, _) in fits.items()}}
    folds = {"fleet": members, **{c: f for c, (_, _, _, f) in fits.items()}}
    chosen = choose(estimates)
    choice = {
        "chosen": chosen,
        "reason": "out of distribution: the lowest estimated rollout MSE (leave-one-trajectory-out) of the candidates",
        "candidates": [{"name": c, "label": CANDIDATES[c], "estimate": estimates[c].to_json()} for c in CANDIDATES],
    }
    if chosen == "bicycle":
        record = {**fits["bicycle"][1], "metric_scales_source": record["metric_scales_source"],
                  "data": record["data"], "vehicle": record["vehicle"], "identification": record["identification"]}  # fmt: skip
    elif chosen == "scratch":
        record = {**{k: v for k, v in record.items() if k != "pretrained"}, **fits["scratch"][1]}
    record.update(method=name, estimate=estimates[chosen].to_json(), out_of_distribution=verdict, choice=choice)
    if warn is not None:
        others = " and ".join(f"{estimates[c].rollout_mse:.3f} {SHORT[c]}" for c in CANDIDATES if c != chosen)
        warn(
            f"{head}; wrote the {CANDIDATES[chosen]} (estimated rollout MSE {estimates[chosen].rollout_mse:.3f}, "
            f"against {others}); --strict refuses such a vehicle"
        )
    return models[chosen], record, folds[chosen]


# --- updating a model with new logs (`kinofleet adapt --from`) ------------------------------------
@dataclass(frozen=True)
class UpdateSettings:
    """Settings of :func:`update` (``kinofleet adapt --from``); the rest is the model's recorded recipe."""

    steps: int | None = None  # None: the model's recorded recipe's
    batch_size: int | None = None  # None: the model's recorded recipe's
    old_weight: float = DEFAULT_OLD_WEIGHT  # old : new windows of the vehicle's share of every batch
    strict: bool = False  # new trajectories out of distribution: refuse (exit 2); else a warning
    ood_rule: str = ood.DEFAULT_RULE
    estimate: bool = True  # leave one new trajectory out (the old data in every fold)
    threads: int = 1  # the model and its folds split over this many threads (the same models on any count)

    def __post_init__(self) -> None:
        check_threads(self.threads, "--threads")
        if not (math.isfinite(self.old_weight) and self.old_weight >= 0.0):
            raise KinofleetError(f"--old-weight: expected a non-negative weight, got {self.old_weight}")


def updatable(model_dir: Path) -> tuple[PlainMLP, dict]:
    """``(model, config)`` of a fleet model fine-tuned by this method, the kind ``adapt --from``
    updates; any other folder is a one-line :class:`KinofleetError` saying what it is."""
    model_dir = Path(model_dir)
    path = model_dir / CONFIG_FILE
    if not path.is_file():
        why = "no config.json" if model_dir.is_dir() else "it does not exist"
        raise KinofleetError(f"{model_dir}: not a model folder ({why}); --from takes a folder kinofleet adapt wrote")
    meta = read_json_or_empty(path)
    fmt, method, chosen = meta.get("format"), meta.get("method"), (meta.get("choice") or {}).get("chosen", "fleet")
    if method == name and chosen != "fleet" and chosen in CANDIDATES:
        raise KinofleetError(
            f"{model_dir}: a {CANDIDATES[chosen]} (format {fmt!r}; kinofleet's choice for an out-of-distribution "
            f"vehicle); --from updates only a {CANDIDATES['fleet']} ({FORMAT!r}): adapt without --from on all "
            "the trajectories to weigh the candidates again"
        )
    if fmt != FORMAT or method != name or "adaptation" not in meta:
        what = f"format {fmt!r}" + (f", method {method!r}" if method else "")
        raise KinofleetError(
            f"{model_dir}: {what}; --from updates a {FORMAT!r} folder of kinofleet's method (from kinofleet adapt)"
        )
    return load_plain_mlp(model_dir)


def update(
    new: NewVehicle,
    from_dir: Path,
    out_dir: Path,
    *,
    seed: int,
    settings: UpdateSettings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Update the model at ``from_dir`` (:func:`updatable`) with ``new``'s trajectories into ``out_dir``
    (:func:`kinofleet.adapt.update.update_model`; ``new.kb`` the knowledge base, ``new.pretrained``
    the fleet models, default: the ones it recorded). ``from_dir`` is never written unless
    ``out_dir`` is that folder; it is then replaced in one step once the update is complete.
    The record's ``update`` says what it was updated from, with which old data and weights.
    """
    s = settings or UpdateSettings()
    if new.kb is None:
        raise KinofleetError("kinofleet's method adapts from a knowledge base (make one with kinofleet build-kb)")
    from_dir, out_dir = Path(from_dir), Path(out_dir)
    start, meta = updatable(from_dir)
    in_place = out_dir.resolve() == from_dir.resolve()
    if from_dir.resolve() in out_dir.resolve().parents:
        raise KinofleetError(f"{out_dir}: inside {from_dir}, which an update never writes into; give another folder")
    if not in_place:
        check_model_out(out_dir)
    recipe = recorded_recipe(meta, str(from_dir / CONFIG_FILE), steps=s.steps, batch_size=s.batch_size)
    pretrained = Path(new.pretrained if new.pretrained is not None else str(meta.get("pretrained")))
    if not pretrained.is_dir():
        raise KinofleetError(
            f"{from_dir}: its pretrained fleet models ({pretrained}) are not there; pass --pretrained with the folder"
        )
    origin = {"from": str(from_dir.resolve()),
              "from_config_sha256": hashlib.sha256((from_dir / CONFIG_FILE).read_bytes()).hexdigest(),
              "from_weights_sha256": (meta.get("weights") or {}).get("sha256"), "in_place": in_place}  # fmt: skip
    members: list = []
    model, record = update_model(
        new.kb, pretrained, start, meta, new.dataset, new.vehicle, trajectories=new.trajectories, seed=seed,
        config=recipe, old_weight=s.old_weight, ood_rule=s.ood_rule, strict=s.strict,
        estimate=s.estimate, fold_models=members, warn=warn, origin=origin, threads=s.threads,
    )  # fmt: skip
    record["method"] = name
    _record_spread(record, members, new, model)

    def write(folder: Path) -> None:  # the model with its members, complete or not at all
        model.save(folder, record=record)
        if "spread" in record:
            spread.save_members(folder, members, [f["held_out"] for f in record["estimate"]["folds"]])

    write_folder(out_dir, write, replace=in_place)
    if progress is not None:
        progress(recipe.steps)
    a = record["adaptation"]
    summary = {
        "neighbors": [
            {"name": n["name"], "distance": n.get("distance"), "weight": n["weight"]} for n in a["neighbors"]
        ],
        "adaptation": {k: v for k, v in a.items() if k not in ("curve", "neighbors")},
        "estimate": record.get("estimate"),
        "update": record["update"],
    }
    return Adapted(model, record, summary)


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce ``kinofleet`` cell: ``trajectories`` trajectories, from ``models/kinofleet-pretrain``,
    with the ``recipe`` (:class:`MethodConfig` fields) of the cell's profile (:data:`ADAPTATION`)."""
    pretrained = inputs.pretrained(name)
    new = NewVehicle(inputs.new, vehicle, params["trajectories"], kb=inputs.kb, pretrained=pretrained)
    return new, Settings(config=MethodConfig(**params["recipe"]))
