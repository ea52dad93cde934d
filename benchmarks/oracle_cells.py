"""Run a profile's oracle cells into a finished reproduce folder, leaving every stage as it is.

Adding the oracle to ``kinofleet reproduce`` re-plans the train cells, and the closed-loop
stage's key holds them, so a reproduce run on an old folder re-drives its closed loop (36 drives
at the paper's size). This runs only the oracle cells (:mod:`kinofleet.methods.oracle`, the
parameters reproduce plans, with :func:`kinofleet.experiments.cells.run_cell`), one process per
vehicle given, writing ``RUN/cells/oracle_at_V_s0.json`` and ``RUN/models/oracle_at_V_s0``, and
prints each score beside the folder's kinofleet-3 cell of the same vehicle. The cells' upstream
keys are left empty: a later reproduce re-runs them under its own keys.

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.oracle_cells RUN --profile paper --vehicle new1 [--seed 0]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from kinofleet.experiments.cells import common_params, oracle_cell, run_cell
from kinofleet.experiments.profiles import load_profile


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a finished `kinofleet reproduce` folder of that profile")
    ap.add_argument("--profile", required=True)
    ap.add_argument("--vehicle", required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    profile = load_profile(a.profile)
    cell = oracle_cell(profile, a.vehicle, a.seed, common_params(profile, {}))
    rec = run_cell({"root": a.run, "cell": cell.to_json()})
    mine = Path(a.run) / "cells" / f"kinofleet-3_at_{a.vehicle}_s{a.seed}.json"
    k = json.loads(mine.read_text())["score"] if mine.is_file() else None
    o = rec["score"]
    line = f"{a.vehicle}: oracle {o['rollout_mse']:.4f} (5-D {o['rollout_mse_5d']:.4f}), {rec['wall_s']:.0f} s"
    if k is not None:
        line += (f"; kinofleet-3 {k['rollout_mse']:.4f} = {k['rollout_mse'] / o['rollout_mse']:.2f}x "
                 f"(5-D {k['rollout_mse_5d'] / o['rollout_mse_5d']:.2f}x)")  # fmt: skip
    print(line)


if __name__ == "__main__":
    main()
