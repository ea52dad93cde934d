"""Ray backend overhead (issue 8): the same simulation on the local process pool and on Ray.

The work: 64 trajectories of 20 s (``train1`` and ``train2`` of the paper fleet, 32 each, seed 0),
one trajectory per task, 2 workers on both backends; the two datasets are checked to be identical.
Timed in the same run, interleaved over ``repeats`` rounds (medians):

- ``local``: :func:`simulate_fleet` on a fresh forkserver pool of 2 (pool start-up included, as in
  ``kinofleet simulate``);
- ``ray``: the same on a local 2-CPU Ray instance that is already running (a cluster is normally
  up before work arrives), through ``open_backend("ray")``;
- ``ray start-up``: ``ray.init`` of that instance plus the first run on it (worker processes
  start and import kinofleet and MuJoCo) -- what ``kinofleet simulate --backend ray`` without
  ``--address`` pays once.

Target: ray / local <= 1.2 with the cluster running. Both ratios are printed: without and with
cluster start-up.

Usage: ``python benchmarks/bench_ray.py [--trajectories 64] [--repeats 2] [--quick]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kinofleet.backends import open_backend
from kinofleet.data.vehicle import PAPER_TRAIN
from kinofleet.sim.simulator import simulate_fleet

WORKERS = 2
TARGET_RATIO = 1.2


def _timed(fn) -> tuple[float, list]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def run(quick: bool = False, trajectories: int | None = None, repeats: int | None = None) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("bench_ray needs Ray: pip install ray==2.60.0 (the 'ray' extra)") from None
    n = trajectories or (16 if quick else 64)
    repeats = repeats or (1 if quick else 2)
    specs = list(PAPER_TRAIN[:2])
    per_vehicle = n // len(specs)
    sim = lambda backend=None: simulate_fleet(  # noqa: E731
        specs, per_vehicle, seed=0, duration=20.0, workers=WORKERS, backend=backend
    )
    if ray.is_initialized():
        raise RuntimeError("bench_ray starts its own Ray instance; call it with Ray not initialised")
    t_local_first, ref = _timed(sim)  # also starts the forkserver (once per process), as any first run does
    t0 = time.perf_counter()
    ray.init(num_cpus=WORKERS, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    t_init = time.perf_counter() - t0
    local, remote = [], []
    try:
        with open_backend("ray") as backend:
            t_first, got = _timed(lambda: sim(backend))
            for r, g in zip(ref, got):
                np.testing.assert_array_equal(r.rows, g.rows)  # the same dataset on both backends
            for _ in range(repeats):  # interleaved: load from other processes hits both alike
                local.append(_timed(sim)[0])
                remote.append(_timed(lambda: sim(backend))[0])
            t_chunk4 = _timed(
                lambda: simulate_fleet(
                    specs, per_vehicle, seed=0, duration=20.0, workers=WORKERS, backend=backend, chunk_size=4
                )
            )[0]
    finally:
        ray.shutdown()
    t_local, t_ray = float(np.median(local)), float(np.median(remote))
    startup = t_init + t_first
    label = f"{n} x 20 s trajectories, 2 workers"
    return {
        "local_pool_s": {"value": t_local, "unit": "s", "target": None, "note": f"{label}, pool start-up included"},
        "ray_s": {"value": t_ray, "unit": "s", "target": None, "note": f"{label}, Ray instance running"},
        "ray_over_local": {
            "value": t_ray / t_local,
            "unit": "x",
            "target": f"<= {TARGET_RATIO:g}",
            "note": f"median of {repeats} interleaved rounds, cluster start-up excluded",
        },
        "ray_startup_s": {
            "value": startup,
            "unit": "s",
            "target": None,
            "note": f"ray.init {t_init:.1f} s + first run {t_first:.1f} s (workers start and import)",
        },
        "ray_with_startup_over_local": {
            "value": startup / t_local,
            "unit": "x",
            "target": None,
            "note": "a one-off `simulate --backend ray` without --address: ray.init + first run vs local",
        },
        "ray_chunk4_over_local": {
            "value": t_chunk4 / t_local,
            "unit": "x",
            "target": None,
            "note": "4 trajectories per task instead of 1 (fewer, larger tasks)",
        },
        "local_first_run_s": {
            "value": t_local_first,
            "unit": "s",
            "target": None,
            "note": "first local run of the process (forkserver start-up included)",
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=None, help="trajectories in all (default 64, quick 16)")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved rounds (default 2, quick 1)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    for name, f in run(args.quick, args.trajectories, args.repeats).items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:28s} {f['value']:8.3f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
