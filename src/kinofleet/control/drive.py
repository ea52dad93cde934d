"""Closed-loop driving of a simulated vehicle with MPPI over a model (``kinofleet drive``, docs/deployment.md).

The vehicle starts at rest at the origin heading along the path (:mod:`kinofleet.control.paths`), settled
as in data collection (:meth:`kinofleet.sim.simulator.VehicleSimulator.start`). Each log step — the
model's own rate, one command per step, held as the exploration driver's are — the controller
sees what the data defines (docs/protocol.md §3): the world pose, the state from the last two
poses and, for a history-conditioned model, the last K transitions ``(s_j, u_j, y_j)``. Until
that history exists (K + 1 steps; 1 step for any model, which needs two poses for a state) the
vehicle follows the path with a model-free pure-pursuit steering law on the chassis' geometry at
the reference speed (the run-up, :func:`pure_pursuit`: the same for every model), and those steps
are left out of the tracking metrics.

Metrics (:class:`DriveResult`): per step the signed cross-track error to the nearest path point
ahead and the heading and speed errors; the mean and RMS of |cross-track| and the lap time
(start to a full lap of a closed path, or to the end of an open one). The drive ends at a lap,
at a failure — *left the course* (|cross-track| beyond ``course_half_width``), *rollover* (tilt
beyond 60°, the simulator's criterion) or *unstable* (non-finite pose, or the chassis launched
above 0.5 m) — or at the time limit.

    >>> result = drive(predictor, spec, make_path("oval"), DriveConfig(speed=5.0))  # doctest: +SKIP
    >>> result.summary["mean_abs_cross_track_m"], result.summary["lap_time_s"]    # doctest: +SKIP
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from kinofleet.control.mppi import MPPIConfig, MPPIController
from kinofleet.control.online import OnlineUpdates
from kinofleet.control.paths import ReferencePath
from kinofleet.data.files import atomic_write_bytes, atomic_write_json
from kinofleet.data.frames import wrap_angle
from kinofleet.data.schema import DT
from kinofleet.data.transitions import next_state, trajectory_targets
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.models.predictors import History, Predictor
from kinofleet.sim.mjcf import DEFAULT_GEOMETRY
from kinofleet.sim.scenarios import Scenario
from kinofleet.sim.simulator import MAX_HEIGHT, MAX_TILT_COS, VehicleSimulator

LOG_COLUMNS = ("t", "x", "y", "yaw", "speed", "steer_cmd", "speed_cmd", "cross_track", "heading_error",
               "progress_m", "control_ms", "runup")  # fmt: skip


@dataclass(frozen=True)
class DriveConfig:
    """A closed-loop drive: reference speed, course, time limit and the controller's settings."""

    speed: float = 5.0  # m/s
    course_half_width: float = 2.0  # m: farther from the path is "left the course"
    time_factor: float = 2.5  # the drive stops after time_factor × (laps × path length / speed) + run-up
    max_time_s: float | None = None  # or after this many seconds, if sooner
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    laps: int = 1  # a closed path: the drive completes after this many laps

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise KinofleetError(f"--speed {self.speed}: expected a positive speed in m/s")
        if not self.course_half_width > 0 or not self.time_factor > 1:
            raise KinofleetError("course_half_width must be > 0 m and time_factor > 1")
        if not (isinstance(self.laps, int) and self.laps >= 1):
            raise KinofleetError(f"--laps {self.laps!r}: expected a whole number of laps >= 1")

    def to_json(self) -> dict:
        return {"speed": self.speed, "course_half_width": self.course_half_width, "time_factor": self.time_factor,
                "max_time_s": self.max_time_s, "mppi": self.mppi.to_json(), "laps": self.laps}  # fmt: skip


@dataclass(frozen=True)
class DriveResult:
    """Per-step log (:data:`LOG_COLUMNS`, (T, 12)) and the summary of one drive."""

    log: np.ndarray
    summary: dict
    path: ReferencePath

    def column(self, name: str) -> np.ndarray:
        return self.log[:, LOG_COLUMNS.index(name)]


def observe(poses: np.ndarray, actions: np.ndarray, k: int, *, extended: bool, dt: float = DT):
    """``(state (S,), history)`` now, as the data defines them (docs/protocol.md §3), from the poses
    (t+1, 6) and actions (t, 2) so far: ``s_t`` from the last two poses and the last ``k`` transitions
    ``(s_j, u_j, y_j)``, j = t-k .. t-1 (None when ``k`` is 0). Needs t >= k + 1."""
    y = trajectory_targets(poses[-(k + 2) :])  # (k+1, 6): y_{t-k-1} .. y_{t-1}
    s = next_state(y, dt, extended)  # (k+1, S): s_{t-k} .. s_t
    if k == 0:
        return s[-1], None
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)[None]  # noqa: E731
    return s[-1], History(f32(s[:-1]), f32(actions[-k:]), f32(y[1:]))


def pure_pursuit(pose: np.ndarray, path: ReferencePath, progress: int, lookahead: float = 2.0) -> float:
    """Steering command (normalised) of pure pursuit towards the path point ``lookahead`` m ahead of
    point ``progress``: ``δ = atan(2 L sin α / d)``, α the bearing of that point from the heading,
    d its distance, L and the lock the simulated chassis' (kinofleet.sim.mjcf)."""
    tx, ty = path.points[int(path.window(progress + int(round(lookahead / path.spacing)), 1)[0])]
    dx, dy = tx - pose[0], ty - pose[1]
    alpha = float(wrap_angle(math.atan2(dy, dx) - pose[5]))
    d = max(math.hypot(dx, dy), 1e-3)
    delta = math.atan(2.0 * DEFAULT_GEOMETRY.wheelbase * math.sin(alpha) / d)
    return float(np.clip(delta / DEFAULT_GEOMETRY.steer_lock, -1.0, 1.0))


def drive(
    predictor: Predictor,
    spec: VehicleSpec,
    path: ReferencePath,
    config: DriveConfig = DriveConfig(),  # noqa: B008
    *,
    dt: float = DT,
    progress: Callable[[int], None] | None = None,
    spread: Callable | None = None,
    scenario: Scenario | None = None,
    online: OnlineUpdates | None = None,
) -> DriveResult:
    """Drive ``spec`` in the MuJoCo simulator along ``path`` with MPPI over ``predictor`` (see the module
    docstring); ``spread``, the model's predictive spread, for a controller with ``config.mppi.risk > 0``;
    ``scenario``, what changes about the vehicle during the drive (:mod:`kinofleet.sim.scenarios`);
    ``online``, a learner that sees every transition and may hand the controller a new model between
    two control steps (:class:`kinofleet.control.online.OnlineUpdates`)."""
    if config.laps > 1 and not path.closed:
        raise KinofleetError(f"--laps {config.laps}: path {path.name!r} is open (one pass); laps need a closed path")
    if abs(dt - DT) > 1e-12:
        raise KinofleetError(
            f"the model steps at {1 / dt:g} Hz; the simulator logs (and is commanded) at {1 / DT:g} Hz"
        )
    ctrl = MPPIController(predictor, path, config.mppi, speed=config.speed, dt=dt, spread=spread)
    sim = VehicleSimulator(spec)
    k_hist, extended = predictor.history, predictor.extended
    runup = k_hist + 1
    max_steps = runup + int(math.ceil(config.time_factor * config.laps * path.length / config.speed / dt))
    if config.max_time_s is not None:
        max_steps = min(max_steps, int(round(config.max_time_s / dt)))
    poses = [sim.start(0.0)]
    actions: list[np.ndarray] = []
    rows, failure, lap_time = [], None, None
    lap_progress = 0.0
    last_index = 0
    swaps: list[int] = []
    for step in range(max_steps):
        pose = poses[-1]
        running_up = step < runup
        if online is not None:  # between two control steps (its own cost and any wait are in its report)
            online.observe(pose, actions[-1] if actions else None)
            if (new_model := online.poll(step)) is not None:
                ctrl.predictor = new_model  # this step plans with it
                swaps.append(step)
        t0 = time.perf_counter()
        if running_up:
            ctrl.update_progress(pose[:2])
            u = np.array([pure_pursuit(pose, path, ctrl.progress), config.speed])
        else:
            state, history = observe(np.asarray(poses), np.asarray(actions), k_hist, extended=extended, dt=dt)
            u = ctrl.command(pose[[0, 1, 5]], state, history)
        control_ms = (time.perf_counter() - t0) * 1e3
        ctrl.update_progress(pose[:2])
        idx, cross, head = path.locate(torch.as_tensor(pose[None, :2]), ctrl.progress, 1)
        # arc length travelled: forward steps of the nearest-point index (a lap wraps round)
        d_idx = (int(idx[0]) - last_index) % len(path) if path.closed else int(idx[0]) - last_index
        if d_idx < len(path) // 2:
            lap_progress += d_idx * path.spacing
        last_index = int(idx[0])
        speed = float(np.hypot(*(pose[:2] - poses[-2][:2]))) / dt if len(poses) > 1 else 0.0
        rows.append([step * dt, pose[0], pose[1], pose[5], speed, u[0], u[1], float(cross[0]),
                     float(wrap_angle(pose[5] - float(head[0]))), lap_progress, control_ms, float(running_up)])  # fmt: skip
        if not running_up and abs(float(cross[0])) > config.course_half_width:
            failure = "left the course"
            break
        if lap_progress >= config.laps * path.length - path.spacing:
            lap_time = step * dt
            break
        if scenario is not None:
            scenario.apply(sim, step * dt)
        steer = float(np.clip(u[0], -1.0, 1.0))
        new = sim.step(steer, float(u[1]))
        actions.append(np.array([steer, float(u[1])]))
        poses.append(new)
        if progress is not None:
            progress(1)
        if not np.isfinite(new).all() or new[2] > MAX_HEIGHT:  # non-finite, or launched: the simulator's criteria
            failure = "unstable"
            break
        if math.cos(new[3]) * math.cos(new[4]) < MAX_TILT_COS:
            failure = "rollover"
            break
    log = np.asarray(rows, dtype=np.float64)
    summary = _summary(log, path, config, failure, lap_time, runup)
    if scenario is not None:
        summary["scenario"] = scenario.to_json()
        change = scenario.change_time()
        if change is not None:
            summary["laps_after_change"] = lap_stats(log, path.length, since_s=change, tolerance=path.spacing)
    if online is not None:
        summary["online"] = {**online.report(), "swap_steps": swaps}
    return DriveResult(log, summary, path)


def lap_stats(log: np.ndarray, lap_length: float, since_s: float = 0.0, tolerance: float = 0.0) -> list[dict]:
    """Tracking per lap of a drive's ``log`` (:data:`LOG_COLUMNS`): lap ``j`` (from 1) holds the
    tracked steps (after the run-up) whose progress lies in ``[p0 + (j-1)·L, p0 + j·L)``, where
    ``p0`` is the progress at time ``since_s`` (the start, or a change of the vehicle) and ``L`` the
    lap length; each lap's mean and RMS |cross-track| (m), its steps and whether it was driven to
    its end (within ``tolerance`` m: the drive ends one path point before a full lap)."""
    col = LOG_COLUMNS.index
    t, prog, cross = log[:, col("t")], log[:, col("progress_m")], log[:, col("cross_track")]
    tracked = log[:, col("runup")] == 0
    after = t >= since_s - 1e-9
    if not after.any():
        return []
    p0 = float(prog[after][0])
    lap = np.floor((prog - p0) / lap_length).astype(int) + 1  # (T,)
    out = []
    for j in range(1, int(lap[after].max()) + 1):
        sel = after & tracked & (lap == j)
        if not sel.any():
            continue
        e = np.abs(cross[sel])
        out.append({"lap": j, "steps": int(sel.sum()), "mean_abs_cross_track_m": float(e.mean()),
                    "rms_cross_track_m": float(np.sqrt((e**2).mean())),
                    "complete": bool(prog[-1] >= p0 + j * lap_length - tolerance - 1e-9)})  # fmt: skip
    return out


def _summary(log: np.ndarray, path: ReferencePath, config: DriveConfig, failure, lap_time, runup: int) -> dict:
    """The drive's metrics over the steps after the run-up (None where the drive ended before any)."""
    tracked = log[log[:, LOG_COLUMNS.index("runup")] == 0]

    def stat(column: str, fn) -> float | None:
        return float(fn(tracked[:, LOG_COLUMNS.index(column)])) if len(tracked) else None

    return {
        "path": path.name,
        "path_length_m": path.length,
        "completed": lap_time is not None,
        "lap_time_s": lap_time,
        "failure": failure if failure is not None else (None if lap_time is not None else "timeout"),
        "steps": int(len(log)),
        "runup_steps": int(runup),
        "mean_abs_cross_track_m": stat("cross_track", lambda x: np.abs(x).mean()),
        "rms_cross_track_m": stat("cross_track", lambda x: np.sqrt((x**2).mean())),
        "max_abs_cross_track_m": stat("cross_track", lambda x: np.abs(x).max()),
        "mean_abs_heading_error_rad": stat("heading_error", lambda x: np.abs(x).mean()),
        "mean_speed_mps": stat("speed", np.mean),
        "progress_m": float(log[-1, LOG_COLUMNS.index("progress_m")]) if len(log) else 0.0,
        "mean_control_ms": stat("control_ms", np.mean),
        "max_control_ms": stat("control_ms", np.max),
        "laps": lap_stats(log, path.length, tolerance=path.spacing) if path.closed else [],
        "config": config.to_json(),
    }


def write_drive(result: DriveResult, out_dir: Path, extra: dict) -> dict[str, Path]:
    """Write ``tracking.csv`` (the per-step log), ``summary.json`` and ``path.png`` into ``out_dir``, atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = [",".join(LOG_COLUMNS)] + [",".join(f"{v:.6g}" for v in row) for row in result.log]
    files = {"tracking": out_dir / "tracking.csv", "summary": out_dir / "summary.json", "plot": out_dir / "path.png"}
    atomic_write_bytes(files["tracking"], ("\n".join(lines) + "\n").encode())
    atomic_write_json(files["summary"], {**extra, **result.summary})
    atomic_write_bytes(files["plot"], plot_drive(result, extra.get("title", "")))
    return files


def plot_drive(result: DriveResult, title: str = "") -> bytes:
    """PNG (bytes) of the driven path over the reference, and the cross-track error over time."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4.5))
    ax, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.2, 1]})
    p = result.path.points
    closed = np.vstack([p, p[:1]]) if result.path.closed else p
    ax.plot(closed[:, 0], closed[:, 1], "k--", lw=1, label="reference")
    ax.plot(result.column("x"), result.column("y"), "C0", lw=1.5, label="driven")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax2.plot(result.column("t"), result.column("cross_track"), "C1")
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("cross-track error (m)")
    s = result.summary
    lap = "no lap" if s["lap_time_s"] is None else f"lap {s['lap_time_s']:.2f} s"
    err = "-" if s["mean_abs_cross_track_m"] is None else f"{s['mean_abs_cross_track_m']:.3f} m"
    fig.suptitle(f"{title} {s['path']}: mean |e| {err}, {lap}" + (f", {s['failure']}" if s["failure"] else ""),
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()
