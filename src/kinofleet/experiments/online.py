"""The online-adaptation section of ``kinofleet reproduce`` (issue 24, docs/deployment.md): a vehicle that
changes while it drives, tracked by its static model, by the same model learning online, and by a
model adapted offline on 3 trajectories of the changed vehicle (the reference).

For the section's vehicle (its kinofleet model of the beyond table, seed 0) on ``laps`` laps of one
closed path, each scenario drives three rows with the same controller:

- ``payload``: the vehicle's sprung mass is added on the deck at ``change_at`` s
  (:mod:`kinofleet.control.scenarios`); laps are counted from the loading. The reference is
  kinofleet's method (``kinofleet adapt``, the profile's recipe, configuration unknown) on 3
  trajectories of the loaded vehicle, driven through the same course and change;
- ``low-grip``: a stretch of every lap (25-60 %) with ``grip`` × the tires' friction; the
  reference is adapted on 3 trajectories of the vehicle with that grip everywhere;
- ``prior``: no change, but no data either: the fleet prior alone (kinofleet's fleet model at the
  fleet's mean condition) static and online; the reference is the vehicle's own adapted model.

Each row records the cross-track error per lap, the failure, the worst control step (planning, plus
the weight swap that may land between two steps; the wait for a learner that a faster-than-real-time
simulation outruns is not a control step) and, online, the updates (how many, their wall time
against the period: on a robot, an update slower than the period is late). The changed vehicles' trajectories
and reference models are kept under ``stages/online/``.

    >>> doc = run_online(profile.online, root, cells, recipe)                    # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from kinofleet.adapt.online import learner_from_fleet, learner_from_model
from kinofleet.control.drive import DriveConfig, drive
from kinofleet.control.mppi import MPPIConfig
from kinofleet.control.online import BackgroundUpdates, OnlineConfig
from kinofleet.control.paths import make_path
from kinofleet.control.scenarios import PAYLOAD_OFFSET, make_scenario
from kinofleet.data.dataset import FleetDataset, NewVehicle, add_vehicles, simulation_source
from kinofleet.data.files import atomic_write_json
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.experiments.profiles import OnlineSettings
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods import get as get_method
from kinofleet.methods.base import NewVehicle as MethodInput
from kinofleet.models.folders import load_folder
from kinofleet.models.predictors import predictor_for
from kinofleet.sim.mjcf import DEFAULT_GEOMETRY
from kinofleet.sim.simulator import VehicleSimulator, simulate_trajectory

RESULTS_FILE = "online.json"
REFERENCE_TRAJECTORIES = 3
DATA_SEED = 1000  # the changed vehicles' trajectories: seeds apart from every dataset of the profile
ROWS = ("static", "online", "reference")


def changed_vehicle_data(spec: VehicleSpec, scenario: str, grip: float, duration: float) -> list[np.ndarray]:
    """3 trajectories of the vehicle after the change (the payload carried; the grip everywhere)."""
    if scenario == "payload":
        sim = VehicleSimulator(spec, payload=(sprung_mass(spec), PAYLOAD_OFFSET))
    else:
        a_m, mu_f, a_s = spec.configuration
        sim = VehicleSimulator(VehicleSpec.create(spec.name, [a_m, mu_f * grip, a_s], spec.embodiment))
    return [simulate_trajectory(sim, i, seed=DATA_SEED, duration=duration).rows for i in range(REFERENCE_TRAJECTORIES)]


def sprung_mass(spec: VehicleSpec) -> float:
    """The vehicle's chassis mass (kg): the payload scenario's mass, so that it doubles."""
    return DEFAULT_GEOMETRY.chassis_mass * (spec.configuration[0] if spec.configuration else 1.0)


def adapt_kinofleet(kb: KnowledgeBase, data: Path, name: str, pretrained: Path, out: Path, recipe: dict) -> Path:
    """kinofleet's method (``recipe``, no estimate) on the first 3 trajectories of vehicle ``name`` of the
    dataset ``data``, written to ``out`` (kept: an existing model there is reused)."""
    from kinofleet.adapt.pretrained_mlp import MethodConfig
    from kinofleet.methods.kinofleet import Settings

    if not (out / "config.json").is_file():
        new = MethodInput(FleetDataset.open(data), name, REFERENCE_TRAJECTORIES, kb=kb, pretrained=pretrained)
        get_method("kinofleet").adapt(
            new, out, seed=0, settings=Settings(config=MethodConfig(**recipe), estimate=False)
        )
    return out


def adapt_to_changed(kb: KnowledgeBase, spec: VehicleSpec, scenario: str, grip: float, duration: float, *,
                     data: Path, out: Path, pretrained: Path, recipe: dict) -> Path:  # fmt: skip
    """A reference: :func:`adapt_kinofleet` on 3 trajectories of ``spec`` after the change
    (:func:`changed_vehicle_data`), kept as a dataset in ``data`` with the configuration unknown (what
    changed is not measured); ``out`` is returned (reused when it exists)."""
    name = f"{spec.name}_{scenario.replace('-', '_')}"
    if not (out / "config.json").is_file() and not (data / "fleet.json").is_file():
        rows = changed_vehicle_data(spec, scenario, grip, duration)
        add_vehicles(data, [NewVehicle(VehicleSpec.create(name, None), np.concatenate(rows), tuple(len(r) for r in rows),
                                       simulation_source(DATA_SEED, duration))])  # fmt: skip
    return adapt_kinofleet(kb, data, name, pretrained, out, recipe)


def _reference(root: Path, kb: KnowledgeBase, spec: VehicleSpec, scenario: str, settings: OnlineSettings,
               recipe: dict, duration: float) -> Path:  # fmt: skip
    """``stages/online/reference-SCENARIO``: kinofleet's method on 3 trajectories of the changed vehicle."""
    on = root / "stages" / "online"
    return adapt_to_changed(kb, spec, scenario, settings.grip, duration, data=on / f"data-{scenario}",
                            out=on / f"reference-{scenario}", pretrained=root / "models" / "kinofleet-pretrain",
                            recipe=recipe)  # fmt: skip


def model_predictor(model_dir: Path):
    """The predictor of any model folder."""
    model, meta, history = load_folder(model_dir)
    return predictor_for(model, history, meta)


def run_online(settings: OnlineSettings, root: Path, cells: dict, recipe: dict, *, duration: float,
               progress: Callable[[str], None] | None = None) -> dict:  # fmt: skip
    """Drive every scenario's three rows; write and return ``stages/online.json``. ``recipe``: kinofleet's
    adaptation recipe of the profile (the references'); ``duration``: the new vehicles' trajectory length."""
    st = root / "stages"
    kb = KnowledgeBase.open(st / "kb")
    spec = FleetDataset.open(st / "new").vehicle(settings.vehicle).spec
    own = Path(cells[f"kinofleet-3@{settings.vehicle}#s0"]["model"])
    pretrained = root / "models" / "kinofleet-pretrain"
    path = make_path(settings.path, size=settings.size)
    online = OnlineConfig(period_s=settings.period)
    rows = []
    refs: dict[str, Path] = {}

    def drive_config(seed: int) -> DriveConfig:
        return DriveConfig(speed=settings.speed, laps=settings.laps,
                           mppi=MPPIConfig(samples=settings.samples, horizon=settings.horizon, seed=seed))  # fmt: skip

    for seed in range(settings.seed, settings.seed + settings.controller_seeds):
        config = drive_config(seed)
        for scenario in settings.scenarios:
            change = None
            if scenario != "prior":
                change = make_scenario(scenario, path, at_s=settings.change_at, mass_kg=sprung_mass(spec),
                                       factor=settings.grip)  # fmt: skip
            for row in ROWS:
                if row == "reference":  # adapted once, driven with every seed
                    if scenario not in refs:
                        refs[scenario] = own if scenario == "prior" else _reference(root, kb, spec, scenario, settings,
                                                                                    recipe, duration)  # fmt: skip
                    ref = refs[scenario]
                    result, model = drive(model_predictor(ref), spec, path, config, scenario=change), str(ref)
                else:
                    learner = None  # only what the row needs: a learner loads its rehearsal data
                    if scenario == "prior":
                        learner = learner_from_fleet(kb, pretrained, seed=seed)
                    elif row == "online":
                        learner = learner_from_model(own, kb, seed=seed)
                    start = learner.initial_predictor() if scenario == "prior" else model_predictor(own)
                    model = "fleet prior" if scenario == "prior" else str(own)
                    if row == "static":
                        result = drive(start, spec, path, config, scenario=change)
                    else:
                        with BackgroundUpdates(learner, online, extended=start.extended) as up:
                            result = drive(start, spec, path, config, scenario=change, online=up)
                rows.append(_row(result.summary, scenario, row, model, seed))
                if progress is not None:
                    progress(f"{scenario} {row}" + (f" (seed {seed})" if settings.controller_seeds > 1 else ""))
    doc = {"settings": {**settings.__dict__, "scenarios": list(settings.scenarios)}, "controller": drive_config(settings.seed).to_json(),
           "online": online.to_json(), "rows": rows, "targets": targets(rows)}  # fmt: skip
    atomic_write_json(st / RESULTS_FILE, doc)
    return doc


def _row(s: dict, scenario: str, row: str, model: str, seed: int) -> dict:
    """One drive's line of the section: cross-track per complete lap, failure, control-step times, updates."""
    laps = s["laps_after_change"] if scenario == "payload" else s["laps"]
    o = s.get("online") or {}
    return {
        "scenario": scenario, "row": row, "model": model, "seed": seed, "failure": s["failure"],
        "laps": [lap["mean_abs_cross_track_m"] for lap in laps if lap["complete"]],
        "mean_abs_cross_track_m": s["mean_abs_cross_track_m"], "max_control_ms": s["max_control_ms"],
        "mean_control_ms": s["mean_control_ms"],
        # the worst step of a real-time loop: planning, plus a weight swap landing on it
        "max_step_ms": s["max_control_ms"] + (o.get("swap_ms_max") or 0.0),
        **({"updates": o["updates_swapped"], "learner_wall_s_max": o["learner_wall_s_max"], "late": o["late"],
            "swap_ms_max": o["swap_ms_max"]} if o else {}),
    }  # fmt: skip


def _lap(rows: list[dict], scenario: str, row: str, lap: int) -> float | None:
    r = next((x for x in rows if x["scenario"] == scenario and x["row"] == row), None)
    return None if r is None or r["failure"] not in (None, "timeout") or len(r["laps"]) < lap else r["laps"][lap - 1]


def _ratio(a, b):
    return None if a is None or b is None or b <= 0 else a / b


# the targets: (what, at most, at least, the measured figure of one controller seed's rows, how the
# seeds' figures combine: the median, or for the worst step the maximum)
TARGETS = (
    ("payload: online / reference, 2nd lap after the change", 1.2, None,
     lambda rs: _ratio(_lap(rs, "payload", "online", 2), _lap(rs, "payload", "reference", 2)), np.median),
    ("payload: online / static, 2nd lap after the change", 0.7, None,
     lambda rs: _ratio(_lap(rs, "payload", "online", 2), _lap(rs, "payload", "static", 2)), np.median),
    ("payload: static / reference, 2nd lap after the change (the change matters)", None, 1.5,
     lambda rs: _ratio(_lap(rs, "payload", "static", 2), _lap(rs, "payload", "reference", 2)), np.median),
    ("prior: online / reference, 3rd lap", 1.5, None,
     lambda rs: _ratio(_lap(rs, "prior", "online", 3), _lap(rs, "prior", "reference", 3)), np.median),
    ("worst control step (ms, planning + weight swap), every drive", 50.0, None,
     lambda rs: max((r["max_step_ms"] for r in rs if r.get("max_step_ms") is not None), default=None), max),
)  # fmt: skip


def targets(rows: list[dict]) -> list[dict]:
    """The issue's targets, each with its measured figure and whether it holds (None: not measured).

    With several controller seeds each figure is measured per seed (``per_seed``; None where a drive
    failed), the figure is their median (the worst step: their maximum) and ``holding`` counts the
    seeds on which it holds."""
    seeds = sorted({r.get("seed", 0) for r in rows})
    out = []
    for what, limit, at_least, measure, combine in TARGETS:

        def holds(v, limit=limit, at_least=at_least):
            return None if v is None else (v >= at_least if limit is None else v <= limit)

        per_seed = [measure([r for r in rows if r.get("seed", 0) == s]) for s in seeds]
        measured = [v for v in per_seed if v is not None]
        value = float(combine(measured)) if measured else None
        t = {"target": what, "limit": limit, "ratio": value, "holds": holds(value)}
        if at_least is not None:
            t["at_least"] = at_least
        if len(seeds) > 1:
            t.update(seeds=seeds, per_seed=per_seed, holding=sum(bool(holds(v)) for v in per_seed))
        out.append(t)
    return out


def render_online(doc: dict) -> list[str]:
    """The report's "Online adaptation" section (markdown lines)."""
    s = doc["settings"]
    lines = [
        "## Online adaptation: a vehicle that changes while it drives",
        "",
        f"{s['vehicle']}'s kinofleet model (3 trajectories, seed 0) driving {s['laps']} laps of the {s['path']} "
        f"(size {s['size']:g} m) at {s['speed']:g} m/s, MPPI {s['samples']} samples x {s['horizon']} steps, "
        f"{_seeds(s)}: static, learning online (an update every {s['period']:g} s: docs/deployment.md), and a "
        "reference adapted offline on 3 trajectories of the changed vehicle. payload: the sprung mass added at "
        f"{s['change_at']:g} s, laps counted from then; low-grip: {s['grip']:g} x the tires' friction on 25-60 % of "
        "each lap; prior: no data, the fleet prior alone (the reference: the vehicle's own adapted model). "
        "Mean |cross-track| per complete lap (m).",
        "",
        "| scenario | model | lap 1 | lap 2 | lap 3 | later laps | failure | worst control step (+ swap) "
        "| updates (slowest, late) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    n_seeds = s.get("controller_seeds", 1)
    for r in doc["rows"]:
        laps = [f"{x:.3f}" for x in r["laps"]] + ["–"] * 3
        later = " ".join(laps[3 : len(r["laps"])]) if len(r["laps"]) > 3 else "–"
        up = "–" if "updates" not in r else (f"{r['updates']} ({r['learner_wall_s_max']:.1f} s, {r['late']} late)"
                                             if r["learner_wall_s_max"] is not None else "0")  # fmt: skip
        row = r["row"] if n_seeds == 1 else f"{r['row']} (seed {r['seed']})"
        lines.append(f"| {r['scenario']} | {row} | {laps[0]} | {laps[1]} | {laps[2]} | {later} | "
                     f"{r['failure'] or 'none'} | {r['max_step_ms']:.1f} ms | {up} |")  # fmt: skip
    lines += ["", "Targets (issue 24):", ""]
    for t in doc["targets"]:
        v = "not measured" if t["ratio"] is None else f"{t['ratio']:.2f}"
        bound = f"<= {t['limit']:g}" if t.get("limit") is not None else f">= {t['at_least']:g}"
        verdict = {None: "–", True: "holds", False: "does not hold"}[t["holds"]]
        each = ""
        if "per_seed" in t:
            got = ", ".join("–" if x is None else f"{x:.2f}" for x in t["per_seed"])
            each = f"; per seed {got}: holds on {t['holding']} of {len(t['seeds'])}"
        lines.append(f"- {t['target']}: {v} (target {bound}): {verdict}{each}")
    return lines + [""]


def _seeds(s: dict) -> str:
    """``controller seed 0`` or ``controller seeds 0-2 (the targets: medians over them)``."""
    n = s.get("controller_seeds", 1)
    if n == 1:
        return f"controller seed {s['seed']}"
    return f"controller (and learner) seeds {s['seed']}-{s['seed'] + n - 1} (each target: the median over them)"
