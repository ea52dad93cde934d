"""CAR with and without ``--new-weight`` on new vehicles, over seeds, beside models applied as they are.

For each new vehicle: its mobility neighbours from its first ``--adapt`` trajectories (the
knowledge base's encoder, as ``kinofleet adapt``; ``--force`` semantics for an out-of-distribution
vehicle), every neighbour's model applied directly, CAR (``kinofleet.adapt.car.adapt_new_vehicle``, the
code ``kinofleet adapt`` runs) for every seed of ``--seeds``, and CAR with ``new_data_weight``
(``--new-weight``, beyond the paper). ``--score VEHICLE:LABEL:MODEL_DIR`` adds any saved model
folder scored as it is (a From Scratch model, a MAML meta-initialisation or an AnyCar pre-training
before fine-tuning). Everything is scored on the same windows (test trajectories
``--test-from`` … ``--test-from + --test - 1``, windows every ``--stride`` steps from transition
``--min-start``) in the knowledge base's (training fleet's) metric scales.

Prints a Markdown table: rollout MSE (6 dims) mean ± std over windows, 5 dims, position error at
the horizon; CAR rows give the mean over seeds and, in brackets, each seed's MSE. ``--out`` keeps
every score as JSON.

Usage (the tables in docs/adaptation.md and docs/baselines.md)::

    kinofleet reproduce --profile quick --out r
    OMP_NUM_THREADS=1 python -m benchmarks.new_vehicles r/stages/kb r/stages/new --vehicles new1,new2,new3 \\
        --seeds 0,1 --steps 2000 --new-weight 0.2 --test-from 40 --test 8 --stride 4 --min-start 100 \\
        --score new1:scratch=r/models/scratch_at_new1_s0 ... --out new-vehicles.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from kinofleet.adapt.car import adapt_new_vehicle
from kinofleet.adapt.car_adaptation import AdaptationConfig
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import atomic_write_json
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.models.folders import load_folder

FIELDS = ("rollout_mse", "rollout_mse_std", "rollout_mse_5d", "horizon_position_error_m")


def extended_of(model) -> bool:
    """Whether a loaded model uses the extended state (history models have no state kind: False)."""
    return bool(getattr(getattr(model, "config", None), "extended", False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kb", nargs="?", help="knowledge base folder (with its models)")
    ap.add_argument("new", nargs="?", help="fleet dataset of the new vehicles")
    ap.add_argument("--vehicles", default="new1,new2,new3")
    ap.add_argument("--adapt", type=int, default=3, help="first N trajectories adapt")
    ap.add_argument("--test-from", type=int, default=40, help="first test trajectory")
    ap.add_argument("--test", type=int, default=8, help="number of test trajectories")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--new-weight", type=float, default=0.2)
    ap.add_argument("--methods", default="car,car_new_weight", help="which CAR rows to run: car, car_new_weight")
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--min-start", type=int, default=100)
    ap.add_argument("--score", action="append", default=[], metavar="VEHICLE:LABEL:MODEL_DIR")
    ap.add_argument("--out", default="new-vehicles.json")
    ap.add_argument("--report", nargs="+", metavar="JSON", help="print the table of finished result files and exit")
    args = ap.parse_args()
    if args.report:
        print(table(merge(args.report)))
        return
    if not (args.kb and args.new):
        ap.error("give the knowledge base and the new vehicles' dataset (or --report)")
    kb, new = KnowledgeBase.open(args.kb), FleetDataset.open(args.new)
    scales = kb.metric_scales
    seeds = [int(s) for s in args.seeds.split(",")]
    extra: dict[str, list[tuple[str, str]]] = {}
    for item in args.score:
        vehicle, label, model_dir = item.split(":", 2)
        extra.setdefault(vehicle, []).append((label, model_dir))
    t0 = time.perf_counter()
    results: dict = {"settings": vars(args), "vehicles": {}}

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", flush=True)

    def save() -> None:
        atomic_write_json(Path(args.out), results)

    for vehicle in args.vehicles.split(","):
        ext: dict[bool, list] = {}

        def score(model, extended: bool = False, vehicle=vehicle, ext=ext):
            if extended not in ext:
                ext[extended] = new.transitions(
                    vehicle, list(range(args.test_from, args.test_from + args.test)), extended=extended
                )
            trajs = ext[extended]
            return evaluate_model(model, trajs, scales, stride=args.stride, min_start=args.min_start).to_json()

        configuration = new.vehicle(vehicle).spec.configuration
        res: dict = {
            "configuration": None if configuration is None else list(configuration),
            "car": {},
            "car_new_weight": {},
            "neighbors": {},
            "extra": {},
        }
        results["vehicles"][vehicle] = res
        configs = {
            "car": AdaptationConfig(steps=args.steps),
            "car_new_weight": replace(AdaptationConfig(steps=args.steps), new_data_weight=args.new_weight),
        }
        for key in args.methods.split(","):
            cfg = configs[key]
            for seed in seeds:
                run = adapt_new_vehicle(kb, new, vehicle, trajectories=args.adapt, seed=seed, config=cfg, force=True)
                res[key][seed] = score(run.model, extended_of(run.model))
                log(f"{vehicle} {key} seed {seed}: {res[key][seed]['rollout_mse']:.3f}")
                save()
        for n in run.neighbors:
            model, _, _ = load_folder(kb.model_dir(n.name))
            res["neighbors"][n.name] = {"distance": n.distance, "weight": n.weight, **score(model, extended_of(model))}
        for label, model_dir in extra.get(vehicle, []):
            model, _, _ = load_folder(model_dir)
            res["extra"][label] = score(model, extended_of(model))
        save()
    print(table(json.loads(Path(args.out).read_text())))


def _row(first: str, label: str, s: dict) -> str:
    return (
        f"| {first} | {label} | {s['rollout_mse']:.3f} ± {s['rollout_mse_std']:.3f} | {s['rollout_mse_5d']:.3f} | "
        f"{s['horizon_position_error_m']:.2f} m |"
    )


def table(results: dict) -> str:
    """Markdown table of a result file (CAR rows: the mean over the seeds it holds, each seed's MSE in brackets)."""
    rows = []
    new_weight = results["settings"]["new_weight"]
    for vehicle, res in results["vehicles"].items():
        conf = res.get("configuration")
        first = vehicle + ("" if conf is None else f" `{conf}`")
        for key, label in (("car", "CAR"), ("car_new_weight", f"CAR `--new-weight {new_weight}`")):
            runs = res[key]
            if not runs:
                continue
            seeds = sorted(runs, key=int)
            mean = {f: float(np.mean([runs[k][f] for k in seeds])) for f in next(iter(runs.values())) if f in FIELDS}
            per = ", ".join(f"{runs[k]['rollout_mse']:.3f}" for k in seeds)
            rows.append(_row(first, f"{label} (seeds {', '.join(seeds)}: {per})", mean))
            first = ""
        for name, sc in res["neighbors"].items():
            rows.append(_row(first, f"neighbour {name} (d {sc['distance']:.3f}, w {sc['weight']:.2f})", sc))
            first = ""
        for label, sc in res["extra"].items():
            rows.append(_row(first, label, sc))
            first = ""
    windows = {r["windows"] for res in results["vehicles"].values() for r in res["car"].values()}
    head = [
        f"windows per vehicle: {', '.join(str(w) for w in sorted(windows))}",
        "",
        "| new vehicle | model | rollout MSE | 5 dims | position error at 16 steps |",
        "| --- | --- | --- | --- | --- |",
    ]
    return "\n".join(head + rows)


def merge(files: list[str]) -> dict:
    """Several result files (e.g. one process per vehicle or per seed) as one."""
    merged: dict = {"vehicles": {}}
    for f in files:
        doc = json.loads(Path(f).read_text())
        merged.setdefault("settings", doc["settings"])
        for vehicle, res in doc["vehicles"].items():
            into = merged["vehicles"].setdefault(
                vehicle, {"car": {}, "car_new_weight": {}, "neighbors": {}, "extra": {}}
            )
            into.setdefault("configuration", res.get("configuration"))
            for key in ("car", "car_new_weight", "neighbors", "extra"):
                into[key].update(res.get(key, {}))
    return merged


if __name__ == "__main__":
    main()
