"""Adaptation speed (issue 4): a 2000-step CAR adaptation, and the cost of gradient regulation.

Prints, from one run:
- the wall time of a full adaptation with the default settings (2000 steps, batch 256 windows of
  16 steps over the neighbours' mini-batches, constraints refreshed every 100 steps) from
  ``--neighbours`` neighbours and 3 new-vehicle trajectories (target < 60 s on 2 cores);
- the cost of one step with gradient regulation (GEM projection + the constraint refreshes,
  amortised) against the same step without it, measured in the same run on the same data,
  interleaved and the fastest of ``--repeats`` taken (target ratio <= 1.5);
- how often the projection was active, and the time of one projection on its own.

The data is simulated here (seeded): neighbours of the paper fleet (``train1``...) and the new
vehicle ``new1``, 20 s trajectories. The library runs on one torch thread (SPEC §6/§7), so "2
cores" leaves the second core to the rest of the machine.

Usage: ``python benchmarks/bench_adapt.py [--steps 2000] [--neighbours 3] [--trajectories 8]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from kinofleet.adaptation import AdaptationConfig, GradientProjector, NeighborData, adapt
from kinofleet.dynamics import KinodynamicsConfig, KinodynamicsModel
from kinofleet.simulator import simulate_fleet
from kinofleet.transitions import Normalization, trajectory_transitions
from kinofleet.vehicle import PAPER_NEW, PAPER_TRAIN


def simulated_transitions(specs, n_traj: int, seed: int, workers: int) -> dict[str, list]:
    out = {}
    for r in simulate_fleet(specs, n_traj, seed=seed, duration=20.0, workers=workers):
        rows = r.rows.reshape(r.n_trajectories, r.steps_per_trajectory, -1)
        out[r.spec.name] = [trajectory_transitions(x) for x in rows]
    return out


def timed_adaptation(neighbours, new, init, steps: int, **cfg) -> tuple[float, dict]:
    t0 = time.perf_counter()
    res = adapt(neighbours, new, seed=0, config=AdaptationConfig(steps=steps, **cfg), initial_model=init)
    return time.perf_counter() - t0, res.record["adaptation"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="steps of the full adaptation")
    ap.add_argument("--ratio-steps", type=int, default=300, help="steps of each GR / no-GR timing run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--neighbours", type=int, default=3)
    ap.add_argument("--trajectories", type=int, default=8, help="simulated trajectories per neighbour")
    args = ap.parse_args()
    workers = min(2, len(os.sched_getaffinity(0)))
    t0 = time.perf_counter()
    data = simulated_transitions(PAPER_TRAIN[: args.neighbours], args.trajectories, seed=0, workers=workers)
    new = simulated_transitions(PAPER_NEW[:1], 3, seed=1, workers=workers)["new1"]
    print(f"simulated {args.neighbours} x {args.trajectories} + 3 trajectories in {time.perf_counter() - t0:.1f} s")
    weights = np.linspace(2.0, 1.0, args.neighbours)
    weights /= weights.sum()
    neighbours = [NeighborData(n, float(w), trajs) for (n, trajs), w in zip(data.items(), weights)]
    torch.manual_seed(0)
    init = KinodynamicsModel(KinodynamicsConfig(), Normalization.fit(neighbours[0].trajectories))

    wall, rec = timed_adaptation(neighbours, new, init, args.steps)
    proj = rec["projections"]
    print(
        f"full adaptation: {rec['steps_run']} steps, batch {rec['settings']['batch_size']}, "
        f"{len(neighbours)} neighbours, GR on: {wall:.1f} s ({wall / rec['steps_run'] * 1e3:.1f} ms/step; "
        f"target < 60 s); projected {proj['projected']} of {proj['checked']} steps"
    )

    gr, plain = [], []
    for _ in range(args.repeats):  # interleaved, so machine load hits both alike
        plain.append(timed_adaptation(neighbours, new, init, args.ratio_steps, gradient_regulation=False)[0])
        gr.append(timed_adaptation(neighbours, new, init, args.ratio_steps)[0])
    t_gr, t_plain = min(gr) / args.ratio_steps, min(plain) / args.ratio_steps
    print(
        f"step with GR {t_gr * 1e3:.2f} ms vs without {t_plain * 1e3:.2f} ms (same run, best of {args.repeats} x "
        f"{args.ratio_steps} steps, refreshes included): ratio {t_gr / t_plain:.3f} (target <= 1.5)"
    )

    g = torch.randn(sum(p.numel() for p in init.parameters()))
    proj = GradientProjector(torch.randn(3, len(g)))
    for _ in range(50):
        proj.project(-g)
    t1 = time.perf_counter()
    for _ in range(1000):
        proj.project(-g)
    per_call_ms = (time.perf_counter() - t1) / 1000 * 1e3
    print(f"one projection ({len(g)} parameters, 3 constraints, conflicting): {per_call_ms:.3f} ms")


if __name__ == "__main__":
    main()
