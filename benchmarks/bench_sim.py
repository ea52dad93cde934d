"""Simulator speed (issue 2): driver loop vs bare engine, and 2 workers vs 1.

Prints, from one run:
- simulated seconds per wall second on one core for the full driver loop (settle, run-up, logging,
  controller, failure checks), over exploration trajectories of the nominal vehicle;
- the same for a bare ``mj_step`` loop on the same model replaying the same controls (one
  ``mj_step(m, d, 25)`` call per 50 ms command, no controller, no logging): the engine's limit;
- their ratio (target >= 0.85) and the real-time factor (target >= 50x per core);
- the speed-up of ``simulate_fleet`` with 2 workers over 1 on the same work (target >= 1.7x;
  the pool's start-up timed apart and reported with and without), and the projected wall time of the paper fleet (8 vehicles x 400 trajectories x 20 s; target
  <= 15 min on 2 cores).

Usage: ``python benchmarks/bench_sim.py [--trajectories 6] [--pool-trajectories 32] [--quick]``
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from kinofleet.data.schema import DT, RATE_HZ
from kinofleet.data.vehicle import PAPER_TRAIN, VehicleSpec
from kinofleet.sim.driver import ExplorationDriver
from kinofleet.sim.mjcf import STEERED
from kinofleet.sim.simulator import RUNUP_S, SETTLE_S, VehicleSimulator, simulate_fleet, trajectory_rng


def driver_vs_bare(spec: VehicleSpec, n_traj: int, duration: float = 20.0) -> dict:
    sim = VehicleSimulator(spec)
    m, d = sim.model, sim.data
    n_runup, n_log = round(RUNUP_S * RATE_HZ), round(duration * RATE_HZ)
    t = (np.arange(n_runup + n_log) - n_runup) * DT
    plans = []
    for i in range(n_traj):
        rng = trajectory_rng(0, spec.name, i, 0)
        drv = ExplorationDriver.sample(rng)
        plans.append((*drv.commands(t), float(rng.uniform(-np.pi, np.pi))))
    sim.run(*plans[0][:2], n_runup, plans[0][2])  # warm-up
    t0 = time.perf_counter()
    outs = [sim.run(steer, speed, n_runup, yaw0) for steer, speed, yaw0 in plans]
    driver_wall = time.perf_counter() - t0
    assert all(o.rows is not None for o in outs)
    # bare engine: same model, same start, same controls, nothing else
    steer_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"steer_{c}") for c in STEERED]
    lock = sim.geometry.steer_lock
    step = mujoco.mj_step
    t_bare = 0.0
    for (steer, _, yaw0), out in zip(plans, outs):
        sim.reset(yaw0)
        ctrl = np.zeros((len(steer), m.nu))
        ctrl[:, steer_ids] = lock * steer[:, None]
        ctrl[:, 2:] = out.throttle[:, None]
        t0 = time.perf_counter()
        step(m, d, sim.settle_steps)
        for k in range(len(steer)):
            d.ctrl[:] = ctrl[k]
            step(m, d, sim.log_period)
        t_bare += time.perf_counter() - t0
    sim_s = n_traj * (SETTLE_S + RUNUP_S + duration)
    return {
        "driver_rt": sim_s / driver_wall,
        "bare_rt": sim_s / t_bare,
        "logged_rt": n_traj * duration / driver_wall,
    }


def pool_speedup(n_traj: int, duration: float = 20.0, rounds: int = 3) -> dict:
    """1 worker (in-process) vs a 2-worker pool on the same trajectories, in interleaved rounds.

    The pool's start-up (forkserver, worker processes, importing kinofleet and MuJoCo) is a fixed
    cost of about half a second, timed apart: it is several % of this job and nothing on a paper
    fleet, so the speed-up is reported without it (the pool's throughput) and with it. This VM's
    speed drifts by tens of % within a minute, so each round times 1 worker then 2 back to back
    and the figure is the median of the rounds' ratios (their range is printed too).
    """
    from kinofleet.backends import open_backend

    specs = list(PAPER_TRAIN[:2])
    t0 = time.perf_counter()
    with open_backend("local", workers=2, preload=["kinofleet.sim.simulator"]) as pool:
        simulate_fleet(specs, 1, seed=1, duration=1.0, backend=pool)  # starts both workers
        startup = time.perf_counter() - t0
        walls_1, walls_2 = [], []
        for _ in range(rounds):
            t0 = time.perf_counter()
            ref = simulate_fleet(specs, n_traj // 2, seed=0, duration=duration, workers=1)
            walls_1.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            got = simulate_fleet(specs, n_traj // 2, seed=0, duration=duration, backend=pool)
            walls_2.append(time.perf_counter() - t0)
            if not all(np.array_equal(a.rows, b.rows) for a, b in zip(ref, got)):
                raise RuntimeError("the 2-worker pool simulated different trajectories than 1 worker")
    ratios = [a / b for a, b in zip(walls_1, walls_2)]
    cold = [a / (b + startup) for a, b in zip(walls_1, walls_2)]
    return {"wall_1": float(np.median(walls_1)), "wall_2": float(np.median(walls_2)), "startup": startup,
            "traj": n_traj, "rounds": rounds, "speedup": float(np.median(ratios)), "range": (min(ratios), max(ratios)),
            "speedup_cold": float(np.median(cold))}  # fmt: skip


def run(quick: bool = False, trajectories: int | None = None, pool_trajectories: int | None = None) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    n_traj = trajectories or (2 if quick else 6)
    n_pool = pool_trajectories or (16 if quick else 32)  # below ~16 x 20 s the job is too short to time
    out = {}
    for spec in (VehicleSpec.create("nominal", [1.0, 0.75, 1.0]), VehicleSpec.create("heavy", [4.0, 0.9, 0.6])):
        r = driver_vs_bare(spec, n_traj)
        cfg = f"{spec.name} {list(spec.configuration)}, {n_traj} x 20 s, one core"
        out[f"driver_rt_{spec.name}"] = {"value": r["driver_rt"], "unit": "x real time", "target": ">= 50", "note": cfg}
        out[f"bare_rt_{spec.name}"] = {
            "value": r["bare_rt"], "unit": "x real time", "target": None, "note": "bare mj_step, same controls",
        }  # fmt: skip
        out[f"driver_over_bare_{spec.name}"] = {
            "value": r["driver_rt"] / r["bare_rt"], "unit": "ratio", "target": ">= 0.85", "note": "same run",
        }  # fmt: skip
        out[f"logged_rt_{spec.name}"] = {
            "value": r["logged_rt"], "unit": "x real time", "target": None, "note": "logged seconds only",
        }  # fmt: skip
    p = pool_speedup(n_pool, rounds=2 if quick else 3)
    med = f"median of {p['rounds']} rounds"
    out["pool_1_worker_s"] = {"value": p["wall_1"], "unit": "s", "target": None, "note": f"{p['traj']} x 20 s, {med}"}
    out["pool_2_workers_s"] = {"value": p["wall_2"], "unit": "s", "target": None, "note": f"started pool, {med}"}
    out["pool_startup_s"] = {"value": p["startup"], "unit": "s", "target": None, "note": "forkserver + 2 workers"}
    lo, hi = p["range"]
    out["pool_speedup_2_vs_1"] = {
        "value": p["speedup"], "unit": "x", "target": ">= 1.7",
        "note": f"same work, same trajectories; started pool; {med}, range {lo:.2f}-{hi:.2f}",
    }  # fmt: skip
    out["pool_speedup_2_vs_1_cold"] = {
        "value": p["speedup_cold"], "unit": "x", "target": None, "note": "pool start-up included",
    }  # fmt: skip
    out["paper_fleet_projection_min"] = {
        "value": 8 * 400 * p["wall_2"] / p["traj"] / 60, "unit": "min", "target": "<= 15",
        "note": "8 x 400 x 20 s on 2 workers, from the 2-worker rate",
    }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=None, help="driver-loop trajectories (default 6, quick 2)")
    ap.add_argument("--pool-trajectories", type=int, default=None, help="pool trajectories (default 32, quick 8)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    print(f"mujoco {mujoco.__version__}")
    for name, f in run(args.quick, args.trajectories, args.pool_trajectories).items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:28s} {f['value']:8.2f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
