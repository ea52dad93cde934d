"""Dynamic bicycle baseline: a planar single-track vehicle model with fitted tyre, mass and drive
parameters, scored by the same evaluator as every learned model (docs/protocol.md §12, §8).

The model a practitioner would identify from a minute of driving. Every parameter is
mass-normalised (forces per unit mass, yaw inertia per unit mass), so no mass is needed. Internal
state per window: body-frame velocities ``vx, vy`` at the centre of gravity, yaw rate ``r``,
front wheel angle ``δ``, roll ``φ`` and pitch ``θ``; within each 50 ms step ``substeps``
semi-implicit Euler steps of

    δ̇ = (k_δ·steer_cmd − δ) / τ_δ                                  (first-order steering servo)
    a_d = clip((speed_cmd − vx) / τ_v, −a_brake, a_max)             (speed controller demand)
    α_i = atan2(v_lat,i, max(|v_long,i|, v_ε))                      (slip angle in the wheel frame)
    F_y,i = −D_i sin(C atan(B_i α_i)),  D_f = μ g l_r / L,  D_r = μ g l_f / L    (Pacejka-like tyre)
    (F_x,i, F_y,i) scaled onto |F_i| ≤ D_i, F_x,i = a_d / 2          (friction circle, 4WD split)
    v̇x = F_xf cos δ − F_yf sin δ + F_xr − c_d vx + vy r
    v̇y = F_xf sin δ + F_yf cos δ + F_yr − vx r
    ṙ  = (l_f (F_xf sin δ + F_yf cos δ) − l_r F_yr) / i_z
    φ̇ = (φ₀ + k_φ a_y − φ) / τ_φ,   θ̇ = (θ₀ + k_θ a_x − θ) / τ_θ   (first-order roll and pitch)

with ``a_x, a_y`` the body accelerations the tyres produce. The pose change over the step
(``dx, dy, dyaw`` in the yaw frame at t) is integrated with the velocities; ``dz`` is predicted
as 0 (flat ground). A lateral tyre force is also limited to what stops that axle's lateral sliding
within one substep (``|F_y,i| ≤ |v_lat,i| / (h (1 + l_i²/i_z))``). The fitted parameters are
effective values of this simple model, not the vehicle's geometry.

The model keeps its own ``vy`` through a rollout (never re-read from its predicted targets),
starting from the extended state's ``v_lat`` when the window has one (docs/protocol.md §3), else
from ``vy = k_vy · r`` with ``k_vy`` fitted (``l_r`` for a rear axle that does not slide; negative
for a drifting vehicle). Steering starts at ``k_δ·steer_cmd``. Why (first-order roll and pitch,
the force cap, the ``v_lat`` start): docs/decisions.md, 'Bicycle baseline (issue 13)' and
'Baselines: notes moved from their docstrings (issue 21)'. :func:`simulate` (numpy, many parameter
vectors at once) is the fit's and the evaluator's; :class:`TorchBicycle`, the same maths in torch, is
the graph of the ONNX export (:class:`BicycleGraph`, docs/deployment.md).

    >>> fit = fit_bicycle(new_trajs[:3], fleet.metric_scales, seed=0)        # doctest: +SKIP
    >>> fit.model.save("models/bicycle-new1", record=fit.record)              # doctest: +SKIP
    >>> model, meta = load_bicycle("models/bicycle-new1")                    # doctest: +SKIP
    >>> evaluate_model(model, test_trajs, fleet.metric_scales, min_start=100)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from torch._higher_order_ops.scan import scan  # torch.scan's home in torch 2.13 (prototype, exported as ONNX Scan)

from kinofleet._version import __version__
from kinofleet.data.files import CONFIG_FILE, atomic_write_json, read_model_config
from kinofleet.data.schema import DT
from kinofleet.data.transitions import ACTION_NAMES, TARGET_NAMES, read_metric_scales, state_names
from kinofleet.errors import KinofleetError
from kinofleet.models.predictors import WINDOW, History, InputSpec, Predictor

FORMAT = "kinofleet-bicycle-model"
FORMAT_VERSION = 1
GRAVITY = 9.81
V_EPS = 0.5  # m/s, floor of the longitudinal wheel speed in the slip angle (atan2 regularisation)


@dataclass(frozen=True)
class ParamSpec:
    """One fitted parameter: physical bounds, nominal value (the first fit start) and scale."""

    lower: float
    upper: float
    nominal: float
    log: bool  # searched on a log scale (positive quantities spanning decades)
    doc: str


# Bounds are wide enough for the whole simulated fleet (1/10-scale, 2–15 kg, μ 0.6–0.9) and
# for other small vehicles; nominal values are a generic 1/10-scale car.
PARAMS: dict[str, ParamSpec] = {
    "steer_gain": ParamSpec(0.05, 1.0, 0.4, False, "wheel angle per unit steer_cmd (rad)"),
    "steer_tau": ParamSpec(0.005, 0.5, 0.05, True, "steering servo time constant (s)"),
    "lf": ParamSpec(0.01, 0.5, 0.17, True, "centre of gravity to front axle (m)"),
    "lr": ParamSpec(0.01, 0.5, 0.17, True, "centre of gravity to rear axle (m)"),
    "iz": ParamSpec(0.002, 0.2, 0.02, True, "yaw inertia / mass (m^2)"),
    "mu": ParamSpec(0.1, 2.5, 0.8, False, "peak tyre force / weight"),
    "b_front": ParamSpec(0.3, 100.0, 8.0, True, "front tyre stiffness factor B (1/rad)"),
    "b_rear": ParamSpec(0.3, 100.0, 8.0, True, "rear tyre stiffness factor B (1/rad)"),
    "c_shape": ParamSpec(1.0, 2.0, 1.4, False, "tyre shape factor C (above 1: force falls past the peak)"),
    "speed_tau": ParamSpec(0.05, 5.0, 0.5, True, "speed response time constant (s)"),
    "accel_max": ParamSpec(0.1, 40.0, 6.0, True, "largest drive acceleration (m/s^2)"),
    "brake_max": ParamSpec(0.01, 40.0, 6.0, True, "largest braking deceleration (m/s^2)"),
    "drag": ParamSpec(0.0, 2.0, 0.05, False, "linear drag / mass (1/s)"),
    "vy_per_yaw_rate": ParamSpec(-1.0, 1.0, 0.1, False, "initial v_lat per yaw rate, paper state only (m)"),
    "roll0": ParamSpec(-0.1, 0.1, 0.0, False, "roll offset (rad)"),
    "roll_gain": ParamSpec(-0.05, 0.05, 0.0, False, "steady roll per lateral acceleration (rad s^2/m)"),
    "roll_tau": ParamSpec(0.01, 2.0, 0.1, True, "roll time constant (s)"),
    "pitch0": ParamSpec(-0.1, 0.1, 0.0, False, "pitch offset (rad)"),
    "pitch_gain": ParamSpec(-0.05, 0.05, 0.0, False, "steady pitch per longitudinal acceleration (rad s^2/m)"),
    "pitch_tau": ParamSpec(0.01, 2.0, 0.1, True, "pitch time constant (s)"),
}
PARAM_NAMES: tuple[str, ...] = tuple(PARAMS)
LOWER = np.array([p.lower for p in PARAMS.values()])
UPPER = np.array([p.upper for p in PARAMS.values()])
NOMINAL = np.array([p.nominal for p in PARAMS.values()])
_IDX = {k: i for i, k in enumerate(PARAM_NAMES)}


def params_array(params: Mapping[str, float]) -> np.ndarray:
    """``{name: value}`` -> (n_params,) in :data:`PARAM_NAMES` order; ValueError naming what is wrong."""
    missing = [k for k in PARAM_NAMES if k not in params]
    extra = sorted(set(params) - set(PARAM_NAMES))
    if missing or extra:
        raise ValueError(f"parameters must be exactly {', '.join(PARAM_NAMES)} (missing {missing}, unknown {extra})")
    x = np.array([float(params[k]) for k in PARAM_NAMES])
    bad = [k for k, v in zip(PARAM_NAMES, x) if not (math.isfinite(v) and LOWER[_IDX[k]] <= v <= UPPER[_IDX[k]])]
    if bad:
        k = bad[0]
        raise ValueError(f"parameter {k}={params[k]!r} must be a number in [{PARAMS[k].lower}, {PARAMS[k].upper}]")
    return x


def _check_inputs(state0: np.ndarray, actions: np.ndarray) -> None:
    if state0.ndim != 2 or state0.shape[1] not in (4, 5):
        raise ValueError(f"state0 must be (W, 4) paper or (W, 5) extended states, got shape {state0.shape}")
    if actions.ndim != 3 or actions.shape[2] != 2 or actions.shape[0] != state0.shape[0]:
        raise ValueError(f"actions must be (W, H, 2) with W = {state0.shape[0]}, got shape {actions.shape}")


def simulate(
    x: np.ndarray, state0: np.ndarray, actions: np.ndarray, *, substeps: int = 5, dt: float = DT, dtype=np.float64
):
    """Targets (P, W, H, 6) of the bicycle model for P parameter vectors ``x`` (P, n_params) from
    ``state0`` (W, S) under ``actions`` (W, H, 2); every parameter set runs on every window at once.

    (P, W) arrays throughout: the fit's finite-difference Jacobian evaluates all its perturbed
    parameter vectors in one call. ``dtype``: float64 (the fit, the scores) or float32 (the
    controller: numpy's float32 sines and arctangents are 3-6 times faster; within 1e-5 of float64
    after 16 steps, as the exported graph, ``tests/test_bicycle.py``).
    """
    x = np.atleast_2d(np.asarray(x, dtype=np.float64)).astype(dtype)
    state0, actions = np.asarray(state0, dtype=dtype), np.asarray(actions, dtype=dtype)
    _check_inputs(state0, actions)
    if x.shape[1] != len(PARAM_NAMES):
        raise ValueError(f"parameter vectors must have {len(PARAM_NAMES)} entries, got shape {x.shape}")
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    p = {k: x[:, i : i + 1] for k, i in _IDX.items()}  # each (P, 1), broadcasting over windows
    n_w, horizon = actions.shape[:2]
    h = dt / substeps
    wheelbase = p["lf"] + p["lr"]
    d_front = p["mu"] * GRAVITY * p["lr"] / wheelbase  # (P, 1) peak force / mass of each axle
    d_rear = p["mu"] * GRAVITY * p["lf"] / wheelbase
    # largest lateral force per mass that stops an axle's sliding within one substep, per unit slip velocity
    stop_front = 1.0 / (h * (1.0 + p["lf"] ** 2 / p["iz"]))
    stop_rear = 1.0 / (h * (1.0 + p["lr"] ** 2 / p["iz"]))
    steer_blend = 1.0 - np.exp(-h / p["steer_tau"])
    roll_blend = 1.0 - np.exp(-h / p["roll_tau"])
    pitch_blend = 1.0 - np.exp(-h / p["pitch_tau"])

    ones = np.ones((len(x), n_w), dtype=dtype)
    roll, pitch = ones * state0[:, 0], ones * state0[:, 1]  # (P, W)
    r, vx = ones * state0[:, 2], ones * state0[:, 3]
    vy = ones * state0[:, 4] if state0.shape[1] == 5 else p["vy_per_yaw_rate"] * r
    delta = p["steer_gain"] * actions[:, 0, 0]
    out = np.empty((len(x), n_w, horizon, 6), dtype=dtype)
    for t in range(horizon):
        steer_target = p["steer_gain"] * actions[:, t, 0]  # (P, W)
        speed_cmd = actions[:, t, 1]  # (W,)
        px = np.zeros_like(vx)
        py = np.zeros_like(vx)
        yaw = np.zeros_like(vx)
        for _ in range(substeps):
            delta = delta + steer_blend * (steer_target - delta)
            cd, sd = np.cos(delta), np.sin(delta)
            demand = np.clip((speed_cmd - vx) / p["speed_tau"], -p["brake_max"], p["accel_max"])
            fx = 0.5 * demand  # per axle
            # front axle: velocity in the wheel frame
            vfy = vy + p["lf"] * r
            f_long, f_lat = cd * vx + sd * vfy, -sd * vx + cd * vfy
            alpha = np.arctan2(f_lat, np.maximum(np.abs(f_long), V_EPS))
            fyf = -d_front * np.sin(p["c_shape"] * np.arctan(p["b_front"] * alpha))
            fyf = np.clip(fyf, -np.abs(f_lat) * stop_front, np.abs(f_lat) * stop_front)
            scale = np.minimum(1.0, d_front / np.maximum(np.hypot(fx, fyf), 1e-9))
            fxf, fyf = fx * scale, fyf * scale
            # rear axle
            vry = vy - p["lr"] * r
            alpha = np.arctan2(vry, np.maximum(np.abs(vx), V_EPS))
            fyr = -d_rear * np.sin(p["c_shape"] * np.arctan(p["b_rear"] * alpha))
            fyr = np.clip(fyr, -np.abs(vry) * stop_rear, np.abs(vry) * stop_rear)
            scale = np.minimum(1.0, d_rear / np.maximum(np.hypot(fx, fyr), 1e-9))
            fxr, fyr = fx * scale, fyr * scale
            # body-frame accelerations (per mass)
            fy_front = fxf * sd + fyf * cd
            ax = fxf * cd - fyf * sd + fxr - p["drag"] * vx
            ay = fy_front + fyr
            r_dot = (p["lf"] * fy_front - p["lr"] * fyr) / p["iz"]
            vx = vx + h * (ax + vy * r)
            vy = vy + h * (ay - vx * r)
            r = r + h * r_dot
            roll = roll + roll_blend * (p["roll0"] + p["roll_gain"] * ay - roll)
            pitch = pitch + pitch_blend * (p["pitch0"] + p["pitch_gain"] * ax - pitch)
            # pose in the yaw frame at the step's start (midpoint heading)
            mid = yaw + 0.5 * h * r
            cm, sm = np.cos(mid), np.sin(mid)
            px = px + h * (cm * vx - sm * vy)
            py = py + h * (sm * vx + cm * vy)
            yaw = yaw + h * r
        out[:, :, t, 0], out[:, :, t, 1], out[:, :, t, 2] = px, py, 0.0
        out[:, :, t, 3], out[:, :, t, 4], out[:, :, t, 5] = roll, pitch, yaw
    return out


class TorchBicycle:
    """:func:`simulate` in torch for one parameter vector ``x`` (n_params,), in the dtype of the inputs:
    the same substeps, clipping and formulae, line for line (tests/test_bicycle.py holds the two equal).

    The parameters and the constants derived from them are Python floats (float64, as in
    :func:`simulate`), so a traced graph holds them as constants. A rollout is :meth:`start` (the
    internal state from ``state0`` and the first action) and one :meth:`step` per action; the
    exported graph (:class:`BicycleGraph`) scans :meth:`step` over the actions. :func:`simulate` stays
    the fit's path (every perturbed parameter vector at once).
    """

    def __init__(self, x, *, substeps: int = 5, dt: float = DT) -> None:
        xs = np.asarray(x, dtype=np.float64)
        if xs.shape != (len(PARAM_NAMES),):
            raise ValueError(f"the parameter vector must have {len(PARAM_NAMES)} entries, got shape {xs.shape}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.p = p = {k: float(xs[i]) for k, i in _IDX.items()}
        self.substeps = substeps
        self.h = h = dt / substeps
        wheelbase = p["lf"] + p["lr"]
        self.d_front = p["mu"] * GRAVITY * p["lr"] / wheelbase  # peak force / mass of each axle
        self.d_rear = p["mu"] * GRAVITY * p["lf"] / wheelbase
        # largest lateral force per mass that stops an axle's sliding within one substep, per unit slip velocity
        self.stop_front = 1.0 / (h * (1.0 + p["lf"] ** 2 / p["iz"]))
        self.stop_rear = 1.0 / (h * (1.0 + p["lr"] ** 2 / p["iz"]))
        self.steer_blend = 1.0 - math.exp(-h / p["steer_tau"])
        self.roll_blend = 1.0 - math.exp(-h / p["roll_tau"])
        self.pitch_blend = 1.0 - math.exp(-h / p["pitch_tau"])

    def start(self, state0: Tensor, actions: Tensor) -> tuple[Tensor, ...]:
        """The internal state ``(δ, vx, vy, r, φ, θ)``, each (W,), at the start of a window."""
        roll, pitch, r, vx = state0[:, 0], state0[:, 1], state0[:, 2], state0[:, 3]
        vy = state0[:, 4] if state0.shape[1] == 5 else self.p["vy_per_yaw_rate"] * r
        delta = self.p["steer_gain"] * actions[:, 0, 0]
        return delta, vx, vy, r, roll, pitch

    def step(self, carry: tuple[Tensor, ...], action: Tensor) -> tuple[tuple[Tensor, ...], Tensor]:
        """One 50 ms step under ``action`` (W, 2): ``(internal state after it, target (W, 6))``."""
        p, h = self.p, self.h
        delta, vx, vy, r, roll, pitch = carry
        steer_target = p["steer_gain"] * action[:, 0]
        speed_cmd = action[:, 1]
        px = torch.zeros_like(vx)
        py = torch.zeros_like(vx)
        yaw = torch.zeros_like(vx)
        for _ in range(self.substeps):
            delta = delta + self.steer_blend * (steer_target - delta)
            cd, sd = torch.cos(delta), torch.sin(delta)
            demand = torch.clamp((speed_cmd - vx) / p["speed_tau"], -p["brake_max"], p["accel_max"])
            fx = 0.5 * demand  # per axle
            # front axle: velocity in the wheel frame
            vfy = vy + p["lf"] * r
            f_long, f_lat = cd * vx + sd * vfy, -sd * vx + cd * vfy
            alpha = torch.atan2(f_lat, torch.clamp(torch.abs(f_long), min=V_EPS))
            fyf = -self.d_front * torch.sin(p["c_shape"] * torch.atan(p["b_front"] * alpha))
            fyf = torch.clamp(fyf, -torch.abs(f_lat) * self.stop_front, torch.abs(f_lat) * self.stop_front)
            # np.hypot as sqrt(x² + y²) (no ONNX kernel for hypot; equal to an ulp at these magnitudes)
            scale = torch.clamp(self.d_front / torch.clamp(torch.sqrt(fx * fx + fyf * fyf), min=1e-9), max=1.0)
            fxf, fyf = fx * scale, fyf * scale
            # rear axle
            vry = vy - p["lr"] * r
            alpha = torch.atan2(vry, torch.clamp(torch.abs(vx), min=V_EPS))
            fyr = -self.d_rear * torch.sin(p["c_shape"] * torch.atan(p["b_rear"] * alpha))
            fyr = torch.clamp(fyr, -torch.abs(vry) * self.stop_rear, torch.abs(vry) * self.stop_rear)
            scale = torch.clamp(self.d_rear / torch.clamp(torch.sqrt(fx * fx + fyr * fyr), min=1e-9), max=1.0)
            fxr, fyr = fx * scale, fyr * scale
            # body-frame accelerations (per mass)
            fy_front = fxf * sd + fyf * cd
            ax = fxf * cd - fyf * sd + fxr - p["drag"] * vx
            ay = fy_front + fyr
            r_dot = (p["lf"] * fy_front - p["lr"] * fyr) / p["iz"]
            vx = vx + h * (ax + vy * r)
            vy = vy + h * (ay - vx * r)
            r = r + h * r_dot
            roll = roll + self.roll_blend * (p["roll0"] + p["roll_gain"] * ay - roll)
            pitch = pitch + self.pitch_blend * (p["pitch0"] + p["pitch_gain"] * ax - pitch)
            # pose in the yaw frame at the step's start (midpoint heading)
            mid = yaw + 0.5 * h * r
            cm, sm = torch.cos(mid), torch.sin(mid)
            px = px + h * (cm * vx - sm * vy)
            py = py + h * (sm * vx + cm * vy)
            yaw = yaw + h * r
        target = torch.stack([px, py, torch.zeros_like(px), roll, pitch, yaw], dim=-1)
        return (delta, vx, vy, r, roll, pitch), target

    def rollout(self, state0: Tensor, actions: Tensor) -> Tensor:
        """Targets (W, H, 6) from ``state0`` (W, S) under ``actions`` (W, H, 2)."""
        _check_inputs(state0, actions)
        carry, out = self.start(state0, actions), []
        for t in range(actions.shape[1]):
            carry, target = self.step(carry, actions[:, t])
            out.append(target)
        return torch.stack(out, dim=1)


def simulate_torch(x, state0: Tensor, actions: Tensor, *, substeps: int = 5, dt: float = DT) -> Tensor:
    """:func:`simulate` for one parameter vector ``x`` (n_params,) in torch (:class:`TorchBicycle`):
    targets (W, H, 6) from ``state0`` (W, S) under ``actions`` (W, H, 2), in their dtype."""
    return TorchBicycle(x, substeps=substeps, dt=dt).rollout(state0, actions)


@dataclass(frozen=True)
class BicycleConfig:
    """How a bicycle model runs: integration substeps per 50 ms step, and the state kind it was
    fitted on (``paper`` or ``extended``; it runs on either, this is the kind to score it on)."""

    substeps: int = 5
    state_kind: str = "paper"

    def __post_init__(self) -> None:
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        if self.state_kind not in ("paper", "extended"):
            raise ValueError(f"state_kind must be 'paper' or 'extended', got {self.state_kind!r}")

    @property
    def extended(self) -> bool:
        return self.state_kind == "extended"


class BicycleModel:
    """The fitted dynamic bicycle model as a kinofleet kinodynamics model (docs/protocol.md §12).

    ``model.rollout(state0 (B, S), actions (B, H, 2)) -> (B, H, 6)`` carries the internal
    velocities and wheel angle through the window (what :func:`kinofleet.fleet.evaluate.evaluate_model`
    uses); ``model(state (B, S), action (B, 2)) -> (B, 6)`` is one step from a state alone. Works
    on paper (S = 4) and extended (S = 5) states; torch tensors in, torch tensors out (float64).

        >>> model = BicycleModel(dict(zip(PARAM_NAMES, NOMINAL)))
        >>> model.rollout(torch.tensor([[0.0, 0.0, 0.0, 5.0]]), torch.zeros(1, 16, 2)).shape
        torch.Size([1, 16, 6])
    """

    def __init__(
        self, params: Mapping[str, float], *, substeps: int = 5, state_kind: str = "paper", metric_scales=None
    ) -> None:
        self.x = params_array(params)  # validated (n_params,)
        self.config = BicycleConfig(substeps=substeps, state_kind=state_kind)
        self.metric_scales = None if metric_scales is None else np.asarray(metric_scales, dtype=np.float64)

    @property
    def params(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(PARAM_NAMES, self.x)}

    def predictor(self) -> Predictor:
        """This model behind the controller's and the export's rollout interface: a whole window per
        call (the internal velocities and wheel angle carry through it), on the state kind it was fitted on."""
        return BicyclePredictor(self, extended=self.config.extended)

    def predict(self, state0: np.ndarray, actions: np.ndarray, dtype=np.float64) -> np.ndarray:
        """numpy (W, S), (W, H, 2) -> (W, H, 6) predicted targets, computed in ``dtype``."""
        return simulate(self.x, state0, actions, substeps=self.config.substeps, dtype=dtype)[0]

    def rollout(self, state0, actions, dtype=np.float64) -> torch.Tensor:
        s0 = torch.as_tensor(state0).detach().cpu().numpy()
        acts = torch.as_tensor(actions).detach().cpu().numpy()
        return torch.from_numpy(self.predict(s0, acts, dtype))

    def __call__(self, state, action) -> torch.Tensor:
        a = torch.as_tensor(action)
        if a.ndim != 2:
            raise ValueError(f"action must be (B, 2), got shape {tuple(a.shape)}")
        return self.rollout(state, a[:, None, :])[:, 0]

    # -- checkpoints --
    def save(self, model_dir: str | Path, record: dict | None = None) -> Path:
        """Write ``config.json`` (atomically) into ``model_dir``: format, versions, parameters, record.

        No weights file: the parameters are the whole model, stored as JSON numbers (exact
        round trip of float64 through ``repr``).
        """
        model_dir = Path(model_dir)
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "kinofleet_version": __version__,
            "method": "bicycle",
            "model": {"kind": "dynamic-bicycle", "substeps": self.config.substeps, "dt": DT, "params": self.params},
            "state_kind": self.config.state_kind,  # fitted on; runs on both (v_lat is read when present)
            "state_names": list(state_names(self.config.extended)),
            "action_names": list(ACTION_NAMES),
            "target_names": list(TARGET_NAMES),
            "parameter_docs": {k: s.doc for k, s in PARAMS.items()},
            **(
                {"metric_scales": dict(zip(TARGET_NAMES, (float(s) for s in self.metric_scales)))}
                if self.metric_scales is not None
                else {}
            ),
            **(record or {}),
        }
        model_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(model_dir / CONFIG_FILE, meta)
        return model_dir

    @classmethod
    def load(cls, model_dir: str | Path) -> BicycleModel:
        return load_bicycle(model_dir)[0]


# --- behind the predictor interface (kinofleet.models.predictors) ---------------------------------
class BicycleGraph(nn.Module):
    """``(state0 (B, S), actions (B, h, 2)) -> targets (B, h, 6)`` of a bicycle model, any h >= 1, for
    export: traced, :meth:`TorchBicycle.step` scanned over the actions (one step's graph, an ONNX
    ``Scan``); run eagerly, the same steps in a loop (:meth:`TorchBicycle.rollout`: an eager scan
    compiles its step first, seconds)."""

    def __init__(self, model: BicycleModel) -> None:
        super().__init__()
        self.maths = TorchBicycle(model.x, substeps=model.config.substeps)

    def forward(self, state0: Tensor, actions: Tensor) -> Tensor:
        if not torch.compiler.is_compiling():
            return self.maths.rollout(state0, actions)
        carry = tuple(c.contiguous() for c in self.maths.start(state0, actions))  # as the step's outputs (scan)
        _, targets = scan(self.maths.step, carry, actions.transpose(0, 1))
        return targets.transpose(0, 1)  # (h, B, 6) -> (B, h, 6)


class BicyclePredictor(Predictor):
    """The bicycle: its own rollout from the state and every action of the window (no history), any
    number of steps; in PyTorch the numpy model in float32 (the controller's rollout: 1.8 times the
    speed of float64 at 1024 × 16; docs/decisions.md, "The bicycle under MPPI"), exported
    :class:`BicycleGraph`."""

    kind = WINDOW

    @torch.no_grad()
    def rollout(self, state0: Tensor, actions: Tensor, history: History | None = None) -> Tensor:
        return self.model.rollout(state0, actions, dtype=np.float32)

    def export_module(self):
        graph = BicycleGraph(self.model).eval()
        inputs = [
            InputSpec("state0", ("batch", self.state_dim), state_names(self.extended)),
            InputSpec("actions", ("batch", "steps", len(ACTION_NAMES)), ACTION_NAMES),
        ]
        return graph, inputs, InputSpec("targets", ("batch", "steps", len(TARGET_NAMES)), TARGET_NAMES)


def load_bicycle(model_dir: str | Path) -> tuple[BicycleModel, dict]:
    """``(model, config.json contents)`` of a saved bicycle model folder; KinofleetError on anything malformed."""
    path = Path(model_dir) / CONFIG_FILE
    meta = read_model_config(model_dir, FORMAT, FORMAT_VERSION, (), "a bicycle model", weights=False)
    spec = meta.get("model")
    if not isinstance(spec, dict) or not isinstance(spec.get("params"), dict):
        raise KinofleetError(f"{path}: field 'model' must be an object with 'params' and 'substeps'")
    if spec.get("dt") != DT:
        raise KinofleetError(f"{path}: field 'model.dt' must be {DT} (the logging period), got {spec.get('dt')!r}")
    scales = None
    if "metric_scales" in meta:
        scales = read_metric_scales(meta["metric_scales"], str(path))
    try:
        model = BicycleModel(
            spec["params"], substeps=spec.get("substeps"), state_kind=meta.get("state_kind"), metric_scales=scales
        )
    except (TypeError, ValueError) as e:
        raise KinofleetError(f"{path}: field 'model' is malformed ({e})") from None
    return model, meta
