"""A training worker's start (issue 25, item 2): its first optimizer step, with and without torch preloaded.

``reproduce`` (and ``make demo``) starts the local forkserver with its first pool — the fleet's
simulator, which needs no torch — and the forkserver starts once per process, so every later
training worker used to import torch (about 1.5 s) and, at its first optimizer, ``torch._dynamo``
(1.2 s more) itself. :func:`kinofleet.backends.preload_forkserver` names them before that first
pool. This benchmark runs each case in a fresh interpreter (a forkserver starts once): a pool of 2
workers preloaded as the simulator's was, then as ``reproduce`` preloads it now, each worker timing
its first ``torch.optim.Adam`` step (imports included); the figure is today's worker start over the
one before, same run.

Usage: ``OMP_NUM_THREADS=1 python -m benchmarks.bench_worker_start`` (or ``python -m benchmarks --only worker_start``)
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEFORE = ["kinofleet.sim.simulator"]  # the fleet simulator pool's preload, which started the forkserver
NOW = ["kinofleet.sim.simulator", "torch", "torch._dynamo", "kinofleet.models.kinodynamics"]  # reproduce's

_CHILD = """
import json, sys
sys.path.insert(0, {root!r})
from kinofleet.backends import ProcessPoolBackend, preload_forkserver
from benchmarks.bench_worker_start import first_step
preload_forkserver({preload!r})
b = ProcessPoolBackend(2)
try:
    print(json.dumps(b.map(first_step, [0, 1])))
finally:
    b.close()
"""


def first_step(_: int) -> float:
    """Seconds a worker takes to import torch and take its first Adam step (a training unit's start)."""
    t0 = time.perf_counter()
    import torch

    p = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.Adam([p])
    p.grad = torch.ones(3)
    opt.step()
    return time.perf_counter() - t0


def _measure(preload: list[str]) -> list[float]:
    code = _CHILD.format(root=str(ROOT), preload=preload)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    rounds = 1 if quick else 3
    before, now = [], []
    for _ in range(rounds):  # interleaved: the machine's speed moves both alike
        before += _measure(BEFORE)
        now += _measure(NOW)
    b, n = min(before), min(now)
    return {
        "worker_first_step_before_s": {"value": b, "unit": "s", "target": None,
                                       "note": "a training worker's imports and first Adam step, the forkserver "
                                       "preloaded as the simulator pool's (fastest of the workers)"},
        "worker_first_step_s": {"value": n, "unit": "s", "target": None,
                                "note": f"the same with reproduce's preload (torch, torch._dynamo): {b - n:.2f} s "
                                "saved a worker"},
    }  # fmt: skip


def main() -> None:
    for name, f in run().items():
        print(f"{name:28s} {f['value']:8.3f} {f['unit']}  {f['note']}")


if __name__ == "__main__":
    main()
