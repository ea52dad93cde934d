"""Leave-one-vehicle-out (LOVO) choice of kinofleet's method, and its measurement on the new vehicles.

``python -m benchmarks.lovo_method STAGE --run RUN --work WORK [...]`` where ``RUN`` is a finished
``kinofleet reproduce`` folder of a profile (its ``stages/fleet``, ``stages/kb`` with the paper
models, ``stages/new`` and ``cells/``) and ``WORK`` a folder for this benchmark's models and logs:

- ``pretrain [--held-out NAME ...] [--condition latent|configuration]``: for each held-out training
  vehicle, the fleet-wide plain MLP on the other vehicles (``WORK/pretrain/lovo-NAME``), conditioned
  on the mobility latent or on the configuration; ``--vehicles`` the per-vehicle plain MLPs;
  ``--full`` the fleet model on the whole fleet (for the new vehicles);
- ``grid [--held-out NAME ...] [--seed S] [--recipes R ...]``: every recipe of :data:`RECIPES` on
  each held-out vehicle (its first 3 trajectories are the new data, the rest are scored), the
  held-out score recorded along the adaptation steps; one JSON line per trial in ``WORK/trials.jsonl``;
- ``table``: the LOVO tables and the new-vehicle table -> ``--out`` (docs/results/lovo-method/results.md);
- ``seeds``: every recipe and step count run with several seeds on every held-out vehicle, ranked
  by rollout MSE with the seed spread -> ``--out`` (docs/results/lovo-method/paper-recipes.md);
- ``new [--seed S]``: the default method on the run's new vehicles, scored like the run's cells,
  with the run's neighbour / CAR / AnyCar scores beside it -> ``WORK/new.jsonl``.

Protocol (docs/protocol.md §12): scores are docs/protocol.md §8 rollout scores (16 steps, windows
every 4 steps from transition 100, the training fleet's metric scales). For speed the knowledge
base's encoder is the one trained on the whole fleet (it saw the held-out vehicle's trajectories
during training); the neighbours' latent space (PCA, centroids, threshold) is refitted without
the held-out vehicle, and neither the neighbours nor the fleet model ever include it.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np
import torch

from kinofleet.adapt.car_adaptation import AdaptationConfig, NeighborData
from kinofleet.adapt.car_adaptation import adapt as car_adapt
from kinofleet.adapt.new_vehicle import adapt_new_vehicle
from kinofleet.adapt.pretrained_mlp import (
    VEHICLE_MODELS,
    MethodConfig,
    Neighbour,
    PretrainConfig,
    adapt,
    configuration_rows,
    fleet_model_folder,
    kb_embeddings,
    load_pretrained,
    pretrain_fleet_model,
    pretrain_vehicle_model,
)
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import atomic_write_bytes
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.fleet.neighbors import LatentSpace, inverse_square_weights, select_cumulative
from kinofleet.models.kinodynamics import load_model
from kinofleet.models.plain_mlp import load_plain_mlp

NEW = 3  # trajectories of the held-out vehicle given as new data
HORIZON, STRIDE, MIN_START = 16, 4, 100
CHECKPOINTS = (0, 50, 100, 200, 300)
RECIPES: dict[str, dict] = {
    "fleet-l0.5": dict(start="fleet", new_share=0.5),
    "fleet-l1.0": dict(start="fleet", new_share=1.0),
    "fleet-l0.25": dict(start="fleet", new_share=0.25),
    "fleet-l0.5-head": dict(start="fleet", new_share=0.5, finetune="head"),
    "fleetnull-l0.5": dict(start="fleet-null", new_share=0.5),
    "fleetcfg-l0.5": dict(start="fleet", new_share=0.5, condition="configuration"),
    "fleetcfg-l1.0": dict(start="fleet", new_share=1.0, condition="configuration"),
    "fleetcfg-l0.25": dict(start="fleet", new_share=0.25, condition="configuration"),
    "fleetcfg-l0.5-ema0.99": dict(start="fleet", new_share=0.5, condition="configuration", average=0.99),
    "fleetcfg-l0.5-ema0.995": dict(start="fleet", new_share=0.5, condition="configuration", average=0.995),
    "fleetcfg-l0.5-cos": dict(start="fleet", new_share=0.5, condition="configuration", schedule="cosine"),
    "fleetcfg-l0.5-cos-ema0.99": dict(
        start="fleet", new_share=0.5, condition="configuration", schedule="cosine", average=0.99
    ),
    "fleetcfg-l0.5-lr3e-4": dict(start="fleet", new_share=0.5, condition="configuration", lr=3e-4),
    "fleetcfg-l0.5-cos-lr2e-3": dict(
        start="fleet", new_share=0.5, condition="configuration", schedule="cosine", lr=2e-3
    ),
    "fleetcfg-l0.75-cos": dict(start="fleet", new_share=0.75, condition="configuration", schedule="cosine"),
    "neighbor-l0.5": dict(start="neighbor", new_share=0.5),
    "neighbor-l1.0": dict(start="neighbor", new_share=1.0),
}


def score(model, trajs, scales) -> dict:
    s = evaluate_model(model, trajs, scales, horizon=HORIZON, stride=STRIDE, min_start=MIN_START)
    return {"mse": s.rollout_mse, "mse5": s.rollout_mse_5d, "pos": s.horizon_position_error_m, "windows": s.windows}


def lovo_neighbours(kb: KnowledgeBase, fleet: FleetDataset, held: str, new_paper) -> list:
    """CAR's neighbours of ``held`` among the other fleet vehicles (latent space refitted without it)."""
    arrays = kb.embeddings()
    names = [n for n in kb.fleet_vehicles if n != held]
    z, owner = arrays["conditional"], arrays["vehicle"]
    space = LatentSpace.fit(names, [z[owner == kb.fleet_vehicles.index(n)] for n in names])
    z_new = kb.embedder.embed(new_paper, kb.vehicle_configuration(held))
    res = space.identify(z_new)
    if res.out_of_distribution:  # as CAR with --force: every vehicle weighted 1/d^2, top ones to 0.9
        d = np.array([res.distances[n] for n in names])
        w = inverse_square_weights(d)
        keep = select_cumulative(w)
        return [(names[i], float(w[i] / w[keep].sum()), float(d[i])) for i in keep], True
    return [(n.name, n.weight, n.distance) for n in res.neighbors], False


def cmd_pretrain(args, kb, fleet) -> None:
    work = Path(args.work) / "pretrain"
    cfg = PretrainConfig(
        **({"steps": args.fleet_steps} if args.fleet_steps else {}),
        **({"vehicle_steps": args.vehicle_steps} if args.vehicle_steps else {}),
        condition=args.condition,
    )
    emb = kb_embeddings(kb) if args.condition == "latent" else configuration_rows(kb, fleet.names)
    trajs = {n: fleet.transitions(n, extended=True) for n in fleet.names}
    log = Path(args.work) / "pretrain.jsonl"
    jobs = [(h, [n for n in fleet.names if n != h]) for h in (args.held_out or [])]
    if args.full:
        jobs.append((None, list(fleet.names)))
    for held, names in jobs:
        out = work / ("full" if held is None else f"lovo-{held}") / fleet_model_folder(args.condition)
        if (out / "config.json").is_file():
            continue
        model, rec = pretrain_fleet_model({n: trajs[n] for n in names}, emb, seed=args.seed, config=cfg)
        rec["held_out"] = held
        model.save(out, record=rec)
        _append(log, {"stage": "pretrain-fleet", "held_out": held, "condition": args.condition, **rec["pretraining"]})
    if args.vehicles:
        for n in fleet.names:
            out = work / VEHICLE_MODELS / n
            if (out / "config.json").is_file():
                continue
            model, rec = pretrain_vehicle_model(trajs[n], seed=args.seed, config=cfg)
            model.save(out, record={**rec, "vehicle": n})
            _append(log, {"stage": "pretrain-vehicle", "vehicle": n, **rec["pretraining"]})


def _append(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(obj) + "\n")


def cmd_grid(args, kb, fleet) -> None:
    work = Path(args.work)
    scales = fleet.metric_scales
    emb = kb_embeddings(kb)
    log = work / "trials.jsonl"
    done = set()
    if log.is_file():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            done.add((r["held_out"], r["recipe"], r["seed"]))
    for held in args.held_out or fleet.names:
        n_traj = fleet.vehicle(held).trajectories
        new_paper = fleet.transitions(held, list(range(NEW)))
        new_ext = fleet.transitions(held, list(range(NEW)), extended=True)
        test_ext = fleet.transitions(held, list(range(NEW, n_traj)), extended=True)
        test_paper = fleet.transitions(held, list(range(NEW, n_traj)))
        chosen, ood = lovo_neighbours(kb, fleet, held, new_paper)
        top = max(chosen, key=lambda c: c[1])[0]
        z_new = kb.embedder.embed(new_paper, unconditional=True)
        neighbours = [Neighbour(n, w, fleet.transitions(n, extended=True), emb[n], d) for n, w, d in chosen]
        fleet_model, latent, vehicle_model = None, None, None  # loaded only if a recipe needs them
        if (work / "pretrain" / f"lovo-{held}" / fleet_model_folder("latent")).is_dir():
            fleet_model, latent = load_pretrained(work / "pretrain" / f"lovo-{held}")
        if (work / "pretrain" / VEHICLE_MODELS / top).is_dir():
            vehicle_model, _ = load_plain_mlp(work / "pretrain" / VEHICLE_MODELS / top)
        base = {"held_out": held, "seed": args.seed, "neighbours": chosen, "ood": ood}
        # references: the paper-class neighbour model, and CAR (paper recipe, the run's quick settings)
        if (held, "paper-neighbour", args.seed) not in done:
            paper_top, _ = load_model(kb.model_dir(top))
            _append(log, {**base, "recipe": "paper-neighbour", "curve": [{"step": 0, **score(paper_top, test_paper,
                                                                                               scales)}]})  # fmt: skip
        if (held, "car-paper", args.seed) not in done and "car-paper" in (args.recipes or ["car-paper"]):
            t0 = time.perf_counter()
            paper_top, _ = load_model(kb.model_dir(top))
            nd = [NeighborData(n, w, fleet.transitions(n), d) for n, w, d in chosen]
            res = car_adapt(nd, new_paper, seed=args.seed, config=AdaptationConfig(steps=args.car_steps),
                            initial_model=paper_top)  # fmt: skip
            _append(log, {**base, "recipe": "car-paper", "wall_s": time.perf_counter() - t0,
                          "curve": [{"step": args.car_steps, **score(res.model, test_paper, scales)}]})  # fmt: skip
        for name, kw in RECIPES.items():
            if args.recipes and name not in args.recipes or (held, name + args.tag, args.seed) in done:
                continue
            checkpoints = tuple(args.checkpoints or CHECKPOINTS)
            cfg = MethodConfig(steps=max(checkpoints), **kw)
            start, lat, z, nbs = vehicle_model if cfg.start == "neighbor" else fleet_model, latent, z_new, neighbours
            if cfg.condition == "configuration" and cfg.start == "fleet":
                folder = work / "pretrain" / f"lovo-{held}"
                if not (folder / fleet_model_folder(cfg.condition) / "config.json").is_file():
                    continue  # not pretrained yet: a later run of the grid fills it in
                start, lat = load_pretrained(folder, cfg.condition)
                z = np.asarray(kb.vehicle_configuration(held), dtype=np.float64)[None]
                rows = configuration_rows(kb, [n for n, _, _ in chosen])
                nbs = [Neighbour(nb.name, nb.weight, nb.trajectories, rows[nb.name], nb.distance) for nb in neighbours]
            t0 = time.perf_counter()
            _, rec = adapt(new_ext, nbs, start, seed=args.seed, config=cfg, latent=lat,
                           new_embeddings=z, checkpoints=checkpoints,
                           on_checkpoint=lambda step, m, t=test_ext: score(m, t, scales))  # fmt: skip
            curve = [{k: v for k, v in p.items()} for p in rec["adaptation"]["curve"]]
            _append(log, {**base, "recipe": name + args.tag, "settings": cfg.to_json(), "wall_s": time.perf_counter() - t0,
                          "curve": curve})  # fmt: skip


HEADER = """# kinofleet's method: leave-one-vehicle-out choice and new-vehicle measurement

Written by `python -m benchmarks.lovo_method table --run RUN --work WORK --out {out}` from the
trials of the commands below (RUN = a finished `kinofleet reproduce --profile quick` folder: its
training fleet `paper-train`, 10 trajectories per vehicle, seed 0; its knowledge base, paper models
and AnyCar pre-training; its new vehicles, seed 1). Model class: `kinofleet.models.plain_mlp.PlainMLP`
(two GELU layers of 128, extended state with `v_lat`); pretraining `PretrainConfig()` (seed 0).

    python -m benchmarks.lovo_method pretrain --run RUN --work WORK --vehicles --held-out train1 ... train8 --full
    python -m benchmarks.lovo_method pretrain --run RUN --work WORK --condition configuration --held-out train1 ... train8 --full
    python -m benchmarks.lovo_method grid --run RUN --work WORK --held-out NAME --seed 0     # each of train1 ... train8
    python -m benchmarks.lovo_method grid --run RUN --work WORK --held-out NAME --recipes fleetcfg-l0.5 fleet-l0.5 \\
        --checkpoints 300 450 600 --tag @600 --seed 0
    python -m benchmarks.lovo_method grid --run RUN --work WORK --held-out NAME --recipes fleetcfg-l0.5 \\
        --checkpoints 0 300 600 --tag @600 --seed 1
    python -m benchmarks.lovo_method grid --run RUN --work WORK --held-out NAME --recipes fleetcfg-l0.5-cos \\
        --checkpoints 0 N --tag _cN --seed S          # N = 600, 1200; S = 0, 1, 2 (quick-recipes.md)
    python -m benchmarks.lovo_method new --run RUN --work WORK --anycar --seed S \\
        --config '{{"steps": 1200}}'                    # S = 0, 1, 2: the quick profile's recipe

**Protocol.** Leave-one-vehicle-out on the training fleet only: each training vehicle in turn is
held out; its first 3 trajectories are the new data, its other 7 the score; the other 7 vehicles
are the knowledge base (their fleet models are pretrained without the held-out vehicle). CAR's
mobility neighbours are found in a latent space (PCA, centroids, threshold) refitted without the
held-out vehicle; for speed the encoder itself is the knowledge base's, trained on the whole fleet
(it saw the held-out vehicle's trajectories). Scores: docs/protocol.md §8, 16-step rollouts, windows
every 4 steps from transition 100, the training fleet's metric scales; 6-D and 5-D (no `dz`) MSE
and the position error after 16 steps: the mean over held-out vehicles of each vehicle's mean
over its trials (adaptation seeds; "trials (seeds)" counts them). Every
adaptation recipe is scored along its steps (constant learning rate, so the score at step N is
that of an N-step run). The new vehicles' test data were never used to choose anything.

Recipes: start `fleet` (fleet model conditioned on the latent of the 3 trajectories), `fleetcfg`
(conditioned on the configuration), `fleetnull` (the fleet model's null condition), `neighbor`
(the best neighbour's own plain MLP); `l` = share of every batch from the new trajectories, the
rest a rehearsal of the neighbours' data in proportion to their weights; `head` = output layer
only; `car-paper` = the paper's CAR (`kinofleet.adapt.car_adaptation.adapt`, the paper MLP, 300 steps as
in the quick profile); `paper-neighbour` = the best neighbour's paper model, untouched.
"""


def _recipe_rows(rows: list[dict]) -> tuple[list[str], dict, list]:
    vehicles = sorted({r["held_out"] for r in rows})
    cells: dict[tuple[str, int], list] = {}
    for r in rows:
        for p in r["curve"]:
            if "mse5" in p:
                cells.setdefault((r["recipe"], p["step"]), []).append((r["held_out"], r["seed"], p))
    ranked = []
    for (recipe, step), pts in cells.items():
        present = sorted({v for v, _, _ in pts})

        def m(k, pts=pts, present=present) -> float:  # mean over vehicles of the mean over seeds
            return float(np.mean([np.mean([p[k] for v, _, p in pts if v == u]) for u in present]))

        seeds = len({s for _, s, _ in pts})
        ranked.append((m("mse5"), recipe, step, len(pts), seeds, m("mse"), m("pos"), present == vehicles))
    ranked.sort()
    return vehicles, cells, ranked


def _fmt(values: list[float], digits: int = 3) -> str:
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def cmd_table(args, kb, fleet) -> None:
    work = Path(args.work)
    rows = [json.loads(x) for x in (work / "trials.jsonl").read_text().splitlines()]
    vehicles, cells, ranked = _recipe_rows([r for r in rows if r["seed"] == args.seed])  # like for like
    head = "| recipe | steps | trials (seeds) | rollout MSE | 5-D MSE | position error at 16 steps (m) |"
    rule = "| --- | --- | --- | --- | --- | --- |"
    best: dict[str, tuple] = {}
    for r in ranked:
        if r[7]:
            best.setdefault(r[1], r)
    top = min(best.values())
    out = [HEADER.format(out=args.out), "## Leave-one-vehicle-out: the best step count of each recipe", "",
           f"Adaptation seed {args.seed} (every recipe has it). Lowest mean 5-D MSE over all {len(vehicles)} "
           f"held-out vehicles: **{top[1]} at {top[2]} steps**.", "",
           head, rule]  # fmt: skip
    for mse5, recipe, step, n, seeds, mse, pos, _ in sorted(best.values()):
        out.append(f"| {recipe} | {step} | {n} ({seeds}) | {mse:.3f} | {mse5:.3f} | {pos:.3f} |")
    out += ["", "Per held-out vehicle (5-D MSE / position error in m, seed mean), at those step counts:", "",
            "| recipe | steps | " + " | ".join(vehicles) + " |", "| --- | --- |" + " --- |" * len(vehicles)]  # fmt: skip
    for _m, recipe, step, *_ in sorted(best.values()):
        vals = []
        for v in vehicles:
            ps = [p for vv, _, p in cells[(recipe, step)] if vv == v]
            vals.append(f"{np.mean([p['mse5'] for p in ps]):.3f} / {np.mean([p['pos'] for p in ps]):.2f}")
        out.append(f"| {recipe} | {step} | " + " | ".join(vals) + " |")
    _v, _c, all_seeds = _recipe_rows(rows)
    multi = sorted((r for r in all_seeds if r[4] > 1 and r[1] != "paper-neighbour"), key=lambda r: (r[1], r[2]))
    if multi:
        out += ["", "Recipes and step counts run with more than one adaptation seed (all seeds):", "", head, rule]
        for mse5, recipe, step, n, seeds, mse, pos, _ in multi:
            out.append(f"| {recipe} | {step} | {n} ({seeds}) | {mse:.3f} | {mse5:.3f} | {pos:.3f} |")
    out += ["", f"## Leave-one-vehicle-out: every recipe at every measured step (seed {args.seed})", "", head, rule]
    for mse5, recipe, step, n, seeds, mse, pos, complete in ranked:
        mark = "" if complete else " (not all vehicles)"
        out.append(f"| {recipe}{mark} | {step} | {n} ({seeds}) | {mse:.3f} | {mse5:.3f} | {pos:.3f} |")
    new_log = work / "new.jsonl"
    if new_log.is_file():
        out += _new_section([json.loads(x) for x in new_log.read_text().splitlines()])
    out += ["", "The trial logs behind these tables (one JSON line per pretraining, LOVO trial and new-vehicle run,",
            "with settings, neighbours, curves and wall times) are in `logs/`; `table --work` on a folder holding",
            "them as `trials.jsonl` and `new.jsonl` rewrites this file."]  # fmt: skip
    atomic_write_bytes(Path(args.out), ("\n".join(out) + "\n").encode())


SEEDS_HEADER = """# kinofleet's fine-tuning recipe: leave-one-vehicle-out with several seeds

Written by `python -m benchmarks.lovo_method seeds --run RUN --work WORK --out {out}` from the
trials in `WORK/trials.jsonl` (logs: {logs}). {about}

Each row is a recipe scored at a step count (for a cosine schedule the step count is the
schedule's length: a separate run per row) on every training vehicle held out in turn: its first 3
trajectories are the new data, its other trajectories the score; the fleet model is pretrained
without it and its neighbours are found without it. Scores: 16-step rollouts, windows every 4
steps from transition 100, the training fleet's metric scales (means of 6-D rollout MSE, of 5-D MSE without
`dz`, and of the position error). "mean" = mean over held-out
vehicles of each vehicle's mean over seeds; "seed spread" = mean over vehicles of each vehicle's
worst seed / best seed (1 = every seed alike). The new vehicles' data are not used.

Recipes: `fleetcfg` = the fleet model conditioned on the held-out vehicle's configuration;
`l` = share of every batch from its 3 trajectories (the rest rehearses the neighbours' data by
their weights); `cos` = the learning rate decays on a half cosine from 1e-3 to 0 over the steps
(else constant); `emaD` = the result is the exponential moving average of the weights (decay D);
`lrX` = the (peak) rate X instead of 1e-3.
"""


def cmd_seeds(args, kb, fleet) -> None:
    """Every recipe and step run with more than one seed on every held-out vehicle: a ranked table."""
    work = Path(args.work)
    rows = [json.loads(x) for x in (work / "trials.jsonl").read_text().splitlines()]
    vehicles = sorted({r["held_out"] for r in rows})
    pts: dict[tuple[str, int], dict[str, dict[int, dict]]] = {}
    start: dict[str, float] = {}
    for r in rows:
        settings = r.get("settings") or {}
        for p in r["curve"]:
            if "mse5" not in p:
                continue
            if p["step"] == 0:
                start[r["held_out"]] = p["mse"]  # the fleet model, not fine-tuned (every recipe starts there)
                continue
            if settings.get("schedule") == "cosine" and p["step"] != settings.get("steps"):
                continue  # mid-schedule: not what a run of that many steps gives
            recipe = re.sub(r"_c\d+$", "", r["recipe"])  # the grid's --tag of a longer curve
            pts.setdefault((recipe, p["step"]), {}).setdefault(r["held_out"], {})[r["seed"]] = p
    table = []
    for (recipe, step), by_vehicle in pts.items():
        seeds = {s for v in by_vehicle.values() for s in v}
        if sorted(by_vehicle) != vehicles or len(seeds) < 2 or recipe == "paper-neighbour":
            continue

        def m(k, bv=by_vehicle) -> float:
            return float(np.mean([np.mean([p[k] for p in v.values()]) for v in bv.values()]))

        spread = float(np.mean([max(p["mse"] for p in v.values()) / min(p["mse"] for p in v.values())
                                for v in by_vehicle.values()]))  # fmt: skip
        per = [float(np.mean([p["mse"] for p in by_vehicle[u].values()])) for u in vehicles]
        n = sum(len(v) for v in by_vehicle.values())
        table.append((m("mse"), recipe, step, n, len(seeds), m("mse5"), m("pos"), spread, per))
    table.sort()
    neighbour = {r["held_out"]: r["curve"][0]["mse"] for r in rows if r["recipe"] == "paper-neighbour"}
    out = [SEEDS_HEADER.format(out=args.out, logs=args.logs or "`WORK/trials.jsonl`", about=args.about), "",
           "| recipe | steps | trials (seeds) | rollout MSE | 5-D MSE | position error at 16 steps (m) | seed spread |",
           "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for mse, recipe, step, n, seeds, mse5, pos, spread, _ in table:
        out.append(f"| {recipe} | {step} | {n} ({seeds}) | {mse:.4f} | {mse5:.4f} | {pos:.3f} | {spread:.2f} |")
    out += ["", "Rollout MSE per held-out vehicle (mean over seeds):", "",
            "| recipe | steps | " + " | ".join(vehicles) + " |", "| --- | --- |" + " --- |" * len(vehicles)]  # fmt: skip
    if sorted(start) == vehicles:
        out.append("| fleet model, not fine-tuned | 0 | " + " | ".join(f"{start[v]:.3f}" for v in vehicles) + " |")
    if neighbour:
        out.append("| best neighbour's paper model, untouched | – | "
                   + " | ".join(f"{neighbour[v]:.3f}" if v in neighbour else "–" for v in vehicles) + " |")  # fmt: skip
    for _mse, recipe, step, _n, _s, _m5, _p, _sp, per in table:
        out.append(f"| {recipe} | {step} | " + " | ".join(f"{x:.3f}" for x in per) + " |")
    atomic_write_bytes(Path(args.out), ("\n".join(out) + "\n").encode())


NEW_ROWS = (
    ("kinofleet", "kinofleet (3 traj.), the chosen defaults"),
    ("best-neighbour-paper (re-scored)", "best neighbour's paper model, untouched"),
    ("car_at_{v}_s0", "CAR, the paper's method (3 traj.; reproduce cell)"),
    ("anycar-3 (re-run)", "AnyCar (3 traj.; the run's pre-training, fine-tuned here)"),
    ("anycar-3_at_{v}_s0", "AnyCar (3 traj.; reproduce cell)"),
    ("scratch_at_{v}_s0", "From Scratch (40 traj.), the paper MLP (reproduce cell)"),
)


def _new_section(rows: list[dict]) -> list[str]:
    latest = rows[-1].get("settings")  # the recipe of the last run (earlier defaults' rows stay in the log)
    rows = [r for r in rows if r.get("settings") == latest]
    seeds = sorted({r["seed"] for r in rows})
    steps, schedule = latest.get("steps"), latest.get("schedule", "constant")
    out = ["", "## The new vehicles (quick profile: new1, new2, new3)", "",
           f"The chosen recipe ({steps} steps, {schedule} learning rate; every setting in the log's `settings`) "
           f"pretrained on the whole training fleet and adapted on each new "
           f"vehicle's first 3 trajectories, seeds {seeds}; scored on the profile's 8 test trajectories (the same "
           "windows and scales as the reproduce cells, whose scores are copied; the neighbour model is re-scored "
           "here as a check). Mean ± std over seeds where there are several.", "",
           "| vehicle | model | seeds | rollout MSE | 5-D MSE | position error at 16 steps (m) | windows |",
           "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for v in sorted({r["vehicle"] for r in rows}):
        rs = [r for r in rows if r["vehicle"] == v]
        for key, label in NEW_ROWS:
            k = key.format(v=v)
            pts = [r[k] for r in rs if k in r]
            if not pts:
                continue
            if key.startswith(("best", "car_", "anycar-3_", "scratch")):
                pts = pts[:1]  # deterministic or a single recorded cell
            out.append(f"| {v} | {label} | {len(pts)} | {_fmt([p['mse'] for p in pts])} | "
                       f"{_fmt([p['mse5'] for p in pts])} | {_fmt([p['pos'] for p in pts], 2)} | {pts[0]['windows']} |")  # fmt: skip
    walls = [r["adapt_wall_s"] for r in rows]
    out += ["", f"Wall time of `adapt_new_vehicle` (identification + {steps} steps) on this shared, loaded 2-core "
            f"machine: {min(walls):.0f}–{max(walls):.0f} s per run (not a benchmark: the load varied)."]  # fmt: skip
    return out


def cmd_new(args, kb, fleet) -> None:
    run = Path(args.run)
    new = FleetDataset.open(run / "stages" / "new")
    scales = kb.metric_scales
    cfg = MethodConfig(**json.loads(args.config)) if args.config else MethodConfig()
    for entry in new.vehicles:
        name = entry.name
        test = list(range(entry.trajectories - args.test, entry.trajectories))
        t0 = time.perf_counter()
        model, rec = adapt_new_vehicle(kb, Path(args.work) / "pretrain" / "full", new, name, trajectories=NEW,
                                       seed=args.seed, config=cfg, force=True)  # fmt: skip
        wall = time.perf_counter() - t0
        out = {"vehicle": name, "seed": args.seed, "settings": cfg.to_json(), "adapt_wall_s": wall,
               "adapt_loop_wall_s": rec["adaptation"]["wall_s"], "test_trajectories": test,
               "neighbours": [(n["name"], n["weight"]) for n in rec["adaptation"]["neighbors"]],
               "kinofleet": score(model, new.transitions(name, test, extended=True), scales)}  # fmt: skip
        test_paper = new.transitions(name, test)
        top = max(rec["adaptation"]["neighbors"], key=lambda n: n["weight"])["name"]
        out["best-neighbour-paper (re-scored)"] = score(load_model(kb.model_dir(top))[0], test_paper, scales)
        if args.anycar:  # AnyCar (3): the run's pre-trained AnyCar fine-tuned as reproduce does
            import tempfile

            from kinofleet.baselines import anycar

            with tempfile.TemporaryDirectory() as tmp:
                data = {"dataset": str(new.root), "vehicle": name, "trajectories": list(range(NEW))}
                anycar.finetune_dir(run / "models" / "anycar-pretrain", new.transitions(name, list(range(NEW))),
                                    Path(tmp) / "m", seed=args.seed, data=data)  # fmt: skip
                out["anycar-3 (re-run)"] = score(anycar.load_anycar(Path(tmp) / "m")[0], test_paper, scales)
        for cell in sorted((run / "cells").glob(f"*_at_{name}*.json")):
            c = json.loads(cell.read_text())
            s = c.get("score") or {}
            if "rollout_mse" in s:
                out[cell.stem] = {"mse": s["rollout_mse"], "mse5": s["rollout_mse_5d"],
                                  "pos": s["horizon_position_error_m"], "windows": s["windows"]}  # fmt: skip
        _append(Path(args.work) / "new.jsonl", out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("stage", choices=["pretrain", "grid", "table", "seeds", "new"])
    p.add_argument("--run", required=True, help="a finished kinofleet reproduce folder (quick profile)")
    p.add_argument("--work", required=True)
    p.add_argument("--held-out", nargs="*")
    p.add_argument("--vehicles", action="store_true")
    p.add_argument("--full", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--condition", default="latent", help="pretrain: the fleet model's condition (latent, configuration)"
    )
    p.add_argument("--recipes", nargs="*")
    p.add_argument("--fleet-steps", type=int, help="override PretrainConfig.steps (smoke tests)")
    p.add_argument("--vehicle-steps", type=int, help="override PretrainConfig.vehicle_steps (smoke tests)")
    p.add_argument("--tag", default="", help="grid: suffix of the recipe names logged (e.g. a longer curve)")
    p.add_argument("--car-steps", type=int, default=300)
    p.add_argument("--checkpoints", type=int, nargs="*", help=f"steps scored along each adaptation {CHECKPOINTS}")
    p.add_argument("--anycar", action="store_true", help="new: also fine-tune the run's AnyCar on 3 trajectories")
    p.add_argument("--test", type=int, default=8)
    p.add_argument("--config", help="JSON of MethodConfig fields for the new stage (default: the defaults)")
    p.add_argument("--out", default="docs/results/lovo-method/results.md")
    p.add_argument("--logs", help="seeds: where the trial logs are committed (named in the header)")
    p.add_argument("--about", default="", help="seeds: a sentence on the run and pretraining (in the header)")
    args = p.parse_args()
    torch.set_num_threads(1)
    kb = KnowledgeBase.open(Path(args.run) / "stages" / "kb")
    fleet = FleetDataset.open(Path(args.run) / "stages" / "fleet")
    stages = {"pretrain": cmd_pretrain, "grid": cmd_grid, "table": cmd_table, "seeds": cmd_seeds, "new": cmd_new}
    stages[args.stage](args, kb, fleet)


if __name__ == "__main__":
    main()
