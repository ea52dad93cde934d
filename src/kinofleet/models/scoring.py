"""The evaluation metric of docs/protocol.md §8, for any model that maps (state, action) to a target.

Every method is scored on the same held-out test trajectories of the new vehicle: each window of
``H = 16`` consecutive transitions is rolled out autoregressively from its true initial state with
its true actions (a predicted target becomes the next state through
:func:`kinofleet.data.transitions.next_state`, as the data defines it), and the predicted targets are
compared with the true ones in units standardised by fixed fleet-wide scales (docs/protocol.md §8; floors of
1 mm and 1 mrad), so that every method is judged on one scale:

- **rollout MSE**: mean over windows, steps and the six target dimensions (the paper's figure),
  with the standard deviation over windows of the per-window MSE; also without ``dz`` (five
  dimensions), whose per-step flat-ground noise would otherwise weigh as much as ``dx``;
- **horizon position error**: the distance in metres between the predicted and the true position
  after H steps (body-frame steps chained through the predicted and true yaw changes).

Models are composed, not inherited: anything callable as ``model(state (B, S), action (B,
A)) -> target (B, 6)`` on torch tensors in physical units works — a :class:`KinodynamicsModel`, a
baseline, an analytic model. A model with a ``rollout(state0, actions)`` method (B, S), (B, H, A)
-> (B, H, 6) is rolled out by that method (same maths, faster); a model that predicts whole
windows another way can score its (W, H, 6) predictions with :func:`score_predictions`.

A saved model folder of any method is scored by :mod:`kinofleet.fleet.evaluate`.

    >>> trajs = FleetDataset.open("test").transitions("new1")                 # doctest: +SKIP
    >>> score = evaluate_model(model, trajs, fleet.metric_scales)             # doctest: +SKIP
    >>> score.rollout_mse, score.rollout_mse_std, score.horizon_position_error_m  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from kinofleet.data.transitions import TARGET_NAMES, Transitions, Windows, make_windows, next_state

DZ = TARGET_NAMES.index("dz")
FIVE_DIMS = tuple(i for i in range(6) if i != DZ)


@dataclass(frozen=True)
class RolloutScore:
    """docs/protocol.md §8 metric over ``windows`` windows of ``horizon`` steps (means and population stds)."""

    rollout_mse: float  # 6 dimensions (the paper's)
    rollout_mse_std: float  # std over windows of the per-window 6-dim MSE
    rollout_mse_5d: float  # without dz
    rollout_mse_5d_std: float
    horizon_position_error_m: float  # mean over windows, metres
    horizon_position_error_std_m: float
    per_dimension: dict[str, float]  # MSE per target dimension
    windows: int
    horizon: int

    def to_json(self) -> dict:
        return asdict(self)


def _as_tensor(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float32)


@torch.no_grad()
def rollout_predictions(model: Callable, state0: np.ndarray, actions: np.ndarray, *, chunk: int = 8192) -> np.ndarray:
    """Predicted targets (W, H, 6) of ``model`` rolled out from ``state0`` (W, S) under ``actions`` (W, H, A).

    ``nn.Module`` models run in eval mode (their mode is restored afterwards).
    """
    extended = state0.shape[1] == 5
    module = model if isinstance(model, torch.nn.Module) else None
    was = module.training if module is not None else False
    if module is not None:
        module.eval()
    try:
        out = []
        for i in range(0, len(state0), chunk):
            s0, acts = _as_tensor(state0[i : i + chunk]), _as_tensor(actions[i : i + chunk])
            if hasattr(model, "rollout"):
                y = model.rollout(s0, acts)  # (B, H, 6)
            else:
                s, ys = s0, []
                for h in range(acts.shape[1]):
                    yh = torch.as_tensor(model(s, acts[:, h]), dtype=torch.float32)  # (B, 6)
                    ys.append(yh)
                    s = next_state(yh, extended=extended)  # (B, S)
                y = torch.stack(ys, dim=1)
            out.append(y.double().numpy())
        return np.concatenate(out)
    finally:
        if module is not None:
            module.train(was)


def horizon_positions(targets: np.ndarray) -> np.ndarray:
    """(W, H, 6) targets -> (W, 3) position after H steps in the yaw frame of each window's start.

    Step h's ``(dx, dy)`` is in the frame at t+h, rotated by the yaw accumulated before it.
    """
    dyaw = targets[..., 5]
    yaw = np.cumsum(dyaw, axis=1) - dyaw  # (W, H): yaw before each step
    dx, dy, dz = targets[..., 0], targets[..., 1], targets[..., 2]
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([(c * dx - s * dy).sum(1), (s * dx + c * dy).sum(1), dz.sum(1)], axis=1)


def score_predictions(pred: np.ndarray, true: np.ndarray, scales: Sequence[float]) -> RolloutScore:
    """docs/protocol.md §8 metric of predicted (W, H, 6) targets against the true ones, standardised by ``scales`` (6,)."""
    pred, true = np.asarray(pred, dtype=np.float64), np.asarray(true, dtype=np.float64)
    scales = np.asarray(scales, dtype=np.float64)
    if pred.shape != true.shape or pred.ndim != 3 or pred.shape[2] != 6:
        raise ValueError(f"predictions {pred.shape} and truth {true.shape} must both be (W, H, 6)")
    if scales.shape != (6,) or not (np.isfinite(scales).all() and (scales > 0).all()):
        raise ValueError(f"metric scales must be six positive numbers, got {scales}")
    se = ((pred - true) / scales) ** 2  # (W, H, 6)
    per_window = se.mean(axis=(1, 2))  # (W,)
    per_window_5 = se[..., list(FIVE_DIMS)].mean(axis=(1, 2))
    pos_err = np.linalg.norm(horizon_positions(pred) - horizon_positions(true), axis=1)  # (W,)
    dims = se.mean(axis=(0, 1))
    return RolloutScore(
        rollout_mse=float(per_window.mean()),
        rollout_mse_std=float(per_window.std()),
        rollout_mse_5d=float(per_window_5.mean()),
        rollout_mse_5d_std=float(per_window_5.std()),
        horizon_position_error_m=float(pos_err.mean()),
        horizon_position_error_std_m=float(pos_err.std()),
        per_dimension={k: float(v) for k, v in zip(TARGET_NAMES, dims)},
        windows=int(len(pred)),
        horizon=int(pred.shape[1]),
    )


def evaluate_windows(model: Callable, windows: Windows, scales: Sequence[float]) -> RolloutScore:
    """Score ``model`` on prepared windows (their states must be of the model's state kind)."""
    return score_predictions(rollout_predictions(model, windows.state0, windows.actions), windows.targets, scales)


def evaluate_model(
    model: Callable,
    trajectories: Sequence[Transitions],
    scales: Sequence[float],
    *,
    horizon: int = 16,
    stride: int = 1,
    min_start: int = 0,
) -> RolloutScore:
    """Score ``model`` on every ``horizon``-step window (start every ``stride`` from ``min_start``) of ``trajectories``.

    A model with a ``predict_windows(trajectories, horizon, stride, min_start) -> (W, H, 6)`` method
    (a history-conditioned model such as AnyCar, which needs the data before each window) predicts
    the windows itself, in :func:`kinofleet.data.transitions.make_windows` order; any other model is
    rolled out from each window's true initial state.
    """
    trajectories = list(trajectories)
    windows = make_windows(trajectories, horizon, stride, min_start)
    if hasattr(model, "predict_windows"):
        pred = model.predict_windows(trajectories, horizon=horizon, stride=stride, min_start=min_start)
        return score_predictions(pred, windows.targets, scales)
    return evaluate_windows(model, windows, scales)
