"""Model study (issue 13): which kinodynamics model class is most accurate from a few trajectories.

``python -m benchmarks.model_study --profile tiny|quick|paper --seeds 0 [1 2] --out DIR``

Every class is scored by :func:`kinofleet.fleet.evaluate.evaluate_model` on the same windows (from
transition ``min_start`` = 100, so history models have their history; stride of the profile), in
the training fleet's metric scales (docs/protocol.md §8), for:

- **new vehicles** (the paper's ``[3.0, 0.75, 1.6]``, ``[0.6, 0.7, 0.8]``, ``[0.6, 0.75, 1.2]``):
  the first N trajectories as data (N of the profile's ``amounts``), scored on the test trajectories
  after the largest N;
- **leave-one-vehicle-out** on the training fleet: a training vehicle held out, its first 3
  trajectories as the data, its last ``lovo_test`` trajectories as the score; fleet-wide models are
  pre-trained without it.

Per-vehicle classes are trained From Scratch on the N trajectories (a seeded 10 % of them, at least
one, held out for early stopping — the split of ``kinofleet.models.kinodynamics.train_vehicle``, the same for
every class); fleet-wide classes (conditioned MLP, AnyCar) are pre-trained on the fleet and
fine-tuned on the same split (with fleet rehearsal); their N = 0 row is the pre-trained model alone.
The data are simulated into ``DIR/data`` (reused when present), each cell's score is cached in
``DIR/cells`` (a rerun only runs what is missing), and ``DIR/results.md`` + ``DIR/model-study.png``
are written at the end. One torch thread (docs/protocol.md §6).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from kinofleet.adapt.history_mlp import MLPTrainConfig, finetune_history_mlp, train_history_mlp
from kinofleet.baselines import anycar
from kinofleet.data.dataset import FleetDataset, add_vehicles, simulated_vehicles
from kinofleet.data.files import atomic_write_json
from kinofleet.data.vehicle import CONFIG_RANGES, PAPER_NEW, PAPER_TRAIN, VehicleSpec
from kinofleet.data.windows import split_trajectories
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.fleet.vehicle_models import TrainConfig, train_model
from kinofleet.models.history_mlp import HistoryMLPConfig, load_history_mlp
from kinofleet.models.kinodynamics import KinodynamicsConfig
from kinofleet.sim.simulator import simulate_fleet
from kinofleet.training import vehicle_seed


# --- model classes ------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelClass:
    """One line of the study: how a model of this class is built for a vehicle."""

    name: str
    label: str
    kind: str  # "paper" (KinodynamicsModel), "mlp" (HistoryMLP per vehicle), "fleet-mlp", "anycar"
    extended: bool = True
    hidden: tuple[int, ...] = ()
    history: int = 0
    condition: bool = False  # fleet-mlp: conditioned on the vehicle's configuration

    @property
    def fleet_wide(self) -> bool:
        return self.kind in ("fleet-mlp", "anycar")


CLASSES: tuple[ModelClass, ...] = (
    ModelClass("paper-mlp", "paper MLP, paper state", "paper", extended=False),
    ModelClass("paper-mlp-ext", "paper MLP, extended state", "paper"),
    ModelClass("mlp64", "MLP 2x64, ext", "mlp", hidden=(64, 64)),
    ModelClass("mlp256-paper", "MLP 2x256, paper state", "mlp", extended=False, hidden=(256, 256)),
    ModelClass("mlp256", "MLP 2x256, ext", "mlp", hidden=(256, 256)),
    ModelClass("mlp256-k2", "MLP 2x256, ext, K=2", "mlp", hidden=(256, 256), history=2),
    ModelClass("mlp256-k4", "MLP 2x256, ext, K=4", "mlp", hidden=(256, 256), history=4),
    ModelClass("mlp256-k8", "MLP 2x256, ext, K=8", "mlp", hidden=(256, 256), history=8),
    ModelClass("fleet-mlp256", "fleet MLP 2x256, ext (no conditioning) + fine-tune", "fleet-mlp", hidden=(256, 256)),
    ModelClass(
        "fleet-mlp256-config",
        "fleet MLP 2x256, ext, conditioned on configuration + fine-tune",
        "fleet-mlp",
        hidden=(256, 256),
        condition=True,
    ),  # fmt: skip
    ModelClass("anycar", "AnyCar (reference) + fine-tune", "anycar", extended=False),
)
BY_NAME = {c.name: c for c in CLASSES}


# --- profiles -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class StudyProfile:
    """Sizes and budgets of one study run."""

    name: str
    fleet: tuple[VehicleSpec, ...]
    fleet_trajectories: int  # per training vehicle
    new: tuple[VehicleSpec, ...]
    amounts: tuple[int, ...]  # N: trajectories of each new vehicle
    test_trajectories: int  # after the largest N
    lovo: tuple[str, ...]  # held-out training vehicles
    lovo_new: int  # first trajectories of a held-out vehicle used as data
    lovo_test: int  # last trajectories of a held-out vehicle scored
    duration_s: float
    fleet_seed: int
    new_seed: int
    paper_train: TrainConfig  # paper MLP From Scratch
    mlp_train: MLPTrainConfig  # HistoryMLP From Scratch
    fleet_train: MLPTrainConfig  # fleet-wide HistoryMLP pre-training
    fleet_val_fraction: float  # of each vehicle's trajectories held out in pre-training
    finetune: MLPTrainConfig  # fleet-wide HistoryMLP fine-tuning (with rehearsal)
    anycar: anycar.AnyCarConfig
    stride: int
    min_start: int
    horizon: int = 16
    classes: tuple[str, ...] = field(default_factory=lambda: tuple(c.name for c in CLASSES))


def _profiles() -> dict[str, StudyProfile]:
    quick_anycar = anycar.PROFILES["quick"]
    tiny = StudyProfile(
        name="tiny", fleet=(PAPER_TRAIN[0], PAPER_TRAIN[7]), fleet_trajectories=3, new=PAPER_NEW[1:2],
        amounts=(1, 2), test_trajectories=1, lovo=(PAPER_TRAIN[7].name,), lovo_new=1, lovo_test=1, duration_s=6.0,
        fleet_seed=0, new_seed=1, paper_train=TrainConfig(steps=6, batch_size=32, eval_every=3),
        mlp_train=MLPTrainConfig(steps=6, batch_size=32, eval_every=3, val_windows=64),
        fleet_train=MLPTrainConfig(steps=6, batch_size=32, eval_every=3, val_windows=64), fleet_val_fraction=0.3,
        finetune=MLPTrainConfig(steps=4, batch_size=32, lr=3e-4, eval_every=2, rehearsal_share=0.5, val_windows=64),
        anycar=quick_anycar.replace(
            steps=6, batch_size=16, warmup_steps=2, eval_every=3, val_fraction=0.3, finetune_steps=4,
            finetune_batch_size=16, finetune_eval_every=2, val_windows=64, finetune_val_windows=64,
        ),
        stride=8, min_start=20,
    )  # fmt: skip
    quick = StudyProfile(
        name="quick", fleet=PAPER_TRAIN, fleet_trajectories=10, new=PAPER_NEW, amounts=(3, 10, 40),
        test_trajectories=8, lovo=("train8",), lovo_new=3, lovo_test=4, duration_s=20.0, fleet_seed=0, new_seed=1,
        paper_train=TrainConfig(steps=400),  # the quick reproduce profile's From Scratch budget
        mlp_train=MLPTrainConfig(steps=400, eval_every=50, patience=3),
        fleet_train=MLPTrainConfig(steps=800, eval_every=100, patience=3), fleet_val_fraction=0.1,
        finetune=MLPTrainConfig(steps=200, lr=3e-4, eval_every=25, patience=3, rehearsal_share=0.5),
        anycar=quick_anycar, stride=4, min_start=100,
    )  # fmt: skip
    paper = StudyProfile(
        name="paper", fleet=PAPER_TRAIN, fleet_trajectories=400, new=PAPER_NEW, amounts=(3, 10, 40, 400),
        test_trajectories=40, lovo=tuple(v.name for v in PAPER_TRAIN), lovo_new=3, lovo_test=40, duration_s=20.0,
        fleet_seed=0, new_seed=1, paper_train=TrainConfig(steps=3000),
        mlp_train=MLPTrainConfig(steps=3000, eval_every=100, patience=10),
        fleet_train=MLPTrainConfig(steps=10000, eval_every=250, patience=10), fleet_val_fraction=0.02,
        finetune=MLPTrainConfig(steps=1000, lr=3e-4, eval_every=50, patience=6, rehearsal_share=0.5),
        anycar=anycar.PROFILES["paper"], stride=1, min_start=100,
    )  # fmt: skip
    return {p.name: p for p in (tiny, quick, paper)}


PROFILES = _profiles()


# --- data ---------------------------------------------------------------------------------------
def _dataset(root: Path, specs: Sequence[VehicleSpec], n: int, seed: int, duration: float) -> FleetDataset:
    """The simulated dataset at ``root`` (simulated now unless a matching one is there)."""
    if (root / "fleet.json").is_file():
        ds = FleetDataset.open(root)
        for s in specs:
            e = ds.vehicle(s.name)
            src = ds.meta["vehicles"][ds.names.index(s.name)]["source"]
            ok = (
                e.trajectories >= n and list(e.spec.configuration) == list(s.configuration)
                and src.get("seed") == seed and src.get("duration_s") == duration
            )  # fmt: skip
            if not ok:
                raise SystemExit(f"{root}: vehicle {s.name} is not the study's data; use a fresh --out folder")
        return ds
    print(f"simulating {len(specs)} vehicles x {n} trajectories into {root}", flush=True)
    results = simulate_fleet(list(specs), n, seed=seed, duration=duration, workers=1)
    return add_vehicles(root, simulated_vehicles(results, seed=seed, duration=duration))


@dataclass
class Data:
    profile: StudyProfile
    fleet: FleetDataset
    new: FleetDataset
    _cache: dict = field(default_factory=dict)

    @property
    def scales(self) -> np.ndarray:
        return self.fleet.metric_scales

    def trajs(self, which: str, name: str, extended: bool, indices: Sequence[int]):
        key = (which, name, extended)
        if key not in self._cache:
            ds = self.fleet if which == "fleet" else self.new
            self._cache[key] = ds.transitions(name, extended=extended)
        return [self._cache[key][i] for i in indices]

    def config(self, name: str) -> np.ndarray:
        for ds in (self.fleet, self.new):
            if name in ds.names:
                return np.asarray(ds.vehicle(name).spec.configuration, dtype=np.float64)
        raise KeyError(name)


def open_data(profile: StudyProfile, out: Path) -> Data:
    p = profile
    fleet = _dataset(out / "data" / "fleet", p.fleet, p.fleet_trajectories, p.fleet_seed, p.duration_s)
    new_n = max(p.amounts) + p.test_trajectories
    new = _dataset(out / "data" / "new", p.new, new_n, p.new_seed, p.duration_s)
    return Data(p, fleet, new)


# --- cells --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """Whose data: a new vehicle (``lovo`` False) or a held-out training vehicle."""

    vehicle: str
    lovo: bool
    n: int  # trajectories of data (0: a fleet-wide model's pre-training alone)

    @property
    def label(self) -> str:
        return f"{'lovo:' if self.lovo else ''}{self.vehicle}:{self.n}"


def _data_indices(data: Data, case: Case) -> tuple[list[int], list[int]]:
    """(data trajectories, test trajectories) of a case."""
    p = data.profile
    if case.lovo:
        total = data.fleet.vehicle(case.vehicle).trajectories
        return list(range(case.n)), list(range(total - p.lovo_test, total))
    first = max(p.amounts)
    return list(range(case.n)), list(range(first, first + p.test_trajectories))


def _split(data_idx: list[int], case: Case, seed: int) -> tuple[list[int], list[int]]:
    """Seeded train/validation split of the data trajectories, the same for every class."""
    rng = np.random.default_rng(vehicle_seed(seed, f"{case.vehicle}:{case.n}:{case.lovo}"))
    tr, val = split_trajectories(len(data_idx), 0.1, rng)
    return [data_idx[i] for i in tr], [data_idx[i] for i in val]


def _fleet_names(data: Data, exclude: str | None) -> list[str]:
    return [n for n in data.fleet.names if n != exclude]


def _fleet_split(data: Data, names: list[str], extended: bool, seed: int, val_fraction: float):
    """Pre-training trajectories: per vehicle a seeded validation share; returns train/val lists and names."""
    tr, val, tr_names, val_names = [], [], [], []
    for name in names:
        n = data.fleet.vehicle(name).trajectories
        a, b = split_trajectories(n, val_fraction, np.random.default_rng(vehicle_seed(seed, name)))
        tr += data.trajs("fleet", name, extended, a)
        val += data.trajs("fleet", name, extended, b)
        tr_names += [name] * len(a)
        val_names += [name] * len(b)
    return tr, val, tr_names, val_names


def pretrained(data: Data, cls: ModelClass, exclude: str | None, seed: int, out: Path):
    """The fleet-wide model of ``cls`` pre-trained without ``exclude`` (cached under ``out/models``)."""
    p = data.profile
    folder = out / "models" / f"{cls.name}-without-{exclude or 'none'}-s{seed}"
    names = _fleet_names(data, exclude)
    if cls.kind == "anycar":
        if not (folder / "config.json").is_file():
            anycar.pretrain(data.fleet.root, folder, seed=seed, vehicles=names, config=p.anycar)
        model, meta = anycar.load_anycar(folder)
        return model, meta
    if not (folder / "config.json").is_file():
        tr, val, trn, valn = _fleet_split(data, names, cls.extended, seed, p.fleet_val_fraction)
        cfg = HistoryMLPConfig(
            state_dim=5 if cls.extended else 4, hidden=cls.hidden, history=cls.history,
            condition_dim=3 if cls.condition else 0,
            condition_names=tuple(CONFIG_RANGES) if cls.condition else (),
        )  # fmt: skip
        conds = (lambda ns: [data.config(n) for n in ns]) if cls.condition else (lambda ns: None)
        result = train_history_mlp(
            tr,
            val,
            seed=seed,
            model_config=cfg,
            config=p.fleet_train,
            conditions=conds(trn),
            val_conditions=conds(valn),
        )
        result.model.save(folder, record={**result.record, "vehicles": names})
    return load_history_mlp(folder)


def run_cell(data: Data, cls: ModelClass, case: Case, seed: int, out: Path) -> dict:
    """Train/fine-tune the model of one (class, case, seed) and score it."""
    p = data.profile
    t0 = time.perf_counter()
    which = "fleet" if case.lovo else "new"
    data_idx, test_idx = _data_indices(data, case)
    test = data.trajs(which, case.vehicle, cls.extended, test_idx)
    tr_idx, val_idx = _split(data_idx, case, seed)
    train = data.trajs(which, case.vehicle, cls.extended, tr_idx)
    val = data.trajs(which, case.vehicle, cls.extended, val_idx)
    info: dict = {"train_trajectories": tr_idx, "val_trajectories": val_idx, "test_trajectories": test_idx}
    if cls.kind == "paper":
        result = train_model(
            train, val, seed=seed, config=p.paper_train, model_config=KinodynamicsConfig.for_state(cls.extended)
        )
        model = result.model
        info["steps_run"] = result.record["training"]["steps_run"]
    elif cls.kind == "mlp":
        cfg = HistoryMLPConfig(state_dim=5 if cls.extended else 4, hidden=cls.hidden, history=cls.history)
        result = train_history_mlp(train, val, seed=seed, model_config=cfg, config=p.mlp_train)
        model = result.model
        info["steps_run"] = result.record["training"]["steps_run"]
    else:
        base, pre_meta = pretrained(data, cls, case.vehicle if case.lovo else None, seed, out)
        names = _fleet_names(data, case.vehicle if case.lovo else None)
        if cls.kind == "anycar":
            if case.n == 0:
                model = base
            else:
                split = pre_meta["data"]["split"]  # rehearsal: the pre-training trajectories
                rehearsal = [t for name in names for t in data.trajs("fleet", name, False, split[name]["train"])]
                model, rec = anycar.finetune(
                    base, data.trajs(which, case.vehicle, False, data_idx), rehearsal, seed=seed
                )
                info["steps_run"] = rec["steps_run"]
        else:
            cond = data.config(case.vehicle) if cls.condition else None
            if case.n == 0:
                model = base.with_condition(cond) if cls.condition else base
            else:
                reh, _, reh_names, _ = _fleet_split(data, names, cls.extended, seed, p.fleet_val_fraction)
                model, rec = finetune_history_mlp(
                    base, train, val, seed=seed, config=p.finetune, condition=cond, rehearsal=reh,
                    rehearsal_conditions=[data.config(n) for n in reh_names] if cls.condition else None,
                )  # fmt: skip
                info["steps_run"] = rec["steps_run"]
    score = evaluate_model(model, test, data.scales, horizon=p.horizon, stride=p.stride, min_start=p.min_start)
    return {
        "class": cls.name, "vehicle": case.vehicle, "lovo": case.lovo, "n": case.n, "seed": seed,
        "score": score.to_json(), "wall_s": time.perf_counter() - t0, "info": info,
    }  # fmt: skip


def plan(profile: StudyProfile, classes: Sequence[ModelClass]) -> list[tuple[ModelClass, Case]]:
    """Every (class, case) of a seed, fewest trajectories first (LOVO with them), then the largest N,
    then the others: a run stopped early has the few-shot cells of every class."""
    cases = [Case(name, True, n) for name in profile.lovo for n in (0, profile.lovo_new)]
    cases += [Case(v.name, False, n) for n in (0,) + profile.amounts for v in profile.new]
    order = [0, profile.lovo_new, profile.amounts[0], profile.amounts[-1], *profile.amounts[1:-1]]
    rank = {n: i for i, n in reversed(list(enumerate(order)))}
    cases.sort(key=lambda c: rank[c.n])
    return [(cls, c) for c in cases for cls in classes if c.n > 0 or cls.fleet_wide]


def _cell_path(out: Path, profile: StudyProfile, cls: ModelClass, case: Case, seed: int) -> Path:
    key = json.dumps({"profile": _profile_json(profile), "class": asdict(cls), "seed": seed}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:10]
    return out / "cells" / f"{cls.name}-{'lovo-' if case.lovo else ''}{case.vehicle}-n{case.n}-s{seed}-{digest}.json"


def _profile_json(profile: StudyProfile) -> dict:
    d = asdict(profile)
    d.pop("classes")
    return json.loads(json.dumps(d, default=str))


# --- report -------------------------------------------------------------------------------------
METRICS = (("rollout_mse", "rollout MSE (6-D)"), ("rollout_mse_5d", "rollout MSE (5-D, no dz)"),
           ("horizon_position_error_m", "position error at 16 steps (m)"))  # fmt: skip


def _agg(cells: list[dict], metric: str) -> tuple[float, float] | None:
    """Mean over vehicles per seed, then mean and std over seeds."""
    if not cells:
        return None
    seeds = sorted({c["seed"] for c in cells})
    per_seed = [np.mean([c["score"][metric] for c in cells if c["seed"] == s]) for s in seeds]
    return float(np.mean(per_seed)), float(np.std(per_seed))


def _fmt(v: tuple[float, float] | None, seeds: int, cells: int = 0, expected: int = 0) -> str:
    """``mean`` (± std over seeds); ``(k/n)`` when only k of the n vehicle-seed cells were run."""
    if v is None:
        return "—"
    text = f"{v[0]:.3f} ± {v[1]:.3f}" if seeds > 1 else f"{v[0]:.3f}"
    return text + (f" ({cells}/{expected})" if cells < expected else "")


def report(results: list[dict], profile: StudyProfile, classes: Sequence[ModelClass], seeds: Sequence[int],
           command: str, wall_s: float) -> str:  # fmt: skip
    cols = [("new", n) for n in ((0,) + profile.amounts)] + [("lovo", profile.lovo_new)]
    head = [f"N = {n}" for _, n in cols[:-1]] + [f"LOVO ({profile.lovo_new})"]
    lines = [
        f"# Model study ({profile.name} profile)",
        "",
        f"Command: `{command}`",
        "",
        f"Seeds: {', '.join(map(str, seeds))} ({len(seeds)}; {'mean ± std over seeds' if len(seeds) > 1 else 'one seed, no spread'}). "
        f"New vehicles: {', '.join(f'{v.name} {list(v.configuration)}' for v in profile.new)}, "
        f"first N trajectories as data, scored on {profile.test_trajectories} test trajectories each "
        f"(mean over the {len(profile.new)} vehicles). LOVO: training vehicle(s) {', '.join(profile.lovo)} held out "
        f"(fleet-wide models pre-trained without it), its first {profile.lovo_new} trajectories as data, its last "
        f"{profile.lovo_test} scored. Fleet: {len(profile.fleet)} vehicles x {profile.fleet_trajectories} trajectories "
        f"of {profile.duration_s:g} s. Windows of {profile.horizon} steps from transition {profile.min_start}, stride "
        f"{profile.stride}, in the training fleet's metric scales (docs/protocol.md §8). N = 0: a fleet-wide model's "
        f"pre-training alone. Wall time of the cells: {sum(r['wall_s'] for r in results) / 60:.1f} min, one thread, on a "
        f"shared 2-core machine (not a timing).",
        "",
    ]
    for metric, title in METRICS:
        lines += [f"## {title}", "", "| model class | " + " | ".join(head) + " |", "|---" * (len(cols) + 1) + "|"]
        for cls in classes:
            row = []
            for kind, n in cols:
                sel = [r for r in results if r["class"] == cls.name and r["n"] == n and r["lovo"] == (kind == "lovo")]
                expected = len(seeds) * (len(profile.lovo) if kind == "lovo" else len(profile.new))
                row.append(_fmt(_agg(sel, metric), len(seeds), len(sel), expected))
            lines.append(f"| {cls.label} | " + " | ".join(row) + " |")
        lines.append("")
    amounts = (0,) + profile.amounts
    lines += ["## Per vehicle: 5-D MSE / position error (m)", "",
              "| model class | vehicle | " + " | ".join(f"N = {n}" for n in amounts) + " |",
              "|---|---|" + "---|" * len(amounts)]  # fmt: skip
    cases = [(v.name, False, amounts) for v in profile.new] + [(v, True, (0, profile.lovo_new)) for v in profile.lovo]
    for cls in classes:
        for name, lovo, ns in cases:
            row = []
            for n in amounts:
                sel = [r for r in results if r["class"] == cls.name and r["vehicle"] == name and r["lovo"] == lovo
                       and r["n"] == n and n in ns]  # fmt: skip
                a, b = _agg(sel, "rollout_mse_5d"), _agg(sel, "horizon_position_error_m")
                row.append("—" if a is None else f"{a[0]:.3f} / {b[0]:.2f}")
            lines.append(f"| {cls.label} | {'LOVO ' if lovo else ''}{name} | " + " | ".join(row) + " |")
    lines += ["", "`(k/n)`: only k of the n vehicle cells of that column were run (the mean is over those).",
              "Figure: `model-study.png` (error against number of trajectories, one line per class; points with "
              "every vehicle only).", ""]  # fmt: skip
    return "\n".join(lines)


def figure(results: list[dict], profile: StudyProfile, classes: Sequence[ModelClass], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_seeds = len({r["seed"] for r in results})
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4))
    for ax, (metric, title) in zip(axes, METRICS):
        for i, cls in enumerate(classes):
            xs, ys = [], []
            for n in profile.amounts:
                sel = [r for r in results if r["class"] == cls.name and r["n"] == n and not r["lovo"]]
                v = _agg(sel, metric)
                if v is not None and len({(r["vehicle"], r["seed"]) for r in sel}) == len(profile.new) * n_seeds:
                    xs.append(n)
                    ys.append(v[0])
            style = "--" if cls.fleet_wide else "-"
            ax.plot(xs, ys, style, marker="o", label=cls.label, color=plt.cm.tab10(i % 10))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(list(profile.amounts), [str(n) for n in profile.amounts])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("trajectories of the new vehicle")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"Model study, {profile.name} profile: mean over the new vehicles (dashed: fleet-wide, fine-tuned)")
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- entry point --------------------------------------------------------------------------------
def run_study(profile: StudyProfile, seeds: Sequence[int], out: Path, classes: Sequence[ModelClass],
              command: str, log=print, report_only: bool = False, only_n: Sequence[int] | None = None,
              reverse: bool = False) -> list[dict]:  # fmt: skip
    """Run every missing cell (or none, ``report_only``; or those of ``only_n`` trajectories), then write
    results.json, results.md and the figure."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    torch.set_num_threads(1)
    data = None if report_only else open_data(profile, out)
    cells = plan(profile, classes)
    results, missing = [], 0
    for seed in seeds:
        for i, (cls, case) in (reversed if reverse else iter)(list(enumerate(cells))):
            path = _cell_path(out, profile, cls, case, seed)
            if path.is_file():
                results.append(json.loads(path.read_text()))
                continue
            if report_only or (only_n is not None and case.n not in only_n):
                missing += 1
                continue
            rec = run_cell(data, cls, case, seed, out)
            atomic_write_json(path, rec)
            results.append(rec)
            s = rec["score"]
            log(f"[{i + 1}/{len(cells)} seed {seed}] {cls.name} {case.label}: mse {s['rollout_mse']:.3f} "
                f"5d {s['rollout_mse_5d']:.3f} pos {s['horizon_position_error_m']:.2f} m ({rec['wall_s']:.0f} s)")  # fmt: skip
    wall = time.perf_counter() - t0
    atomic_write_json(out / "results.json", {"profile": _profile_json(profile), "seeds": list(seeds), "cells": results})
    md = report(results, profile, classes, seeds, command, wall)
    if missing:
        md += f"\n{missing} of {len(cells) * len(seeds)} cells were not run (shown as —).\n"
    (out / "results.md").write_text(md)
    figure(results, profile, classes, out / "model-study.png")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.model_study", description=__doc__.split("\n")[0])
    ap.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--classes", nargs="+", choices=[c.name for c in CLASSES], default=None,
                    help="model classes to run (default: all)")  # fmt: skip
    ap.add_argument("--report-only", action="store_true", help="write the report from the cells already run")
    ap.add_argument("--only-n", type=int, nargs="+", default=None,
                    help="run only the cells of these trajectory counts (e.g. a second process for N = 10)")  # fmt: skip
    ap.add_argument(
        "--reverse", action="store_true", help="run the cells last first (a second process meets the first)"
    )
    args = ap.parse_args(argv)
    profile = PROFILES[args.profile]
    classes = [BY_NAME[c] for c in (args.classes or profile.classes)]
    command = "python -m benchmarks.model_study " + " ".join(sys.argv[1:] if argv is None else argv)
    run_study(profile, args.seeds, args.out, classes, command, log=lambda m: print(m, flush=True),
              report_only=args.report_only, only_n=args.only_n, reverse=args.reverse)  # fmt: skip
    print(f"wrote {args.out / 'results.md'} and {args.out / 'model-study.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
