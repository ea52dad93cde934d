"""The cells of ``kinofleet reproduce``: one method on one new vehicle with one seed (paper §V, docs/protocol.md §10).

:func:`plan_cells` lays out the grid the profile's tables need; :func:`run_cell` runs one cell in
a worker through the method registry (:mod:`kinofleet.methods`): a ``<method>-pretrain`` cell
runs the method's fleet-wide pretraining, a ``neighbor`` cell scores a knowledge-base model as it
is, and any other cell adapts its method to the new vehicle and scores the result with
:func:`kinofleet.fleet.evaluate.evaluate_model` on the held-out test trajectories
(:func:`test_trajectories`) in the training fleet's metric scales. Each finished cell writes its
model folder and ``cells/ID.json`` atomically, so a run resumes at its first unfinished cell.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import torch

from kinofleet import methods
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import atomic_write_json, read_json_or_empty, temp_dir_for
from kinofleet.experiments.profiles import FEW_SHOT_METHODS, Profile
from kinofleet.fleet.evaluate import spread_calibration
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods import CellInputs
from kinofleet.methods.base import without_curve
from kinofleet.models.folders import load_folder
from kinofleet.models.scoring import evaluate_model

ABLATIONS = ("MN", "WD", "WL", "GR")
PRETRAIN = "-pretrain"  # suffix of a pretraining cell's kind: maml-pretrain, anycar-pretrain


def pipeline_suffix(seed: int) -> str:
    """The suffix of seed ``seed``'s own pipeline folders and ids: '' for seed 0, else ``_sN``.

    Each seed has its own knowledge base (encoder and fleet models: ``stages/kb_sN``), identification
    (``stages/identify_sN.json``) and fleet-wide pretrainings (``models/<method>-pretrain_sN``); the
    simulated data are shared. Seed 0's names are those of a one-seed run, so its caches carry over.
    """
    return "" if seed == 0 else f"_s{seed}"


def key_of(obj) -> str:
    """A short stable hash of a JSON-able object (the cache key of a stage or a cell)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def fresh_dir(path: Path) -> Path:
    """A new empty temporary sibling of ``path`` (renamed into place when complete)."""
    return temp_dir_for(path)


def replace_dir(tmp: Path, path: Path) -> None:
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)


@dataclass(frozen=True)
class Cell:
    """One unit of the experiment grid: a method on a new vehicle with a seed."""

    id: str  # e.g. car@new2#s0, neighbor-train3@new1, maml-pretrain
    kind: str  # neighbor | <method> | <method>-pretrain (scratch = the kinodynamics method)
    vehicle: str | None
    seed: int
    params: dict = field(default_factory=dict)  # everything the cell's result depends on

    @property
    def key(self) -> str:
        return key_of({"id": self.id, "kind": self.kind, "vehicle": self.vehicle, "seed": self.seed, **self.params})

    @property
    def folder(self) -> str:
        return self.id.replace("@", "_at_").replace("#", "_")

    def describe(self) -> str:
        return f"cell {self.id}"

    def to_json(self) -> dict:
        return {"id": self.id, "kind": self.kind, "vehicle": self.vehicle, "seed": self.seed, "params": self.params}


def test_trajectories(new: FleetDataset, vehicle: str, profile_new: dict, extended: bool = False):
    """The new vehicle's held-out test trajectories: the ``test_trajectories`` after its From Scratch ones."""
    first = profile_new["scratch_trajectories"]
    return new.transitions(vehicle, list(range(first, first + profile_new["test_trajectories"])), extended)


def _score(model, trajs, scales, ev: dict) -> dict:
    return evaluate_model(
        model, trajs, scales, horizon=ev["horizon"], stride=ev["stride"], min_start=ev["min_start"]
    ).to_json()


def run_cell(task: dict) -> dict:
    """Run one cell (in a worker): train/adapt what it needs, score it, write its outputs atomically.

    ``task`` = ``{"root": results folder, "cell": Cell fields}``. Returns the cell record, which is
    also written to ``ROOT/cells/ID.json``.
    """
    torch.set_num_threads(1)
    root = Path(task["root"])
    cell = Cell(**task["cell"])
    p = cell.params
    t0 = time.perf_counter()
    info: dict = {}
    model_dir = root / "models" / cell.folder
    tmp = fresh_dir(model_dir)
    try:
        score = None
        sfx = pipeline_suffix(p.get("pipeline", 0))  # the knowledge base and pretrainings of the cell's seed
        if cell.kind.endswith(PRETRAIN):
            pre = methods.get(cell.kind.removesuffix(PRETRAIN)).pretraining
            source = root / "stages" / (pre.inputs + (sfx if pre.inputs == "kb" else ""))  # the fleet is shared
            rec = pre.run(source, tmp, profile=p["profile"], seed=cell.seed)
            info["training"] = without_curve(rec.get("training"))
        else:
            kb = KnowledgeBase.open(root / "stages" / f"kb{sfx}")
            new = FleetDataset.open(root / "stages" / "new")
            if cell.kind == "neighbor":  # a knowledge-base model, scored as it is
                model = load_folder(kb.model_dir(p["neighbor"])).model
                shutil.rmtree(tmp)
                tmp = None
                info["model"] = str(kb.model_dir(p["neighbor"]))
            else:
                method = methods.get(cell.kind)
                inputs = CellInputs(kb, new, root / "stages" / f"kb-simple{sfx}", root / "models", sfx)
                target, settings = method.cell(cell.vehicle, p, inputs)
                adapted = method.adapt(target, tmp, seed=cell.seed, settings=settings)
                model = adapted.model
                info.update(adapted.summary)
            extended = bool(getattr(getattr(model, "config", None), "extended", False))  # the model's state kind
            test = test_trajectories(new, cell.vehicle, p["new"], extended)
            score = _score(model, test, kb.metric_scales, p["evaluation"])
            if tmp is not None and (cal := spread_calibration(tmp, test, **p["evaluation"], model=model)) is not None:
                score["spread"] = cal  # the predictive spread's coverage of the test positions
        if tmp is not None:
            replace_dir(tmp, model_dir)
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
        "finished": now(),
        "info": info,
        "model": str(model_dir) if model_dir.exists() else info.get("model"),
    }
    atomic_write_json(root / "cells" / f"{cell.folder}.json", out)
    return out


# --- the grid -----------------------------------------------------------------------------------
# the oracle's steps, in units of kinofleet's fleet-model pretraining budget (1000 quick, 5000 paper): at 1x
# it was not converged on the quick training fleet, at 4x it was (docs/decisions.md, "The oracle")
ORACLE_BUDGET = 4


def pipeline_params(seed: int) -> dict:
    """The parameter naming a cell's pipeline seed (whose knowledge base and pretrainings it uses);
    none for seed 0, so that its keys are those of a one-seed run."""
    return {"pipeline": seed} if seed else {}


def common_params(profile: Profile, upstream: dict, pipeline: int = 0) -> dict:
    """The parameters every cell of ``profile`` carries: its new-vehicle split, its evaluation, ``upstream``
    keys, and :func:`pipeline_params` of its seed."""
    return {
        **pipeline_params(pipeline),
        "new": {
            "adapt_trajectories": profile.new.adapt_trajectories,
            "scratch_trajectories": profile.new.scratch_trajectories,
            "test_trajectories": profile.new.test_trajectories,
        },
        "evaluation": {"horizon": profile.horizon, "stride": profile.stride, "min_start": profile.min_start},
        "upstream": upstream,
    }


def kinofleet_budget(profile: Profile) -> str:
    """The budget kinofleet's cells of ``profile`` run at: its own for quick and paper, else quick's."""
    return profile.name if profile.name in ("quick", "paper") else "quick"


def oracle_cell(profile: Profile, vehicle: str, seed: int, common: dict) -> Cell:
    """The oracle's cell: kinofleet's model class on all of the vehicle's From Scratch trajectories,
    kinofleet's recipe for :data:`ORACLE_BUDGET` × its fleet pretraining steps (a limit: trained to convergence)."""
    kf, budget = methods.get("kinofleet"), kinofleet_budget(profile)
    params = {**common, "trajectories": profile.new.scratch_trajectories,
              "steps": ORACLE_BUDGET * kf.pretraining.steps(budget), "recipe": kf.ADAPTATION[budget].to_json()}  # fmt: skip
    return Cell(f"oracle@{vehicle}#s{seed}", "oracle", vehicle, seed, params)


def plan_cells(
    profile: Profile, seeds: Sequence[int], identification: Mapping[int, dict], keys: dict
) -> tuple[list, list]:
    """The ``(train, adapt)`` cells the profile's tables need, for every seed.

    ``identification[s]``: seed ``s``'s identify stage; ``keys``: the stage keys, ``kb_sN`` and
    ``kb-simple_sN`` for seed N's own knowledge bases (:func:`pipeline_suffix`). Every seed has its own
    pretraining cells (``anycar-pretrain#s1``) and neighbour cells (``neighbor-train3@new1#s1``);
    seed 0's ids and keys are those of a one-seed run.
    """
    train: dict[str, Cell] = {}
    adapt: dict[str, Cell] = {}
    tables = profile.tables
    beyond = tables.get("beyond", ())  # beyond the paper: every few-shot method on each vehicle
    # the few-shot methods the beyond table runs (a restricted profile's, e.g. the demo's kinofleet only)
    few = set(profile.beyond_methods or FEW_SHOT_METHODS) if beyond else set()
    physical = tables.get("V", ())  # the physical experiment: CAR, its neighbours, From Scratch, kinofleet
    budget = kinofleet_budget(profile)
    # kinofleet's adaptation recipe (its profile's) and its spread rules are in its cells' key: a changed
    # recipe or rule re-runs them (a cached cell would keep the spread of the rule it ran with)
    kinofleet = methods.get("kinofleet")
    recipe = kinofleet.ADAPTATION[budget].to_json()
    spread_rules = {kind: list(rule) for kind, rule in kinofleet.SPREAD_RULES.items()}

    def add(cells: dict, c: Cell) -> None:
        cells.setdefault(c.id, c)

    car = {"steps": profile.adaptation_steps, "batch": profile.adaptation_batch}
    for s in seeds:
        sfx, tag = pipeline_suffix(s), "" if s == 0 else f"#s{s}"
        pipe = pipeline_params(s)
        common = common_params(profile, {"new": keys["new"], "kb": keys[f"kb{sfx}"]}, s)
        pre = {}  # this seed's pretraining cells' keys
        for method, prof in (("anycar", profile.anycar), ("maml", profile.maml)):
            if "II" in tables or method in few or physical:
                c = Cell(f"{method}-pretrain{tag}", f"{method}-pretrain", None, profile.kb_seed + s,
                         {"profile": prof, "upstream": {"fleet": keys["fleet"]}, **pipe})  # fmt: skip
                train[c.id] = c
                pre[method] = c.key
        # kinofleet's fleet models, from the knowledge base (its fleet and embeddings)
        if "kinofleet" in few or physical:
            steps = kinofleet.pretraining.steps(budget)  # in the key: a changed budget re-runs the cell
            c = Cell(f"kinofleet-pretrain{tag}", "kinofleet-pretrain", None, profile.kb_seed + s,
                     {"profile": budget, "steps": steps, "upstream": {"kb": keys[f"kb{sfx}"]}, **pipe})  # fmt: skip
            train[c.id] = c
            pre["kinofleet"] = c.key
        for v in tables.get("I", ()):
            add(train, Cell(f"scratch@{v}#s{s}", "scratch", v, s, {**common, "steps": profile.scratch_steps}))
            add(adapt, Cell(f"car@{v}#s{s}", "car", v, s, {**common, **car}))
        for v in tables.get("II", ()):
            add(adapt, Cell(f"car@{v}#s{s}", "car", v, s, {**common, **car}))
            for method in ("maml", "anycar"):
                for label, n in (("3", profile.new.adapt_trajectories), ("400", profile.new.scratch_trajectories)):
                    params = {**common, "trajectories": n, "pretrain": pre[method]}
                    add(adapt, Cell(f"{method}-{label}@{v}#s{s}", method, v, s, params))
        # beyond: its references (From Scratch; the neighbours below) and the methods in `few`; Table V: the
        # same rows with every method (Table I's rows with kinofleet's, every few-shot baseline's, the oracle's)
        for v, which in [*((v, few) for v in beyond), *((v, set(FEW_SHOT_METHODS)) for v in physical)]:
            add(train, Cell(f"scratch@{v}#s{s}", "scratch", v, s, {**common, "steps": profile.scratch_steps}))
            if "car" in which:
                add(adapt, Cell(f"car@{v}#s{s}", "car", v, s, {**common, **car}))
            n3 = profile.new.adapt_trajectories
            for method in ("maml", "anycar"):
                if method in which:
                    params = {**common, "trajectories": n3, "pretrain": pre[method]}
                    add(adapt, Cell(f"{method}-3@{v}#s{s}", method, v, s, params))
            if "bicycle" in which:
                add(adapt, Cell(f"bicycle-3@{v}#s{s}", "bicycle", v, s, {**common, "trajectories": n3}))
            if "kinofleet" in which:
                params = {**common, "trajectories": n3, "pretrain": pre["kinofleet"], "recipe": recipe,
                          "spread_rules": spread_rules}  # fmt: skip
                add(adapt, Cell(f"kinofleet-3@{v}#s{s}", "kinofleet", v, s, params))
            if "oracle" in which:
                add(train, oracle_cell(profile, v, s, common))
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
                "upstream": {**common["upstream"], "kb-simple": keys[f"kb-simple{sfx}"]},
            }
            add(adapt, Cell(f"car-simple@{v}#s{s}", "car", v, s, simple))
        for v in dict.fromkeys((*tables.get("I", ()), *beyond, *physical)):  # neighbour models: as they are
            for n in identification[s][v]["conditional"]["neighbors"]:
                params = {**common, "neighbor": n["name"]}
                add(adapt, Cell(f"neighbor-{n['name']}@{v}{tag}", "neighbor", v, s, params))
    return list(train.values()), list(adapt.values())


def cell_seconds(root: Path, cells: Sequence[Cell]) -> float:
    """Total wall time of the finished cells (each on one worker): the stage's compute, whichever run did it."""
    return sum(float(read_json_or_empty(root / "cells" / f"{c.folder}.json").get("wall_s", 0.0)) for c in cells)


def cell_done(root: Path, c: Cell) -> bool:
    """``cells/ID.json`` holds a finished record of this cell (same key)."""
    path = root / "cells" / f"{c.folder}.json"
    if not path.is_file():
        return False
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return rec.get("key") == c.key
