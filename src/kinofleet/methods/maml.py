"""MAML baseline: first-order meta-training on the fleet, then fine-tuning on the new vehicle (paper §V-B).

The work is :mod:`kinofleet.baselines.maml`; this module fits it to the method protocol.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

from kinofleet.baselines import maml as baseline
from kinofleet.methods.base import (
    Adapted,
    CellInputs,
    FinetuneSettings,
    NewVehicle,
    Pretraining,
    finetune_pretrained,
)
from kinofleet.models.kinodynamics import FORMAT, load_model

name = "maml"
formats = (FORMAT,)
pretraining = Pretraining(
    label="MAML meta-initialisation",
    profiles=baseline.PROFILES,
    steps=lambda profile: baseline.PROFILES[profile].meta_iterations,
    run=baseline.pretrain,
)

Settings = FinetuneSettings  # estimate: record a held-out error estimate (`finetune` sets it)


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Fine-tune the meta-initialisation ``new.pretrained`` with its recorded settings; saved to ``out_dir``."""
    return finetune_pretrained(
        new, out_dir, seed=seed, finetune_dir=baseline.finetune_dir, load=load_model, progress=progress,
        settings=settings,
        missing="MAML fine-tunes a meta-initialisation (make one with kinofleet baseline maml)",
    )  # fmt: skip


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, None]:
    """A reproduce ``maml`` cell: fine-tune ``models/maml-pretrain`` on ``trajectories`` trajectories."""
    return NewVehicle(inputs.new, vehicle, params["trajectories"], pretrained=inputs.pretrained("maml")), None
