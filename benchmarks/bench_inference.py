"""Batched inference latency of a kinodynamics model (issue 8): the shape an MPPI controller needs.

One call of :meth:`KinodynamicsModel.rollout` on 1024 samples x 16 steps (1024 initial states and
1024 action sequences of 16 steps -> (1024, 16, 6) targets), in eval mode under ``torch.no_grad``
on one torch thread; the median of ``repeats`` timed calls after a warm-up (target: under 20 ms).
The thread's CPU time per call is reported beside the wall time: on a shared, loaded machine
the wall time includes the time the thread waited for a core.
The inputs are real: 16-step windows of simulated trajectories of the paper fleet's ``train1``
(seeded), and the model's normalisation is fitted on them. The weights are a seeded
initialisation: latency does not depend on their values. Also timed in the same run: the
extended-state model (5 state features), and batches of 256 and 4096 samples.

Usage: ``python benchmarks/bench_inference.py [--repeats 200] [--quick]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from kinofleet.data.transitions import Normalization, make_windows, trajectory_transitions
from kinofleet.data.vehicle import PAPER_TRAIN
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel
from kinofleet.sim.simulator import simulate_fleet
from kinofleet.training import torch_threads

HORIZON = 16  # rollout steps (docs/protocol.md §6)
TARGET_MS = 20.0  # issue 8: 1024 x 16-step rollout on one core


def _windows(extended: bool, n_traj: int = 4):
    r = simulate_fleet(PAPER_TRAIN[:1], n_traj, seed=0, duration=20.0, workers=1)[0]
    rows = r.rows.reshape(r.n_trajectories, r.steps_per_trajectory, -1)
    trajs = [trajectory_transitions(x, extended=extended) for x in rows]
    return trajs, make_windows(trajs, HORIZON, stride=1)


def rollout_latency(extended: bool, batch: int, repeats: int, trajs=None, windows=None) -> dict:
    """Latency of one ``rollout`` of ``batch`` samples x 16 steps: median, 10th and 90th percentile (ms)."""
    if trajs is None:
        trajs, windows = _windows(extended)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = KinodynamicsModel(KinodynamicsConfig.for_state(extended), Normalization.fit(trajs)).eval()
    idx = np.arange(batch) % len(windows.state0)  # (B,) reuse windows if the batch is larger
    s0 = torch.as_tensor(windows.state0[idx], dtype=torch.float32)  # (B, S)
    u = torch.as_tensor(windows.actions[idx], dtype=torch.float32)  # (B, H, 2)
    times, cpu = [], []
    with torch_threads(1), torch.no_grad():
        for _ in range(max(10, repeats // 10)):  # warm-up (allocator, first-call dispatch)
            y = model.rollout(s0, u)
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            y = model.rollout(s0, u)  # (B, H, 6)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    assert y.shape == (batch, HORIZON, 6) and torch.isfinite(y).all()
    ms = np.asarray(times) * 1e3
    return {
        "median": float(np.median(ms)),
        "p10": float(np.percentile(ms, 10)),
        "p90": float(np.percentile(ms, 90)),
        "cpu_median": float(np.median(cpu) * 1e3),  # this thread's CPU time: what the call costs on a free core
    }


def run(quick: bool = False, repeats: int | None = None) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    repeats = repeats or (50 if quick else 200)
    out = {}
    for extended in (False, True):
        trajs, windows = _windows(extended, n_traj=2 if quick else 4)
        kind = "extended" if extended else "paper"
        batches = (1024,) if quick or extended else (256, 1024, 4096)
        for batch in batches:
            r = rollout_latency(extended, batch, repeats if batch <= 1024 else max(10, repeats // 4), trajs, windows)
            main = batch == 1024
            out[f"rollout_{batch}x16_{kind}_ms"] = {
                "value": r["median"],
                "unit": "ms",
                "target": f"< {TARGET_MS:g}" if main else None,
                "note": f"{kind} state, one thread, no_grad, eval, wall median; p10 {r['p10']:.2f} / p90 {r['p90']:.2f}",
            }
            if main:
                out[f"rollout_{batch}x16_{kind}_cpu_ms"] = {
                    "value": r["cpu_median"],
                    "unit": "ms",
                    "target": f"< {TARGET_MS:g}",
                    "note": "CPU time of the calling thread, median: the cost on a core of its own (load-independent)",
                }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per shape (default 200, quick 50)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    print(f"torch {torch.__version__}")
    for name, f in run(args.quick, args.repeats).items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:32s} {f['value']:8.2f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
