"""How much should an update weigh a model's old data? ``kinofleet adapt --from`` (issue 24, item 3).

From a finished ``kinofleet reproduce`` folder (its knowledge base, new vehicles, pretrained fleet
models and the kinofleet model of ``--vehicle`` adapted on its first 3 trajectories), two scenarios:

- **same vehicle, more data**: the next ``--new`` trajectories of the same vehicle (after the old
  model's; the profile's held-out test trajectories are never trained on), written as a dataset of
  their own (as newly imported logs are);
- **changed vehicle**: the same vehicle heavier and with less grip (``--changed``, simulated with
  ``kinofleet simulate`` into the work folder: ``--new`` trajectories to update on, the profile's
  number of test trajectories from another seed; ``--changed`` repeatable).

For each ``--weights`` value the old model is updated (``kinofleet adapt --from MODEL --old-weight W
--no-estimate``), and it, the old model and (``--references``) a fresh adapt on all the vehicle's
data of the scenario are scored by ``kinofleet evaluate --min-start 100`` on the scenario's test
trajectories. Prints a table of test rollout MSE with the ratio to the old model's and each fit's training wall time.

Usage (the quick profile's artefacts; one seed, a few minutes on 2 cores)::

    kinofleet reproduce --profile quick --out q
    OMP_NUM_THREADS=1 python -m benchmarks.adapt_update q --work /tmp/upd --weights 0,0.3,1 --references
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from kinofleet.data.dataset import FleetDataset, NewVehicle, add_vehicles


def kinofleet(*args, capture: bool = False) -> str:
    """Run one ``kinofleet`` command on one thread; its stdout (a failure stops the benchmark)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    exe = Path(sys.executable).with_name("kinofleet")
    r = subprocess.run([str(exe), *map(str, args)], env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"kinofleet {' '.join(map(str, args))}: exit {r.returncode}\n{r.stderr[-2000:]}")
    if r.stderr.strip():
        print(r.stderr.strip(), file=sys.stderr)
    return r.stdout if capture else ""


def write_subset(src: Path, vehicle: str, indices: list[int], out: Path) -> Path:
    """Trajectories ``indices`` of ``vehicle`` in the dataset ``src`` as a dataset of their own at ``out``."""
    if (out / "fleet.json").is_file():
        return out
    ds = FleetDataset.open(src)
    entry = ds.vehicle(vehicle)
    trajs = ds.trajectories(vehicle, indices)
    source = {**(entry.source or {}), "subset_of": str(src), "trajectories": indices}
    add_vehicles(out, [NewVehicle(entry.spec, np.concatenate(trajs), tuple(len(t) for t in trajs), source)])
    return out


def score(model: Path, test: Path, vehicle: str) -> float:
    """Test rollout MSE (6 dims, windows from transition 100) of a model folder."""
    out = kinofleet("evaluate", model, test, "--vehicle", vehicle, "--min-start", 100, "--json", capture=True)
    return float(json.loads(out)["rollout_mse"])


def wall(model: Path) -> float | None:
    """The training wall time a model folder records (its adaptation's)."""
    return (json.loads((model / "config.json").read_text()).get("adaptation") or {}).get("wall_s")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, help="a finished kinofleet reproduce folder")
    ap.add_argument("--vehicle", default="new1")
    ap.add_argument("--model", type=Path, help="the old model (default: RESULTS/models/kinofleet-3_at_VEHICLE_s0)")
    ap.add_argument("--new", type=int, default=3, help="trajectories of each update")
    ap.add_argument("--weights", default="0,0.3,1", help="old weights to compare, comma-separated")
    ap.add_argument(
        "--changed",
        action="append",
        help="a changed vehicle's configuration (repeatable; default 4.0,0.6,1.6 and 5.0,0.45,1.6)",
    )
    ap.add_argument("--changed-seed", type=int, default=3, help="seed of its update trajectories (test: +1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the updates")
    ap.add_argument("--steps", type=int, help="update steps (default: the old model's recipe)")
    ap.add_argument("--references", action="store_true", help="also a fresh adapt on all of each scenario's data")
    ap.add_argument("--work", type=Path, required=True, help="work folder (datasets and models; reused)")
    args = ap.parse_args(argv)

    res, v, work = args.results, args.vehicle, args.work
    profile = json.loads((res / "results.json").read_text())["profile"]["new"]
    kb, new_dir = res / "stages" / "kb", res / "stages" / "new"
    old = args.model or res / "models" / f"kinofleet-3_at_{v}_s0"
    meta = json.loads((old / "config.json").read_text())
    n_old = len(meta["data"]["trajectories"])
    steps = args.steps or meta["adaptation"]["settings"]["steps"]
    first_test = profile["scratch_trajectories"]
    n_test = profile["test_trajectories"]
    if n_old + args.new > first_test:
        raise SystemExit(f"{v}: {n_old} + {args.new} trajectories reach into the held-out test ones ({first_test}..)")
    work.mkdir(parents=True, exist_ok=True)
    same = (
        write_subset(new_dir, v, list(range(n_old, n_old + args.new)), work / "same-new"),
        write_subset(new_dir, v, list(range(first_test, first_test + n_test)), work / "same-test"),
    )
    scenarios = {"same vehicle": ("same", *same)}
    for cfg in args.changed or ["4.0,0.6,1.6", "5.0,0.45,1.6"]:
        tag = f"changed-{cfg}"
        for folder, n, seed in ((work / f"{tag}-new", args.new, args.changed_seed),
                                (work / f"{tag}-test", n_test, args.changed_seed + 1)):  # fmt: skip
            if not (folder / "fleet.json").is_file():
                kinofleet("simulate", folder, "--vehicle", f"{v}={cfg}", "--trajectories", n, "--seed", seed,
                          "--duration", profile["duration_s"], "--workers", 1)  # fmt: skip
        scenarios[f"changed ({cfg})"] = (tag, work / f"{tag}-new", work / f"{tag}-test")
    weights = [float(w) for w in args.weights.split(",")]
    rows = []
    for label, (tag, upd, test) in scenarios.items():
        rows.append((label, f"old model ({n_old} trajectories)", score(old, test, v), None))
        for w in weights:
            out = work / f"{tag}-w{w:g}-s{args.seed}"
            if not (out / "config.json").is_file():
                kinofleet("adapt", kb, upd, "--from", old, "--out", out, "--old-weight", w, "--steps", steps,
                          "--seed", args.seed, "--no-estimate")  # fmt: skip
            rows.append((label, f"update, old weight {w:g}", score(out, test, v), wall(out)))
        if args.references:
            out = work / f"{tag}-fresh-s{args.seed}"
            src, n = (new_dir, n_old + args.new) if tag == "same" else (upd, args.new)  # all of the vehicle's data
            if not (out / "config.json").is_file():
                kinofleet("adapt", kb, src, "--vehicle", v, "--trajectories", n, "--out", out, "--steps", steps,
                          "--seed", args.seed, "--no-estimate", "--pretrained", meta["pretrained"])  # fmt: skip
            rows.append((label, f"fresh adapt ({n} trajectories)", score(out, test, v), wall(out)))
    print(f"\n{v}: old model {old} ({n_old} trajectories); {args.new} new trajectories per update; "
          f"{steps} steps; seed {args.seed}; test: {n_test} trajectories, windows from transition 100\n")  # fmt: skip
    print("| scenario | model | test rollout MSE | / old model | wall s |")
    print("| --- | --- | --- | --- | --- |")
    base = {}
    for label, model, mse, secs in rows:
        base.setdefault(label, mse)
        print(f"| {label} | {model} | {mse:.4f} | {mse / base[label]:.2f} | {'' if secs is None else f'{secs:.0f}'} |")


if __name__ == "__main__":
    main()
