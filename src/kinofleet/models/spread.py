"""Predictive spread of a model fitted on a few trajectories: a calibrated jackknife (issue 22, part 2).

The error estimate leaves each of the new vehicle's K trajectories out once
(:mod:`kinofleet.fleet.estimate`): its K fold models, each fitted on all but one trajectory, are
kept in the model folder (``members/0`` .. ``members/K-1``, each a model folder of its own) with
two tables in ``config.json`` ``spread``, both over the pose along the horizon — position ``x``,
``y`` (m, in the yaw frame of the window's start) and heading ``yaw`` (rad) after 1 .. H steps:

- ``residual_std`` (H, 3): the RMS error of each fold on the trajectory it did not see, pooled —
  the predictive standard deviation where the model's data reaches;
- ``reference_spread`` (H, 3): the folds' mean disagreement (standard deviation over members) on
  the windows the model was fitted on.

From a state and actions, with ``s`` (H, 3) the folds' disagreement there, the predictive standard
deviation is ``scale * residual_std * max(1, s / reference_spread)`` per step and pose component
(rule ``widened``): where the folds disagree more than on the driving they were fitted on, the
model is extrapolating and the spread widens in proportion; rule ``constant`` keeps
``scale * residual_std``. ``scale`` (:data:`SCALE`) corrects the folds' residuals, which come from
models fitted on one trajectory fewer than the model itself. The
mean is the model's own prediction, so its accuracy is unchanged. The nominal 90 % region of the
position after H steps is the ellipse ``(dx / sx)^2 + (dy / sy)^2 <= -2 ln 0.1`` (a 2-D Gaussian).
Which rule, and how well it covers: docs/decisions.md, "Predictive spread (issue 22)".

    >>> sm = load_spread("mycar-model")                      # doctest: +SKIP
    >>> mean, std = sm.rollout_spread(state0, actions)       # (B, H, 6) targets, (B, H, 3) pose std
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from kinofleet.data.files import CONFIG_FILE, read_json_or_empty
from kinofleet.data.transitions import Windows, make_windows
from kinofleet.errors import KinofleetError
from kinofleet.models.bicycle import BicycleModel
from kinofleet.models.bicycle import simulate as bicycle_simulate
from kinofleet.models.folders import load_folder
from kinofleet.models.predictors import lift_to_world
from kinofleet.models.scoring import rollout_predictions

MEMBERS = "members"  # sub-folder of a model folder with its fold models
RULES = ("widened", "constant")
POSE_NAMES = ("x", "y", "yaw")
CHI2_2D_90 = -2.0 * math.log(0.1)  # 90 % quantile of a chi-square with 2 degrees of freedom
TINY = 1e-9
SCALE = 0.8  # factor on the predictive std: the lowest mean NLL by leave-one-vehicle-out (docs/decisions.md)


def poses(targets: np.ndarray) -> np.ndarray:
    """(W, H, 6) per-step targets -> (W, H, 3) pose after each step: x, y (yaw frame of the start), yaw.

    Step h's ``(dx, dy)`` is in the frame at t+h, rotated by the yaw accumulated before it (as in
    :func:`kinofleet.models.scoring.horizon_positions`, of which the last step is the position).
    """
    targets = np.asarray(targets, dtype=np.float64)
    dyaw = targets[..., 5]
    yaw_before = np.cumsum(dyaw, axis=1) - dyaw  # (W, H)
    c, s = np.cos(yaw_before), np.sin(yaw_before)
    x = np.cumsum(c * targets[..., 0] - s * targets[..., 1], axis=1)
    y = np.cumsum(s * targets[..., 0] + c * targets[..., 1], axis=1)
    return np.stack([x, y, np.cumsum(dyaw, axis=1)], axis=-1)


def member_targets(members: Sequence, state0: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(K, W, H, 6) targets predicted by each member from ``state0`` (W, S) under ``actions`` (W, H, A);
    bicycle members (one parameter vector each) run as one simulation of all their parameters."""
    if len(members) > 1 and all(isinstance(m, BicycleModel) for m in members):
        substeps = {m.config.substeps for m in members}
        if len(substeps) == 1:
            return bicycle_simulate(np.stack([m.x for m in members]), state0, actions, substeps=substeps.pop())
    return np.stack([rollout_predictions(m, state0, actions) for m in members])


def member_poses(members: Sequence, state0: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(K, W, H, 3) poses predicted by each member from ``state0`` (W, S) under ``actions`` (W, H, A)."""
    y = member_targets(members, np.asarray(state0), np.asarray(actions))  # (K, W, H, 6)
    k, w, h, _ = y.shape
    return poses(y.reshape(k * w, h, 6)).reshape(k, w, h, 3)


@dataclass(frozen=True)
class SpreadTables:
    """The two (H, 3) tables of the module doc and the rule that combines them."""

    residual_std: np.ndarray
    reference_spread: np.ndarray
    members: int
    rule: str = "widened"
    scale: float = 1.0  # factor on the predictive std (SCALE: chosen by leave-one-vehicle-out)

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise KinofleetError(f"spread rule {self.rule!r}: expected one of {', '.join(RULES)}")

    @property
    def horizon(self) -> int:
        return len(self.residual_std)

    def std(self, disagreement: np.ndarray) -> np.ndarray:
        """Predictive std (..., T, 3) from the members' disagreement (..., T, 3), T <= :attr:`horizon`."""
        t = disagreement.shape[-2]
        if t > self.horizon:
            raise KinofleetError(f"the spread covers {self.horizon} steps, asked for {t}")
        res, ref = self.scale * self.residual_std[:t], self.reference_spread[:t]
        if self.rule == "constant":
            return np.broadcast_to(res, disagreement.shape).copy()
        return res * np.maximum(1.0, disagreement / np.maximum(ref, TINY))

    def to_json(self) -> dict:
        return {"method": "calibrated jackknife (leave-one-trajectory-out folds)", "rule": self.rule,
                "scale": self.scale, "members": self.members, "pose": list(POSE_NAMES),
                "residual_std": self.residual_std.tolist(), "reference_spread": self.reference_spread.tolist()}  # fmt: skip

    @classmethod
    def from_json(cls, d: dict, where: str = "spread") -> SpreadTables:
        try:
            res, ref = (
                np.asarray(d["residual_std"], dtype=np.float64),
                np.asarray(d["reference_spread"], dtype=np.float64),
            )
            members, rule, scale = int(d["members"]), str(d.get("rule", "widened")), float(d.get("scale", 1.0))
        except (KeyError, TypeError, ValueError) as e:
            raise KinofleetError(f"{where}: field 'spread' is malformed ({e})") from None
        if res.ndim != 2 or res.shape[1] != 3 or res.shape != ref.shape:
            raise KinofleetError(f"{where}: field 'spread' needs two (H, 3) tables, got {res.shape} and {ref.shape}")
        return cls(res, ref, members, rule, scale)


def fit_tables(
    folds: Sequence[tuple[object, Windows]], members: Sequence, fitted: Windows, *, rule: str = "widened",
    scale: float | None = None,
) -> SpreadTables:  # fmt: skip
    """The tables from ``folds`` (each fold model with the windows of the trajectory it did not see)
    and the ``members`` (the same fold models) on the ``fitted`` windows of every trajectory."""
    if len(members) < 2:
        raise KinofleetError(f"a spread needs at least 2 fold models, got {len(members)}")
    errors = [poses(rollout_predictions(m, w.state0, w.actions)) - poses(w.targets) for m, w in folds]
    err = np.concatenate(errors)  # (sum W, H, 3)
    err[..., 2] = np.angle(np.exp(1j * err[..., 2]))  # heading error wrapped to (-pi, pi]
    residual = np.sqrt((err**2).mean(axis=0))  # (H, 3)
    reference = member_poses(members, fitted.state0, fitted.actions).std(axis=0).mean(axis=0)  # (H, 3)
    return SpreadTables(residual, reference, len(members), rule, SCALE if scale is None else scale)


def predict(model, members: Sequence, tables: SpreadTables, state0: np.ndarray, actions: np.ndarray):
    """``(targets (W, H, 6), pose std (W, H, 3))``: the model's prediction and its predictive spread."""
    mean = rollout_predictions(model, state0, actions)
    return mean, tables.std(member_poses(members, state0, actions).std(axis=0))


def calibration(mean_targets: np.ndarray, std: np.ndarray, true_targets: np.ndarray) -> dict:
    """How well the spread describes the true positions after H steps: the share of windows inside
    the nominal 90 % ellipse (``coverage_90``), the mean Gaussian negative log-likelihood of the 2-D
    position (nats) and the mean ellipse radii (m)."""
    p_hat, p = poses(mean_targets)[:, -1, :2], poses(true_targets)[:, -1, :2]  # (W, 2)
    sd = np.maximum(np.asarray(std)[:, -1, :2], TINY)  # (W, 2)
    m2 = (((p - p_hat) / sd) ** 2).sum(axis=1)  # squared Mahalanobis distance (W,)
    nll = 0.5 * m2 + np.log(2.0 * math.pi * sd[:, 0] * sd[:, 1])
    return {"windows": len(m2), "coverage_90": float((m2 <= CHI2_2D_90).mean()), "nll": float(nll.mean()),
            "radius_90_m": [float(r) for r in (math.sqrt(CHI2_2D_90) * sd).mean(axis=0)]}  # fmt: skip


def save_members(model_dir: str | Path, members: Sequence, held_out: Sequence[int]) -> None:
    """Write each fold model into ``model_dir/members/i`` (its own folder format)."""
    for i, (m, h) in enumerate(zip(members, held_out)):
        m.save(Path(model_dir) / MEMBERS / str(i), record={"member": i, "held_out_trajectory": int(h)})


class SpreadModel:
    """A model folder's model with its members and tables: ``rollout`` as the model,
    ``rollout_spread`` also the pose std (torch in, torch out), ``pose_std`` the std alone in torch
    (what the controller's risk term calls, :mod:`kinofleet.control.mppi`)."""

    def __init__(self, model, members: Sequence, tables: SpreadTables) -> None:
        self.model, self.members, self.tables = model, list(members), tables
        self._res = torch.as_tensor(tables.residual_std, dtype=torch.float32)  # (H, 3)
        self._ref = torch.as_tensor(np.maximum(tables.reference_spread, TINY), dtype=torch.float32)
        self._torch = all(isinstance(m, torch.nn.Module) for m in self.members)  # else: numpy (the bicycle)

    @property
    def horizon(self) -> int:
        """The longest horizon the spread covers (the error estimate's)."""
        return self.tables.horizon

    def pose_std(self, state0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predictive pose std (N, T, 3) from ``state0`` (N, S) under ``actions`` (N, T, A), T <= H, in torch."""
        t = actions.shape[1]
        if t > self.horizon:
            raise KinofleetError(f"the spread covers {self.horizon} steps, asked for {t}")
        with torch.no_grad():
            if self._torch:
                targets = torch.stack([m.rollout(state0, actions).float() for m in self.members])  # (K, N, T, 6)
            else:
                s0, acts = state0.detach().double().cpu().numpy(), actions.detach().double().cpu().numpy()
                targets = torch.from_numpy(member_targets(self.members, s0, acts)).float()
            zero = targets.new_zeros(3)
            p = torch.stack([lift_to_world(y, zero) for y in targets])  # (K, N, T, 3)
        disagreement = p.std(dim=0, unbiased=False)  # (N, T, 3)
        if self.tables.rule == "constant":
            return self._res[:t].expand_as(disagreement)
        return self._res[:t] * torch.clamp(disagreement / self._ref[:t], min=1.0)

    def rollout(self, state0, actions):
        return self.model.rollout(state0, actions)

    def rollout_spread(self, state0, actions) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S), (B, H, A) -> targets (B, H, 6), pose std (B, H, 3)."""
        s0 = torch.as_tensor(state0).detach().cpu().numpy()
        acts = torch.as_tensor(actions).detach().cpu().numpy()
        mean, std = predict(self.model, self.members, self.tables, s0, acts)
        return torch.from_numpy(mean), torch.from_numpy(std)


def load_spread(model_dir: str | Path, model=None) -> SpreadModel | None:
    """The :class:`SpreadModel` of a model folder (``model``: the folder's model, if already loaded),
    or None when it records no spread."""
    model_dir = Path(model_dir)
    meta = read_json_or_empty(model_dir / CONFIG_FILE)
    if "spread" not in meta:
        return None
    tables = SpreadTables.from_json(meta["spread"], str(model_dir / CONFIG_FILE))
    members = [load_folder(model_dir / MEMBERS / str(i)).model for i in range(tables.members)]
    return SpreadModel(load_folder(model_dir).model if model is None else model, members, tables)


def from_folds(
    members: Sequence, trajectories: Sequence, estimate: dict, *, rule: str = "widened", scale: float | None = None
) -> SpreadTables:
    """The tables of the fold models ``members`` of an error estimate (its ``to_json()``: each fold's
    held-out trajectory and first window) on the (model-state) ``trajectories`` they were fitted from."""
    folds = estimate["folds"]
    if len(members) != len(folds):
        raise KinofleetError(f"a spread needs one model per fold: {len(members)} models, {len(folds)} folds")
    h, stride = estimate["horizon"], estimate["stride"]
    held = [(m, make_windows([trajectories[f["held_out"]]], h, stride, f["min_start"])) for m, f in zip(members, folds)]
    return fit_tables(held, members, make_windows(trajectories, h, stride, 0), rule=rule, scale=scale)
