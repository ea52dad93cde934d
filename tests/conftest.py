"""Shared fixtures: small fleets built once per test session, and the test tiers.

Two kinds of fleet data:

- *synthetic* fleets (``small_fleet_dir``, :func:`write_synthetic_fleet`): a kinematic car driven
  by the simulator's exploration commands, integrated in closed form, written as a real Parquet
  fleet dataset — no MuJoCo, milliseconds to build. For tests of maths, IO, training and the CLI.
- *simulated* fleets (``sim_fleet_dir``, ``adapt_dirs``, :func:`write_fleet`): MuJoCo. For tests of
  the simulator and of results that need its physics; every test that requests them is ``slow``.

``pytest -m "not slow"`` is the fast tier and runs no MuJoCo at all: a test outside ``slow`` that
builds a MuJoCo model fails, naming this file. ``make test`` runs both tiers.
"""

from __future__ import annotations

import os

# One OpenMP/BLAS thread in every test process and in every process the tests start (CLI
# subprocesses, pool and Ray workers), set before numpy and torch load: `make test` runs one
# pytest-xdist worker per core, and two threads each oversubscribe the cores (issue 21: on a clean
# clone with 2 cores, 682 s of pytest with the default threads, 430 s with one).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import fcntl
import functools
import math
import shutil
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import pytest

from kinofleet.data.dataset import FleetDataset, NewVehicle, add_vehicles
from kinofleet.data.schema import COL, DT, FLOAT_COLUMNS, RATE_HZ
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.sim import simulator
from kinofleet.sim.driver import ExplorationDriver
from kinofleet.sim.simulator import RUNUP_S, VehicleResult, simulate_fleet, trajectory_rng

SMALL_FLEET = (
    VehicleSpec.create("light", [0.8, 0.85, 1.0]),
    VehicleSpec.create("heavy", [3.5, 0.65, 1.5]),
)
# fixtures that run MuJoCo: a test requesting one is marked slow (pytest_collection_modifyitems)
MUJOCO_FIXTURES = frozenset({"sim_fleet_dir", "sim_fleet", "adapt_dirs"})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if MUJOCO_FIXTURES & set(item.fixturenames):
            item.add_marker(pytest.mark.slow)


# The fast-tier guard: while a test outside ``slow`` runs (its fixtures included), compiling a
# MuJoCo model or sending trajectories to be simulated raises. Both are caught in this process,
# before any pool worker would simulate.
_FAST_TEST: list[str | None] = [None]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _FAST_TEST[0] = None if item.get_closest_marker("slow") else item.nodeid
    try:
        return (yield)
    finally:
        _FAST_TEST[0] = None


def _refused_in_the_fast_tier(real):
    @functools.wraps(real)
    def guarded(*args, **kwargs):
        if _FAST_TEST[0] is not None:
            raise AssertionError(
                f"{_FAST_TEST[0]} runs MuJoCo but is not marked slow: mark it @pytest.mark.slow, "
                "or give it a synthetic fleet (tests/conftest.py)"
            )
        return real(*args, **kwargs)

    return guarded


def pytest_configure(config):
    mujoco.MjModel.from_xml_string = _refused_in_the_fast_tier(mujoco.MjModel.from_xml_string)
    mujoco.MjModel.from_xml_path = _refused_in_the_fast_tier(mujoco.MjModel.from_xml_path)
    mujoco.MjSpec.compile = _refused_in_the_fast_tier(mujoco.MjSpec.compile)  # kinofleet.sim.embodiments
    simulator.map_on = _refused_in_the_fast_tier(simulator.map_on)  # simulate_fleet's dispatch


def pytest_sessionstart(session):
    # one torch thread per test process: `make test` runs two pytest-xdist workers on two cores
    import torch

    torch.set_num_threads(1)


# --- smaller named budgets for reproduce runs in tests ---------------------------------------
def small_kinofleet_budget(monkeypatch, *, steps: int = 60, adapt_steps: int = 20) -> None:
    """kinofleet's pretraining and adaptation on a test budget for reproduce runs in this process.

    A profile other than ``paper`` runs kinofleet's method on the ``quick`` budget; its 1,000
    pretraining steps dominate a small test profile's run. Needs ``workers=1`` (the cells run here).
    """
    from kinofleet.adapt.pretrained_mlp import MethodConfig, PretrainConfig
    from kinofleet.methods import kinofleet as kf

    monkeypatch.setitem(kf.PROFILES, "quick", PretrainConfig(steps=steps, vehicle_steps=steps // 2))
    monkeypatch.setitem(kf.ADAPTATION, "quick", MethodConfig(steps=adapt_steps))


def small_baseline_budgets(monkeypatch) -> None:
    """MAML's and AnyCar's ``quick`` budgets shrunk to a few steps and the bicycle's fit to a few
    evaluations, for runs in this process whose tests check what is written and how it is wired,
    not how well the baselines learn."""
    import dataclasses

    from kinofleet.baselines import anycar, maml
    from kinofleet.methods import bicycle
    from kinofleet.methods import kinofleet as kf

    small_maml = dict(meta_iterations=10, eval_every=5, finetune_steps=10, finetune_eval_every=5)
    monkeypatch.setitem(maml.PROFILES, "quick", dataclasses.replace(maml.PROFILES["quick"], **small_maml))
    small_anycar = dict(steps=20, warmup_steps=5, eval_every=10, finetune_steps=10, finetune_eval_every=5)
    monkeypatch.setitem(anycar.PROFILES, "quick", dataclasses.replace(anycar.PROFILES["quick"], **small_anycar))
    # the bicycle's fit: one start of a few evaluations (a full fit is ~10-25 s of least squares)
    small_fit = functools.partial(bicycle.fit_bicycle, starts=1, start_nfev=8, max_nfev=8)
    monkeypatch.setattr(bicycle, "fit_bicycle", small_fit)
    monkeypatch.setattr(kf, "fit_bicycle", small_fit)  # kinofleet's fleet-free candidate (out of distribution)


# --- read-only data built once per test run ---------------------------------------------------
def shared_dir(tmp_path_factory, name: str, build: Callable[[Path], object]) -> Path:
    """A read-only folder built once per test run, shared by the pytest-xdist workers.

    The first worker to ask builds it under a lock (``build(folder)``) in the run's common temporary
    folder; the others wait and reuse it. Without xdist it is a plain per-session folder.
    """
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the folder every worker's basetemp lives in
    root = base / f"shared-{name}"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not (root / ".built").exists():
                shutil.rmtree(root, ignore_errors=True)
                root.mkdir()
                build(root)
                (root / ".built").touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return root


# --- simulated fleets (MuJoCo, slow) -------------------------------------------------------------
def write_fleet(root: Path, specs, n_traj: int, *, seed: int = 0, duration: float = 10.0, workers: int = 1):
    results = simulate_fleet(specs, n_traj, seed=seed, duration=duration, workers=workers)
    source = {"kind": "simulated", "seed": seed}
    return add_vehicles(
        root,
        [
            NewVehicle(r.spec, r.rows, (r.steps_per_trajectory,) * r.n_trajectories, source, r.discarded)
            for r in results
        ],
    )


@pytest.fixture(scope="session")
def sim_fleet_dir(tmp_path_factory) -> Path:
    """``small_fleet_dir``'s two vehicles simulated by MuJoCo, 3 trajectories of 10 s (read-only)."""
    return shared_dir(tmp_path_factory, "simfleet", lambda d: write_fleet(d / "fleet", SMALL_FLEET, 3)) / "fleet"


@pytest.fixture(scope="session")
def sim_fleet(sim_fleet_dir) -> FleetDataset:
    return FleetDataset.open(sim_fleet_dir)


# --- synthetic fleets (a kinematic car, no MuJoCo) -----------------------------------------------
WHEELBASE = 0.34  # m, the simulated chassis' (kinofleet.sim.mjcf.VehicleGeometry)
STEER_LOCK = 0.45  # rad at a normalised command of 1
GRAVITY = 9.81
SUBSTEPS = 10  # integration steps per logged step


def kinematic_car_rows(spec: VehicleSpec, traj: int, *, seed: int, duration: float) -> np.ndarray:
    """(T, 15) FLOAT_COLUMNS rows of trajectory ``traj``: a kinematic bicycle on a sprung body whose
    behaviour depends on the configuration, driven by the exploration commands the simulator would
    draw for it (same seed, same commands and start heading).

    Mass scale ``alpha_m``: slower speed response, less drive acceleration, more understeer, a
    lower body frequency; friction ``mu_f``: the yaw rate saturates at ``mu_f g / v``; spring scale
    ``alpha_s``: roll and pitch (damped second-order responses to lateral and longitudinal
    acceleration), ride height. Commands are held over each logged step, the state integrated on
    a finer grid; logged velocities are the instantaneous ones (world linear, body angular).
    """
    alpha_m, mu_f, alpha_s = spec.configuration
    rng = trajectory_rng(seed, spec.name, traj, 0)
    driver = ExplorationDriver.sample(rng)
    yaw0 = float(rng.uniform(-math.pi, math.pi))
    n_runup, n_log = round(RUNUP_S * RATE_HZ), round(duration * RATE_HZ)
    steer, speed = driver.commands((np.arange(n_runup + n_log) - n_runup) * DT)
    h = DT / SUBSTEPS
    tau_v, a_max, understeer = 0.3 * alpha_m, 8.0 / alpha_m, 0.004 * alpha_m
    k_steer = 1.0 - math.exp(-h / 0.08)
    w_body = 12.0 * math.sqrt(alpha_s / alpha_m)  # rad/s, body roll/pitch frequency; damping ratio 0.3
    x = y = v = delta = roll = pitch = droll = dpitch = 0.0
    yaw = yaw0
    out = np.empty((n_runup + n_log, 10))  # x, y, yaw, v, yaw rate, roll, pitch, their rates, z
    for k in range(n_runup + n_log):
        for _ in range(SUBSTEPS):
            accel = min(max((speed[k] - v) / tau_v, -2 * a_max), a_max)
            delta += (STEER_LOCK * steer[k] - delta) * k_steer
            cap = mu_f * GRAVITY / max(v, 0.5)
            omega = cap * math.tanh(v * math.tan(delta) / (WHEELBASE * (1 + understeer * v * v)) / cap)
            roll_ss, pitch_ss = -0.06 * v * omega / (GRAVITY * alpha_s), -0.04 * accel / (GRAVITY * alpha_s)
            droll += h * (w_body**2 * (roll_ss - roll) - 0.6 * w_body * droll)
            dpitch += h * (w_body**2 * (pitch_ss - pitch) - 0.6 * w_body * dpitch)
            roll, pitch = roll + h * droll, pitch + h * dpitch
            x += h * v * math.cos(yaw + 0.5 * h * omega)
            y += h * v * math.sin(yaw + 0.5 * h * omega)
            yaw += h * omega
            v += h * accel
        out[k] = (x, y, yaw, v, omega, roll, pitch, droll, dpitch, 0.08 - 0.005 * alpha_m / alpha_s)
    log = out[n_runup:]
    rows = np.empty((len(log), len(FLOAT_COLUMNS)))
    rows[:, COL["t"]] = np.arange(len(log)) * DT
    rows[:, COL["x"]], rows[:, COL["y"]], rows[:, COL["z"]] = log[:, 0], log[:, 1], log[:, 9]
    rows[:, COL["roll"]], rows[:, COL["pitch"]] = log[:, 5], log[:, 6]
    rows[:, COL["yaw"]] = np.pi - np.mod(np.pi - log[:, 2], 2 * np.pi)  # wrapped to (-π, π]
    rows[:, COL["vx"]], rows[:, COL["vy"]] = log[:, 3] * np.cos(log[:, 2]), log[:, 3] * np.sin(log[:, 2])
    rows[:, COL["vz"]] = 0.0
    rows[:, COL["wx"]], rows[:, COL["wy"]], rows[:, COL["wz"]] = log[:, 7], log[:, 8], log[:, 4]
    rows[:, COL["steer_cmd"]], rows[:, COL["speed_cmd"]] = steer[n_runup:], speed[n_runup:]
    return rows


def synthetic_vehicle(spec: VehicleSpec, n_traj: int, *, seed: int = 0, duration: float = 10.0) -> VehicleResult:
    """:func:`kinofleet.sim.simulator.simulate_vehicle`'s result, from the kinematic car (no MuJoCo)."""
    trajs = [kinematic_car_rows(spec, i, seed=seed, duration=duration) for i in range(n_traj)]
    return VehicleResult(spec, np.concatenate(trajs), n_traj, len(trajs[0]))


def write_synthetic_fleet(root: Path, specs, n_traj: int, *, seed: int = 0, duration: float = 10.0) -> FleetDataset:
    """:func:`write_fleet` from the kinematic car: a real Parquet fleet dataset, no MuJoCo."""
    source = {"kind": "synthetic", "model": "kinematic car (tests/conftest.py)", "seed": seed}
    results = [synthetic_vehicle(s, n_traj, seed=seed, duration=duration) for s in specs]
    return add_vehicles(
        root, [NewVehicle(r.spec, r.rows, (r.steps_per_trajectory,) * r.n_trajectories, source) for r in results]
    )


@pytest.fixture(scope="session")
def small_fleet_dir(tmp_path_factory) -> Path:
    """A synthetic two-vehicle dataset, 3 trajectories of 10 s each (read-only: copy it before changing it)."""
    return shared_dir(tmp_path_factory, "fleet", lambda d: write_synthetic_fleet(d / "fleet", SMALL_FLEET, 3)) / "fleet"


def tiny_kb_and_pretrained(fleet_dir: Path, root: Path):
    """A tiny knowledge base of ``fleet_dir`` (``root/kb``) and kinofleet's pretrained fleet models
    of it (``root/pre``), about 8 s: ``(KnowledgeBase, pretrain folder)``."""
    from kinofleet.adapt.pretrained_mlp import PretrainConfig, pretrain
    from kinofleet.fleet import knowledge_base as kbm
    from kinofleet.fleet.vehicle_models import TrainConfig, train_fleet_models

    cfg = TrainConfig(steps=20, batch_size=16, eval_every=10)
    kb = kbm.build_knowledge_base(
        fleet_dir, root / "kb", profile="quick", max_iters=20, seed=0,
        extra_stage=lambda ds, tmp: train_fleet_models(ds, tmp / "models", seed=0, config=cfg, workers=1),
    )  # fmt: skip
    pre = pretrain(FleetDataset.open(fleet_dir), kb, root / "pre", seed=0,
                   config=PretrainConfig(width=16, steps=20, batch_size=16))  # fmt: skip
    return kb, pre


@pytest.fixture
def fleet_copy(small_fleet_dir, tmp_path) -> Path:
    dst = tmp_path / "fleet"
    shutil.copytree(small_fleet_dir, dst)
    return dst


@pytest.fixture(scope="session")
def small_fleet(small_fleet_dir) -> FleetDataset:
    return FleetDataset.open(small_fleet_dir)


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` with its bytes (to assert a folder was left unchanged)."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --- kinodynamics models and adaptation (issue 4) ----------------------------------------------
ADAPT_NEIGHBOURS = (
    VehicleSpec.create("nb_light", [1.0, 0.75, 1.0]),
    VehicleSpec.create("nb_heavy", [3.0, 0.75, 1.0]),
)
ADAPT_NEW = VehicleSpec.create("mid", [2.0, 0.75, 1.0])


@pytest.fixture(scope="session")
def adapt_dirs(tmp_path_factory) -> dict[str, Path]:
    """A two-vehicle fleet (8 x 20 s each), a new vehicle between them: 3 adaptation trajectories
    (seed 1) and 4 test trajectories (seed 2) in separate datasets (read-only)."""

    def build(root: Path) -> None:
        write_fleet(root / "fleet", ADAPT_NEIGHBOURS, 8, seed=0, duration=20.0)
        write_fleet(root / "new", (ADAPT_NEW,), 3, seed=1, duration=20.0)
        write_fleet(root / "test", (ADAPT_NEW,), 4, seed=2, duration=20.0)

    root = shared_dir(tmp_path_factory, "adapt", build)
    return {"fleet": root / "fleet", "new": root / "new", "test": root / "test"}


def assert_user_error(result, fragment: str) -> None:
    """A CLI result that failed as bad input must: exit code 2, one ``error:`` line, no traceback."""
    assert result.exit_code == 2, result.output
    err = result.stderr
    assert "Traceback" not in result.output and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert fragment in err, err


def drive_exploration_cleanly(sim) -> np.ndarray:
    """Drive ``sim`` (a VehicleSimulator) through 20 s of seeded exploration and assert what every
    vehicle must show: no MuJoCo warning, no NaN, no rollover (roll and pitch under 30°), on its
    wheels and never launched (0.03 m < z < 0.2 m). Returns the logged rows (T, 15)."""
    from kinofleet.sim.simulator import trajectory_rng

    driver = ExplorationDriver.sample(trajectory_rng(0, "corner", 0, 0))
    n_runup, n = 40, 400
    steer, speed = driver.commands((np.arange(n_runup + n) - n_runup) * DT)
    out = sim.run(steer, speed, n_runup)
    assert out.rows is not None, out.reason
    assert all(w.number == 0 for w in sim.data.warning)
    assert np.isfinite(out.rows).all()
    assert np.abs(out.rows[:, COL["roll"]]).max() < np.radians(30)
    assert np.abs(out.rows[:, COL["pitch"]]).max() < np.radians(30)
    z = out.rows[:, COL["z"]]
    assert z.min() > 0.03 and z.max() < 0.2
    return out.rows
