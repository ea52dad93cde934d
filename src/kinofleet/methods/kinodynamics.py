"""From Scratch: the paper's kinodynamics MLP trained on the vehicle's own trajectories (paper §IV-C, §V-A).

Also the loader of every kinodynamics-model folder (neighbour models of a knowledge base, CAR and
MAML folders hold the same model format).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from kinofleet.fleet.vehicle_models import TrainConfig, train_vehicle
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle, without_curve
from kinofleet.models.kinodynamics import FORMAT, load_model

name = "kinodynamics"
formats = (FORMAT,)
pretraining = None


@dataclass(frozen=True)
class Settings:
    config: TrainConfig = TrainConfig()  # noqa: RUF009 (frozen)
    extended: bool = False  # state kind: paper (False) or extended


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Train a model on ``new``'s first trajectories (a seeded 10 % held out for early stopping), saved to ``out_dir``."""
    s = settings or Settings()
    rec = train_vehicle(
        new.dataset.root, new.vehicle, out_dir, seed=seed, config=s.config, extended=s.extended,
        trajectories=new.trajectories, progress=progress,
    )  # fmt: skip
    model, _ = load_model(out_dir)
    return Adapted(model, rec, {"training": without_curve(rec["training"])})


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce ``scratch`` cell: ``scratch_trajectories`` trajectories, ``steps`` gradient steps."""
    new = NewVehicle(inputs.new, vehicle, params["new"]["scratch_trajectories"])
    return new, Settings(config=TrainConfig(steps=params["steps"]))
