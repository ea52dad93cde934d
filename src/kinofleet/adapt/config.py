"""Settings of CAR's adaptation (:mod:`kinofleet.adapt.car_adaptation`), importable without torch.

The CLI reads its option defaults here, so that ``kinofleet adapt --help`` loads no model code;
:mod:`kinofleet.adapt.car_adaptation` re-exports every name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from kinofleet.data.schema import HORIZON

# Defaults chosen by leave-one-vehicle-out on the training fleet (docs/decisions.md).
DEFAULT_STEPS = 2000
DEFAULT_BATCH = 256


@dataclass(frozen=True)
class AdaptationConfig:
    """Settings of :func:`~kinofleet.adapt.car_adaptation.adapt` (paper §III-D, §IV-C); recorded in the adapted model."""

    steps: int = DEFAULT_STEPS  # gradient steps (paper: 2000)
    batch_size: int = DEFAULT_BATCH  # windows per step, over all neighbours' mini-batches
    lr: float = 1e-3  # Adam (paper)
    horizon: int = HORIZON  # rollout steps of the loss (paper: 16)
    refresh_every: int = 100  # steps between constraint-gradient refreshes (paper: 100)
    weighted_aggregation: bool = True  # WD: subset sizes proportional to the weights (else equal)
    weighted_loss: bool = True  # WL: sum_i w_i L_i (else sum_i L_i / K)
    gradient_regulation: bool = True  # GR: GEM projection against the new vehicle's gradients
    warm_start: bool = True  # start from the highest-weight neighbour's model (else from scratch)
    select_best: bool = True  # keep the parameters with the lowest D_new loss among refresh points
    lr_schedule: str = "cosine"  # cosine (lr decays to 0 over `steps`) or constant (the paper's)
    projection: str = "gradient"  # GR projects the gradient (paper, then Adam) or Adam's update
    new_data_weight: float = 0.0  # beyond the paper: D_new as one more mini-batch, this loss weight
    patience: int | None = None  # stop after this many refreshes without a better D_new loss

    def to_json(self) -> dict:
        return asdict(self)
