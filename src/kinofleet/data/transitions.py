"""Transitions: states, actions, body-frame targets and H-step windows (paper §IV-A, docs/protocol.md §3, §8).

For a trajectory of logged poses ``p_t = (x, y, z, roll, pitch, yaw)`` and commands ``u_t``:

- target ``y_t = [dx, dy, dz, roll_{t+1}, pitch_{t+1}, dyaw]``: the pose change from t to t+1 in
  the gravity-aligned body frame at t (rotated by yaw only), yaw change wrapped to (-π, π];
- state ``s_t = [roll_t, pitch_t, yaw_rate_t, v_t]`` with ``yaw_rate_t = dyaw_{t-1}/dt`` and
  ``v_t = dx_{t-1}/dt`` (finite differences of the previous transition), plus
  ``v_lat_t = dy_{t-1}/dt`` in the optional extended state;
- action ``u_t = [steer_cmd_t, speed_cmd_t]``.

Because the state is a function of the previous target, :func:`next_state` turns a model's own
predicted target into the next state exactly as the data defines it, which is what an
autoregressive rollout needs. A trajectory of T logged steps gives T-2 transitions (t = 1..T-2).

    >>> import numpy as np
    >>> rows = np.zeros((5, 15)); rows[:, 1] = np.arange(5) * 0.25  # x grows 0.25 m per step
    >>> tr = trajectory_transitions(rows)
    >>> tr.states[:, 3]  # v = dx / dt = 5 m/s
    array([5., 5., 5.])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kinofleet.data.frames import world_to_yaw_frame, wrap_angle
from kinofleet.data.schema import COL, COMMAND_COLUMNS, DT, POSE_COLUMNS
from kinofleet.errors import KinofleetError

STATE_NAMES: tuple[str, ...] = ("roll", "pitch", "yaw_rate", "v")
EXTENDED_STATE_NAMES: tuple[str, ...] = STATE_NAMES + ("v_lat",)
ACTION_NAMES: tuple[str, ...] = ("steer_cmd", "speed_cmd")
TARGET_NAMES: tuple[str, ...] = ("dx", "dy", "dz", "roll", "pitch", "dyaw")
# Floors of the fleet-wide metric scales (docs/protocol.md §8): 1 mm for positions, 1 mrad for angles.
METRIC_SCALE_FLOORS: tuple[float, ...] = (1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)

_POSE = [COL[c] for c in POSE_COLUMNS]
_CMD = [COL[c] for c in COMMAND_COLUMNS]
# next state from a target: roll_{t+1}, pitch_{t+1}, dyaw/dt, dx/dt (, dy/dt)
_NEXT_STATE_INDEX = [3, 4, 5, 0]
_NEXT_STATE_INDEX_EXT = [3, 4, 5, 0, 1]


def state_names(extended: bool = False) -> tuple[str, ...]:
    return EXTENDED_STATE_NAMES if extended else STATE_NAMES


def trajectory_targets(poses: np.ndarray) -> np.ndarray:
    """(T, 6) world poses -> (T-1, 6) targets ``y_t`` for t = 0..T-2."""
    d = poses[1:] - poses[:-1]  # (T-1, 6)
    yaw = poses[:-1, 5]
    dx, dy = world_to_yaw_frame(d[:, 0], d[:, 1], yaw)
    return np.stack([dx, dy, d[:, 2], poses[1:, 3], poses[1:, 4], wrap_angle(d[:, 5])], axis=1)


def next_state(target, dt: float = DT, extended: bool = False):
    """Target ``y_t`` (..., 6) -> state ``s_{t+1}`` (..., S); works on numpy arrays and torch tensors."""
    s = target[..., _NEXT_STATE_INDEX_EXT if extended else _NEXT_STATE_INDEX] * 1.0  # a copy
    s[..., 2:] = s[..., 2:] / dt
    return s


@dataclass(frozen=True)
class Transitions:
    """Transitions of one trajectory: ``states`` (N, S), ``actions`` (N, A), ``targets`` (N, 6)."""

    states: np.ndarray
    actions: np.ndarray
    targets: np.ndarray

    def __len__(self) -> int:
        return len(self.targets)

    def tokens(self) -> np.ndarray:
        """Encoder tokens ``x_t = [s_t, u_t, y_t]`` (N, S + A + 6)."""
        return np.concatenate([self.states, self.actions, self.targets], axis=1)


def trajectory_transitions(rows: np.ndarray, extended: bool = False) -> Transitions:
    """(T, 15) logged rows (FLOAT_COLUMNS) of one trajectory -> its T-2 transitions."""
    if len(rows) < 3:
        raise ValueError(f"a trajectory needs at least 3 logged steps for one transition, got {len(rows)}")
    y = trajectory_targets(rows[:, _POSE])  # (T-1, 6): y_0..y_{T-2}
    states = next_state(y[:-1], DT, extended)  # s_1..s_{T-2} from y_0..y_{T-3}
    return Transitions(states=states, actions=rows[1:-1][:, _CMD].copy(), targets=y[1:])


@dataclass(frozen=True)
class Windows:
    """H-step windows for rollouts: initial state, actions and true targets/states along the window.

    ``state0`` (W, S), ``actions`` (W, H, A), ``targets`` (W, H, 6), ``states`` (W, H, S) with
    ``states[:, 0] == state0``.
    """

    state0: np.ndarray
    actions: np.ndarray
    targets: np.ndarray
    states: np.ndarray

    def __len__(self) -> int:
        return len(self.state0)


def window_starts(n: int, horizon: int = 16, stride: int = 1, min_start: int = 0) -> np.ndarray:
    """Start rows of the windows of one trajectory of ``n`` transitions (the order every scorer uses).

    Windows start every ``stride`` from ``min_start`` (a history-conditioned model such as AnyCar
    needs ``min_start`` transitions before a window) while ``horizon`` transitions remain.
    """
    if min_start < 0:
        raise ValueError(f"min_start must be >= 0, got {min_start}")
    return np.arange(min_start, max(min_start, n - horizon + 1), stride)


def make_windows(trajs: Sequence[Transitions], horizon: int = 16, stride: int = 1, min_start: int = 0) -> Windows:
    """Every window of ``horizon`` consecutive transitions (start every ``stride`` from ``min_start``) of each trajectory."""
    s0, acts, tgts, sts = [], [], [], []
    for tr in trajs:
        starts = window_starts(len(tr), horizon, stride, min_start)
        if len(starts) == 0:
            continue
        idx = starts[:, None] + np.arange(horizon)[None, :]  # (W, H)
        sts.append(tr.states[idx])
        acts.append(tr.actions[idx])
        tgts.append(tr.targets[idx])
        s0.append(tr.states[idx[:, 0]])
    if not s0:
        raise KinofleetError(
            f"no trajectory has the {min_start + horizon + 2} logged steps one {horizon}-step window"
            + (f" after {min_start} steps of history" if min_start else "")
            + " needs"
        )
    return Windows(np.concatenate(s0), np.concatenate(acts), np.concatenate(tgts), np.concatenate(sts))


@dataclass(frozen=True)
class Normalization:
    """Per-feature mean/std of states, actions and targets, fitted on a model's training data."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    target_mean: np.ndarray
    target_std: np.ndarray

    @classmethod
    def fit(cls, trajs: Sequence[Transitions], min_std: float = 1e-6) -> Normalization:
        s = np.concatenate([t.states for t in trajs])
        a = np.concatenate([t.actions for t in trajs])
        y = np.concatenate([t.targets for t in trajs])

        def ms(x):
            return x.mean(0), np.maximum(x.std(0), min_std)

        return cls(*ms(s), *ms(a), *ms(y))

    def to_json(self) -> dict:
        return {k: [float(v) for v in getattr(self, k)] for k in self.__dataclass_fields__}

    @classmethod
    def from_json(cls, d: dict) -> Normalization:
        """Read :meth:`to_json`'s form back; ValueError unless every std is positive and every value finite."""
        norm = cls(**{k: np.asarray(d[k], dtype=np.float64) for k in cls.__dataclass_fields__})
        for k in cls.__dataclass_fields__:
            v = getattr(norm, k)
            if v.ndim != 1 or not np.isfinite(v).all() or (k.endswith("_std") and not (v > 0).all()):
                what = "positive finite numbers" if k.endswith("_std") else "finite numbers"
                raise ValueError(f"{k} must be a list of {what}, got {d[k]!r}")
        return norm


def model_io_fields(extended: bool, normalization: Normalization, horizon: int) -> dict:
    """What a state-based model folder's ``config.json`` records about its inputs and outputs: the state
    kind and the state, action and target names, the rollout horizon and the normalisation."""
    return {
        "state_kind": "extended" if extended else "paper",
        "state_names": list(state_names(extended)),
        "action_names": list(ACTION_NAMES),
        "target_names": list(TARGET_NAMES),
        "horizon": horizon,
        "normalization": normalization.to_json(),
    }


def read_metric_scales(recorded, where: str) -> np.ndarray:
    """The six metric scales of a ``{dx: .., dy: .., ..}`` mapping stored in a file (``where`` names
    the file); KinofleetError unless all six are positive finite numbers."""
    try:
        values = np.array([float(recorded[k]) for k in TARGET_NAMES])
    except (KeyError, TypeError, ValueError):
        values = None
    if values is None or not (np.isfinite(values).all() and (values > 0).all()):
        raise KinofleetError(
            f"{where}: field 'metric_scales' must map {', '.join(TARGET_NAMES)} to positive numbers, got {recorded!r}"
        )
    return values


def metric_scales(trajs: Sequence[Transitions]) -> np.ndarray:
    """Fleet-wide per-target scales of the rollout metric (docs/protocol.md §8): std with 1 mm / 1 mrad floors."""
    y = np.concatenate([t.targets for t in trajs])
    return np.maximum(y.std(0), np.asarray(METRIC_SCALE_FLOORS))
