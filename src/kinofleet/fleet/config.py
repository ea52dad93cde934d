"""Settings of the fleet layer that importing costs nothing (no torch, no pyarrow).

:class:`TrainConfig` (:mod:`kinofleet.fleet.vehicle_models`) and the out-of-distribution rule names
(:mod:`kinofleet.fleet.ood`) live here so that the CLI can show them in its option defaults and
help without loading model code; both modules re-export them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from kinofleet.data.schema import HORIZON

RULES: tuple[str, ...] = ("calibrated", "paper")  # out-of-distribution rules (kinofleet.fleet.ood)
DEFAULT_RULE = "calibrated"


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :func:`~kinofleet.fleet.vehicle_models.train_model` (docs/protocol.md §6); recorded in the checkpoint."""

    steps: int = 3000  # maximum gradient steps (docs/protocol.md §6 prototype: 3000 at batch 256)
    batch_size: int = 256  # windows per step
    lr: float = 1e-3  # Adam (paper §IV-C)
    horizon: int = HORIZON  # rollout steps of the loss (paper: T_pred = 16)
    eval_every: int = 100  # steps between validation evaluations
    patience: int = 10  # evaluations without improvement before stopping early
    val_fraction: float = 0.1  # share of trajectories held out for validation (at least one)
    val_windows: int = 4096  # at most this many validation windows (evenly spaced, for speed)

    def to_json(self) -> dict:
        return asdict(self)
