"""Any saved kinodynamics model as a *predictor*: H targets from the current state, the recent
history and candidate actions, in one call — what the controller (:mod:`kinofleet.control.mppi`) and the
ONNX export (:mod:`kinofleet.control.onnx_export`) both use.

Every model :func:`kinofleet.models.folders.load_folder` returns fits one of three forms:

- **plain** (history 0): the evaluator's interface, ``model(state (B, S), action (B, A)) -> (B, 6)``
  and, where the model has one, its faster ``rollout(state0, actions)`` (the paper's
  :class:`~kinofleet.models.kinodynamics.KinodynamicsModel` — From Scratch, neighbour, CAR, MAML —,
  kinofleet's :class:`~kinofleet.models.plain_mlp.PlainMLP`, a history-free
  :class:`~kinofleet.models.history_mlp.HistoryMLP`);
- **history step** (a :class:`~kinofleet.models.history_mlp.HistoryMLP` with K > 0): one step also reads
  the K states and actions before the current ones, and a rollout shifts that history by its own
  predicted states and the given actions (docs/protocol.md §3);
- **history window** (AnyCar, docs/protocol.md §9): the K transitions before a window (states,
  actions, targets) and up to H future actions give all the window's targets in one pass; the
  analytic bicycle's window (:class:`~kinofleet.models.bicycle.BicyclePredictor`) is its state and
  actions, its internal velocities and wheel angle carried through.

The :class:`History` a predictor is given holds the real past (rows ``t-K .. t-1``), shared by
every candidate action sequence (batch 1) or one per sequence; :func:`shift_history` appends one
transition. A rollout's targets are turned into world poses by :func:`lift_to_world`.

    >>> model, meta, k = load_folder("models/car")                        # doctest: +SKIP
    >>> pred = predictor_for(model, k)                                      # doctest: +SKIP
    >>> y = pred.rollout(state0, actions, history)  # (N, S), (N, T, A) -> (N, T, 6)  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from kinofleet.data.schema import DT, RATE_HZ
from kinofleet.data.transitions import ACTION_NAMES, TARGET_NAMES, next_state, state_names
from kinofleet.errors import KinofleetError

STEP, WINDOW = "step", "window"
HISTORY_FIELDS = ("states", "actions", "targets")  # every field a history may hold, in this order


@dataclass(frozen=True)
class History:
    """The K transitions before the current step: ``states`` (B, K, S), ``actions`` (B, K, A),
    ``targets`` (B, K, 6), rows ``t-K .. t-1``; B is 1 (shared) or the batch of the rollout."""

    states: Tensor
    actions: Tensor
    targets: Tensor

    @property
    def length(self) -> int:
        return int(self.states.shape[1])

    def expand(self, batch: int) -> History:
        """The same history for a batch of ``batch`` (a view when B is 1)."""
        return History(*(x.expand(batch, -1, -1) for x in (self.states, self.actions, self.targets)))

    def field(self, name: str) -> Tensor:
        return getattr(self, name)


def shift_history(history: History, state: Tensor, action: Tensor, target: Tensor) -> History:
    """``history`` with transition ``(state (B, S), action (B, A), target (B, 6))`` appended and its oldest dropped."""
    return History(
        torch.cat([history.states[:, 1:], state[:, None]], dim=1),
        torch.cat([history.actions[:, 1:], action[:, None]], dim=1),
        torch.cat([history.targets[:, 1:], target[:, None]], dim=1),
    )


def rollout_steps(
    step: Callable[..., Tensor], state0: Tensor, actions: Tensor, history: History | None, *, fields: tuple[str, ...],
    extended: bool, dt: float = DT,
) -> Tensor:  # fmt: skip
    """Autoregressive rollout of a one-step function: (N, S), (N, T, A) -> (N, T, 6).

    ``step(state, action, *history_fields)`` gives one target (N, 6); each target becomes the next
    state through :func:`kinofleet.data.transitions.next_state` and, when the step reads a history, the
    transition just predicted is appended to it (:func:`shift_history`).
    """
    n, t_steps, _ = actions.shape
    hist = history.expand(n) if history is not None else None
    s, out = state0, []
    for k in range(t_steps):
        u = actions[:, k]
        y = step(s, u, *(hist.field(f) for f in fields)) if hist is not None else step(s, u)  # (N, 6)
        out.append(y)
        if hist is not None:
            hist = shift_history(hist, s, u, y)
        s = next_state(y, dt=dt, extended=extended)  # (N, S)
    return torch.stack(out, dim=1)


@dataclass(frozen=True)
class InputSpec:
    """One input or output of an exported graph: name, shape (``"batch"``, ``"steps"`` or a size) and feature names."""

    name: str
    shape: tuple[int | str, ...]
    features: tuple[str, ...]

    def to_json(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "features": list(self.features)}

    @classmethod
    def from_json(cls, d: dict) -> InputSpec:
        return cls(str(d["name"]), tuple(d["shape"]), tuple(str(f) for f in d["features"]))


class Predictor:
    """A model behind one rollout interface (see the module docstring); subclasses set the form."""

    kind: str = STEP  # "step": one step per call; "window": all steps in one call
    history_fields: tuple[str, ...] = ()  # the fields of History the model reads

    def __init__(self, model, *, extended: bool, history: int = 0) -> None:
        self.model = model
        self.extended = extended
        self.history = history

    @property
    def state_dim(self) -> int:
        return 5 if self.extended else 4

    @property
    def max_steps(self) -> int | None:
        """Most steps one rollout may have (None: any)."""
        return None

    def rollout(self, state0: Tensor, actions: Tensor, history: History | None = None) -> Tensor:
        """Targets (N, T, 6) of ``actions`` (N, T, A) from ``state0`` (N, S) after ``history``, physical units."""
        raise NotImplementedError

    def export_module(self) -> tuple[nn.Module, list[InputSpec], InputSpec]:
        """The one-step graph to export (eval mode, physical units in and out), its inputs and its output."""
        raise NotImplementedError

    def check_history(self, history: History | None) -> None:
        if self.history and (history is None or history.length != self.history):
            got = "none" if history is None else f"{history.length} steps"
            raise KinofleetError(f"this model needs the last {self.history} transitions as history, got {got}")


def step_inputs(state_dim: int, extended: bool) -> list[InputSpec]:
    return [
        InputSpec("state", ("batch", state_dim), state_names(extended)),
        InputSpec("action", ("batch", len(ACTION_NAMES)), ACTION_NAMES),
    ]


TARGET_SPEC = InputSpec("target", ("batch", len(TARGET_NAMES)), TARGET_NAMES)


class _Step(nn.Module):
    """``(state, action) -> target`` of a plain model, for export."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        return self.model(state, action)


class PlainPredictor(Predictor):
    """A model without history: its own ``rollout`` where it has one, else steps of ``model(state, action)``."""

    @torch.no_grad()
    def rollout(self, state0: Tensor, actions: Tensor, history: History | None = None) -> Tensor:
        if hasattr(self.model, "rollout"):
            return torch.as_tensor(self.model.rollout(state0, actions), dtype=torch.float32)
        step = lambda s, u: torch.as_tensor(self.model(s, u), dtype=torch.float32)  # noqa: E731
        return rollout_steps(step, state0, actions, None, fields=(), extended=self.extended)

    def export_module(self):
        if not isinstance(self.model, nn.Module):
            raise KinofleetError(
                f"a {type(self.model).__name__} is not a torch module and has no predictor of its own: "
                "there is no graph to export"
            )
        own = getattr(self.model, "export_step", None)  # a lean one-step graph where the model has one
        module = own() if callable(own) else _Step(self.model).eval()
        return module, step_inputs(self.state_dim, self.extended), TARGET_SPEC


def model_rate_hz(meta: dict, where: str) -> float:
    """The rate (Hz) a model steps at: recorded in its folder, else that of every kinofleet dataset.

    Every fleet dataset is logged at the same rate (docs/protocol.md §2; the dataset reader refuses
    another), so a model trained by kinofleet steps at it; a folder recording another rate is refused.
    """
    rate = meta.get("rate_hz", RATE_HZ)
    if not isinstance(rate, int | float) or abs(float(rate) - RATE_HZ) > 1e-9:
        raise KinofleetError(f"{where}: field 'rate_hz' must be {RATE_HZ:g}, got {rate!r}")
    return float(rate)


def predictor_for(model, history: int, meta: dict | None = None) -> Predictor:
    """The predictor of a loaded model (``history``: the transitions it needs): the model's own
    (``model.predictor()``, e.g. AnyCar's window or a history MLP's step) where it has one, else a plain one."""
    own = getattr(model, "predictor", None)
    if callable(own):
        return own()
    if history:
        raise KinofleetError(f"a {type(model).__name__} needing {history} transitions of history has no predictor")
    meta = meta or {}
    kind = meta.get("state_kind")
    extended = kind == "extended" if kind is not None else bool(getattr(model.config, "extended", False))
    return PlainPredictor(model, extended=extended)


def lift_to_world(targets: Tensor, pose0: Tensor) -> Tensor:
    """World poses (N, T, 3) ``x, y, yaw`` after each step of body-frame ``targets`` (N, T, 6) from ``pose0`` (3,) or (N, 3).

    Step k's ``(dx, dy)`` is in the gravity-aligned frame at step k (docs/protocol.md §3), i.e.
    rotated by the yaw reached before it: ``yaw_k = yaw0 + Σ_{j<k} dyaw_j``.
    """
    pose0 = pose0.reshape(-1, 3)
    dyaw = targets[..., 5]  # (N, T)
    yaw_after = pose0[:, 2:3] + torch.cumsum(dyaw, dim=1)  # (N, T)
    yaw_before = yaw_after - dyaw
    c, s = torch.cos(yaw_before), torch.sin(yaw_before)
    dx, dy = targets[..., 0], targets[..., 1]
    x = pose0[:, 0:1] + torch.cumsum(c * dx - s * dy, dim=1)
    y = pose0[:, 1:2] + torch.cumsum(s * dx + c * dy, dim=1)
    return torch.stack([x, y, yaw_after], dim=-1)  # (N, T, 3)
