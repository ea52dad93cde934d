"""``kinofleet reproduce``: the paper's Tables I-IV and figures, regenerated on our simulator (paper §VI, docs/protocol.md §10).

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
``report``     ``results.md``, ``results.json`` and ``figures/`` (always re-rendered: cheap)
=============  ==========================================================================

A **cell** is one method on one new vehicle with one seed (``car@new2#s0``); cells run through a
:mod:`kinofleet.backends` backend (local process pool or Ray), one torch thread each, and each
finished cell writes its model folder and ``cells/ID.json`` atomically, so an interrupted run
resumes at the first unfinished cell and a finished one re-renders at once. Every method is
scored by :func:`kinofleet.evaluate.evaluate_model` on the same windows of the same held-out test
trajectories of the new vehicle, in the training fleet's metric scales (docs/protocol.md §8). ``stages.log``
records what ran and what came from the cache; ``stages.json`` holds the keys.

    >>> run = reproduce(load_profile("quick"), "results")                     # doctest: +SKIP
    >>> run.results_md.read_text()[:60]                                       # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from kinofleet import __version__
from kinofleet.errors import KinofleetError
from kinofleet.experiments import TABLES, Profile

STAGES = ("fleet", "new", "kb", "kb-simple", "identify", "train", "adapt", "report")
ABLATIONS = ("MN", "WD", "WL", "GR")
RESULTS_FORMAT = "kinofleet-results"
RESULTS_FORMAT_VERSION = 1


def _key(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _fresh_dir(path: Path) -> Path:
    """A new empty temporary sibling of ``path`` (renamed into place when complete)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))


def _replace_dir(tmp: Path, path: Path) -> None:
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)


# --- cells ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Cell:
    """One unit of the experiment grid: a method on a new vehicle with a seed."""

    id: str  # e.g. car@new2#s0, neighbor-train3@new1, maml-pretrain
    kind: str  # neighbor | car | scratch | maml-pretrain | anycar-pretrain | maml | anycar
    vehicle: str | None
    seed: int
    params: dict = field(default_factory=dict)  # everything the cell's result depends on

    @property
    def key(self) -> str:
        return _key({"id": self.id, "kind": self.kind, "vehicle": self.vehicle, "seed": self.seed, **self.params})

    @property
    def folder(self) -> str:
        return self.id.replace("@", "_at_").replace("#", "_")

    def describe(self) -> str:
        return f"cell {self.id}"


def _test_trajectories(new, vehicle: str, profile_new: dict):
    first = profile_new["scratch_trajectories"]
    return new.transitions(vehicle, list(range(first, first + profile_new["test_trajectories"])))


def _score(model, trajs, scales, ev: dict) -> dict:
    from kinofleet.evaluate import evaluate_model

    score = evaluate_model(
        model, trajs, scales, horizon=ev["horizon"], stride=ev["stride"], min_start=ev["min_start"]
    ).to_json()
    return score


def run_cell(task: dict) -> dict:
    """Run one cell (in a worker): train/adapt what it needs, score it, write its outputs atomically.

    ``task`` = ``{"root": results folder, "cell": Cell fields}``. Returns the cell record, which is
    also written to ``ROOT/cells/ID.json``.
    """
    import torch

    from kinofleet.checkpoints import atomic_write_json
    from kinofleet.dataset import FleetDataset
    from kinofleet.knowledge_base import KnowledgeBase

    torch.set_num_threads(1)
    root = Path(task["root"])
    cell = Cell(**task["cell"])
    p = cell.params
    t0 = time.perf_counter()
    info: dict = {}
    model_dir = root / "models" / cell.folder
    tmp = _fresh_dir(model_dir)
    try:
        score = None
        if cell.kind in ("maml-pretrain", "anycar-pretrain"):
            fleet_dir = root / "stages" / "fleet"
            if cell.kind == "maml-pretrain":
                from kinofleet.baselines import maml

                rec = maml.pretrain(fleet_dir, tmp, profile=p["profile"], seed=cell.seed)
            else:
                from kinofleet.baselines import anycar

                rec = anycar.pretrain(fleet_dir, tmp, profile=p["profile"], seed=cell.seed)
            info["training"] = {k: v for k, v in rec.get("training", {}).items() if k != "curve"}
        else:
            kb = KnowledgeBase.open(root / "stages" / "kb")
            new = FleetDataset.open(root / "stages" / "new")
            test = _test_trajectories(new, cell.vehicle, p["new"])
            scales = kb.metric_scales
            if cell.kind == "neighbor":
                from kinofleet.dynamics import load_model

                model, _ = load_model(kb.model_dir(p["neighbor"]))
                shutil.rmtree(tmp)
                tmp = None
                info["model"] = str(kb.model_dir(p["neighbor"]))
            elif cell.kind == "car":
                from kinofleet.adaptation import AdaptationConfig
                from kinofleet.car import ablation_config, adapt_new_vehicle

                base = AdaptationConfig(steps=p["steps"], batch_size=p["batch"])
                config, with_mn = ablation_config(base, p.get("without"))
                encoder = p.get("encoder", "conditional")
                identify_kb = KnowledgeBase.open(root / "stages" / "kb-simple") if encoder == "simple" else None
                run = adapt_new_vehicle(
                    kb, new, cell.vehicle, trajectories=p["new"]["adapt_trajectories"], seed=cell.seed,
                    config=config, mobility_neighbors=with_mn, unconditional=encoder == "unconditional",
                    force=True, identify_kb=identify_kb,
                )  # fmt: skip
                run.model.save(tmp, record=run.record)
                model = run.model
                a = run.record["adaptation"]
                info.update(
                    neighbors=[{"name": n.name, "distance": n.distance, "weight": n.weight} for n in run.neighbors],
                    out_of_distribution=bool(run.identification and run.identification.out_of_distribution),
                    steps_run=a["steps_run"],
                    best_step=a["best_step"],
                    warm_start_from=a["warm_start_from"],
                )
            elif cell.kind == "scratch":
                from kinofleet.dynamics import load_model
                from kinofleet.fleet_models import train_vehicle
                from kinofleet.supervised import TrainConfig

                rec = train_vehicle(
                    new.root, cell.vehicle, tmp, seed=cell.seed, config=TrainConfig(steps=p["steps"]),
                    trajectories=p["new"]["scratch_trajectories"],
                )  # fmt: skip
                model, _ = load_model(tmp)
                info["training"] = {k: v for k, v in rec["training"].items() if k != "curve"}
            elif cell.kind in ("maml", "anycar"):
                n = p["trajectories"]
                trajs = new.transitions(cell.vehicle, list(range(n)))
                data = {"dataset": str(new.root), "vehicle": cell.vehicle, "trajectories": list(range(n))}
                pre = root / "models" / f"{cell.kind}-pretrain"
                if cell.kind == "maml":
                    from kinofleet.baselines import maml
                    from kinofleet.dynamics import load_model

                    rec = maml.finetune_dir(pre, trajs, tmp, seed=cell.seed, data=data)
                    model, _ = load_model(tmp)
                else:
                    from kinofleet.baselines import anycar

                    rec = anycar.finetune_dir(pre, trajs, tmp, seed=cell.seed, data=data)
                    model, _ = anycar.load_anycar(tmp)
                info["finetuning"] = {
                    k: v for k, v in (rec.get("finetuning") or rec.get("training") or {}).items() if k != "curve"
                }
            else:
                raise KinofleetError(f"unknown cell kind {cell.kind!r}")
            score = _score(model, test, scales, p["evaluation"])
        if tmp is not None:
            _replace_dir(tmp, model_dir)
            tmp = None
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    out = {
        "id": cell.id,
        "key": cell.key,
        "kind": cell.kind,
        "vehicle": cell.vehicle,
        "seed": cell.seed,
        "params": {k: v for k, v in p.items() if k not in ("new", "evaluation")},
        "score": score,
        "wall_s": time.perf_counter() - t0,
        "finished": _now(),
        "info": info,
        "model": str(model_dir) if model_dir.exists() else info.get("model"),
    }
    atomic_write_json(root / "cells" / f"{cell.folder}.json", out)
    return out


# --- the grid -----------------------------------------------------------------------------------
def plan_cells(profile: Profile, seeds: Sequence[int], identification: dict, keys: dict) -> tuple[list, list]:
    """The ``(train, adapt)`` cells the profile's tables need (``identification`` from the identify stage)."""
    common = {
        "new": {
            "adapt_trajectories": profile.new.adapt_trajectories,
            "scratch_trajectories": profile.new.scratch_trajectories,
            "test_trajectories": profile.new.test_trajectories,
        },
        "evaluation": {"horizon": profile.horizon, "stride": profile.stride, "min_start": profile.min_start},
        "upstream": {k: keys[k] for k in ("new", "kb")},
    }
    train: dict[str, Cell] = {}
    adapt: dict[str, Cell] = {}
    tables = profile.tables
    pre = {}
    if "II" in tables:
        for method, prof in (("anycar", profile.anycar), ("maml", profile.maml)):
            c = Cell(f"{method}-pretrain", f"{method}-pretrain", None, profile.kb_seed,
                     {"profile": prof, "upstream": {"fleet": keys["fleet"]}})  # fmt: skip
            train[c.id] = c
            pre[method] = c.key

    def add(cells: dict, c: Cell) -> None:
        cells.setdefault(c.id, c)

    car = {"steps": profile.adaptation_steps, "batch": profile.adaptation_batch}
    for s in seeds:
        for v in tables.get("I", ()):
            add(train, Cell(f"scratch@{v}#s{s}", "scratch", v, s, {**common, "steps": profile.scratch_steps}))
            add(adapt, Cell(f"car@{v}#s{s}", "car", v, s, {**common, **car}))
        for v in tables.get("II", ()):
            add(adapt, Cell(f"car@{v}#s{s}", "car", v, s, {**common, **car}))
            for method in ("maml", "anycar"):
                for label, n in (("3", profile.new.adapt_trajectories), ("400", profile.new.scratch_trajectories)):
                    params = {**common, "trajectories": n, "pretrain": pre[method]}
                    add(adapt, Cell(f"{method}-{label}@{v}#s{s}", method, v, s, params))
        for v in tables.get("III", ()):
            add(adapt, Cell(f"car@{v}#s{s}", "car", v, s, {**common, **car}))
            for w in ABLATIONS:
                add(adapt, Cell(f"car-wo-{w}@{v}#s{s}", "car", v, s, {**common, **car, "without": w}))
        for v in tables.get("IV", ()):
            add(adapt, Cell(f"car@{v}#s{s}", "car", v, s, {**common, **car}))
            add(adapt, Cell(f"car-unconditional@{v}#s{s}", "car", v, s, {**common, **car, "encoder": "unconditional"}))
            simple = {
                **common,
                **car,
                "encoder": "simple",
                "upstream": {**common["upstream"], "kb-simple": keys["kb-simple"]},
            }
            add(adapt, Cell(f"car-simple@{v}#s{s}", "car", v, s, simple))
    for v in tables.get("I", ()):  # neighbour models: deterministic, no seed
        for n in identification[v]["conditional"]["neighbors"]:
            add(adapt, Cell(f"neighbor-{n['name']}@{v}", "neighbor", v, 0, {**common, "neighbor": n["name"]}))
    return list(train.values()), list(adapt.values())


# --- stages -------------------------------------------------------------------------------------
class StageLog:
    """``stages.json`` (keys and timings) and ``stages.log`` (one line per stage, ran or cached)."""

    def __init__(self, root: Path, fresh: bool, profile: str) -> None:
        from kinofleet.checkpoints import read_json_or_empty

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

    def record(self, name: str, key: str, wall: float, ran: bool, detail: str = "") -> None:
        from kinofleet.checkpoints import atomic_write_json

        if ran:
            self.data[name] = {"key": key, "wall_s": wall, "finished": _now(), "detail": detail}
        atomic_write_json(
            self.path, {"format": "kinofleet-stages", "format_version": 1, "profile": self.profile, "stages": self.data}
        )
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
            f.write(f"{_now()} {name}: {state}{' (' + detail + ')' if detail else ''}\n")


@dataclass
class ReproduceRun:
    root: Path
    results_md: Path | None
    results_json: Path | None
    timing: list[dict]
    results: dict | None
    stopped_after: str | None = None


def _simulate_into(path: Path, specs, n: int, seed: int, duration: float, workers, backend, address) -> None:
    from kinofleet.dataset import add_vehicles, simulated_vehicles
    from kinofleet.simulator import simulate_fleet

    results = simulate_fleet(specs, n, seed=seed, duration=duration, workers=workers, backend=backend, address=address)
    tmp = _fresh_dir(path)
    try:
        add_vehicles(tmp, simulated_vehicles(results, seed=seed, duration=duration))
        _replace_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def reproduce(
    profile: Profile,
    out: str | Path,
    *,
    seeds: int | None = None,
    tables: Sequence[str] | None = None,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    fresh: bool = False,
    stop_after: str | None = None,
    on_event: Callable[[str, dict], None] | None = None,
) -> ReproduceRun:
    """Run (or resume) the profile's experiments into ``out``; see the module docstring.

    ``tables`` restricts the run to some of I-IV; ``seeds`` overrides the profile's seed count;
    ``stop_after`` ends the run after that stage (resumable); ``on_event(kind, data)`` receives
    ``stage-start``/``stage-done`` and ``cell-done`` events for progress display.
    """
    from kinofleet.backends import check_backend, open_backend
    from kinofleet.vehicle import fleet_specs

    check_backend(backend, workers=workers, address=address)  # before hours of stages, not at the first cell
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
            raise KinofleetError(f"--tables {','.join(tables)}: unknown table {bad[0]!r}; expected some of I,II,III,IV")
        profile = profile.restricted({t: profile.tables[t] for t in TABLES if t in tables and t in profile.tables})
        if not profile.tables:
            raise KinofleetError(f"--tables {','.join(tables)}: the profile covers none of them")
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
    (root / "stages").mkdir(exist_ok=True)
    emit = on_event or (lambda kind, data: None)
    keys: dict[str, str] = {}
    t_run = time.perf_counter()

    def stage(name: str, key_inputs: dict, output: Path | None, fn: Callable[[], str | None]) -> bool:
        key = keys[name] = _key(key_inputs)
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

    def build_kb(variant: str, path: Path, models: bool) -> str:
        from kinofleet.fleet_models import train_fleet_models
        from kinofleet.knowledge_base import build_knowledge_base

        def train_models(ds, tmp: Path) -> None:
            train_fleet_models(ds, tmp / "models", seed=profile.kb_seed, steps=profile.model_steps, workers=workers,
                               backend=backend, address=address)  # fmt: skip

        if path.exists():
            shutil.rmtree(path)
        kb = build_knowledge_base(
            st / "fleet", path, profile=profile.encoder, seed=profile.kb_seed, variant=variant,
            max_iters=profile.encoder_max_iters,
            extra_stage=train_models if models else None,
        )  # fmt: skip
        tr = kb.manifest["encoder_training"]
        return f"separation {tr['separation']:.3f}, {tr['iterations_run']} iterations"

    kb_inputs = {"fleet": keys["fleet"], "encoder": profile.encoder, "max_iters": profile.encoder_max_iters, "seed": profile.kb_seed,
                 "model_steps": profile.model_steps}  # fmt: skip
    stage("kb", kb_inputs, st / "kb", lambda: build_kb("conditional", st / "kb", True))
    if "IV" in profile.tables:
        simple_inputs = {"fleet": keys["fleet"], "encoder": profile.encoder, "max_iters": profile.encoder_max_iters,
                         "seed": profile.kb_seed}  # fmt: skip
        stage("kb-simple", simple_inputs, st / "kb-simple", lambda: build_kb("simple", st / "kb-simple", False))
    else:
        keys["kb-simple"] = ""
    if r := stopped("kb") or stopped("kb-simple"):
        return r

    ident_path = st / "identify.json"

    def identify_all() -> str:
        from kinofleet.checkpoints import atomic_write_json
        from kinofleet.dataset import FleetDataset
        from kinofleet.knowledge_base import KnowledgeBase
        from kinofleet.neighbors import identify

        kb = KnowledgeBase.open(st / "kb")
        simple = KnowledgeBase.open(st / "kb-simple") if "IV" in profile.tables else None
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
        atomic_write_json(ident_path, out)
        return ", ".join(f"{v}: {'/'.join(n['name'] for n in out[v]['conditional']['neighbors'])}" for v in out)

    ident_inputs = {"kb": keys["kb"], "kb-simple": keys["kb-simple"], "new": keys["new"],
                    "n": nw.adapt_trajectories}  # fmt: skip
    stage("identify", ident_inputs, ident_path, identify_all)
    identification = json.loads(ident_path.read_text())
    if r := stopped("identify"):
        return r

    seed_list = list(range(profile.seeds))
    train_cells, adapt_cells = plan_cells(profile, seed_list, identification, keys)
    with open_backend(backend, workers=workers, address=address, preload=["kinofleet.dynamics"]) as be:
        for name, cells in (("train", train_cells), ("adapt", adapt_cells)):
            todo = [c for c in cells if not _cell_done(root, c)]
            key = _key(sorted(c.key for c in cells))
            if not todo:
                keys[name] = key
                log.record(
                    name,
                    key,
                    0.0,
                    ran=False,
                    detail=f"{len(cells)} cells, {_cell_seconds(root, cells):.0f} s of cell time",
                )
                emit("stage-done", {"stage": name, "status": "cached"})
            else:
                emit("stage-start", {"stage": name, "cells": len(todo)})
                t0 = time.perf_counter()
                tasks = [{"root": str(root), "cell": _cell_json(c)} for c in todo]
                be.map(run_cell, tasks, describe=lambda t: f"cell {t['cell']['id']}",
                       progress=lambda i, stage=name: emit("cell-done", {"stage": stage, "n": 1}))  # fmt: skip
                keys[name] = key
                cached = len(cells) - len(todo)
                log.record(name, key, time.perf_counter() - t0, ran=True,
                           detail=f"{len(todo)} cells run" + (f", {cached} cached" if cached else "")
                           + f"; {_cell_seconds(root, cells):.0f} s of cell time")  # fmt: skip
                emit("stage-done", {"stage": name, "status": "ran", "wall_s": time.perf_counter() - t0})
            if r := stopped(name):
                return r

    from kinofleet.report import write_report

    emit("stage-start", {"stage": "report"})
    t0 = time.perf_counter()
    cells = {c.id: json.loads((root / "cells" / f"{c.folder}.json").read_text()) for c in train_cells + adapt_cells}
    total_ran = sum(t["ran_wall_s"] for t in log.timing)
    log.timing.append({"stage": "total", "status": "", "wall_s": time.perf_counter() - t_run, "detail": "this run",
                       "ran_wall_s": total_ran, "ran_at": ""})  # fmt: skip
    results = write_report(root, profile, seed_list, cells, identification, log.timing, log.data)
    log.timing.pop()
    log.record("report", _key(sorted(cells)), time.perf_counter() - t0, ran=True)
    emit("stage-done", {"stage": "report", "status": "ran"})
    return ReproduceRun(root, root / "results.md", root / "results.json", log.timing, results)


def _cell_seconds(root: Path, cells: Sequence[Cell]) -> float:
    """Total wall time of the finished cells (each on one worker): the stage's compute, whichever run did it."""
    from kinofleet.checkpoints import read_json_or_empty

    return sum(float(read_json_or_empty(root / "cells" / f"{c.folder}.json").get("wall_s", 0.0)) for c in cells)


def _cell_json(c: Cell) -> dict:
    return {"id": c.id, "kind": c.kind, "vehicle": c.vehicle, "seed": c.seed, "params": c.params}


def _cell_done(root: Path, c: Cell) -> bool:
    path = root / "cells" / f"{c.folder}.json"
    if not path.is_file():
        return False
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return rec.get("key") == c.key


def versions() -> dict:
    """Versions of what produced a result (kinofleet, Python and the numerical stack)."""
    import platform

    import mujoco
    import numpy
    import torch

    return {
        "kinofleet": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "numpy": numpy.__version__,
    }
