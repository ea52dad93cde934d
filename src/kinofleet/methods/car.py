"""CAR, the paper's method: mobility neighbours, then weighted aggregation, weighted loss and GR (paper §III).

The work is :func:`kinofleet.adapt.car.adapt_new_vehicle`; this module fits it to the method protocol.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from kinofleet.adapt.car import ablation_config, adapt_new_vehicle
from kinofleet.adapt.car_adaptation import AdaptationConfig
from kinofleet.errors import KinofleetError
from kinofleet.fleet import ood
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle
from kinofleet.models.kinodynamics import FORMAT

name = "car"
formats = (FORMAT,)
pretraining = None


@dataclass(frozen=True)
class Settings:
    config: AdaptationConfig = AdaptationConfig()  # noqa: RUF009 (frozen)
    mobility_neighbors: bool = True  # False: the w/o-MN ablation (every fleet vehicle, uniform weights)
    unconditional: bool = False  # identify without the configuration
    force: bool = False  # adapt an out-of-distribution vehicle anyway
    ood_rule: str = ood.DEFAULT_RULE  # the out-of-distribution rule (kinofleet.fleet.ood)
    extended: bool | None = None  # state kind of a cold start (None: the knowledge base models')
    identify_kb: KnowledgeBase | None = None  # another encoder chooses the neighbours (Table IV simple)
    estimate: bool = False  # record a held-out error estimate (one more adaptation per trajectory; `adapt` sets it)


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Adapt from the knowledge base ``new.kb`` to ``new``'s first trajectories; saved to ``out_dir``."""
    s = settings or Settings()
    if new.kb is None:
        raise KinofleetError("CAR adapts from a knowledge base (build one with kinofleet build-kb)")
    run = adapt_new_vehicle(
        new.kb, new.dataset, new.vehicle, trajectories=new.trajectories, seed=seed, config=s.config,
        mobility_neighbors=s.mobility_neighbors, unconditional=s.unconditional, force=s.force, ood_rule=s.ood_rule,
        extended=s.extended,
        identify_kb=s.identify_kb, warn=warn, progress=progress, estimate=s.estimate,
    )  # fmt: skip
    run.model.save(out_dir, record=run.record)
    a = run.record["adaptation"]
    summary = {
        "neighbors": [{"name": n.name, "distance": n.distance, "weight": n.weight} for n in run.neighbors],
        "out_of_distribution": bool(run.record["adaptation"]["forced_out_of_distribution"]),
        "steps_run": a["steps_run"],
        "best_step": a["best_step"],
        "warm_start_from": a["warm_start_from"],
    }
    return Adapted(run.model, run.record, summary)


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce ``car`` cell: ``steps``/``batch``, an ablation ``without`` and an identifying ``encoder``."""
    config, with_mn = ablation_config(AdaptationConfig(steps=params["steps"], batch_size=params["batch"]),
                                      params.get("without"))  # fmt: skip
    encoder = params.get("encoder", "conditional")
    settings = Settings(
        config=config, mobility_neighbors=with_mn, unconditional=encoder == "unconditional", force=True,
        identify_kb=KnowledgeBase.open(inputs.simple_kb_dir) if encoder == "simple" else None,
    )  # fmt: skip
    return NewVehicle(inputs.new, vehicle, params["new"]["adapt_trajectories"], kb=inputs.kb), settings
