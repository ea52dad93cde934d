"""From Scratch on the model study's class: a plain MLP over the extended state and a short history.

The model study (``benchmarks/model_study.py``, docs/results/model-study) compares it with the
paper's MLP; this module trains one on a vehicle's own trajectories (a seeded 10 % held out for
early stopping) and loads its folders (format ``kinofleet-mlp-model``) for ``kinofleet evaluate``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinofleet.adapt.history_mlp import MLPTrainConfig, train_history_mlp
from kinofleet.data.windows import split_trajectories
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle, without_curve
from kinofleet.models.history_mlp import FORMAT, HistoryMLPConfig

name = "mlp"
formats = (FORMAT,)
pretraining = None


@dataclass(frozen=True)
class Settings:
    model: HistoryMLPConfig = HistoryMLPConfig(state_dim=5, hidden=(256, 256), history=4)  # noqa: RUF009
    config: MLPTrainConfig = MLPTrainConfig()  # noqa: RUF009 (frozen)
    val_fraction: float = 0.1


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Train the MLP on ``new``'s first trajectories; saved to ``out_dir``."""
    s = settings or Settings()
    trajs = new.transitions(s.model.state_dim == 5)
    train_idx, val_idx = split_trajectories(len(trajs), s.val_fraction, np.random.default_rng(seed))
    result = train_history_mlp(
        [trajs[i] for i in train_idx], [trajs[i] for i in val_idx], seed=seed, model_config=s.model, config=s.config,
        progress=progress,
    )  # fmt: skip
    record = {**result.record, "method": name, "data": new.provenance()}
    result.model.save(out_dir, record=record)
    return Adapted(result.model, record, {"training": without_curve(record["training"])})


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce cell on ``trajectories`` trajectories (not in the paper's tables; for profiles that add it)."""
    return NewVehicle(inputs.new, vehicle, params["trajectories"]), Settings()
