"""The oracle: kinofleet's model class trained on all of the new vehicle's data (issue 23, item 3).

The limit a few-shot figure is read against: the same plain MLP that ``kinofleet adapt`` writes,
unconditioned and from scratch (no fleet), trained on the many trajectories From Scratch gets
(the profile's ``scratch_trajectories``: 400 at the paper's size) with kinofleet's adaptation
recipe for 4x the steps its fleet model is pretrained with (reproduce's cell sets them:
:data:`kinofleet.experiments.cells.ORACLE_BUDGET`). Unlike the paper's From Scratch (its capped
MLP), its error is what this model class can reach with ample data of the vehicle.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from kinofleet.adapt.pretrained_mlp import MethodConfig, train_from_scratch
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle
from kinofleet.models.plain_mlp import FORMAT

name = "oracle"
formats = (FORMAT,)
pretraining = None


@dataclass(frozen=True)
class Settings:
    config: MethodConfig = MethodConfig()  # noqa: RUF009 (frozen): the recipe, at the oracle's steps


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Train the plain MLP from scratch on ``new``'s first trajectories (extended state); saved to ``out_dir``."""
    s = settings or Settings()
    model, record = train_from_scratch(new.transitions(extended=True), seed=seed, config=s.config)
    record = {**record, "method": name, "data": new.provenance()}
    record["adaptation"]["method"] = "oracle: kinofleet's plain MLP from scratch on all of the vehicle's data"
    model.save(out_dir, record=record)
    if progress is not None:
        progress(s.config.steps)
    a = record["adaptation"]
    summary = {
        "method": a["method"],
        "steps": s.config.steps,
        "trajectories": a["new_trajectories"],
        "wall_s": a["wall_s"],
    }
    return Adapted(model, record, {"adaptation": summary})


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce ``oracle`` cell: ``trajectories`` (the From Scratch count) with ``recipe`` at ``steps``."""
    recipe = replace(MethodConfig(**params["recipe"]), steps=params["steps"])
    return NewVehicle(inputs.new, vehicle, params["trajectories"]), Settings(config=recipe)
