"""AnyCar baseline: a history-conditioned Transformer pre-trained on the fleet, fine-tuned with rehearsal (paper §V-B).

The work is :mod:`kinofleet.baselines.anycar`; this module fits it to the method protocol. Its
models need ``history`` transitions before a window, so they are scored from there on.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

from kinofleet.baselines import anycar as baseline
from kinofleet.methods.base import (
    Adapted,
    CellInputs,
    FinetuneSettings,
    NewVehicle,
    Pretraining,
    finetune_pretrained,
)
from kinofleet.models.anycar import FORMAT, load_anycar

name = "anycar"
formats = (FORMAT,)
pretraining = Pretraining(
    label="pre-trained AnyCar",
    profiles=baseline.PROFILES,
    steps=lambda profile: baseline.PROFILES[profile].steps,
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
    """Fine-tune the pre-trained ``new.pretrained`` (rehearsing its fleet); saved to ``out_dir``."""
    return finetune_pretrained(
        new, out_dir, seed=seed, finetune_dir=baseline.finetune_dir, load=load_anycar, progress=progress,
        settings=settings,
        missing="AnyCar fine-tunes a pre-trained model (make one with kinofleet baseline anycar)",
    )  # fmt: skip


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, None]:
    """A reproduce ``anycar`` cell: fine-tune ``models/anycar-pretrain`` on ``trajectories`` trajectories."""
    pretrained = inputs.pretrained("anycar")
    return NewVehicle(inputs.new, vehicle, params["trajectories"], pretrained=pretrained), None
