"""``kinofleet export onnx`` and ``kinofleet drive``: a model out to a robot, and driven in closed loop."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from kinofleet.cli.common import app, console, step_progress, user_errors
from kinofleet.cli.data import export_app
from kinofleet.control.config import PATHS
from kinofleet.data.vehicle import parse_vehicle_arg
from kinofleet.errors import KinofleetError

# The library modules that load torch, mujoco or onnx are imported inside the commands (fast --help).


@export_app.command("onnx")
def export_onnx_cmd(
    model_dir: Annotated[
        Path, typer.Argument(help="Model folder of any method (kinofleet train, adapt, baseline, ...).")
    ],
    out: Annotated[Path, typer.Option("--out", help="FILE.onnx to write; the sidecar FILE.json is written beside it.")],
    seed: Annotated[int, typer.Option(help="Seed of the random check batch.", min=0)] = 0,
) -> None:
    """Export a model as a single-file ONNX graph (normalisation folded in) and a JSON sidecar; checks
    onnxruntime against PyTorch (within 1e-5) before writing (docs/deployment.md)."""
    from kinofleet.control.onnx_export import export_onnx

    with user_errors():
        t0 = time.perf_counter()
        sc = export_onnx(model_dir, out, seed=seed)
        table = Table(title=f"{out}: {sc.source['model_class']} exported in {time.perf_counter() - t0:.1f} s")
        for col in ("input", "shape", "features"):
            table.add_column(col)
        for spec in (*sc.inputs, sc.output):
            table.add_row(spec.name, "×".join(str(d) for d in spec.shape), ", ".join(spec.features))
        console.print(table)
        console.print(
            f"kind {sc.kind}, state {sc.state_kind}, history {sc.history}, {sc.rate_hz:g} Hz; "
            f"onnxruntime vs PyTorch max |error| {sc.check['max_abs_error']:.2g} on {sc.check['batch']} random inputs; "
            f"sidecar {out.with_suffix('.json')}"
        )


@app.command("drive")
def drive_cmd(
    model: Annotated[Path, typer.Argument(help="Model folder of any method, or an exported FILE.onnx.")],
    vehicle: Annotated[str, typer.Option("--vehicle", help="NAME=ALPHA_M,MU_F,ALPHA_S of the simulated vehicle.")],
    path: Annotated[str, typer.Option("--path", help=f"Reference path: {', '.join(PATHS)}.")] = "figure8",
    speed: Annotated[float, typer.Option(help="Reference speed, m/s.")] = 5.0,
    size: Annotated[float, typer.Option(help="Path scale, m (circle radius of figure8 and oval).")] = 6.0,
    samples: Annotated[int, typer.Option(help="MPPI samples per step.")] = 1024,
    horizon: Annotated[int, typer.Option(help="MPPI horizon, steps.")] = 16,
    seed: Annotated[int, typer.Option(help="Seed of the controller's sampling.", min=0)] = 0,
    risk: Annotated[
        float,
        typer.Option(
            help="Penalise the model's predicted spread: weight of the position variance in units of the cross-track "
            "cost (1: its expected cost; 0: off). Needs a model folder with a spread (kinofleet adapt)."
        ),
    ] = 0.0,
    laps: Annotated[int, typer.Option(help="Laps of a closed path to drive.", min=1)] = 1,
    scenario: Annotated[
        str, typer.Option(help="What changes mid-drive: none, payload (loaded at --change-at) or low-grip (a stretch).")
    ] = "none",
    change_at: Annotated[float, typer.Option(help="payload: when it is loaded, s of drive time.")] = 10.0,
    payload_kg: Annotated[
        float | None, typer.Option(help="payload: its mass, kg (default: the vehicle's sprung mass; it doubles).")
    ] = None,
    grip: Annotated[float, typer.Option(help="low-grip: the tires' friction there, a multiple of theirs.")] = 0.5,
    online: Annotated[
        bool,
        typer.Option(
            "--online",
            help="Adapt while driving: fine-tune a copy of the model on the recent driving every --online-period s in "
            "a background process, with the fleet rehearsal of --kb, and swap it in between control steps.",
        ),
    ] = False,
    kb: Annotated[
        Path | None,
        typer.Option(help="Knowledge base whose fleet --online rehearses (the one the model was adapted with)."),
    ] = None,
    online_period: Annotated[float, typer.Option(help="--online: seconds between updates.")] = 4.0,
    pretrained: Annotated[
        Path | None,
        typer.Option(help="MODEL a knowledge base: kinofleet's pretrained fleet models (default: KB_DIR/kinofleet)."),
    ] = None,
    configuration_known: Annotated[
        bool,
        typer.Option(
            "--configuration-known",
            help="MODEL a knowledge base: condition the fleet prior on --vehicle's configuration (else the fleet mean).",
        ),
    ] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for tracking.csv, summary.json, path.png.")] = None,
) -> None:
    """Drive a simulated vehicle along a path in closed loop with MPPI over the model (docs/deployment.md).

    MODEL may also be a knowledge base folder: the fleet prior alone (kinofleet's fleet model at the
    fleet's mean condition), for a vehicle with no data yet — with --online, it learns as it drives."""
    from contextlib import nullcontext

    from kinofleet.control.drive import DriveConfig, drive, write_drive
    from kinofleet.control.mppi import MPPIConfig
    from kinofleet.control.online import BackgroundUpdates, OnlineConfig
    from kinofleet.control.onnx_export import OnnxPredictor
    from kinofleet.control.paths import make_path
    from kinofleet.control.scenarios import make_scenario
    from kinofleet.data.schema import RATE_HZ
    from kinofleet.fleet.knowledge_base import MANIFEST
    from kinofleet.models.folders import load_folder
    from kinofleet.models.predictors import model_rate_hz, predictor_for
    from kinofleet.models.spread import load_spread
    from kinofleet.sim.mjcf import DEFAULT_GEOMETRY

    with user_errors():
        spec = parse_vehicle_arg(vehicle)
        ref = make_path(path, size=size)
        if risk < 0:
            raise KinofleetError(f"--risk {risk:g}: expected a weight >= 0")
        if payload_kg is None:  # the sprung mass (kinofleet.sim.mjcf: alpha_m scales the chassis)
            payload_kg = DEFAULT_GEOMETRY.chassis_mass * (spec.configuration[0] if spec.configuration else 1.0)
        change = make_scenario(scenario, ref, at_s=change_at, mass_kg=payload_kg, factor=grip)
        prior = model.is_dir() and (model / MANIFEST).is_file()  # a knowledge base: the fleet prior alone
        learner = None
        if pretrained is not None and not prior:
            raise KinofleetError("--pretrained: the fleet prior's models; give a knowledge base as MODEL")
        if configuration_known and not prior:
            raise KinofleetError("--configuration-known: conditions the fleet prior; give a knowledge base as MODEL")
        if online or prior:
            known = spec.configuration if configuration_known else None
            learner = _online_learner(model, kb, prior=prior, seed=seed, configuration=known, pretrained=pretrained)
        if kb is not None and not online:
            raise KinofleetError("--kb: the knowledge base --online rehearses; add --online")
        if online and not (online_period > 0):
            raise KinofleetError(f"--online-period {online_period:g}: expected a positive number of seconds")
        if prior:
            if risk > 0:
                raise KinofleetError("--risk: the fleet prior has no predictive spread; give an adapted model folder")
            pred, rate, source = learner.initial_predictor(), RATE_HZ, {"fleet_prior": learner.describe()}
        elif model.suffix == ".onnx":
            pred = OnnxPredictor.open(model)
            rate, source = pred.sidecar.rate_hz, pred.sidecar.source
        else:
            m, meta, history = load_folder(model)
            pred = predictor_for(m, history, meta)
            rate, source = model_rate_hz(meta, str(model / "config.json")), {"model_dir": str(model.resolve())}
        spread = None
        if risk > 0:
            sm = None if model.suffix == ".onnx" else load_spread(model)
            if sm is None:
                raise KinofleetError(
                    f"--risk: {model} has no predictive spread (a model folder from kinofleet adapt with its estimate has one)"
                )
            if horizon > sm.horizon:
                raise KinofleetError(f"--risk with --horizon {horizon}: {model}'s spread covers {sm.horizon} steps")
            spread = sm.pose_std
        if out is not None and out.exists() and not out.is_dir():
            raise KinofleetError(f"--out {out}: is a file; give a folder")
        if online and model.suffix == ".onnx":
            raise KinofleetError("--online: learns on a model folder (kinofleet adapt), not an exported graph")
        config = DriveConfig(speed=speed, laps=laps,
                             mppi=MPPIConfig(samples=samples, horizon=horizon, seed=seed, risk=risk))  # fmt: skip
        updates = (BackgroundUpdates(learner, OnlineConfig(period_s=online_period), extended=pred.extended)
                   if online else nullcontext())  # fmt: skip
        with updates as up, step_progress(f"driving {spec.name} on {path}", None) as on_steps:
            result = drive(pred, spec, ref, config, dt=1.0 / rate, progress=on_steps, spread=spread, scenario=change,
                           online=up)  # fmt: skip
        s = result.summary
        risky = f", risk {risk:g}" if risk else ""
        table = Table(title=f"{spec.name} on {path} at {speed:g} m/s with MPPI over {model}{risky}")
        for col in ("mean |cross-track|", "RMS", "max", "lap time", "failure", "mean speed", "control step"):
            table.add_column(col)
        f = lambda v, unit, d=3: "-" if v is None else f"{v:.{d}f} {unit}"  # noqa: E731
        table.add_row(
            f(s["mean_abs_cross_track_m"], "m"), f(s["rms_cross_track_m"], "m"), f(s["max_abs_cross_track_m"], "m"),
            f(s["lap_time_s"], "s", 2), s["failure"] or "none", f(s["mean_speed_mps"], "m/s", 2),
            f(s["mean_control_ms"], "ms", 1),
        )  # fmt: skip
        console.print(table)
        _print_laps(s)
        if online:
            o = s["online"]
            wall = "-" if o["learner_wall_s_max"] is None else f"{o['learner_wall_s_max']:.2f} s"
            console.print(
                f"online: {o['updates_swapped']} of {o['updates_started']} updates swapped in, every {online_period:g} s; "
                f"the slowest took {wall} ({o['late']} over the period); worst control step {s['max_control_ms']:.1f} ms "
                f"(+ {o['swap_ms_max'] or 0:.1f} ms for a weight swap between two steps)"
            )
        if out is not None:
            extra = {"model": source, "vehicle": spec.to_json(), "title": spec.name}
            files = write_drive(result, out, extra)
            console.print(f"wrote {', '.join(str(f) for f in files.values())}")


def _online_learner(model: Path, kb_dir: Path | None, *, prior: bool, seed: int, configuration=None,
                    pretrained: Path | None = None):  # fmt: skip
    """The learner of ``drive --online`` (or the fleet prior's model): from a kinofleet model folder and
    the knowledge base it rehearses, or from a knowledge base alone (its pretrained fleet models)."""
    from kinofleet.adapt.online import learner_from_fleet, learner_from_model
    from kinofleet.fleet.knowledge_base import KnowledgeBase
    from kinofleet.methods.kinofleet import ensure_pretrained

    if prior:
        kb = KnowledgeBase.open(model)
        announce = lambda m: console.print(m)  # noqa: E731
        pre = pretrained if pretrained is not None else ensure_pretrained(kb, announce=announce)
        return learner_from_fleet(kb, pre, seed=seed, configuration=configuration)
    if kb_dir is None:
        raise KinofleetError(
            f"--online: give --kb, the knowledge base {model} was adapted with (its fleet is rehearsed)"
        )
    return learner_from_model(model, KnowledgeBase.open(kb_dir), seed=seed)


def _print_laps(s: dict) -> None:
    """Cross-track error per lap (and per lap after the vehicle changed), when there is more than one."""
    rows = [("lap", lap) for lap in s.get("laps", [])] + [
        ("after change", lap) for lap in s.get("laps_after_change", [])
    ]
    if len(s.get("laps", [])) < 2 and not s.get("laps_after_change"):
        return
    table = Table(title="cross-track error per lap")
    for col in ("", "lap", "mean |cross-track|", "RMS", "steps", "complete"):
        table.add_column(col)
    for kind, lap in rows:
        table.add_row(kind, str(lap["lap"]), f"{lap['mean_abs_cross_track_m']:.3f} m", f"{lap['rms_cross_track_m']:.3f} m",
                      str(lap["steps"]), "yes" if lap["complete"] else "no")  # fmt: skip
    console.print(table)
