"""Which model should an out-of-distribution vehicle get? The held-out choice of ``kinofleet adapt`` (issue 22).

For each out-of-distribution probe of :mod:`benchmarks.ood_study` (far, one-parameter-out, other
geometry; configuration withheld, as for an imported real log) and the trust issue's far vehicle
``[7.5, 0.35, 2.8]``, the harness drives ``--trajectories`` adaptation and ``--test`` test
trajectories (seeded), makes the three candidates ``kinofleet adapt`` weighs out of distribution —
the fleet model fine-tuned with rehearsal, the bicycle fitted without the fleet, a plain MLP from
scratch (:mod:`kinofleet.methods.kinofleet`) — each with its leave-one-trajectory-out estimate, and
scores every candidate on the test trajectories (windows from transition 100, stride 1). It reports
the chosen candidate (lowest estimate) against the best one on the test data: the target is
chosen / best ≤ 1.2 on every probe. Writes ``OUT/results.json`` and ``OUT/results.md``.

Usage (the quick profile's knowledge base and its pretrained fleet models)::

    kinofleet reproduce --profile quick --out r
    OMP_NUM_THREADS=1 python -m benchmarks.ood_choice r/stages/kb --pretrained r/models/kinofleet-pretrain \\
        --recipe quick --out ood-choice --seed 0
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.ood_study import drive, probes
from kinofleet.adapt.new_vehicle import adapt_new_vehicle
from kinofleet.data.dataset import FleetDataset, NewVehicle, add_vehicles, simulation_source
from kinofleet.data.transitions import trajectory_transitions
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import ErrorEstimate
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods import kinofleet as method
from kinofleet.models.scoring import evaluate_model

ISSUE_FAR = {"kind": "far", "name": "issue-far", "configuration": (7.5, 0.35, 2.8), "geometry": {}}


def paired_choice(estimates: dict[str, ErrorEstimate], *, every: bool) -> str:
    """The fleet model unless a fleet-free candidate's held-out rollout MSE is lower on every fold (``every``) or
    on more than half of the folds; among those that are, the lowest estimate. The candidates hold out the same
    trajectories, so their folds pair up; a tie is no win."""
    home = {json.dumps(f["held_out"]): f["rollout_mse"] for f in estimates["fleet"].folds}
    winners = []
    for c in (c for c in method.CANDIDATES if c != "fleet"):
        paired = [(f["rollout_mse"], home[k]) for f in estimates[c].folds if (k := json.dumps(f["held_out"])) in home]
        wins = sum(mine < theirs for mine, theirs in paired)
        if paired and (wins == len(paired) if every else 2 * wins > len(paired)):
            winners.append(c)
    return min(winners, key=lambda c: estimates[c].rollout_mse) if winners else "fleet"


# the choice rules tabled side by side: `kinofleet adapt`'s (the lowest estimate) and two paired ones
RULES = {
    "lowest": method.choose,
    "every-fold": lambda e: paired_choice(e, every=True),
    "majority": lambda e: paired_choice(e, every=False),
}


def run_probe(kb, pretrained: Path, p: dict, *, n: int, n_test: int, seed: int, duration: float, recipe) -> dict:
    """Candidates, estimates and test scores for probe ``p``."""
    rows = drive(p, n + n_test, seed, duration)
    rec = {**p, "configuration": list(p["configuration"])}
    if isinstance(rows, str):
        return {**rec, "error": rows}
    name = p["name"].replace(" ", "_").replace(".", "_")
    spec = VehicleSpec.create(name, None)  # configuration withheld
    with tempfile.TemporaryDirectory() as tmp:
        new = add_vehicles(Path(tmp) / "new", [NewVehicle(spec, np.concatenate(rows[:n]), tuple(len(r) for r in rows[:n]),
                                                           simulation_source(seed, duration))])  # fmt: skip
        t0 = time.perf_counter()
        fleet_model, record = adapt_new_vehicle(kb, pretrained, new, name, trajectories=n, seed=seed, config=recipe,
                                                force=True, estimate=True)  # fmt: skip
        trajs = new.first_transitions(name, n, extended=True)
    env = fleet_envelope(FleetDataset.open(kb.fleet_path))
    fits = method.fleet_free_candidates(trajs, kb.metric_scales, seed=seed, config=record_recipe(record), envelope=env)
    wall = time.perf_counter() - t0
    test = [trajectory_transitions(r, True) for r in rows[n:]]
    models = {"fleet": fleet_model, **{c: m for c, (m, _, _, _) in fits.items()}}
    estimates = {"fleet": record["estimate"], **{c: e.to_json() for c, (_, _, e, _) in fits.items()}}
    cands = {}
    for c in method.CANDIDATES:
        s = evaluate_model(models[c], test, kb.metric_scales, horizon=16, stride=1, min_start=100)
        cands[c] = {"estimated": estimates[c]["rollout_mse"], "test": s.rollout_mse, "test_5d": s.rollout_mse_5d,
                    "test_position_m": s.horizon_position_error_m, "estimated_position_m": estimates[c]["position_error_m"],
                    "folds": [{"held_out": f["held_out"], "rollout_mse": f["rollout_mse"]} for f in estimates[c]["folds"]]}  # fmt: skip
    parsed = {c: ErrorEstimate.from_json(e) for c, e in estimates.items()}
    rules = {rule: choose(parsed) for rule, choose in RULES.items()}
    chosen = rules["lowest"]
    best = min(method.CANDIDATES, key=lambda c: cands[c]["test"])
    v = record["out_of_distribution"]
    return {**rec, "candidates": cands, "chosen": chosen, "best": best, "rules": {
                rule: {"chosen": c, "ratio": cands[c]["test"] / cands[best]["test"]} for rule, c in rules.items()},
            "ratio": cands[chosen]["test"] / cands[best]["test"], "coverage": record["estimate"]["coverage"],
            "verdict": {"out_of_distribution": v["out_of_distribution"], "statistic": v["statistic"],
                        "threshold": v["threshold"]}, "wall_s": wall}  # fmt: skip


def record_recipe(record: dict):
    """The adaptation recipe a fleet-model record ran (the scratch candidate runs the same)."""
    return method.MethodConfig(**record["adaptation"]["settings"])


def report(r: dict) -> str:
    ok = [p for p in r["probes"] if "error" not in p]
    lines = [
        f"# The out-of-distribution choice: chosen vs best candidate on the test trajectories (seed {r['seed']})",
        "",
        f"Knowledge base `{r['kb']}`, recipe `{r['recipe']}`; {r['trajectories']} adaptation and {r['test']} test "
        "trajectories of 20 s per probe, configuration withheld. Rollout MSE (6-D, the fleet's metric scales), "
        "test windows from transition 100; estimate = leave one trajectory out.",
        "",
        "| probe | kind | configuration | flagged | fleet est / test | bicycle est / test | scratch est / test "
        "| chosen | best | chosen / best |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for p in ok:
        c = p["candidates"]
        cells = [f"{c[k]['estimated']:.3f} / {c[k]['test']:.3f}" for k in method.CANDIDATES]
        cfg = ", ".join(f"{x:g}" for x in p["configuration"])
        lines.append(f"| {p['name']} | {p['kind']} | {cfg} | {'yes' if p['verdict']['out_of_distribution'] else 'no'} | "
                     + " | ".join(cells) + f" | {p['chosen']} | {p['best']} | {p['ratio']:.2f} |")  # fmt: skip
    for p in r["probes"]:
        if "error" in p:
            lines.append(f"| {p['name']} | {p['kind']} | could not drive: {p['error']} |")
    if ok:
        within = sum(p["ratio"] <= 1.2 for p in ok)
        lines += ["", f"Chosen within 1.2x of the best: {within}/{len(ok)}; worst ratio "
                      f"{max(p['ratio'] for p in ok):.2f}."]  # fmt: skip
    ruled = [p for p in ok if "rules" in p]
    if ruled:
        lines += ["", "Each choice rule (`RULES`; `lowest` is `kinofleet adapt`'s) on the same candidates (chosen, "
                      "chosen / best; the per-fold held-out MSEs are in results.json):", "",
                  "| probe | " + " | ".join(RULES) + " |",
                  "| --- |" + " --- |" * len(RULES)]  # fmt: skip
        for p in ruled:
            lines.append(
                f"| {p['name']} | "
                + " | ".join(f"{p['rules'][r]['chosen']} {p['rules'][r]['ratio']:.2f}" for r in RULES)
                + " |"
            )
        summary = []
        for r in RULES:
            ratios = [p["rules"][r]["ratio"] for p in ruled]
            tests = [p["candidates"][p["rules"][r]["chosen"]]["test"] for p in ruled]
            summary.append(f"{sum(x <= 1.2 for x in ratios)}/{len(ratios)}, worst {max(ratios):.2f}, "
                           f"summed test MSE {sum(tests):.3f}")  # fmt: skip
        lines.append("| **within 1.2x** | " + " | ".join(summary) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kb", help="knowledge base folder")
    ap.add_argument("--pretrained", required=True, help="kinofleet's pretrained fleet models (a pretrain folder)")
    ap.add_argument("--out", required=True, help="folder for results.json and results.md")
    ap.add_argument("--recipe", choices=sorted(method.ADAPTATION), default="paper", help="the adaptation recipe")
    ap.add_argument("--seed", type=int, default=0, help="seed of the probe draws, trajectories and fits")
    ap.add_argument("--far", type=int, default=6, help="far probes drawn (benchmarks.ood_study)")
    ap.add_argument("--trajectories", type=int, default=3)
    ap.add_argument("--test", type=int, default=6)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--only", help="comma-separated probe names (default: every out-of-distribution probe)")
    a = ap.parse_args()
    kb = KnowledgeBase.open(a.kb)
    chosen = [p for p in probes(a.seed, 0, a.far) if p["kind"] != "in-box"] + [ISSUE_FAR]
    if a.only:
        chosen = [p for p in chosen if p["name"] in a.only.split(",")]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"kb": str(Path(a.kb).resolve()), "recipe": a.recipe, "seed": a.seed, "trajectories": a.trajectories,
               "test": a.test, "probes": []}  # fmt: skip
    for p in chosen:
        results["probes"].append(run_probe(kb, Path(a.pretrained), p, n=a.trajectories, n_test=a.test, seed=a.seed,
                                           duration=a.duration, recipe=method.ADAPTATION[a.recipe]))  # fmt: skip
        (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")  # after every probe: resumable view
        (out / "results.md").write_text(report(results))
    print(report(results))


if __name__ == "__main__":
    main()
