"""A held-out error estimate for a model fitted on a few trajectories (issue 22).

Leave one trajectory out: fit the same way on all but one of the new vehicle's trajectories,
score the left-out one (windows from ``min_start``, as the test trajectories are scored), and
average over the folds, weighted by windows. The estimate says how good the written model is
where its data went; how far that data reaches against the fleet's usual driving is reported
beside it (:mod:`kinofleet.fleet.envelope`), because test driving beyond it is worse than any
fold can show.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from kinofleet.data.transitions import Transitions
from kinofleet.errors import KinofleetError
from kinofleet.fleet.envelope import Envelope, coverage, envelope
from kinofleet.models.scoring import evaluate_model

METHOD = "leave-one-trajectory-out"


@dataclass(frozen=True)
class ErrorEstimate:
    """The estimated test error of a model and how it was obtained (recorded in its ``config.json``)."""

    rollout_mse: float  # 6-D, docs/protocol.md §8 units
    rollout_mse_5d: float
    position_error_m: float  # after ``horizon`` steps
    folds: list[dict]  # per fold: the held-out trajectory, its windows and scores
    coverage: dict[str, float] | None  # of the fleet's envelope by the fitted trajectories (None: no fleet)
    horizon: int
    stride: int
    min_start: int
    method: str = METHOD

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> ErrorEstimate:
        return cls(**d)

    def line(self) -> str:
        """``estimated rollout MSE 0.061 (5-D 0.052), 0.17 m after 16 steps (leave-one-trajectory-out, 3 folds)``."""
        text = (
            f"estimated rollout MSE {self.rollout_mse:.3f} (5-D {self.rollout_mse_5d:.3f}), "
            f"{self.position_error_m:.2f} m after {self.horizon} steps ({self.method}, {len(self.folds)} folds)"
        )
        low = self.narrow()
        if low:
            text += f"; the data covers {', '.join(f'{100 * c:.0f} % of the fleet’s {q} range' for q, c in low)}"
        return text

    def narrow(self, below: float = 0.6) -> list[tuple[str, float]]:
        """Quantities whose fleet range the fitted data covers less than ``below`` of."""
        return [] if self.coverage is None else [(q, c) for q, c in self.coverage.items() if c < below]


def leave_one_out(
    fit: Callable[[Sequence[int]], object],
    trajectories: Sequence[Transitions],
    scales: Sequence[float],
    *,
    fleet_envelope: Envelope | None = None,
    reach: Sequence[Transitions] | None = None,
    horizon: int = 16,
    stride: int = 4,
    min_start: int = 100,
) -> ErrorEstimate:
    """Estimate the test error of what ``fit`` makes from all of ``trajectories``.

    ``fit(indices)`` fits on the trajectories at ``indices`` and returns a model that
    :func:`kinofleet.models.scoring.evaluate_model` scores (``trajectories`` must be of its state
    kind); each trajectory is held out once. Needs at least two trajectories, each with one window
    after ``min_start`` (a shorter one is scored from its start, where it has one). The coverage of
    ``fleet_envelope`` is that of ``reach`` (the same trajectories with extended states; default
    ``trajectories`` when they are extended).
    """
    trajectories = list(trajectories)
    if len(trajectories) < 2:
        raise KinofleetError(f"an error estimate leaves one trajectory out: needs at least 2, got {len(trajectories)}")
    folds, weights = [], []
    for held in range(len(trajectories)):
        t = trajectories[held]
        if len(t) < horizon:
            continue  # too short for one window: nothing to score, so no fit for it
        rest = [i for i in range(len(trajectories)) if i != held]
        start = min_start if len(t) >= min_start + horizon else 0
        s = evaluate_model(fit(rest), [t], scales, horizon=horizon, stride=stride, min_start=start)
        folds.append({"held_out": held, "fitted_on": rest, "windows": s.windows, "min_start": start,
                      "rollout_mse": s.rollout_mse, "rollout_mse_5d": s.rollout_mse_5d,
                      "position_error_m": s.horizon_position_error_m})  # fmt: skip
        weights.append(s.windows)
    if not folds:
        raise KinofleetError(f"an error estimate needs trajectories of at least {horizon + 1} transitions")
    w = np.asarray(weights, dtype=np.float64) / sum(weights)

    def mean(key: str) -> float:
        return float(sum(wi * f[key] for wi, f in zip(w, folds)))

    cov = None
    reach = trajectories if reach is None else list(reach)
    if fleet_envelope is not None and reach[0].states.shape[1] == 5:
        cov = coverage(envelope(reach), fleet_envelope)
    return ErrorEstimate(
        rollout_mse=mean("rollout_mse"), rollout_mse_5d=mean("rollout_mse_5d"),
        position_error_m=mean("position_error_m"), folds=folds, coverage=cov, horizon=horizon, stride=stride,
        min_start=min_start,
    )  # fmt: skip
