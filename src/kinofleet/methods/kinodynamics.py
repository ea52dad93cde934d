"""From Scratch: the paper's kinodynamics MLP trained on the vehicle's own trajectories (paper §IV-C, §V-A).

Also the loader of every kinodynamics-model folder (neighbour models of a knowledge base, CAR and
MAML folders hold the same model format).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from kinofleet.data.transitions import Transitions
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import ErrorEstimate, k_fold
from kinofleet.fleet.vehicle_models import TrainConfig, train_on, train_vehicle
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle, without_curve, write_with_estimate
from kinofleet.models.kinodynamics import FORMAT, KinodynamicsModel, load_model

name = "kinodynamics"
formats = (FORMAT,)
pretraining = None


@dataclass(frozen=True)
class Settings:
    config: TrainConfig = TrainConfig()  # noqa: RUF009 (frozen)
    extended: bool = False  # state kind: paper (False) or extended
    estimate: bool = False  # record a held-out error estimate (up to 3 more trainings; `train` sets it)


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Train a model on ``new``'s first trajectories (a seeded 10 % held out for early stopping), saved to ``out_dir``.

    With ``settings.estimate`` (and two trajectories or more), the record's ``estimate`` is the
    held-out error estimate (:func:`kinofleet.fleet.estimate.k_fold`: at most 3 folds of contiguous
    trajectory groups, each trained the same way on the others) in the dataset's metric scales, with
    the coverage of the dataset's driving envelope (all its vehicles).
    """
    s = settings or Settings()

    def write(folder: Path) -> dict:
        return train_vehicle(
            new.dataset.root, new.vehicle, folder, seed=seed, config=s.config, extended=s.extended,
            trajectories=new.trajectories, progress=progress,
        )  # fmt: skip

    def estimate(folder: Path) -> ErrorEstimate:
        trajs = new.transitions(s.extended)
        reach = trajs if s.extended else new.transitions(extended=True)
        return k_fold(lambda idx: fit_on([trajs[i] for i in idx], new.vehicle, seed=seed, settings=s), trajs,
                      new.dataset.metric_scales, fleet_envelope=fleet_envelope(new.dataset), reach=reach)  # fmt: skip

    rec = write_with_estimate(out_dir, write, estimate) if s.estimate and new.trajectories >= 2 else write(out_dir)
    model, _ = load_model(out_dir)
    return Adapted(model, rec, {"training": without_curve(rec["training"])})


def fit_on(trajectories: list[Transitions], vehicle: str, *, seed: int, settings: Settings) -> KinodynamicsModel:
    """The model :func:`adapt` trains on ``trajectories`` of ``vehicle``, without a folder (an estimate's fold)."""
    return train_on(trajectories, vehicle, seed=seed, config=settings.config, extended=settings.extended)[0].model


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce ``scratch`` cell: ``scratch_trajectories`` trajectories, ``steps`` gradient steps."""
    new = NewVehicle(inputs.new, vehicle, params["new"]["scratch_trajectories"])
    return new, Settings(config=TrainConfig(steps=params["steps"]))
