"""MuJoCo fleet simulator: drives vehicles with the exploration driver and logs trajectories.

Paper §IV-A, docs/protocol.md §2. One trajectory: the vehicle is placed at rest with its springs at static
compression, settles for ``settle_s`` with zero commands, then drives a run-up of ``runup_s``
with the trajectory's own exploration commands (so logging starts in motion, not from rest), then
``duration`` seconds are logged at 20 Hz. A trajectory in which the vehicle rolls over (tilt
beyond 60°), leaves the ground, or the simulation goes unstable (non-finite state, MuJoCo
warning) is discarded and re-drawn with the next seed; the count is recorded.

Every random draw comes from ``SeedSequence(seed, spawn_key=(vehicle key, trajectory, attempt))``
so a trajectory depends only on the seed, the vehicle name and its index: the same for any worker
count and any order in which vehicles are simulated.

    >>> from kinofleet.data.vehicle import VehicleSpec
    >>> spec = VehicleSpec.create("nominal", [1.0, 0.75, 1.0])
    >>> result = simulate_vehicle(spec, n_trajectories=2, seed=0, duration=5.0, workers=1)
    >>> result.rows.shape  # (N * T, 15): FLOAT_COLUMNS of every logged step
    (200, 15)
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from kinofleet.backends import Backend, default_workers, map_on
from kinofleet.data.frames import quat_to_rpy
from kinofleet.data.schema import DT, FLOAT_COLUMNS, RATE_HZ
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.sim.driver import ExplorationDriver, SpeedController
from kinofleet.sim.embodiments import build_model, initial_suspension, skid_mixer
from kinofleet.sim.mjcf import DEFAULT_GEOMETRY, VehicleGeometry, yaw_quaternion

CONTROL_HZ = 50.0
SETTLE_S = 0.5
RUNUP_S = 2.0
MAX_ATTEMPTS = 25  # consecutive discarded draws before a vehicle is declared unsimulatable
MAX_TILT_COS = math.cos(math.radians(60.0))  # body z axis this close to horizontal = rollover
MAX_HEIGHT = 0.5  # m, chassis CG above ground: the vehicle has been launched
MAX_SPEED = 30.0  # m/s, faster than the drive can go on flat ground: numerical blow-up


class SimulationError(KinofleetError):
    """A vehicle could not be simulated (every re-draw rolled over or went unstable)."""


@dataclass
class RunOutcome:
    """Raw log of one run: (T, 15) rows in FLOAT_COLUMNS order, or the reason it was discarded."""

    rows: np.ndarray | None
    reason: str = ""
    throttle: np.ndarray | None = None  # (T,) last drive command of each log step, run-up included


class VehicleSimulator:
    """One compiled vehicle model and its driver loop.

    >>> sim = VehicleSimulator(VehicleSpec.create("v", [1.0, 0.75, 1.0]))
    >>> steer = np.zeros(60); speed = np.full(60, 5.0)
    >>> out = sim.run(steer, speed, n_runup=20)
    >>> out.rows.shape
    (40, 15)
    """

    def __init__(
        self, spec: VehicleSpec, geometry: VehicleGeometry = DEFAULT_GEOMETRY, *,
        payload: tuple[float, Sequence[float]] | None = None,
    ) -> None:  # fmt: skip
        """``payload`` ``(mass kg, offset (3,) m)``: the vehicle as built carries it from the start
        (:meth:`add_payload`; the data of a vehicle after a scenario's payload step, kinofleet.sim.scenarios)."""
        import mujoco

        self._mj = mujoco
        self.spec = spec
        self.geometry = geometry
        self.model = build_model(spec, geometry)
        self.data = mujoco.MjData(self.model)
        m = self.model
        name2id = mujoco.mj_name2id
        obj = mujoco.mjtObj
        # every embodiment (kinofleet.sim.embodiments): steer_* servos (none when skid-steered), drive_* motors
        actuators = [mujoco.mj_id2name(m, obj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
        steer_act = [i for i, n in enumerate(actuators) if n.startswith("steer_")]
        drive = [i for i, n in enumerate(actuators) if n.startswith("drive_")]
        for ids in (steer_act, drive):
            if ids and ids != list(range(ids[0], ids[0] + len(ids))):
                raise RuntimeError("steering and drive actuators must each be contiguous")
        self._drive = slice(drive[0], drive[-1] + 1)
        self._steer_slice = slice(steer_act[0], steer_act[-1] + 1) if steer_act else slice(0, 0)  # empty: no-op
        self._skid = skid_mixer(m, spec, geometry)  # tracked: steering -> left/right throttle; else None
        sensor = name2id(m, obj.mjOBJ_SENSOR, "imu_velocimeter")
        self._v_adr = int(m.sensor_adr[sensor])  # forward speed = velocimeter x in the chassis frame
        joints = [mujoco.mj_id2name(m, obj.mjOBJ_JOINT, j) for j in range(m.njnt)]
        self._susp_qpos = [int(m.jnt_qposadr[j]) for j, n in enumerate(joints) if n.startswith("susp_")]
        self._q_susp0 = initial_suspension(spec, geometry)
        dt = m.opt.timestep
        self.log_period = round(DT / dt)
        self.ctrl_period = round(1.0 / CONTROL_HZ / dt)
        self.settle_steps = round(SETTLE_S / dt)
        self.controller = SpeedController(free_speed=geometry.motor_free_speed, dt=self.ctrl_period * dt)
        self._schedule = self._make_schedule()
        # what a scenario may change mid-drive (kinofleet.sim.scenarios), and its values as built
        self._chassis = name2id(m, obj.mjOBJ_BODY, "chassis")
        geoms = [mujoco.mj_id2name(m, obj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        self._tires = np.array([g for g, n in enumerate(geoms) if n.startswith("tire_")], dtype=int)
        c = self._chassis
        if payload is not None:
            self.add_payload(*payload)
        self._built = (float(m.body_mass[c]), m.body_ipos[c].copy(), m.body_inertia[c].copy(),
                       m.body_iquat[c].copy(), m.geom_friction[self._tires, 0].copy())  # fmt: skip
        self.payload_loaded = False

    def _make_schedule(self) -> list[list[tuple[bool, int]]]:
        """Sub-step chunks per log step: (update the controller first?, number of mj_steps).

        The controller runs at CONTROL_HZ on the absolute physics-step clock and the log at
        RATE_HZ; the pattern repeats every lcm(periods) steps, so it is computed once.
        """
        lp, cp = self.log_period, self.ctrl_period
        n_logs = math.lcm(lp, cp) // lp
        schedule = []
        for r in range(n_logs):
            start, end = r * lp, (r + 1) * lp
            points = sorted({start, end} | set(range(-(-start // cp) * cp, end, cp)))
            schedule.append([(p % cp == 0, q - p) for p, q in zip(points[:-1], points[1:])])
        return schedule

    def reset(self, yaw0: float = 0.0) -> None:
        """Put the vehicle at rest at the origin, heading ``yaw0``, springs at static compression."""
        mj, m, d = self._mj, self.model, self.data
        self._restore()
        mj.mj_resetData(m, d)
        d.qpos[3:7] = yaw_quaternion(yaw0)
        for adr in self._susp_qpos:
            d.qpos[adr] = self._q_susp0
        self.controller.reset()
        mj.mj_forward(m, d)

    def run(self, steer: np.ndarray, speed: np.ndarray, n_runup: int, yaw0: float = 0.0) -> RunOutcome:
        """Drive the commands (one per log step, zero-order hold); log the steps after the run-up.

        ``steer``: (T,) normalised steering in [-1, 1]; ``speed``: (T,) speed command in m/s.
        Returns rows for the last ``T - n_runup`` steps; row k holds the state at step k and the
        commands applied from step k to k+1.
        """
        mj, m, d = self._mj, self.model, self.data
        n_total = len(steer)
        self.reset(yaw0)
        mj.mj_step(m, d, self.settle_steps)
        lock = self.geometry.steer_lock
        buf = np.empty((n_total, 14))  # qpos[0:7] (pos, quat), qvel[0:6] (world lin, body ang), throttle
        qpos, qvel, ctrl, sensordata = d.qpos, d.qvel, d.ctrl, d.sensordata
        steer_slice, drive, v_adr, controller = self._steer_slice, self._drive, self._v_adr, self.controller
        skid = self._skid
        schedule, n_sched = self._schedule, len(self._schedule)
        step = mj.mj_step
        throttle = 0.0
        for k in range(n_total):
            buf[k, :7] = qpos[:7]
            buf[k, 7:13] = qvel[:6]
            ctrl[steer_slice] = lock * steer[k]
            target = speed[k]
            for update, n in schedule[k % n_sched]:
                if update:
                    throttle = controller(target, sensordata[v_adr])
                    ctrl[drive] = throttle if skid is None else skid(throttle, steer[k], qvel)
                step(m, d, n)
            buf[k, 13] = throttle
        reason = self._failure(buf)
        if reason:
            return RunOutcome(None, reason)
        log = buf[n_runup:]
        rows = np.empty((len(log), len(FLOAT_COLUMNS)))
        rows[:, 0] = np.arange(len(log)) * DT
        rows[:, 1:4] = log[:, 0:3]
        rows[:, 4:7] = quat_to_rpy(log[:, 3:7])
        rows[:, 7:13] = log[:, 7:13]
        rows[:, 13] = steer[n_runup:]
        rows[:, 14] = speed[n_runup:]
        return RunOutcome(rows, throttle=buf[:, 13].copy())

    # --- closed loop (kinofleet.control.drive): one log step at a time, the commands chosen as it goes ---
    def start(self, yaw0: float = 0.0) -> np.ndarray:
        """Reset and settle as :meth:`run` does; returns the pose (6,) ``x, y, z, roll, pitch, yaw``."""
        self.reset(yaw0)
        self._mj.mj_step(self.model, self.data, self.settle_steps)
        self._k, self._throttle = 0, 0.0
        return self.pose()

    def step(self, steer: float, speed: float) -> np.ndarray:
        """Hold ``steer`` (normalised) and ``speed`` (m/s) for one log step exactly as :meth:`run`
        does (after :meth:`start`); returns the pose (6,) after it."""
        d = self.data
        d.ctrl[self._steer_slice] = self.geometry.steer_lock * steer
        for update, n in self._schedule[self._k % len(self._schedule)]:
            if update:
                self._throttle = self.controller(speed, d.sensordata[self._v_adr])
                d.ctrl[self._drive] = (
                    self._throttle if self._skid is None else self._skid(self._throttle, steer, d.qvel)
                )
            self._mj.mj_step(self.model, d, n)
        self._k += 1
        return self.pose()

    # --- a vehicle that changes while it drives (kinofleet.sim.scenarios) ---
    def add_payload(self, mass_kg: float, offset_m: Sequence[float]) -> None:
        """Fix a point mass ``mass_kg`` to the chassis at ``offset_m`` (3,) in the chassis frame, now:
        the chassis becomes the combined rigid body (:func:`kinofleet.sim.scenarios.combined_inertia`)
        and the model's derived constants are recomputed; the state (poses, velocities) is kept.
        Undone by :meth:`reset` (and :meth:`start`)."""
        from kinofleet.sim.scenarios import combined_inertia

        m, c = self.model, self._chassis
        mass, com, inertia, quat = combined_inertia(float(m.body_mass[c]), m.body_ipos[c], m.body_inertia[c],
                                                    m.body_iquat[c], float(mass_kg), np.asarray(offset_m, float))  # fmt: skip
        m.body_mass[c], m.body_ipos[c], m.body_inertia[c], m.body_iquat[c] = mass, com, inertia, quat
        self._set_const()
        self.payload_loaded = True

    def tire_positions(self) -> np.ndarray:
        """World positions (W, 3) of the tire geoms' centres now (W = 0 for a vehicle without tires)."""
        return self.data.geom_xpos[self._tires].copy()

    def set_tire_grip(self, factor: np.ndarray) -> None:
        """Each tire's sliding friction = ``factor`` (W,) × the vehicle's own (tires have contact
        priority, so their friction is the contact's)."""
        self.model.geom_friction[self._tires, 0] = self._built[4] * np.asarray(factor, dtype=float)

    def _set_const(self) -> None:
        """Recompute the model's constants derived from masses (subtree masses, inverse weights the
        contact solver uses) on a scratch ``MjData``, so the running state is untouched."""
        self._mj.mj_setConst(self.model, self._mj.MjData(self.model))

    def _restore(self) -> None:
        """The vehicle as built: no payload, its own tire friction."""
        if not self.payload_loaded and np.array_equal(self.model.geom_friction[self._tires, 0], self._built[4]):
            return
        m, c = self.model, self._chassis
        m.body_mass[c], m.body_ipos[c], m.body_inertia[c], m.body_iquat[c] = self._built[:4]
        m.geom_friction[self._tires, 0] = self._built[4]
        if self.payload_loaded:
            self._set_const()
        self.payload_loaded = False

    def pose(self) -> np.ndarray:
        """The chassis pose now (6,): position and roll, pitch, yaw (docs/protocol.md §3 convention)."""
        q = self.data.qpos
        return np.concatenate([q[0:3], quat_to_rpy(q[3:7])])

    def _failure(self, buf: np.ndarray) -> str:
        d = self.data
        warnings = [w.number for w in d.warning]
        if any(warnings) or not np.isfinite(buf).all() or not np.isfinite(d.qpos).all():
            return "unstable"
        q = buf[:, 3:7] / np.linalg.norm(buf[:, 3:7], axis=1, keepdims=True)
        up_z = 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)  # z component of the chassis z axis
        if (up_z < MAX_TILT_COS).any():
            return "rollover"
        if (buf[:, 2] > MAX_HEIGHT).any() or (np.linalg.norm(buf[:, 7:10], axis=1) > MAX_SPEED).any():
            return "unstable"
        return ""


def vehicle_key(name: str) -> int:
    """Stable 32-bit key of a vehicle name (part of every trajectory's seed)."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")


def trajectory_rng(seed: int, name: str, traj: int, attempt: int) -> np.random.Generator:
    """The random generator of draw ``attempt`` of trajectory ``traj`` of vehicle ``name``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(vehicle_key(name), traj, attempt)))


@dataclass
class TrajectoryResult:
    rows: np.ndarray  # (T, 15) FLOAT_COLUMNS
    discarded: dict[str, int]  # reason -> count of draws discarded before this one


def simulate_trajectory(
    sim: VehicleSimulator, traj: int, *, seed: int, duration: float, max_attempts: int = MAX_ATTEMPTS
) -> TrajectoryResult:
    """Simulate trajectory ``traj`` of ``sim``'s vehicle, re-drawing after a rollover or instability."""
    n_log = round(duration * RATE_HZ)
    n_runup = round(RUNUP_S * RATE_HZ)
    t = (np.arange(n_runup + n_log) - n_runup) * DT
    discarded: dict[str, int] = {}
    for attempt in range(max_attempts):
        rng = trajectory_rng(seed, sim.spec.name, traj, attempt)
        driver = ExplorationDriver.sample(rng)
        yaw0 = float(rng.uniform(-math.pi, math.pi))
        steer, speed = driver.commands(t)
        out = sim.run(steer, speed, n_runup, yaw0)
        if out.rows is not None:
            return TrajectoryResult(out.rows, discarded)
        discarded[out.reason] = discarded.get(out.reason, 0) + 1
    raise SimulationError(
        f"vehicle {sim.spec.name!r}: {max_attempts} consecutive draws of trajectory {traj} were "
        f"discarded ({', '.join(f'{k}: {v}' for k, v in discarded.items())}); "
        "the configuration is outside what the simulated vehicle can drive"
    )


# --- Parallel collection ------------------------------------------------------------------------
_WORKER_SIMS: dict[VehicleSpec, VehicleSimulator] = {}


@dataclass(frozen=True)
class TrajectoryChunk:
    """One unit of work for a backend: consecutive trajectories of one vehicle."""

    spec: VehicleSpec  # the vehicle
    trajs: tuple[int, ...]  # trajectory indices, consecutive
    seed: int  # the dataset seed (docs/protocol.md §2: trajectory_rng)
    duration: float  # logged seconds per trajectory

    def describe(self) -> str:
        """The unit's name in errors: ``vehicle train3, trajectories 8-15``."""
        a, b = self.trajs[0], self.trajs[-1]
        return f"vehicle {self.spec.name}, " + (f"trajectory {a}" if a == b else f"trajectories {a}-{b}")


def simulate_chunk(chunk: TrajectoryChunk) -> list[TrajectoryResult]:
    """Worker entry point: simulate a chunk of one vehicle's trajectories (model cached per process)."""
    sim = _WORKER_SIMS.get(chunk.spec)
    if sim is None:
        sim = _WORKER_SIMS[chunk.spec] = VehicleSimulator(chunk.spec)
    return [simulate_trajectory(sim, i, seed=chunk.seed, duration=chunk.duration) for i in chunk.trajs]


@dataclass
class VehicleResult:
    """All trajectories of one vehicle, in trajectory order."""

    spec: VehicleSpec
    rows: np.ndarray  # (N * T, 15) FLOAT_COLUMNS, trajectory after trajectory
    n_trajectories: int
    steps_per_trajectory: int
    discarded: dict[str, int] = field(default_factory=dict)

    @property
    def discarded_total(self) -> int:
        return sum(self.discarded.values())


def check_simulation_args(n_trajectories: int, duration: float, workers: int | None) -> int:
    """Validate the arguments of :func:`simulate_fleet`; returns the worker count to use."""
    if n_trajectories < 1:
        raise KinofleetError(f"--trajectories: expected a positive count, got {n_trajectories}")
    if not (duration > 0 and math.isfinite(duration)) or round(duration * RATE_HZ) < 3:
        raise KinofleetError(f"--duration: expected at least {3 / RATE_HZ:g} s, got {duration}")
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise KinofleetError(f"--workers: expected a positive count, got {workers}")
    return workers


def simulate_fleet(
    specs: Sequence[VehicleSpec],
    n_trajectories: int,
    *,
    seed: int = 0,
    duration: float = 20.0,
    workers: int | None = None,
    chunk_size: int = 1,
    progress: Callable[[int], None] | None = None,
    backend: Backend | str | None = None,
    address: str | None = None,
) -> list[VehicleResult]:
    """Simulate ``n_trajectories`` per vehicle in parallel; identical for any ``workers`` and backend.

    Chunks of ``chunk_size`` trajectories are the units of work of ``backend`` (see
    :mod:`kinofleet.backends`): an open backend, or ``"local"`` (default: a process pool of
    ``workers``) / ``"ray"`` (Ray at ``address``, or a local instance of ``workers`` CPUs) to open
    one for this call. The results are gathered in order here, so a failed chunk (after the
    backend's retries) raises and nothing partial is returned. ``progress(n)`` is called after
    every finished chunk with the number of trajectories it held.
    """
    check_simulation_args(n_trajectories, duration, workers)
    if chunk_size < 1:
        raise KinofleetError(f"chunk_size: expected a positive count, got {chunk_size}")
    chunks = [
        TrajectoryChunk(spec, tuple(range(i, min(i + chunk_size, n_trajectories))), seed, duration)
        for spec in specs
        for i in range(0, n_trajectories, chunk_size)
    ]
    report = (lambda i: progress(len(chunks[i].trajs))) if progress else None
    done = map_on(
        backend, simulate_chunk, chunks, workers=workers, address=address, preload=["kinofleet.sim.simulator"], describe=TrajectoryChunk.describe, progress=report,
    )  # fmt: skip
    per_vehicle = len(chunks) // max(1, len(specs))
    out = []
    for v, spec in enumerate(specs):
        trajs = [r for chunk in done[v * per_vehicle : (v + 1) * per_vehicle] for r in chunk]
        if len(trajs) != n_trajectories:  # a backend must never return a short result
            raise RuntimeError(f"vehicle {spec.name}: {len(trajs)} of {n_trajectories} trajectories returned")
        discarded: dict[str, int] = {}
        for r in trajs:
            for k, c in r.discarded.items():
                discarded[k] = discarded.get(k, 0) + c
        out.append(
            VehicleResult(
                spec=spec,
                rows=np.concatenate([r.rows for r in trajs]),
                n_trajectories=n_trajectories,
                steps_per_trajectory=len(trajs[0].rows),
                discarded=discarded,
            )
        )
    return out


def simulate_vehicle(spec: VehicleSpec, n_trajectories: int, **kwargs) -> VehicleResult:
    """:func:`simulate_fleet` for a single vehicle."""
    return simulate_fleet([spec], n_trajectories, **kwargs)[0]
