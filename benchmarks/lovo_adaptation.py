"""Leave-one-vehicle-out study of CAR's adaptation settings on the training fleet (docs/protocol.md §7).

The adaptation defaults (2000 steps, cosine decay, batch 256, ``select_best``, gradient projection
before Adam, ``--new-weight`` off) are chosen here, never on a new vehicle's data. A training
vehicle ``v`` of the knowledge base is held out: its first ``--new`` trajectories are ``D_new``,
its last ``--test`` trajectories the score; the other vehicles are the fleet, with the knowledge
base's models (each trained on its own vehicle's data only). The latent space (PCA, centroids,
threshold) is refitted on the knowledge base's conditional embeddings of those other vehicles and
``v`` is identified from ``D_new``; the encoder itself, trained on the whole fleet, is the one
proxy. Every variant adapts from the same neighbours, and at every refresh point (every 100
steps) the model is scored on the test trajectories (``adapt(..., on_checkpoint=...)``).

Printed: per step, the mean over the held-out vehicles of the test rollout MSE divided by that of
the untouched highest-weight neighbour model, one column per variant, and the same ratio for the
checkpoint ``select_best`` returns. ``--out`` keeps every curve as JSON (written after each run, so
a stopped study keeps what it finished); ``--report A.json B.json`` prints the table of several
such files together (e.g. two processes that each held out half the vehicles).

Usage (the table in docs/adaptation.md)::

    kinofleet reproduce --profile quick --out r          # or: simulate + build-kb, any fleet
    OMP_NUM_THREADS=1 python -m benchmarks.lovo_adaptation r/stages/kb --held-out train1,train2,train3,train6 \\
        --new 3 --test 3 --steps 2000 --seed 0 --out lovo.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from kinofleet.adapt.car_adaptation import AdaptationConfig, NeighborData, adapt
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import atomic_write_json
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.fleet.neighbors import LatentSpace, inverse_square_weights, select_cumulative
from kinofleet.models.kinodynamics import load_model

# name -> (what it changes against the default, AdaptationConfig overrides); "finetune" is special
VARIANTS = {
    "paper": ("constant learning rate (the paper's Adam 1e-3)", {"lr_schedule": "constant"}),
    "cosine": ("the default: cosine decay 1e-3 -> 0", {}),
    "no-gr": ("cosine, no gradient regulation", {"gradient_regulation": False}),
    "gr-update": ("cosine, GR projects Adam's update", {"projection": "update"}),
    "new-weight-0.2": ("cosine, D_new as 0.2 of batch and loss", {"new_data_weight": 0.2}),
    "new-weight-0.5": ("cosine, D_new as 0.5 of batch and loss", {"new_data_weight": 0.5}),
    "finetune": ("plain fine-tuning of the neighbour's model on D_new (no GR, last step)", {}),
}


def neighbours_of(kb: KnowledgeBase, held_out: str, d_new) -> tuple[list[tuple[str, float, float]], bool]:
    """``[(name, distance, weight)]`` of ``held_out`` among the other fleet vehicles, and whether it was OOD."""
    names = kb.fleet_vehicles
    emb = kb.embeddings()
    others = [n for n in names if n != held_out]
    latent = LatentSpace.fit(others, [emb["conditional"][emb["vehicle"] == names.index(n)] for n in others])
    z = kb.embedder.embed(d_new, kb.vehicle_configuration(held_out))  # (3, d), conditional path
    res = latent.identify(z)
    if not res.out_of_distribution:
        return [(n.name, n.distance, n.weight) for n in res.neighbors], False
    d = np.array([res.distances[n] for n in others])  # adapt --force's rule
    w = inverse_square_weights(d)
    keep = select_cumulative(w)
    return [(others[i], float(d[i]), float(w[i] / w[keep].sum())) for i in keep], True


def run_vehicle(kb, fleet, held_out, variants, args, log, out: dict, save) -> None:
    trajs = fleet.transitions(held_out)
    if args.new + args.test > len(trajs):
        raise SystemExit(f"{held_out}: {len(trajs)} trajectories, fewer than --new {args.new} + --test {args.test}")
    d_new, test = trajs[: args.new], trajs[-args.test :]
    scales = kb.metric_scales

    def score(model) -> float:
        return evaluate_model(model, test, scales, stride=args.stride).rollout_mse

    chosen, ood = neighbours_of(kb, held_out, d_new)
    top = max(chosen, key=lambda c: c[2])[0]
    base, _ = load_model(kb.model_dir(top))
    base_mse = score(base)
    log(f"{held_out}: neighbours {[(n, round(w, 2)) for n, _, w in chosen]}, untouched {top} {base_mse:.4f}")
    nb_data = [NeighborData(n, w, fleet.transitions(n), d) for n, d, w in chosen]
    out.update(neighbors=chosen, out_of_distribution=ood, warm_start=top, untouched_mse=base_mse)
    out.setdefault("runs", {})
    default = AdaptationConfig(steps=args.steps)
    for name in variants:
        if name in out["runs"]:
            log(f"{held_out} {name}: finished in an earlier run (--resume)")
            continue
        t0 = time.perf_counter()
        if name == "finetune":
            cfg = replace(default, gradient_regulation=False, select_best=False)
            data = [NeighborData(held_out, 1.0, d_new)]
        else:
            cfg, data = replace(default, **VARIANTS[name][1]), nb_data
        res = adapt(
            data, d_new, seed=args.seed, config=cfg, initial_model=base,
            on_checkpoint=lambda step, model: {"test_mse": score(model)},
        )  # fmt: skip
        rec = res.record["adaptation"]
        curve = {p["step"]: p["test_mse"] for p in rec["curve"]}
        out["runs"][name] = {"curve": curve, "best_step": rec["best_step"], "best_mse": curve[rec["best_step"]]}
        log(
            f"{held_out} {name}: step {args.steps} {curve[max(curve)] / base_mse:.3f}, "
            f"select_best (step {rec['best_step']}) {curve[rec['best_step']] / base_mse:.3f} "
            f"[{time.perf_counter() - t0:.0f} s]"
        )
        save()


def table(results: dict, every: int = 200) -> str:
    """Markdown: mean over held-out vehicles of MSE / untouched-neighbour MSE, per step and variant."""
    # the variants every vehicle has finished, then the vehicles that have finished all of them
    done = {h: set(r.get("runs", {})) for h, r in results["vehicles"].items() if r.get("runs")}
    wanted = results.get("settings", {}).get("variants")
    variants = [
        v for v in VARIANTS if (wanted is None or v in wanted.split(",")) and any(v in d for d in done.values())
    ]
    vehicles = [h for h, d in done.items() if all(v in d for v in variants)]
    steps = sorted({int(s) for h in vehicles for r in results["vehicles"][h]["runs"].values() for s in r["curve"]})

    def ratio(h, v, s):
        r = results["vehicles"][h]
        return r["runs"][v]["curve"][str(s) if str(s) in r["runs"][v]["curve"] else s] / r["untouched_mse"]

    lines = ["| step | " + " | ".join(variants) + " |", "| --- |" + " --- |" * len(variants)]
    for s in steps:
        if s % every and s != steps[-1]:
            continue
        lines.append(
            f"| {s} | " + " | ".join(f"{np.mean([ratio(h, v, s) for h in vehicles]):.3f}" for v in variants) + " |"
        )

    def best_ratio(v):
        return np.mean([results["vehicles"][h]["runs"][v]["best_mse"] / results["vehicles"][h]["untouched_mse"]
                        for h in vehicles])  # fmt: skip

    best = ["—" if v == "finetune" else f"{best_ratio(v):.3f}" for v in variants]
    lines.append("| `select_best` | " + " | ".join(best) + " |")
    per = [
        f"{h}: untouched {results['vehicles'][h]['warm_start']} {results['vehicles'][h]['untouched_mse']:.4f}, "
        f"neighbours " + ", ".join(f"{n} {w:.2f}" for n, _, w in results["vehicles"][h]["neighbors"])
        for h in vehicles
    ]
    return "\n".join(lines) + "\n\n" + "\n".join(per)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kb", nargs="?", help="knowledge base folder (with its models)")
    ap.add_argument("--held-out", default="train1,train2,train3,train6", help="comma-separated training vehicles")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--new", type=int, default=3, help="first N trajectories of the held-out vehicle are D_new")
    ap.add_argument("--test", type=int, default=40, help="its last N trajectories are the score")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--stride", type=int, default=4, help="test windows start every N steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="lovo-adaptation.json")
    ap.add_argument("--rows-every", type=int, default=200, help="print every N-th step of the curves")
    ap.add_argument("--resume", action="store_true", help="keep the finished runs in --out and do the rest")
    ap.add_argument("--report", nargs="+", metavar="JSON", help="print the table of finished result files and exit")
    args = ap.parse_args()
    if args.report:
        merged = {"vehicles": {}}
        for f in args.report:
            doc = json.loads(Path(f).read_text())
            merged["vehicles"].update(doc["vehicles"])
            merged.setdefault("settings", doc.get("settings", {}))
        print(table(merged, args.rows_every))
        return
    if not args.kb:
        ap.error("give the knowledge base folder (or --report)")
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {', '.join(unknown)}")
    kb = KnowledgeBase.open(args.kb)
    fleet = FleetDataset.open(kb.fleet_path)
    results = {"settings": vars(args), "knowledge_base": str(Path(args.kb).resolve()), "vehicles": {}}
    if args.resume and Path(args.out).is_file():
        results["vehicles"] = json.loads(Path(args.out).read_text())["vehicles"]
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", flush=True)

    def save() -> None:
        atomic_write_json(Path(args.out), results)

    for held_out in args.held_out.split(","):
        results["vehicles"].setdefault(held_out, {})
        run_vehicle(kb, fleet, held_out, variants, args, log, results["vehicles"][held_out], save)
    print(table(json.loads(Path(args.out).read_text()), args.rows_every))


if __name__ == "__main__":
    main()
