"""Leave-one-vehicle-out choice of the predictive spread's rule (issue 22, part 2).

Each training vehicle in turn plays the new vehicle: the fleet model is pretrained without it
(the quick profile's ``PretrainConfig()``, latent-conditioned, as for a vehicle of unknown
configuration), CAR's neighbours are found among the others
(:func:`benchmarks.lovo_method.lovo_neighbours`), kinofleet's method adapts on its first 3
trajectories with the quick recipe and keeps the 3 leave-one-trajectory-out fold models of the
error estimate, and the spread (:mod:`kinofleet.models.spread`) is scored on its other
trajectories — the coverage of the nominal 90 % region of the position after 16 steps and the
NLL — for each rule. Only the training fleet is used; the new vehicles' test data choose nothing.

Usage (RUN a finished ``kinofleet reproduce --profile quick`` folder)::

    OMP_NUM_THREADS=1 python -m benchmarks.lovo_spread --run RUN --work WORK --out OUT --seed 0

Writes ``WORK/pretrain/lovo-NAME`` (cached), ``OUT/results.json`` and ``OUT/results.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.lovo_method import lovo_neighbours
from kinofleet.adapt.pretrained_mlp import (
    MethodConfig,
    Neighbour,
    PretrainConfig,
    adapt,
    fleet_model_folder,
    kb_embeddings,
    load_pretrained,
    pretrain_fleet_model,
)
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import make_windows
from kinofleet.fleet.estimate import leave_one_out
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods.kinofleet import fleet_free_candidates
from kinofleet.models import spread
from kinofleet.models.scoring import evaluate_model, rollout_predictions

NEW = 3
HORIZON, STRIDE, MIN_START = 16, 4, 100
SCALES = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2)  # factors on the predictive std: the calibration's sensitivity


def held_out_vehicle(
    kb, fleet, held: str, work: Path, *, seed: int, recipe: MethodConfig, dump: Path | None = None,
    candidates: bool = False,
) -> dict:  # fmt: skip
    """Adapt to training vehicle ``held`` as if new; the spread's calibration under every rule.
    ``dump``: also write ``dump/NAME.npz``, the poses every rule is computed from (``benchmarks.spread_rules``);
    ``candidates``: also fit the fleet-free candidates of an out-of-distribution vehicle (the bicycle and
    the plain MLP from scratch, with their fold models) and dump them as ``NAME-bicycle.npz``, ``NAME-scratch.npz``."""
    folder = work / "pretrain" / f"lovo-{held}"
    emb = kb_embeddings(kb)
    if not (folder / fleet_model_folder("latent") / "config.json").is_file():
        trajs = {n: fleet.transitions(n, extended=True) for n in fleet.names if n != held}
        model, rec = pretrain_fleet_model(trajs, emb, seed=seed, config=PretrainConfig())
        model.save(folder / fleet_model_folder("latent"), record={**rec, "held_out": held})
    start, latent = load_pretrained(folder)
    n_traj = fleet.vehicle(held).trajectories
    new_paper = fleet.transitions(held, list(range(NEW)))
    new_ext = fleet.transitions(held, list(range(NEW)), extended=True)
    test = fleet.transitions(held, list(range(NEW, n_traj)), extended=True)
    chosen, ood = lovo_neighbours(kb, fleet, held, new_paper)
    neighbours = [Neighbour(n, w, fleet.transitions(n, extended=True), emb[n], d) for n, w, d in chosen]
    t0 = time.perf_counter()

    def fit(indices):
        z = kb.embedder.embed([new_paper[i] for i in indices], unconditional=True)
        return adapt([new_ext[i] for i in indices], neighbours, start, seed=seed, config=recipe, latent=latent,
                     new_embeddings=z)[0]  # fmt: skip

    model = fit(list(range(NEW)))
    members: list = []

    def fold(indices):
        members.append(fit(indices))
        return members[-1]

    est = leave_one_out(fold, new_ext, kb.metric_scales)
    w = make_windows(test, HORIZON, STRIDE, MIN_START)
    score = evaluate_model(model, test, kb.metric_scales, horizon=HORIZON, stride=STRIDE, min_start=MIN_START)
    if dump is not None:
        dump_poses(dump / f"{held}.npz", model, members, est.to_json(), new_ext, w)
        if candidates:
            for name, (m, _, e, folds) in fleet_free_candidates(new_ext, kb.metric_scales, seed=seed,
                                                                config=recipe).items():  # fmt: skip
                dump_poses(dump / f"{held}-{name}.npz", m, folds, e.to_json(), new_ext, w)
    rules, scaled = {}, {}
    for rule in spread.RULES:
        tables = spread.from_folds(members, new_ext, est.to_json(), model=model, rule=rule, scale=1.0)  # factors below
        mean, std = spread.predict(model, members, tables, w.state0, w.actions)
        rules[rule] = spread.calibration(mean, std, w.targets)
        scaled[rule] = {f"{k:g}": spread.calibration(mean, k * std, w.targets) for k in SCALES}
    return {"held_out": held, "neighbours": chosen, "ood": ood, "seed": seed, "test_mse": score.rollout_mse,
            "estimated_mse": est.rollout_mse, "rules": rules, "scaled": scaled, "wall_s": time.perf_counter() - t0}  # fmt: skip


def dump_poses(path: Path, model, members: list, estimate: dict, fitted: list, test) -> None:
    """The raw poses (x, y, yaw after 1..H steps) of the model, its fold members and the truth on the
    test windows, the fitted windows (every trajectory from its start; ``inner``: from ``MIN_START``) and
    each fold's held-out windows."""
    arrays = {}
    named = (("test", test), ("fitted", make_windows(fitted, HORIZON, STRIDE, 0)),
             ("inner", make_windows(fitted, HORIZON, STRIDE, MIN_START)))  # fmt: skip
    for name, w in named:
        arrays[f"{name}_model"] = spread.poses(rollout_predictions(model, w.state0, w.actions))  # (W, H, 3)
        arrays[f"{name}_members"] = spread.member_poses(members, w.state0, w.actions)  # (K, W, H, 3)
        arrays[f"{name}_true"] = spread.poses(w.targets)
    for k, (m, f) in enumerate(zip(members, estimate["folds"])):
        w = make_windows([fitted[f["held_out"]]], HORIZON, STRIDE, f["min_start"])
        arrays[f"fold{k}_member"] = spread.poses(rollout_predictions(m, w.state0, w.actions))
        arrays[f"fold{k}_true"] = spread.poses(w.targets)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def report(rows: list[dict], command: str) -> str:
    lines = [
        "# Predictive spread: leave-one-vehicle-out on the training fleet",
        "",
        f"Command: `{command}`. Each training vehicle adapted from its first 3 trajectories (quick recipe, "
        "fleet model pretrained without it, latent-conditioned), scored on its other trajectories (windows "
        "every 4 steps from transition 100): coverage of the nominal 90 % region of the position after 16 "
        "steps, and the mean NLL of that position (nats); base std blended with the model's own error at "
        f"`spread.BLEND` = {spread.BLEND} (other blends and scales: `python -m benchmarks.spread_rules DUMP`).",
        "",
        "| held out | measured / estimated MSE | " + " | ".join(f"{r} coverage | {r} NLL" for r in spread.RULES) + " |",
        "| --- | --- | " + " | ".join("--- | ---" for _ in spread.RULES) + " |",
    ]
    for r in rows:
        cells = " | ".join(
            f"{100 * r['rules'][k]['coverage_90']:.0f} % | {r['rules'][k]['nll']:.2f}" for k in spread.RULES
        )
        lines.append(f"| {r['held_out']} | {r['test_mse'] / r['estimated_mse']:.2f} | {cells} |")
    means = " | ".join(
        f"{100 * np.mean([r['rules'][k]['coverage_90'] for r in rows]):.0f} % | "
        f"{np.mean([r['rules'][k]['nll'] for r in rows]):.2f}"
        for k in spread.RULES
    )
    lines.append(f"| **mean** | {np.mean([r['test_mse'] / r['estimated_mse'] for r in rows]):.2f} | {means} |")
    if all("scaled" in r for r in rows):
        lines += ["", "The predictive std times a factor (mean over the held-out vehicles; coverage range in brackets):", "",
                  "| rule | " + " | ".join(f"x{k:g}" for k in SCALES) + " |", "| --- |" + " --- |" * len(SCALES)]  # fmt: skip
        for rule in spread.RULES:
            cells = []
            for k in SCALES:
                cov = [r["scaled"][rule][f"{k:g}"]["coverage_90"] for r in rows]
                nll = np.mean([r["scaled"][rule][f"{k:g}"]["nll"] for r in rows])
                cells.append(f"{100 * np.mean(cov):.0f} % ({100 * min(cov):.0f}-{100 * max(cov):.0f}), NLL {nll:.2f}")
            lines.append(f"| {rule} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a finished `kinofleet reproduce --profile quick` folder")
    ap.add_argument("--work", required=True, help="folder for the held-out pretrainings (cached)")
    ap.add_argument("--out", required=True, help="folder for results.json and results.md")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--held-out", nargs="*", help="training vehicles to hold out (default: all)")
    ap.add_argument("--dump", help="folder for each held-out vehicle's raw poses (benchmarks.spread_rules reads it)")
    ap.add_argument("--candidates", action="store_true", help="also dump the fleet-free candidates (with --dump)")
    a = ap.parse_args()
    run = Path(a.run)
    kb = KnowledgeBase.open(run / "stages" / "kb")
    fleet = FleetDataset.open(kb.fleet_path)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    command = f"python -m benchmarks.lovo_spread --run RUN --work WORK --out OUT --seed {a.seed}"
    for held in a.held_out or fleet.names:
        rows.append(held_out_vehicle(kb, fleet, held, Path(a.work), seed=a.seed, recipe=MethodConfig(steps=1200),
                                     dump=Path(a.dump) if a.dump else None, candidates=a.candidates))  # fmt: skip
        (out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
        (out / "results.md").write_text(report(rows, command))
    print(report(rows, command))


if __name__ == "__main__":
    main()
