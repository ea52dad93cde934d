"""``kinofleet reproduce``: the paper's Tables I-IV and figures, regenerated on our simulator (paper §V, docs/protocol.md §10).

A run is a chain of **stages**, each caching its artefacts in the results folder under a key made
from everything it depends on (its settings and the keys of the stages before it):

=============  ==========================================================================
``fleet``      simulate the training fleet (``stages/fleet``, a fleet dataset)
``new``        simulate the new vehicles: adaptation, From Scratch and test trajectories
``kb``         knowledge base: the conditional encoder and one model per training vehicle
``kb-simple``  the *simple* encoder for Table IV (only when Table IV is asked for)
``identify``   each new vehicle's mobility neighbours (conditional, unconditional, simple)
``train``      cells that train from large data: MAML meta-training, AnyCar pre-training,
               From Scratch models (one per new vehicle and seed)
``adapt``      cells that adapt or only score: CAR, its ablations and encoder variants,
               neighbour models, MAML and AnyCar fine-tuning on 3 and on many trajectories
``closed-loop`` the new vehicles' models driving paths with MPPI (only when the profile has a
               ``closed_loop`` section; :mod:`kinofleet.experiments.closed_loop`)
``online``     a new vehicle that changes while it drives: its kinofleet model static, learning
               online, and a reference adapted on the changed vehicle (only with an ``online``
               section; :mod:`kinofleet.experiments.online`)
``report``     ``results.md``, ``results.json`` and ``figures/`` (always re-rendered: cheap)
=============  ==========================================================================

A **cell** is one method on one new vehicle with one seed (``car@new2#s0``): :mod:`kinofleet.experiments.cells`
plans the grid and runs each cell through the method registry (:mod:`kinofleet.methods`) on a
:mod:`kinofleet.backends` backend (local process pool or Ray), one torch thread each; each
finished cell writes its model folder and ``cells/ID.json`` atomically, so an interrupted run
resumes at the first unfinished cell and a finished one re-renders at once. Every method is
scored by :func:`kinofleet.fleet.evaluate.evaluate_model` on the same windows of the same held-out test
trajectories of the new vehicle, in the training fleet's metric scales (docs/protocol.md §8).
:func:`kinofleet.experiments.report.write_report` renders the results. ``stages.log``
records what ran and what came from the cache; ``stages.json`` holds the keys.

**Seeds** vary the whole pipeline after the simulated data: seed ``s`` has its own knowledge bases
(encoder and fleet models drawn with the profile's knowledge-base seed + ``s``: ``stages/kb_sN``),
its own identification (``stages/identify_sN.json``) and its own pretrainings (``models/<method>-pretrain_sN``),
so a neighbour set or a claim that holds on one encoder only shows as such in the report. Seed 0's
folders, ids and keys are those of a one-seed run.

    >>> run = reproduce(load_profile("quick"), "results")                     # doctest: +SKIP
    >>> run.results_md.read_text()[:60]                                       # doctest: +SKIP
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from kinofleet.backends import TORCH_PRELOAD, check_backend, open_backend, preload_forkserver, runs_in_workers
from kinofleet.data.dataset import FleetDataset, add_vehicles, simulated_vehicles
from kinofleet.data.files import atomic_write_json, read_json_or_empty
from kinofleet.data.vehicle import fleet_specs
from kinofleet.errors import KinofleetError
from kinofleet.experiments.cells import (
    cell_done,
    cell_seconds,
    fresh_dir,
    key_of,
    now,
    pipeline_suffix,
    plan_cells,
    replace_dir,
    run_cell,
)
from kinofleet.experiments.closed_loop import RESULTS_FILE as CLOSED_LOOP_FILE
from kinofleet.experiments.closed_loop import run_closed_loop
from kinofleet.experiments.profiles import FEW_SHOT_METHODS, TABLES, Profile
from kinofleet.experiments.report import write_report
from kinofleet.fleet.knowledge_base import KnowledgeBase, build_knowledge_base
from kinofleet.fleet.neighbors import identify
from kinofleet.fleet.vehicle_models import train_fleet_models
from kinofleet.sim.simulator import simulate_fleet

STAGES = ("fleet", "new", "kb", "kb-simple", "identify", "train", "adapt", "closed-loop", "online", "report")


# --- stages -------------------------------------------------------------------------------------
class StageLog:
    """``stages.json`` (keys and timings) and ``stages.log`` (one line per stage, ran or cached)."""

    def __init__(self, root: Path, fresh: bool, profile: str) -> None:

        self.root = root
        self.path = root / "stages.json"
        self.profile = profile
        previous = {} if fresh else read_json_or_empty(self.path)
        if previous.get("profile", profile) != profile:  # its stages would be replaced, not resumed
            raise KinofleetError(
                f"{root}: holds a reproduce run of profile {previous['profile']!r}, not {profile!r}; "
                "give another --out folder, or --fresh to replace that run"
            )
        self.data = previous.get("stages", {})
        self.timing: list[dict] = []

    def cached(self, name: str, key: str, output: Path | None) -> bool:
        rec = self.data.get(name)
        return bool(rec and rec.get("key") == key and (output is None or output.exists()))

    def save(self) -> None:
        atomic_write_json(
            self.path, {"format": "kinofleet-stages", "format_version": 1, "profile": self.profile, "stages": self.data}
        )

    def record(self, name: str, key: str, wall: float, ran: bool, detail: str = "") -> None:

        if ran:
            self.data[name] = {"key": key, "wall_s": wall, "finished": now(), "detail": detail}
        self.save()
        prev = self.data.get(name, {})
        if not ran and prev.get("detail"):
            detail = f"{detail}; {prev['detail']}" if detail else prev["detail"]
        entry = {"stage": name, "status": "ran" if ran else "cached", "wall_s": wall, "detail": detail}
        # what the stage cost when it ran (this run, or the earlier run whose artefacts are reused)
        entry["ran_wall_s"] = float(wall if ran else prev.get("wall_s", 0.0))
        entry["ran_at"] = prev.get("finished", "")
        self.timing.append(entry)
        with open(self.root / "stages.log", "a") as f:
            state = f"ran in {wall:.1f} s" if ran else "cached"
            f.write(f"{now()} {name}: {state}{' (' + detail + ')' if detail else ''}\n")


@dataclass
class ReproduceRun:
    root: Path
    results_md: Path | None
    results_json: Path | None
    timing: list[dict]
    results: dict | None
    stopped_after: str | None = None


def _simulate_into(path: Path, specs, n: int, seed: int, duration: float, workers, backend, address) -> None:

    results = simulate_fleet(specs, n, seed=seed, duration=duration, workers=workers, backend=backend, address=address)
    tmp = fresh_dir(path)
    try:
        add_vehicles(tmp, simulated_vehicles(results, seed=seed, duration=duration))
        replace_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def reproduce(
    profile: Profile,
    out: str | Path,
    *,
    seeds: int | None = None,
    tables: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    fresh: bool = False,
    stop_after: str | None = None,
    on_event: Callable[[str, dict], None] | None = None,
) -> ReproduceRun:
    """Run (or resume) the profile's experiments into ``out``; see the module docstring.

    ``tables`` restricts the run to some of I-IV; ``methods`` the beyond table's few-shot methods to
    some of :data:`FEW_SHOT_METHODS` (its references, From Scratch and the best neighbour, always
    run); ``seeds`` overrides the profile's seed count;
    ``stop_after`` ends the run after that stage (resumable); ``on_event(kind, data)`` receives
    ``stage-start``/``stage-done`` and ``cell-done`` events for progress display.
    """

    check_backend(backend, workers=workers, address=address)  # before hours of stages, not at the first cell
    if backend in (None, "local"):  # the fleet's simulator pool starts the forkserver: with what training needs
        preload_forkserver(["kinofleet.sim.simulator", *TORCH_PRELOAD, "kinofleet.models.kinodynamics"])
    root = Path(out).resolve()
    if root.exists() and not root.is_dir():
        raise KinofleetError(f"{root}: exists and is not a folder")
    if root.exists() and any(root.iterdir()) and not (root / "stages.json").is_file():
        raise KinofleetError(f"{root}: exists and is not a reproduce results folder; give a new or empty one")
    if stop_after is not None and stop_after not in STAGES:
        raise KinofleetError(f"stop after {stop_after!r}: expected one of {', '.join(STAGES)}")
    if tables is not None:
        bad = [t for t in tables if t not in TABLES]
        if bad:
            raise KinofleetError(
                f"--tables {','.join(tables)}: unknown table {bad[0]!r}; expected some of {','.join(TABLES)}"
            )
        profile = profile.restricted({t: profile.tables[t] for t in TABLES if t in tables and t in profile.tables})
        if not profile.tables:
            raise KinofleetError(f"--tables {','.join(tables)}: the profile covers none of them")
    if methods is not None:
        if "beyond" not in profile.tables:
            raise KinofleetError(f"--methods {','.join(methods)}: the run has no beyond table; add beyond to --tables")
        if not methods:
            raise KinofleetError(f"--methods: expected some of {','.join(FEW_SHOT_METHODS)}, got none")
        profile = profile.restricted(profile.tables, beyond_methods=tuple(methods))
    if seeds is not None:
        if seeds < 1:
            raise KinofleetError(f"--seeds: expected a positive count, got {seeds}")
        profile = profile.restricted(profile.tables, seeds=seeds)
    train_specs = fleet_specs(profile.fleet.vehicles, option="fleet.vehicles")
    new_all = {s.name: s for s in fleet_specs(profile.new.vehicles, option="new.vehicles")}
    missing = [v for v in profile.new_vehicles if v not in new_all]
    if missing:
        raise KinofleetError(
            f"profile {profile.name}: tables name new vehicle {missing[0]!r}, not in {profile.new.vehicles} "
            f"({', '.join(new_all)})"
        )
    new_specs = list(new_all.values())  # all of them, whatever the tables: a demo reuses a full run's stages
    if len(train_specs) < 2:
        raise KinofleetError(f"profile {profile.name}: the training fleet needs at least two vehicles")
    log = StageLog(root, fresh, profile.name)  # refuses a folder holding another profile's run
    if fresh and root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    log.save()  # first: a run killed in its first stage leaves a folder that resumes, not a foreign one
    (root / "stages").mkdir(exist_ok=True)
    emit = on_event or (lambda kind, data: None)
    keys: dict[str, str] = {}
    t_run = time.perf_counter()

    def stage(name: str, key_inputs: dict, output: Path | None, fn: Callable[[], str | None]) -> bool:
        key = keys[name] = key_of(key_inputs)
        if log.cached(name, key, output):
            log.record(name, key, 0.0, ran=False)
            emit("stage-done", {"stage": name, "status": "cached"})
            return False
        emit("stage-start", {"stage": name})
        t0 = time.perf_counter()
        detail = fn() or ""
        log.record(name, key, time.perf_counter() - t0, ran=True, detail=detail)
        emit("stage-done", {"stage": name, "status": "ran", "wall_s": time.perf_counter() - t0})
        return True

    def stopped(name: str) -> ReproduceRun | None:
        if stop_after == name:
            return ReproduceRun(root, None, None, log.timing, None, stopped_after=name)
        return None

    st = root / "stages"
    f = profile.fleet
    fleet_inputs = {"specs": [s.to_json() for s in train_specs], "n": f.trajectories, "seed": f.seed,
                    "duration": f.duration_s}  # fmt: skip
    stage("fleet", fleet_inputs, st / "fleet", lambda: _simulate_into(
        st / "fleet", train_specs, f.trajectories, f.seed, f.duration_s, workers, backend, address))  # fmt: skip
    if r := stopped("fleet"):
        return r
    nw = profile.new
    n_new = nw.scratch_trajectories + nw.test_trajectories
    new_inputs = {"specs": [s.to_json() for s in new_specs], "n": n_new, "seed": nw.seed, "duration": nw.duration_s}
    stage("new", new_inputs, st / "new", lambda: _simulate_into(
        st / "new", new_specs, n_new, nw.seed, nw.duration_s, workers, backend, address))  # fmt: skip
    if r := stopped("new"):
        return r

    def build_kb(variant: str, path: Path, models: bool, seed: int) -> str:

        def train_models(ds, tmp: Path) -> None:
            train_fleet_models(ds, tmp / "models", seed=seed, steps=profile.model_steps, workers=workers,
                               backend=backend, address=address)  # fmt: skip

        if path.exists():
            shutil.rmtree(path)
        kb = build_knowledge_base(
            st / "fleet", path, profile=profile.encoder, seed=seed, variant=variant,
            max_iters=profile.encoder_max_iters,
            extra_stage=train_models if models else None, beside=runs_in_workers(backend, workers),
        )  # fmt: skip
        tr = kb.manifest["encoder_training"]
        return f"separation {tr['separation']:.3f}, {tr['iterations_run']} iterations"

    # every seed its own knowledge bases (encoder and fleet models), drawn with the profile's seed + s
    seed_list = list(range(profile.seeds))
    for s in seed_list:
        sfx, kb_seed = pipeline_suffix(s), profile.kb_seed + s
        kb_inputs = {"fleet": keys["fleet"], "encoder": profile.encoder, "max_iters": profile.encoder_max_iters,
                     "seed": kb_seed, "model_steps": profile.model_steps}  # fmt: skip
        stage(f"kb{sfx}", kb_inputs, st / f"kb{sfx}",
              lambda sfx=sfx, kb_seed=kb_seed: build_kb("conditional", st / f"kb{sfx}", True, kb_seed))  # fmt: skip
        if "IV" in profile.tables:
            simple_inputs = {"fleet": keys["fleet"], "encoder": profile.encoder,
                             "max_iters": profile.encoder_max_iters, "seed": kb_seed}  # fmt: skip
            stage(f"kb-simple{sfx}", simple_inputs, st / f"kb-simple{sfx}",
                  lambda sfx=sfx, kb_seed=kb_seed: build_kb("simple", st / f"kb-simple{sfx}", False, kb_seed))  # fmt: skip
        else:
            keys[f"kb-simple{sfx}"] = ""
    if r := stopped("kb") or stopped("kb-simple"):
        return r

    def identify_all(sfx: str, path: Path) -> str:

        kb = KnowledgeBase.open(st / f"kb{sfx}")
        simple = KnowledgeBase.open(st / f"kb-simple{sfx}") if "IV" in profile.tables else None
        new = FleetDataset.open(st / "new")
        out: dict = {}
        for v in new.names:
            trans = new.first_transitions(v, nw.adapt_trajectories)
            config = new.vehicle(v).spec.configuration
            out[v] = {
                "conditional": identify(kb, trans, config, vehicle=v).to_json(),
                "unconditional": identify(kb, trans, config, unconditional=True, vehicle=v).to_json(),
            }
            if simple is not None:
                out[v]["simple"] = identify(simple, trans, config, vehicle=v).to_json()
        atomic_write_json(path, out)
        return ", ".join(f"{v}: {'/'.join(n['name'] for n in out[v]['conditional']['neighbors'])}" for v in out)

    identification: dict[int, dict] = {}  # seed -> its identify stage
    for s in seed_list:
        sfx = pipeline_suffix(s)
        ident_path = st / f"identify{sfx}.json"
        ident_inputs = {"kb": keys[f"kb{sfx}"], "kb-simple": keys[f"kb-simple{sfx}"], "new": keys["new"],
                        "n": nw.adapt_trajectories}  # fmt: skip
        stage(f"identify{sfx}", ident_inputs, ident_path, lambda sfx=sfx, path=ident_path: identify_all(sfx, path))
        identification[s] = json.loads(ident_path.read_text())
    if r := stopped("identify"):
        return r

    train_cells, adapt_cells = plan_cells(profile, seed_list, identification, keys)
    with open_backend(
        backend, workers=workers, address=address, preload=[*TORCH_PRELOAD, "kinofleet.models.kinodynamics"]
    ) as be:
        for name, cells in (("train", train_cells), ("adapt", adapt_cells)):
            todo = [c for c in cells if not cell_done(root, c)]
            key = key_of(sorted(c.key for c in cells))
            if not todo:
                keys[name] = key
                log.record(
                    name,
                    key,
                    0.0,
                    ran=False,
                    detail=f"{len(cells)} cells, {cell_seconds(root, cells):.0f} s of cell time",
                )
                emit("stage-done", {"stage": name, "status": "cached"})
            else:
                emit("stage-start", {"stage": name, "cells": len(todo)})
                t0 = time.perf_counter()
                tasks = [{"root": str(root), "cell": c.to_json()} for c in todo]
                be.map(run_cell, tasks, describe=lambda t: f"cell {t['cell']['id']}",
                       progress=lambda i, stage=name: emit("cell-done", {"stage": stage, "n": 1}))  # fmt: skip
                keys[name] = key
                cached = len(cells) - len(todo)
                log.record(name, key, time.perf_counter() - t0, ran=True,
                           detail=f"{len(todo)} cells run" + (f", {cached} cached" if cached else "")
                           + f"; {cell_seconds(root, cells):.0f} s of cell time")  # fmt: skip
                emit("stage-done", {"stage": name, "status": "ran", "wall_s": time.perf_counter() - t0})
            if r := stopped(name):
                return r

    cells = {c.id: json.loads((root / "cells" / f"{c.folder}.json").read_text()) for c in train_cells + adapt_cells}
    closed_loop = None
    if profile.closed_loop is not None:
        cl_inputs = {"train": keys["train"], "adapt": keys["adapt"], "settings": profile.to_json()["closed_loop"]}

        def drive_all() -> str:
            doc = run_closed_loop(profile.closed_loop, root, cells)
            return f"{len(doc['rows'])} drives"

        stage("closed-loop", cl_inputs, st / CLOSED_LOOP_FILE, drive_all)
        closed_loop = json.loads((st / CLOSED_LOOP_FILE).read_text())
        if r := stopped("closed-loop"):
            return r

    online = None
    if profile.online is not None:
        from kinofleet.experiments.online import RESULTS_FILE as ONLINE_FILE
        from kinofleet.experiments.online import run_online
        from kinofleet.methods.kinofleet import ADAPTATION

        budget = profile.name if profile.name in ADAPTATION else "quick"  # as the kinofleet cells' recipe
        recipe = ADAPTATION[budget].to_json()
        on_inputs = {"adapt": keys["adapt"], "settings": profile.to_json()["online"], "recipe": recipe}

        def drive_online() -> str:
            doc = run_online(profile.online, root, cells, recipe, duration=profile.new.duration_s)
            return f"{len(doc['rows'])} drives"

        stage("online", on_inputs, st / ONLINE_FILE, drive_online)
        online = json.loads((st / ONLINE_FILE).read_text())
        if r := stopped("online"):
            return r

    emit("stage-start", {"stage": "report"})
    t0 = time.perf_counter()
    total_ran = sum(t["ran_wall_s"] for t in log.timing)
    log.timing.append({"stage": "total", "status": "", "wall_s": time.perf_counter() - t_run, "detail": "this run",
                       "ran_wall_s": total_ran, "ran_at": ""})  # fmt: skip
    results = write_report(root, profile, seed_list, cells, identification, log.timing, log.data,
                           closed_loop=closed_loop, online=online)  # fmt: skip
    log.timing.pop()
    log.record("report", key_of(sorted(cells)), time.perf_counter() - t0, ran=True)
    emit("stage-done", {"stage": "report", "status": "ran"})
    return ReproduceRun(root, root / "results.md", root / "results.json", log.timing, results)
