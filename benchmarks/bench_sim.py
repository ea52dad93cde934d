"""Simulator speed (issue 2): driver loop vs bare engine, and 2 workers vs 1.

Prints, from one run:
- simulated seconds per wall second on one core for the full driver loop (settle, run-up, logging,
  controller, failure checks), over exploration trajectories of the nominal vehicle;
- the same for a bare ``mj_step`` loop on the same model replaying the same controls (one
  ``mj_step(m, d, 25)`` call per 50 ms command, no controller, no logging): the engine's limit;
- their ratio (target >= 0.85) and the real-time factor (target >= 50x per core);
- the speed-up of ``simulate_fleet`` with 2 workers over 1 on the same work (target >= 1.7x),
  and the projected wall time of the paper fleet (8 vehicles x 400 trajectories x 20 s; target
  <= 15 min on 2 cores).

Usage: ``python benchmarks/bench_sim.py [--trajectories 6] [--pool-trajectories 16]``
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from kinofleet.driver import ExplorationDriver
from kinofleet.mjcf import STEERED
from kinofleet.schema import DT, RATE_HZ
from kinofleet.simulator import RUNUP_S, SETTLE_S, VehicleSimulator, simulate_fleet, trajectory_rng
from kinofleet.vehicle import PAPER_TRAIN, VehicleSpec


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


def pool_speedup(n_traj: int, duration: float = 20.0) -> dict:
    specs = list(PAPER_TRAIN[:2])
    out = {}
    for w in (1, 2):
        t0 = time.perf_counter()
        simulate_fleet(specs, n_traj // 2, seed=0, duration=duration, workers=w)
        out[w] = time.perf_counter() - t0
    return {"wall_1": out[1], "wall_2": out[2], "speedup": out[1] / out[2], "traj": n_traj}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=6)
    ap.add_argument("--pool-trajectories", type=int, default=32)
    args = ap.parse_args()
    print(f"mujoco {mujoco.__version__}")
    for spec in (VehicleSpec.create("nominal", [1.0, 0.75, 1.0]), VehicleSpec.create("heavy", [4.0, 0.9, 0.6])):
        r = driver_vs_bare(spec, args.trajectories)
        print(
            f"{spec.name:8s} {spec.configuration}: driver loop {r['driver_rt']:6.1f}x real time/core | "
            f"bare mj_step {r['bare_rt']:6.1f}x | ratio {r['driver_rt'] / r['bare_rt']:.3f} (target >= 0.85) | "
            f"logged data {r['logged_rt']:.1f}x"
        )
    p = pool_speedup(args.pool_trajectories)
    per_traj_2 = p["wall_2"] / p["traj"]
    paper = 8 * 400 * per_traj_2
    print(
        f"pool: {p['traj']} x 20 s trajectories, 1 worker {p['wall_1']:.2f} s, 2 workers {p['wall_2']:.2f} s, "
        f"speed-up {p['speedup']:.2f}x (target >= 1.7)"
    )
    print(f"paper fleet projection (8 x 400 x 20 s, 2 workers): {paper / 60:.1f} min (target <= 15 min)")


if __name__ == "__main__":
    main()
