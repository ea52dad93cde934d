"""The predictive spread of a finished run's models under today's rule, re-tabled from their kept members.

A ``kinofleet reproduce`` folder keeps each kinofleet cell's model with its fold members
(``models/ID/members``). This script rebuilds each model's spread tables with the current
:func:`kinofleet.models.spread.from_folds` (today's blend and scale for the kind of model it is) from the cell's fitted
trajectories and scores them on the cell's test trajectories exactly as the cell does
(:func:`kinofleet.fleet.evaluate.spread_calibration`), beside the coverage the run recorded. It
trains nothing: the members and the model are the run's.

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.spread_refit RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import CONFIG_FILE
from kinofleet.data.transitions import make_windows
from kinofleet.experiments.cells import test_trajectories
from kinofleet.methods.kinofleet import SPREAD_RULES
from kinofleet.models import spread
from kinofleet.models.folders import load_folder


def refit(run: Path, *, blend: float | None = None, scale: float | None = None) -> list[dict]:
    """One row per kinofleet cell of ``run`` whose model records a spread (``blend``, ``scale``: instead
    of today's; ``blend=0, scale`` the recorded one re-computes what the run recorded)."""
    new = FleetDataset.open(run / "stages" / "new")
    prof = json.loads((run / "results.json").read_text())["profile"]  # what the cells were scored with
    ev = {k: prof[k] for k in ("horizon", "stride", "min_start")}
    rows = []
    for path in sorted((run / "cells").glob("kinofleet-*_at_*.json")):
        cell = json.loads(path.read_text())
        before = (cell.get("score") or {}).get("spread")
        model_dir = Path(cell["model"])
        meta = json.loads((model_dir / CONFIG_FILE).read_text())
        if before is None or "spread" not in meta:
            continue
        p, vehicle = cell["params"], cell["vehicle"]
        model = load_folder(model_dir).model
        extended = bool(getattr(getattr(model, "config", None), "extended", False))
        fitted = new.first_transitions(vehicle, p["trajectories"], extended)
        members = [load_folder(model_dir / spread.MEMBERS / str(i)).model for i in range(meta["spread"]["members"])]
        rule = SPREAD_RULES[(meta.get("choice") or {}).get("chosen", "fleet")]  # what adapt writes today
        tables = spread.from_folds(members, fitted, meta["estimate"], model=model,
                                   blend=rule[0] if blend is None else blend, scale=rule[1] if scale is None else scale)  # fmt: skip
        w = make_windows(list(test_trajectories(new, vehicle, prof["new"], extended)), ev["horizon"], ev["stride"],
                         ev["min_start"])  # fmt: skip
        mean, std = spread.predict(model, members, tables, w.state0, w.actions)
        after = spread.calibration(mean, std, w.targets)
        rows.append({"run": str(run), "cell": cell["id"], "vehicle": vehicle, "seed": cell["seed"],
                     "before": {"coverage_90": before["coverage_90"], "nll": before["nll"]},
                     "after": {**after, "blend": tables.blend, "scale": tables.scale}})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="finished `kinofleet reproduce` folders")
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--blend", type=float, help="instead of today's (0: the folds' residual alone)")
    ap.add_argument("--scale", type=float, help="instead of today's")
    a = ap.parse_args()
    rows = [r for run in a.runs for r in refit(Path(run), blend=a.blend, scale=a.scale)]
    print("| run | cell | coverage before | NLL before | coverage now | NLL now |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        b, n = r["before"], r["after"]
        print(f"| {Path(r['run']).name} | {r['cell']} | {100 * b['coverage_90']:.0f} % | {b['nll']:.2f} | "
              f"{100 * n['coverage_90']:.0f} % | {n['nll']:.2f} |")  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
