"""MPPI path tracking over any kinodynamics model (docs/deployment.md; Williams et al. 2017, via ``pytorch-mppi``).

Each control step samples ``samples`` action sequences of ``horizon`` steps around the nominal
one (Gaussian noise on ``steer_cmd`` and ``speed_cmd``, clipped to the bounds), predicts each
sequence's body-frame targets with the model (:class:`kinofleet.models.predictors.Predictor`: from the
current state and, for a history-conditioned model, the last K transitions the controller keeps),
lifts them to world poses ``x, y, yaw`` from the current pose
(:func:`kinofleet.models.predictors.lift_to_world`), scores them with :class:`TrackingCost` and returns
the first action of the cost-weighted mean sequence; the nominal sequence then shifts one step.

The sampling, the exponential weighting (temperature ``lambda_``), the noise cost and the
receding horizon are ``pytorch_mppi.MPPI``'s. The whole sampled sequence is predicted at once by
the model's own rollout (the call the evaluator scores, docs/protocol.md §8): the sequence's cost
enters as MPPI's terminal cost, called with every sampled action sequence, and
:class:`SequenceMPPI` skips MPPI's per-step loop around it (held pose, zero running cost). Why: docs/decisions.md, 'Closed loop: ONNX export, MPPI, `drive`
(issue 16)'.

Random draws: MPPI samples with torch's global generator; the controller runs it on its own
generator state, seeded by ``MPPIConfig.seed``, and leaves the caller's untouched.

    >>> ctrl = MPPIController(predictor, make_path("oval"), MPPIConfig(), speed=5.0)   # doctest: +SKIP
    >>> u = ctrl.command(pose, state, history)  # (3,), (S,), History | None -> (2,)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from pytorch_mppi import MPPI
from torch import Tensor

from kinofleet.control.paths import ReferencePath
from kinofleet.data.schema import DT
from kinofleet.errors import KinofleetError
from kinofleet.models.predictors import History, Predictor, lift_to_world


@dataclass(frozen=True)
class MPPIConfig:
    """Controller settings (docs/deployment.md); recorded with every drive."""

    samples: int = 1024  # sampled action sequences per step
    horizon: int = 16  # steps per sequence (docs/protocol.md §8: the models' rollout horizon)
    lambda_: float = 1.0  # temperature of the exponential weighting
    noise_steer: float = 0.15  # std of steer_cmd noise (normalised, full lock = 1)
    noise_speed: float = 1.0  # m/s, std of speed_cmd noise
    steer_limit: float = 1.0  # |steer_cmd| bound
    speed_min: float = 0.0  # m/s, speed_cmd bounds
    speed_max: float = 12.0
    w_cross_track: float = 20.0  # cost per m² of cross-track error, per step
    w_heading: float = 10.0  # cost per unit of 1 - cos(heading error), per step
    w_speed: float = 1.0  # cost per (m/s)² of speed error, per step
    w_steer_rate: float = 2.0  # cost per unit² of steer_cmd change between steps
    # risk: weight of the predicted position variance (the model's spread, kinofleet.models.spread), per step,
    # in units of the cross-track cost: 1 adds the expected cross-track cost of the spread, 0 (default) is off
    risk: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("samples", "horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise KinofleetError(f"MPPI {name} must be a positive integer, got {v!r}")
        for name in ("lambda_", "noise_steer", "noise_speed", "steer_limit"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise KinofleetError(f"MPPI {name} must be a positive number, got {v!r}")
        if not (isinstance(self.risk, int | float) and math.isfinite(self.risk) and self.risk >= 0):
            raise KinofleetError(f"MPPI risk must be a number >= 0, got {self.risk!r}")
        if not 0 <= self.speed_min < self.speed_max:
            raise KinofleetError(
                f"MPPI speed bounds must satisfy 0 <= min < max, got {self.speed_min}, {self.speed_max}"
            )

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrackingCost:
    """Path-tracking cost of predicted poses: cross-track, heading and speed errors, and steering rate.

    ``cost = Σ_t w_ct e_ct² + w_h (1 - cos e_h) + w_v (v - v_ref)² + w_δ (Δsteer)²`` over the horizon,
    with ``e_ct, e_h`` against the nearest point of the stretch of path ahead of the vehicle
    (:meth:`kinofleet.control.paths.ReferencePath.locate`) and ``v = dx / dt`` the predicted forward speed.
    """

    path: ReferencePath
    speed: float  # m/s, the reference speed
    w_cross_track: float
    w_heading: float
    w_speed: float
    w_steer_rate: float
    dt: float = DT

    def __call__(
        self, poses: Tensor, targets: Tensor, actions: Tensor, start: int, count: int, steer0: float
    ) -> Tensor:
        """(N, T, 3) world poses, (N, T, 6) targets, (N, T, A) actions -> (N,) costs; path points ``start`` .. +count."""
        _, cross, heading = self.path.locate(poses[..., :2], start, count)  # (N, T)
        cos_err = torch.cos(poses[..., 2] - heading)  # (N, T)
        speed_err = targets[..., 0] / self.dt - self.speed  # (N, T)
        steer = actions[..., 0]
        d_steer = torch.diff(steer, dim=1, prepend=steer.new_full((steer.shape[0], 1), steer0))  # (N, T)
        # each term summed over the horizon: Σ_t e_t² as one dot product per sequence
        dot = torch.linalg.vecdot
        return (
            self.w_cross_track * dot(cross, cross)
            + self.w_heading * (cross.shape[1] - cos_err.sum(dim=1))
            + self.w_speed * dot(speed_err, speed_err)
            + self.w_steer_rate * dot(d_steer, d_steer)
        )  # (N,)


class SequenceMPPI(MPPI):
    """``pytorch_mppi.MPPI`` for a cost of whole action sequences: its per-step rollout loop (held
    dynamics, zero running cost and a copy of every step's state and action, 16 small steps of
    Python per command) is skipped and the sampled sequences (K, T, A) go straight to the terminal
    cost as ``(None, actions[None])`` — the costs that loop gives, bitwise, for a sixth of the MPPI
    step's overhead over the rollout (docs/decisions.md, 'The MPPI step's overhead'). Sampling,
    bounds, noise cost, weighting and the receding horizon are MPPI's own. Needs ``M = 1`` (one
    rollout per sample, deterministic dynamics) and a terminal cost; the ``states`` it keeps are None.
    """

    def _compute_rollout_costs(self, perturbed_actions: Tensor):
        if self.M != 1 or self.terminal_state_cost is None:
            raise KinofleetError("SequenceMPPI scores whole sequences: it needs M = 1 and a terminal cost")
        actions = self.u_scale * perturbed_actions  # (K, T, A), as MPPI's loop stores them
        return self._terminal_state_cost_fn(None, actions[None]), None, actions[None]


class MPPIController:
    """MPPI over ``predictor`` tracking ``path`` at ``speed`` m/s, one :meth:`command` per model step (``dt``)."""

    def __init__(
        self, predictor: Predictor, path: ReferencePath, config: MPPIConfig = MPPIConfig(), *,  # noqa: B008
        speed: float, dt: float = DT, spread: Callable[[Tensor, Tensor], Tensor] | None = None,
    ) -> None:  # fmt: skip
        """``spread(state0 (N, S), actions (N, T, A)) -> pose std (N, T, 3)``: the model's predictive
        spread (:meth:`kinofleet.models.spread.SpreadModel.pose_std`), needed when ``config.risk > 0``."""
        if config.risk > 0 and spread is None:
            raise KinofleetError("MPPI risk > 0 needs the model's predictive spread (a model folder that records one)")
        if not (math.isfinite(speed) and config.speed_min <= speed <= config.speed_max):
            raise KinofleetError(f"--speed {speed}: expected {config.speed_min:g} to {config.speed_max:g} m/s")
        if predictor.max_steps is not None and config.horizon > predictor.max_steps:
            raise KinofleetError(
                f"MPPI horizon {config.horizon}: this model predicts at most {predictor.max_steps} steps"
            )
        self.predictor, self.path, self.config, self.speed, self.dt = predictor, path, config, float(speed), dt
        self.spread = spread
        c = config
        self.cost = TrackingCost(path, float(speed), c.w_cross_track, c.w_heading, c.w_speed, c.w_steer_rate, dt)
        # path points a sequence can reach: the horizon at the top speed, and 3 m of slack
        self.window = int(math.ceil((c.speed_max * c.horizon * dt + 3.0) / path.spacing))
        self.progress = 0  # index of the path point nearest the vehicle
        self._context: tuple[Tensor, Tensor, History | None] | None = None
        self._last_steer = 0.0
        gen = torch.Generator().manual_seed(c.seed)
        self._rng_state = gen.get_state()
        # MPPI's actions are offsets from [0, speed]: its noise cost λ uᵀΣ⁻¹ε pulls actions towards
        # zero, which must mean "straight at the reference speed", not "stop"
        self.offset = torch.tensor([0.0, float(speed)])
        with torch.random.fork_rng(devices=[]):
            self.mppi = SequenceMPPI(
                self._hold, self._no_running_cost, 3,
                torch.diag(torch.tensor([c.noise_steer**2, c.noise_speed**2])),
                num_samples=c.samples, horizon=c.horizon, lambda_=c.lambda_,
                u_min=torch.tensor([-c.steer_limit, c.speed_min]) - self.offset,
                u_max=torch.tensor([c.steer_limit, c.speed_max]) - self.offset,
                u_init=torch.zeros(2), U_init=torch.zeros(c.horizon, 2), terminal_state_cost=self._sequence_cost,
            )  # fmt: skip

    # pytorch_mppi's per-step hooks: the pose is held, the sequence is scored as a whole
    @staticmethod
    def _hold(state: Tensor, action: Tensor) -> Tensor:
        return state

    @staticmethod
    def _no_running_cost(state: Tensor, action: Tensor) -> Tensor:
        return state.new_zeros(state.shape[0])

    def _sequence_cost(self, states: Tensor, actions: Tensor) -> Tensor:
        """MPPI's terminal cost: ``actions`` (1, N, T, A) are the sampled sequences -> (N,) tracking costs."""
        pose, state, history = self._context
        acts = actions[0] + self.offset  # (N, T, A): the commands
        targets = self.predictor.rollout(state.expand(len(acts), -1), acts, history)  # (N, T, 6)
        poses = lift_to_world(targets, pose)  # (N, T, 3)
        cost = self.cost(poses, targets, acts, self.progress, self.window, self._last_steer)
        if self.config.risk > 0:  # E[(e + n)^2] = e^2 + var(n): the expected cross-track cost of the spread
            std = self.spread(state.expand(len(acts), -1), acts)  # (N, T, 3)
            variance = 0.5 * (std[..., 0] ** 2 + std[..., 1] ** 2)  # (N, T): per direction, on average
            cost = cost + self.config.risk * self.config.w_cross_track * variance.sum(dim=1)
        return cost

    def predict(self, pose, state, history: History | None = None, actions: Tensor | None = None) -> Tensor:
        """World poses (T, 3) the model predicts for ``actions`` (T, A) (default: the nominal sequence)."""
        acts = (self.mppi.U + self.offset if actions is None else torch.as_tensor(actions, dtype=torch.float32))[None]
        s = torch.as_tensor(np.asarray(state), dtype=torch.float32)[None]
        return lift_to_world(self.predictor.rollout(s, acts, history), torch.as_tensor(np.asarray(pose)).float())[0]

    def update_progress(self, xy) -> int:
        """Move the progress index to the path point nearest ``xy`` (2,), searching just behind to ahead of it."""
        back = max(1, int(2.0 / self.path.spacing))
        start = self.progress - back if self.path.closed else max(0, self.progress - back)
        self.progress = self.path.nearest(np.asarray(xy, dtype=np.float64), start, self.window + back)
        return self.progress

    def command(self, pose, state, history: History | None = None) -> np.ndarray:
        """The action ``[steer_cmd, speed_cmd]`` (2,) for the vehicle at world ``pose`` (3,) ``x, y, yaw``
        in model ``state`` (S,), after ``history`` (the last K transitions, for a history-conditioned model)."""
        self.predictor.check_history(history)
        pose64 = np.asarray(pose, dtype=np.float64)
        pose_t = torch.as_tensor(pose64).float()
        s = torch.as_tensor(np.asarray(state, dtype=np.float64)).float()
        if s.shape != (self.predictor.state_dim,):
            raise KinofleetError(f"state must have {self.predictor.state_dim} values, got {tuple(s.shape)}")
        self.update_progress(pose64[:2])
        self._context = (pose_t, s[None], history)
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            torch.set_rng_state(self._rng_state)
            u = self.mppi.command(pose_t)
            self._rng_state = torch.get_rng_state()
        self._context = None
        u = (u + self.offset).detach().double().numpy().copy()
        self._last_steer = float(u[0])
        return u
