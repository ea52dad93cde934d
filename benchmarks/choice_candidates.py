"""The out-of-distribution choice of a reproduce run's kinofleet cells, against every candidate's test score (issue 22).

For each ``kinofleet-3`` cell of a finished ``kinofleet reproduce`` folder whose vehicle was found out
of distribution (its record has a ``choice``), refits the three candidates ``kinofleet adapt``
weighed — the fleet model fine-tuned with rehearsal, the bicycle fitted without the fleet, a plain
MLP from scratch (:mod:`kinofleet.methods.kinofleet`), same seed, trajectories and recipe as the
cell — and scores each on the cell's test windows (the reproduce protocol). Prints, per cell, each
candidate's recorded estimate and test rollout MSE, the chosen and the best, and chosen / best
(the target: at most 1.2), and what each rule of :data:`benchmarks.ood_choice.RULES` would have
chosen (from the folds the cell's model folder records).

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.choice_candidates results-physical
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.ood_choice import RULES
from kinofleet.adapt.new_vehicle import adapt_new_vehicle
from kinofleet.adapt.pretrained_mlp import MethodConfig
from kinofleet.data.dataset import FleetDataset
from kinofleet.experiments.cells import test_trajectories
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import ErrorEstimate
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods import kinofleet as method
from kinofleet.models.scoring import evaluate_model


def candidates(root: Path, cell: dict) -> dict:
    """Each candidate's recorded estimate and test score for one out-of-distribution cell."""
    p = cell["params"]
    kb = KnowledgeBase.open(root / "stages" / "kb")
    new = FleetDataset.open(root / "stages" / "new")
    v, seed, n = cell["vehicle"], cell["seed"], p["trajectories"]
    recipe = MethodConfig(**p["recipe"])
    fleet_model, _ = adapt_new_vehicle(kb, root / "models" / "kinofleet-pretrain", new, v, trajectories=n, seed=seed,
                                       config=recipe, force=True)  # fmt: skip
    trajs = new.first_transitions(v, n, extended=True)
    env = fleet_envelope(FleetDataset.open(kb.fleet_path))
    fits = method.fleet_free_candidates(trajs, kb.metric_scales, seed=seed, config=recipe, envelope=env)
    models = {"fleet": fleet_model, **{c: m for c, (m, _, _, _) in fits.items()}}
    prof = json.loads((root / "results.json").read_text())["profile"]  # the run's test trajectories and windows
    ev = {k: prof[k] for k in ("horizon", "stride", "min_start")}
    test = test_trajectories(new, v, prof["new"], extended=True)
    est = {c["name"]: c["rollout_mse"] for c in cell["info"]["choice"]["candidates"]}
    out = {}
    for c in method.CANDIDATES:
        s = evaluate_model(models[c], test, kb.metric_scales, horizon=ev["horizon"], stride=ev["stride"],
                           min_start=ev["min_start"])  # fmt: skip
        out[c] = {"estimated": est.get(c), "test": s.rollout_mse}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reproduce", type=Path, help="a finished kinofleet reproduce folder")
    a = ap.parse_args()
    rows = []
    for f in sorted((a.reproduce / "cells").glob("kinofleet-3_at_*.json")):
        cell = json.loads(f.read_text())
        if not (cell.get("info") or {}).get("choice"):
            continue
        c = candidates(a.reproduce, cell)
        chosen = cell["info"]["choice"]["chosen"]
        best = min(c, key=lambda k: c[k]["test"])
        rules = {r: "?" for r in RULES}
        # the model folder (named as the cell file) keeps the folds
        config = a.reproduce / "models" / f.stem / "config.json"
        if config.is_file():
            ests = {e["name"]: ErrorEstimate.from_json(e["estimate"])
                    for e in json.loads(config.read_text())["choice"]["candidates"]}  # fmt: skip
            rules = {r: f"{k} {c[k]['test'] / c[best]['test']:.2f}" for r, choose in RULES.items()
                     for k in [choose(ests)]}  # fmt: skip
        rows.append((cell["id"], c, chosen, best, c[chosen]["test"] / c[best]["test"], rules))
    print("| cell | fleet est / test | bicycle est / test | scratch est / test | chosen | best | chosen / best | "
          + " | ".join(f"rule {r}" for r in RULES) + " |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |" + " --- |" * len(RULES))
    for cid, c, chosen, best, ratio, rules in rows:
        cells = " | ".join(f"{c[k]['estimated']:.3f} / {c[k]['test']:.3f}" for k in method.CANDIDATES)
        print(f"| {cid} | {cells} | {chosen} | {best} | {ratio:.2f} | " + " | ".join(rules.values()) + " |")
    if not rows:
        print("(no cell of this run was found out of distribution)")


if __name__ == "__main__":
    main()
