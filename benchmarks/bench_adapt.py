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
vehicle ``new1``, 20 s trajectories. The library runs on one torch thread (docs/protocol.md §6/§7), so "2
cores" leaves the second core to the rest of the machine.

Usage: ``python benchmarks/bench_adapt.py [--steps 2000] [--neighbours 3] [--trajectories 8] [--quick]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from kinofleet.adapt.car_adaptation import AdaptationConfig, NeighborData, adapt
from kinofleet.adapt.gem import GradientProjector
from kinofleet.data.transitions import Normalization, trajectory_transitions
from kinofleet.data.vehicle import PAPER_NEW, PAPER_TRAIN
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel
from kinofleet.sim.simulator import simulate_fleet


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


def run(
    quick: bool = False,
    steps: int | None = None,
    ratio_steps: int | None = None,
    repeats: int | None = None,
    neighbours: int = 3,
    trajectories: int | None = None,
) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    steps = steps or (300 if quick else 2000)
    ratio_steps = ratio_steps or (100 if quick else 300)
    repeats = repeats or (1 if quick else 3)
    trajectories = trajectories or (4 if quick else 8)
    workers = min(2, len(os.sched_getaffinity(0)))
    t0 = time.perf_counter()
    data = simulated_transitions(PAPER_TRAIN[:neighbours], trajectories, seed=0, workers=workers)
    new = simulated_transitions(PAPER_NEW[:1], 3, seed=1, workers=workers)["new1"]
    sim_s = time.perf_counter() - t0
    weights = np.linspace(2.0, 1.0, neighbours)
    weights /= weights.sum()
    nbrs = [NeighborData(n, float(w), trajs) for (n, trajs), w in zip(data.items(), weights)]
    with torch.random.fork_rng():
        torch.manual_seed(0)
        init = KinodynamicsModel(KinodynamicsConfig(), Normalization.fit(nbrs[0].trajectories))

    wall, rec = timed_adaptation(nbrs, new, init, steps)
    proj = rec["projections"]
    out = {
        "adaptation_s": {
            "value": wall * 2000 / rec["steps_run"],
            "unit": "s",
            "target": "< 60",
            "note": f"2000-step CAR adaptation, GR on, batch {rec['settings']['batch_size']}, {len(nbrs)} neighbours"
            + (f" (projected from {rec['steps_run']} steps)" if rec["steps_run"] != 2000 else "")
            + f"; GR projection active on {proj['projected']} of {proj['checked']} steps; data simulated in {sim_s:.1f} s",
        },  # fmt: skip
        "adaptation_step_ms": {
            "value": wall / rec["steps_run"] * 1e3,
            "unit": "ms",
            "target": None,
            "note": "GR on, refreshes included",
        },  # fmt: skip
    }
    gr, plain = [], []
    for _ in range(repeats):  # interleaved, so machine load hits both alike
        plain.append(timed_adaptation(nbrs, new, init, ratio_steps, gradient_regulation=False)[0])
        gr.append(timed_adaptation(nbrs, new, init, ratio_steps)[0])
    t_gr, t_plain = min(gr) / ratio_steps, min(plain) / ratio_steps
    out["gr_step_over_plain"] = {
        "value": t_gr / t_plain, "unit": "x", "target": "<= 1.5",
        "note": f"GR {t_gr * 1e3:.2f} ms vs {t_plain * 1e3:.2f} ms per step, best of {repeats} x {ratio_steps} steps",
    }  # fmt: skip

    gen = torch.Generator().manual_seed(0)
    g = torch.randn(sum(p.numel() for p in init.parameters()), generator=gen)
    projector = GradientProjector(torch.randn(3, len(g), generator=gen))
    for _ in range(50):
        projector.project(-g)
    t1 = time.perf_counter()
    for _ in range(1000):
        projector.project(-g)
    out["projection_ms"] = {
        "value": (time.perf_counter() - t1) / 1000 * 1e3, "unit": "ms", "target": None,
        "note": f"one GEM projection, {len(g)} parameters, 3 constraints, conflicting (mean of 1000)",
    }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=None, help="steps of the full adaptation (default 2000, quick 300)")
    ap.add_argument("--ratio-steps", type=int, default=None, help="steps of each GR / no-GR timing run")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--neighbours", type=int, default=3)
    ap.add_argument("--trajectories", type=int, default=None, help="simulated trajectories per neighbour")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    figures = run(args.quick, args.steps, args.ratio_steps, args.repeats, args.neighbours, args.trajectories)
    for name, f in figures.items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:22s} {f['value']:8.3f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
