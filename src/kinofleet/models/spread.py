"""Predictive spread of a model fitted on a few trajectories: a calibrated jackknife (issue 22, part 2).

The error estimate's K fold models (each fitted on all but one trajectory) are kept in the model
folder (``members/0`` .. ``members/K-1``) with three (H, 3) tables in ``config.json`` ``spread``,
over the pose ``x``, ``y`` (m, yaw frame of the window's start), ``yaw`` (rad) after 1 .. H steps:
``residual_std`` (the folds' RMS error on the trajectory each did not see), ``inner_std`` (the
model's own RMS error on its fitted windows) and ``reference_spread`` (the folds' mean disagreement
on the fitted windows). With ``s`` the folds' disagreement on a rollout, the predictive std is
``scale * base * max(1, s / reference_spread)`` (rule ``widened``; ``constant``: ``scale * base``),
``base = sqrt(blend * inner_std**2 + (1 - blend) * residual_std**2)``: the folds over-state the
model's error (one trajectory fewer), its in-sample error under-states it, and the spread widens
where the folds disagree more than on their own driving. The mean is the model's own prediction.
The nominal 90 % region of the position after H steps is the ellipse ``(dx/sx)^2 + (dy/sy)^2 <=
-2 ln 0.1``. ``blend`` and ``scale`` are chosen by leave-one-vehicle-out: docs/decisions.md,
"Predictive spread (issue 22, part 2)".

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
# chosen by leave-one-vehicle-out on the training fleet (docs/decisions.md, "Predictive spread"):
BLEND = 0.9  # weight of the model's in-sample error in the base std (0: the folds' alone)
SCALE = 1.1  # factor on the predictive std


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
    """The (H, 3) tables of the module doc and the rule that combines them (no ``inner_std``: the
    folds' residual alone, as in models written before the blend)."""

    residual_std: np.ndarray
    reference_spread: np.ndarray
    members: int
    rule: str = "widened"
    scale: float = 1.0  # factor on the predictive std (SCALE: chosen by leave-one-vehicle-out)
    inner_std: np.ndarray | None = None
    blend: float = 0.0  # weight of inner_std in the base std (BLEND: chosen by leave-one-vehicle-out)

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise KinofleetError(f"spread rule {self.rule!r}: expected one of {', '.join(RULES)}")
        if not 0.0 <= self.blend <= 1.0:
            raise KinofleetError(f"spread blend {self.blend}: expected a weight in [0, 1]")

    def base(self) -> np.ndarray:
        """(H, 3) base std: ``sqrt(blend * inner_std**2 + (1 - blend) * residual_std**2)``."""
        if self.inner_std is None:
            return self.residual_std
        return np.sqrt(self.blend * self.inner_std**2 + (1.0 - self.blend) * self.residual_std**2)

    @property
    def horizon(self) -> int:
        return len(self.residual_std)

    def std(self, disagreement: np.ndarray) -> np.ndarray:
        """Predictive std (..., T, 3) from the members' disagreement (..., T, 3), T <= :attr:`horizon`."""
        t = disagreement.shape[-2]
        if t > self.horizon:
            raise KinofleetError(f"the spread covers {self.horizon} steps, asked for {t}")
        res, ref = self.scale * self.base()[:t], self.reference_spread[:t]
        if self.rule == "constant":
            return np.broadcast_to(res, disagreement.shape).copy()
        return res * np.maximum(1.0, disagreement / np.maximum(ref, TINY))

    def to_json(self) -> dict:
        d = {"method": "calibrated jackknife (leave-one-trajectory-out folds)", "rule": self.rule,
             "scale": self.scale, "members": self.members, "pose": list(POSE_NAMES),
             "residual_std": self.residual_std.tolist(), "reference_spread": self.reference_spread.tolist()}  # fmt: skip
        if self.inner_std is not None:
            d.update(inner_std=self.inner_std.tolist(), blend=self.blend)
        return d

    @classmethod
    def from_json(cls, d: dict, where: str = "spread") -> SpreadTables:
        try:
            res, ref = (
                np.asarray(d["residual_std"], dtype=np.float64),
                np.asarray(d["reference_spread"], dtype=np.float64),
            )
            members, rule, scale = int(d["members"]), str(d.get("rule", "widened")), float(d.get("scale", 1.0))
            inner = None if d.get("inner_std") is None else np.asarray(d["inner_std"], dtype=np.float64)
            blend = float(d.get("blend", 0.0))
        except (KeyError, TypeError, ValueError) as e:
            raise KinofleetError(f"{where}: field 'spread' is malformed ({e})") from None
        if res.ndim != 2 or res.shape[1] != 3 or res.shape != ref.shape:
            raise KinofleetError(f"{where}: field 'spread' needs two (H, 3) tables, got {res.shape} and {ref.shape}")
        if inner is not None and inner.shape != res.shape:
            raise KinofleetError(f"{where}: field 'spread' inner_std is {inner.shape}, expected {res.shape}")
        return cls(res, ref, members, rule, scale, inner, blend)


def error_rms(err: np.ndarray) -> np.ndarray:
    """(W, H, 3) pose errors -> (H, 3) RMS over the windows, the heading error wrapped to (-pi, pi]."""
    err = np.array(err, dtype=np.float64)
    err[..., 2] = np.angle(np.exp(1j * err[..., 2]))
    return np.sqrt((err**2).mean(axis=0))


def pose_rms(pairs: Sequence[tuple[object, Windows]]) -> np.ndarray:
    """(H, 3) RMS pose error of each model on its windows, pooled over all the windows (heading wrapped)."""
    return error_rms(
        np.concatenate([poses(rollout_predictions(m, w.state0, w.actions)) - poses(w.targets) for m, w in pairs])
    )


def fit_tables(
    folds: Sequence[tuple[object, Windows]], members: Sequence, fitted: Windows, *, rule: str = "widened",
    scale: float | None = None, inner: tuple[object, Windows] | None = None, blend: float | None = None,
) -> SpreadTables:  # fmt: skip
    """The tables from ``folds`` (each fold model with the windows of the trajectory it did not see)
    and the ``members`` (the same fold models) on the ``fitted`` windows of every trajectory;
    ``inner``: the model with the windows it was fitted on (its in-sample error, ``inner_std``)."""
    if len(members) < 2:
        raise KinofleetError(f"a spread needs at least 2 fold models, got {len(members)}")
    residual = pose_rms(folds)
    reference = member_poses(members, fitted.state0, fitted.actions).std(axis=0).mean(axis=0)  # (H, 3)
    inner_std = None if inner is None else pose_rms([inner])
    return SpreadTables(residual, reference, len(members), rule, SCALE if scale is None else scale, inner_std,
                        (BLEND if blend is None else blend) if inner is not None else 0.0)  # fmt: skip


def predict(model, members: Sequence, tables: SpreadTables, state0: np.ndarray, actions: np.ndarray):
    """``(targets (W, H, 6), pose std (W, H, 3))``: the model's prediction and its predictive spread."""
    mean = rollout_predictions(model, state0, actions)
    return mean, tables.std(member_poses(members, state0, actions).std(axis=0))


def calibration(mean_targets: np.ndarray, std: np.ndarray, true_targets: np.ndarray) -> dict:
    """How well the spread describes the true positions after H steps: the share of windows inside
    the nominal 90 % ellipse (``coverage_90``), the mean Gaussian negative log-likelihood of the 2-D
    position (nats) and the mean ellipse radii (m)."""
    return position_calibration(
        poses(true_targets)[:, -1, :2] - poses(mean_targets)[:, -1, :2], np.asarray(std)[:, -1, :2]
    )


def position_calibration(err: np.ndarray, std: np.ndarray) -> dict:
    """:func:`calibration` from the position errors (W, 2) and their predicted std (W, 2)."""
    sd = np.maximum(np.asarray(std), TINY)  # (W, 2)
    m2 = ((np.asarray(err) / sd) ** 2).sum(axis=1)  # squared Mahalanobis distance (W,)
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
        self._res = torch.as_tensor(tables.scale * tables.base(), dtype=torch.float32)  # (H, 3)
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
    members: Sequence, trajectories: Sequence, estimate: dict, *, model=None, rule: str = "widened",
    scale: float | None = None, blend: float | None = None,
) -> SpreadTables:  # fmt: skip
    """The tables of the fold models ``members`` of an error estimate (its ``to_json()``: each fold's
    held-out trajectory and first window) on the (model-state) ``trajectories`` they were fitted from;
    ``model`` (fitted on all of them) gives ``inner_std``, on its windows from the estimate's first."""
    folds = estimate["folds"]
    if len(members) != len(folds):
        raise KinofleetError(f"a spread needs one model per fold: {len(members)} models, {len(folds)} folds")
    h, stride = estimate["horizon"], estimate["stride"]
    held = [(m, make_windows([trajectories[f["held_out"]]], h, stride, f["min_start"])) for m, f in zip(members, folds)]
    inner = None
    if model is not None:
        w = make_windows(trajectories, h, stride, estimate["min_start"])
        inner = (model, w if len(w.state0) else make_windows(trajectories, h, stride, 0))
    return fit_tables(held, members, make_windows(trajectories, h, stride, 0), rule=rule, scale=scale, inner=inner,
                      blend=blend)  # fmt: skip
