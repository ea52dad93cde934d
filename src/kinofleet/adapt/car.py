"""CAR end to end for one new vehicle: identify its mobility neighbours, then adapt (paper §III-C, §III-D).

The knowledge base supplies the encoder, the fleet's latent space and one kinodynamics model per
training vehicle; the new vehicle supplies a few trajectories (and its configuration, if known).
:func:`adapt_new_vehicle` is what ``kinofleet adapt --method paper`` and ``kinofleet reproduce`` run:

1. mobility neighbours from the encoder (docs/protocol.md §5) — or, for the w/o-MN ablation, every fleet
   vehicle with uniform weights; a vehicle the out-of-distribution rule (:mod:`kinofleet.fleet.ood`:
   the ``calibrated`` rule by default, the paper's latent test with ``ood_rule="paper"``)
   flags is refused unless ``force``; where no centroid lies within the paper's ``eps``, every
   training vehicle is weighted ``1/d^2`` and the top ones kept up to cumulative 0.9;
2. the warm start from the highest-weight neighbour's model (docs/protocol.md §7), whose state kind the
   adapted model keeps;
3. :func:`kinofleet.adapt.car_adaptation.adapt` with weighted aggregation, weighted loss and gradient
   regulation against the new trajectories.

``identify_kb`` lets another knowledge base's encoder choose the neighbours while the models come
from ``kb`` (the Table IV *simple* encoder is trained separately but adapts the same models).

    >>> kb, new = KnowledgeBase.open("kb"), FleetDataset.open("new")               # doctest: +SKIP
    >>> run = adapt_new_vehicle(kb, new, "new1", trajectories=3, seed=0)           # doctest: +SKIP
    >>> run.model.save("adapted", record=run.record)                               # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from kinofleet.adapt.car_adaptation import AdaptationConfig, NeighborData, adapt, uniform_neighbors
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import TARGET_NAMES
from kinofleet.errors import KinofleetError
from kinofleet.fleet import neighbors as nb
from kinofleet.fleet import ood
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import leave_one_out
from kinofleet.fleet.neighbors import Neighbor, NeighborResult, inverse_square_weights, select_cumulative
from kinofleet.fleet.ood import Verdict
from kinofleet.models.kinodynamics import load_model


@dataclass
class CarRun:
    """An adapted model with its full record (what ``config.json`` stores) and the neighbours used."""

    model: object  # KinodynamicsModel
    record: dict
    identification: NeighborResult | None  # None for the w/o-MN ablation
    neighbors: list[Neighbor]


def check_kb_models(kb, cold_start: bool = False) -> None:
    """The knowledge base's fleet is unchanged since it was built and (unless cold start) has its models."""

    fleet = FleetDataset.open(kb.fleet_path)
    recorded = {v["name"]: v.get("sha256") for v in kb.manifest["fleet"]["vehicles"]}
    for name, sha in recorded.items():
        if fleet.vehicle(name).sha256 != sha:
            raise KinofleetError(
                f"{kb.fleet_path}: vehicle {name!r} changed since the knowledge base {kb.root} was built; rebuild it"
            )
    missing = [n for n in kb.fleet_vehicles if not (kb.model_dir(n) / "config.json").is_file()]
    if missing and not cold_start:
        raise KinofleetError(
            f"{kb.model_dir(missing[0])}: missing; the knowledge base has no kinodynamics model for "
            f"{', '.join(missing)} (rebuild it with build-kb, or use --cold-start)"
        )


def choose_neighbors(
    kb,
    new_trajectories,
    configuration,
    *,
    mobility_neighbors: bool = True,
    unconditional: bool = False,
    force: bool = False,
    vehicle: str | None = None,
    identify_kb=None,
    ood_rule: str = ood.DEFAULT_RULE,
    new_trajectories_of: Callable[[bool], Sequence] | None = None,
    refusal_hint: str = "Pass --force to adapt anyway",
) -> tuple[list[Neighbor], NeighborResult | None, Verdict | None]:
    """The neighbours CAR adapts from (step 1 above): ``(chosen, identification, verdict)``.

    The out-of-distribution verdict is ``ood_rule``'s (:mod:`kinofleet.fleet.ood`; ``new_trajectories_of(extended)``
    gives the new trajectories in either state kind, default: ``new_trajectories``, paper state); an
    out-of-distribution vehicle raises :class:`~kinofleet.fleet.ood.OutOfDistributionError` unless ``force``.
    Without mobility neighbours (the w/o-MN ablation) there is no identification and no verdict.
    """
    if not mobility_neighbors:
        return [Neighbor(n, None, w) for n, w in uniform_neighbors(kb.fleet_vehicles)], None, None
    source = identify_kb if identify_kb is not None else kb
    if identify_kb is not None and identify_kb.fleet_vehicles != kb.fleet_vehicles:
        raise KinofleetError(
            f"{identify_kb.root}: its fleet ({', '.join(identify_kb.fleet_vehicles)}) is not the fleet of "
            f"{kb.root} ({', '.join(kb.fleet_vehicles)})"
        )
    result = nb.identify(source, new_trajectories, configuration, unconditional, vehicle=vehicle)
    if new_trajectories_of is None:

        def new_trajectories_of(extended: bool) -> Sequence:
            if extended:
                raise KinofleetError(
                    "the knowledge base's models use the extended state; give the new trajectories in it"
                )
            return new_trajectories

    verdict = ood.judge(kb, result, ood_rule, new_trajectories_of, None if unconditional else configuration)
    if verdict.out_of_distribution and not force:
        raise ood.OutOfDistributionError(
            f"{vehicle or 'the new vehicle'} is out of distribution for the fleet of {kb.root} ({verdict.describe()}); "
            f"adapting from this fleet would likely hurt. {refusal_hint}"
        )
    chosen = list(result.neighbors)
    if result.out_of_distribution:  # no centroid within eps: the nearest ones, by the same weights
        names = list(result.distances)
        d = np.array([result.distances[n] for n in names])
        w = inverse_square_weights(d)
        keep = select_cumulative(w)
        chosen = [Neighbor(names[i], float(d[i]), float(w[i] / w[keep].sum())) for i in keep]
    return chosen, result, verdict


def adapt_new_vehicle(
    kb,
    new,
    vehicle: str | None,
    *,
    trajectories: int = 3,
    seed: int,
    config: AdaptationConfig = AdaptationConfig(),  # noqa: B008
    mobility_neighbors: bool = True,
    unconditional: bool = False,
    force: bool = False,
    ood_rule: str = ood.DEFAULT_RULE,
    extended: bool | None = None,
    identify_kb=None,
    warn: Callable[[str], None] | None = None,
    progress: Callable[[int], None] | None = None,
    threads: int | None = 1,
    estimate: bool = False,
) -> CarRun:
    """Adapt a model to vehicle ``vehicle`` of the fleet dataset ``new`` from its first ``trajectories``.

    ``kb`` is a :class:`~kinofleet.fleet.knowledge_base.KnowledgeBase`; ``config.warm_start`` False is the
    cold-start ablation (then ``extended`` picks the state kind; with a warm start it must match the
    models' or be None). ``warn(message)`` receives identification warnings. With ``estimate``, the
    record's ``estimate`` is the held-out error estimate (:func:`kinofleet.fleet.estimate.leave_one_out`:
    the same adaptation from the same start and neighbours on all but one trajectory).
    """

    cold_start = not config.warm_start
    entry = new.resolve_vehicle(vehicle)
    new_paper = new.first_transitions(entry.name, trajectories)  # checks the count
    check_kb_models(kb, cold_start)
    fleet = FleetDataset.open(kb.fleet_path)
    chosen, result, verdict = choose_neighbors(
        kb, new_paper, entry.spec.configuration, mobility_neighbors=mobility_neighbors,
        unconditional=unconditional, force=force, vehicle=entry.name, identify_kb=identify_kb, ood_rule=ood_rule,
        new_trajectories_of=lambda e: new.first_transitions(entry.name, trajectories, e) if e else new_paper,
    )  # fmt: skip
    if result is not None and warn is not None:
        for w in result.warnings:
            warn(w)
    top = max(chosen, key=lambda n: n.weight)  # first of equal weights (fleet order for w/o MN)

    initial = None
    if not cold_start:
        initial, _ = load_model(kb.model_dir(top.name))
        if extended is not None and extended != initial.config.extended:
            raise KinofleetError(
                f"--state {'extended' if extended else 'paper'}: the knowledge base's models use the "
                f"{initial.config.state_kind} state (a warm start keeps it; use --cold-start for another)"
            )
        extended = initial.config.extended
    extended = bool(extended)
    neighbours = [
        NeighborData(n.name, n.weight, fleet.transitions(n.name, extended=extended), n.distance) for n in chosen
    ]
    new_trans = new.first_transitions(entry.name, trajectories, extended) if extended else new_paper
    res = adapt(
        neighbours, new_trans, seed=seed, config=config, initial_model=initial, progress=progress, threads=threads
    )
    rec = res.record
    if estimate and trajectories >= 2:

        def fit_on(indices: Sequence[int]):
            fold = [new_trans[i] for i in indices]
            return adapt(neighbours, fold, seed=seed, config=config, initial_model=initial, threads=threads).model

        reach = new_trans if extended else new.first_transitions(entry.name, trajectories, True)
        est = leave_one_out(fit_on, new_trans, kb.metric_scales, fleet_envelope=fleet_envelope(fleet), reach=reach)
        rec["estimate"] = est.to_json()
    rec["adaptation"]["mobility_neighbors"] = mobility_neighbors
    rec["adaptation"]["forced_out_of_distribution"] = bool(verdict is not None and verdict.out_of_distribution)
    rec["identification"] = None if result is None else result.to_json()
    rec["out_of_distribution"] = (
        None if verdict is None else {**verdict.to_json(), "forced": verdict.out_of_distribution}
    )
    if identify_kb is not None:
        rec["identification_knowledge_base"] = str(Path(identify_kb.root).resolve())
    rec["vehicle"] = {
        "name": entry.name,
        "embodiment": entry.spec.embodiment,
        "configuration": None if entry.spec.configuration is None else list(entry.spec.configuration),
    }
    rec["data"] = {
        "dataset": str(Path(new.root).resolve()),
        "dataset_sha256": entry.sha256,
        "vehicle": entry.name,
        "trajectories": list(range(trajectories)),
    }
    rec["knowledge_base"] = {
        "path": str(Path(kb.root).resolve()),
        "fingerprint": kb.manifest.get("fingerprint"),
        "fleet": str(kb.fleet_path),
    }
    rec["metric_scales"] = {k: float(v) for k, v in zip(TARGET_NAMES, kb.metric_scales)}
    rec["metric_scales_source"] = f"training fleet {kb.fleet_path}"
    return CarRun(res.model, rec, result, chosen)


def ablation_config(base: AdaptationConfig, without: str | None) -> tuple[AdaptationConfig, bool]:
    """``(config, mobility_neighbors)`` of CAR without one component: None, MN, WD, WL or GR (paper Table III)."""
    if without is None:
        return base, True
    key = without.upper()
    if key == "MN":
        return base, False
    fields = {"WD": "weighted_aggregation", "WL": "weighted_loss", "GR": "gradient_regulation"}
    if key not in fields:
        raise KinofleetError(f"ablation {without!r}: expected one of MN, WD, WL, GR")
    return replace(base, **{fields[key]: False}), True
