"""The ``kinofleet`` command line (the only place that parses arguments or prints).

Bad input anywhere below ends as ``error: <one line>`` on stderr and exit code 2.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from kinofleet import __version__
from kinofleet.errors import KinofleetError

app = typer.Typer(
    name="kinofleet",
    help="Cross-vehicle kinodynamics adaptation (CAR) for heterogeneous ground-vehicle fleets.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
# Rich wraps at 80 columns when not on a terminal; tables of a fleet need more (logs, CI, pipes).
console = Console(width=None if sys.stdout.isatty() else 160)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else 160)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a :class:`KinofleetError` into a one-line message and exit code 2."""
    try:
        yield
    except KinofleetError as e:
        err_console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        err_console.print("interrupted; nothing was written")
        raise typer.Exit(130) from None


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    )


def _stop(progress: Progress) -> None:
    """Stop a bar that was shown (rich's ``Progress.stop`` prints a blank line even for one never started)."""
    if progress.live.is_started:
        progress.stop()


@contextmanager
def _step_progress(description: str, total: int | None) -> Iterator:
    """A progress bar shown from the first reported step on (an input error before it prints alone).

    Yields ``on_steps(k)`` for the library's ``progress`` callbacks; a block that finishes fills the bar.
    """
    progress = _progress()
    task = progress.add_task(description, total=total)

    def on_steps(k: int) -> None:
        if not progress.live.is_started:
            progress.start()
        progress.advance(task, k)

    try:
        yield on_steps
        if total is not None:
            progress.update(task, completed=total)
    finally:
        _stop(progress)


def _resolve_fleet(vehicles: list[str], fleets: list[str]):
    from kinofleet.vehicle import fleet_specs, parse_vehicle_arg

    specs = [parse_vehicle_arg(v) for v in vehicles]
    for f in fleets:
        specs += fleet_specs(f, option="--fleet")
    if not specs:
        raise KinofleetError("no vehicles: give --vehicle NAME=ALPHA_M,MU_F,ALPHA_S or --fleet")
    return specs


def _fmt_range(r, fmt: str = ".2f") -> str:
    return "-" if r is None else f"{r[0]:{fmt}} … {r[1]:{fmt}}"


def _fmt_config(c) -> str:
    return "unknown" if c is None else ", ".join(f"{x:g}" for x in c)


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(help="Fleet dataset folder to create or append to.")],
    vehicle: Annotated[list[str], typer.Option("--vehicle", help="NAME=ALPHA_M,MU_F,ALPHA_S (repeatable).")] = [],  # noqa: B006
    fleet: Annotated[list[str], typer.Option("--fleet", help="paper-train, paper-new or a fleet YAML file.")] = [],  # noqa: B006
    trajectories: Annotated[int, typer.Option(help="Trajectories per vehicle.")] = 10,
    duration: Annotated[float, typer.Option(help="Logged seconds per trajectory.")] = 20.0,
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
    workers: Annotated[int | None, typer.Option(help="Worker processes (default: all cores).")] = None,
    backend: Annotated[str, typer.Option(help="local (process pool) or ray (tasks on a Ray cluster).")] = "local",
    address: Annotated[
        str | None, typer.Option(help="Ray cluster address (auto, HOST:PORT); default: start a local Ray.")
    ] = None,
) -> None:
    """Simulate vehicles with the exploration driver and write (or append to) a fleet dataset."""
    with user_errors():
        from kinofleet.backends import open_backend
        from kinofleet.dataset import add_vehicles, check_new_names, simulated_vehicles
        from kinofleet.simulator import check_simulation_args, simulate_fleet

        specs = _resolve_fleet(vehicle, fleet)
        n_workers = check_simulation_args(trajectories, duration, workers)
        check_new_names(out_dir, [s.name for s in specs])
        t0 = time.perf_counter()
        # local: no more processes than trajectories; ray: None = every CPU of the cluster
        n_workers = workers if backend == "ray" else min(n_workers, len(specs) * trajectories)
        with (
            open_backend(backend, workers=n_workers, address=address, preload=["kinofleet.simulator"]) as runner,
            _progress() as progress,
        ):
            task = progress.add_task(
                f"simulating ({runner.name}, {runner.workers} workers)", total=len(specs) * trajectories
            )
            results = simulate_fleet(
                specs, trajectories, seed=seed, duration=duration, workers=runner.workers, backend=runner,
                progress=lambda n: progress.advance(task, n),
            )  # fmt: skip
        wall = time.perf_counter() - t0
        ds = add_vehicles(out_dir, simulated_vehicles(results, seed=seed, duration=duration))
        table = Table(title=f"{out_dir}: {len(results)} vehicle(s) added in {wall:.1f} s")
        for col in ("vehicle", "configuration", "trajectories", "discarded", "speed m/s", "|yaw rate| max"):
            table.add_column(col)
        for r in results:
            s = ds.summary(r.spec.name)
            yr = s["yaw_rate_rps"]
            table.add_row(
                r.spec.name, _fmt_config(r.spec.configuration), str(r.n_trajectories),
                str(r.discarded_total), _fmt_range(s["speed_mps"]), f"{max(abs(yr[0]), abs(yr[1])):.2f} rad/s",
            )  # fmt: skip
        sim_s = sum(r.n_trajectories for r in results) * duration
        table.caption = f"{sim_s:.0f} s of driving logged, {sim_s / wall:.0f}× real time"
        console.print(table)


@app.command()
def inspect(
    dataset: Annotated[Path, typer.Argument(help="Fleet dataset folder.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Show a fleet dataset: vehicles, configurations, counts, duration and motion ranges."""
    with user_errors():
        from kinofleet.dataset import FleetDataset

        ds = FleetDataset.open(dataset)
        summaries = [ds.summary(n) for n in ds.names]
        if as_json:
            out = {
                "dataset": str(dataset),
                "format_version": ds.meta["format_version"],
                "rate_hz": ds.meta["rate_hz"],
                "metric_scales": ds.meta.get("metric_scales"),
                "vehicles": summaries,
            }
            sys.stdout.write(json.dumps(out, indent=2) + "\n")
            return
        table = Table(title=f"{dataset} (format {ds.meta['format_version']}, {ds.meta['rate_hz']:g} Hz)")
        cols = ("vehicle", "embodiment", "configuration", "traj", "duration", "speed m/s", "yaw rate rad/s",
                "roll °", "pitch °", "discarded")  # fmt: skip
        for col in cols:
            table.add_column(col)
        for s in summaries:
            table.add_row(
                s["name"], s["embodiment"], _fmt_config(s["configuration"]), str(s["trajectories"]),
                f"{s['duration_s'] / 60:.1f} min", _fmt_range(s["speed_mps"]), _fmt_range(s["yaw_rate_rps"]),
                _fmt_range(s["roll_deg"], ".1f"), _fmt_range(s["pitch_deg"], ".1f"), str(s["discarded"]),
            )  # fmt: skip
        console.print(table)


# --- importers and exporters of real logs (issue 7) --------------------------------------------
import_app = typer.Typer(
    help="Import real vehicle logs (ROS 1/ROS 2 bags, CSV) into a fleet dataset.", no_args_is_help=True
)
export_app = typer.Typer(help="Export a fleet dataset's vehicle as a ROS bag.", no_args_is_help=True)
app.add_typer(import_app, name="import")
app.add_typer(export_app, name="export")


def _parse_config(text: str | None):
    """``--config A,M,S`` -> a validated configuration; absent or ``unknown`` -> None (docs/protocol.md §1)."""
    from kinofleet.vehicle import validate_configuration

    if text is None or text.strip().lower() in ("", "unknown", "none"):
        return None
    return validate_configuration(text.split(","), "--config")


def _import_summary(out_dir: Path, ds, result, wall: float) -> None:
    v = result.vehicle
    src = v.source
    s = ds.summary(v.spec.name)
    table = Table(title=f"{out_dir}: vehicle {v.spec.name!r} imported in {wall:.1f} s")
    for col in ("vehicle", "messages", "kept", "trajectories", "dropped", "speed m/s", "velocities"):
        table.add_column(col)
    table.add_row(
        v.spec.name, f"{result.messages:,}", f"{src['kept_s']:.1f} of {src['covered_s']:.1f} s",
        str(len(v.steps_per_traj)), f"{src['discarded_pieces']} ({src['discarded_s']:.1f} s)",
        _fmt_range(s["speed_mps"]), src["velocities"],
    )  # fmt: skip
    if src["kind"] == "csv":
        notes = [f"{len(src['files'])} CSV file(s), {'/'.join(src['orientation'])} orientation"]
    else:
        notes = [f"{src['pose_topic']} ({src['pose_type']}) + {src['cmd_topic']} ({src['cmd_type']})"]
    unit = f"angle / {src['max_steer_rad']:g} rad" if src["steer_unit"] == "angle" else src["steer_unit"]
    notes += [f"configuration {_fmt_config(v.spec.configuration)}", f"steering {unit}"]
    if src.get("steer_clipped"):
        notes.append(f"{src['steer_clipped']} steering command(s) beyond full lock clipped")
    if "time_source" in src:
        notes.append("clock: " + ", ".join(f"{k} {t}" for k, t in src["time_source"].items()))
    table.caption = "; ".join(notes)
    console.print(table)


_RATE_HELP = "Dataset rate in Hz (fleet datasets are 20 Hz)."
_LEN_HELP = "Seconds per trajectory; a shorter remainder is kept if it holds one 16-step window."
_GAP_HELP = "Split where poses are further apart, or the last command is older, than this (s)."
_STEER_UNIT_HELP = "Steering value's unit: angle (rad, / --max-steer), normalized ([-1, 1]) or yaw-rate (rad/s)."


@import_app.command("bag")
def import_bag_cmd(
    bags: Annotated[list[Path], typer.Argument(help="ROS 1 .bag files, ROS 2 bag folders or .mcap/.db3 files.")],
    out: Annotated[Path, typer.Option("--out", help="Fleet dataset folder to create or append to.")],
    vehicle: Annotated[str, typer.Option("--vehicle", help="Name of the new vehicle.")],
    pose_topic: Annotated[
        str, typer.Option(help="Odometry, PoseStamped, PoseWithCovarianceStamped or TransformStamped topic.")
    ],
    cmd_topic: Annotated[str, typer.Option(help="AckermannDriveStamped, AckermannDrive, Twist or TwistStamped topic.")],
    config: Annotated[str | None, typer.Option(help="ALPHA_M,MU_F,ALPHA_S if known (default: unknown).")] = None,
    rate: Annotated[float, typer.Option(help=_RATE_HELP)] = 20.0,
    trajectory_length: Annotated[float, typer.Option(help=_LEN_HELP)] = 20.0,
    max_gap: Annotated[float, typer.Option(help=_GAP_HELP)] = 0.2,
    steer_field: Annotated[
        str | None, typer.Option(help="Dotted steering field (default per type: drive.steering_angle, angular.z).")
    ] = None,
    speed_field: Annotated[
        str | None, typer.Option(help="Dotted speed field (default per type: drive.speed, linear.x).")
    ] = None,
    steer_unit: Annotated[str | None, typer.Option(help=_STEER_UNIT_HELP + " Default per type.")] = None,
    max_steer: Annotated[float, typer.Option(help="Steering angle at full lock, rad (steer_cmd = 1).")] = 0.45,
    wheelbase: Annotated[float, typer.Option(help="Wheelbase in m, for yaw-rate steering.")] = 0.34,
    time_source: Annotated[str, typer.Option(help="header (header stamps, else bag time) or bag.")] = "header",
) -> None:
    """Import a vehicle from ROS 1 / ROS 2 (sqlite3, MCAP) bags into a fleet dataset."""
    with user_errors():
        from kinofleet.dataset import add_vehicles, check_new_names
        from kinofleet.importers.bag import BagImportOptions, import_bag
        from kinofleet.importers.resample import ResampleOptions
        from kinofleet.vehicle import VehicleSpec

        spec = VehicleSpec.create(vehicle, _parse_config(config))
        check_new_names(out, [spec.name])
        options = BagImportOptions(
            pose_topic=pose_topic, cmd_topic=cmd_topic, steer_field=steer_field, speed_field=speed_field,
            steer_unit=steer_unit, max_steer=max_steer, wheelbase=wheelbase, time_source=time_source,
            resample=ResampleOptions(rate_hz=rate, max_gap_s=max_gap, trajectory_length_s=trajectory_length),
        )  # fmt: skip
        t0 = time.perf_counter()
        result = import_bag(bags, spec, options)
        ds = add_vehicles(out, [result.vehicle])
        _import_summary(out, ds, result, time.perf_counter() - t0)


@import_app.command("csv")
def import_csv_cmd(
    files: Annotated[list[Path], typer.Argument(help="CSV files, one log each.")],
    out: Annotated[Path, typer.Option("--out", help="Fleet dataset folder to create or append to.")],
    vehicle: Annotated[str, typer.Option("--vehicle", help="Name of the new vehicle.")],
    config: Annotated[str | None, typer.Option(help="ALPHA_M,MU_F,ALPHA_S if known (default: unknown).")] = None,
    columns: Annotated[
        str | None,
        typer.Option(
            help="FIELD=COLUMN,... renaming the default columns t,x,y,z, qw,qx,qy,qz or roll,pitch,yaw, "
            "steer_cmd,speed_cmd [, vx,vy,vz,wx,wy,wz]."
        ),
    ] = None,
    time_unit: Annotated[str, typer.Option(help="Unit of the time column: s, ms, us or ns.")] = "s",
    angle_unit: Annotated[str, typer.Option(help="Unit of roll, pitch, yaw columns: rad or deg.")] = "rad",
    steer_unit: Annotated[str, typer.Option(help=_STEER_UNIT_HELP)] = "normalized",
    max_steer: Annotated[float, typer.Option(help="Steering angle at full lock, rad (steer_cmd = 1).")] = 0.45,
    wheelbase: Annotated[float, typer.Option(help="Wheelbase in m, for yaw-rate steering.")] = 0.34,
    rate: Annotated[float, typer.Option(help=_RATE_HELP)] = 20.0,
    trajectory_length: Annotated[float, typer.Option(help=_LEN_HELP)] = 20.0,
    max_gap: Annotated[float, typer.Option(help=_GAP_HELP)] = 0.2,
) -> None:
    """Import a vehicle from CSV logs into a fleet dataset."""
    with user_errors():
        from kinofleet.dataset import add_vehicles, check_new_names
        from kinofleet.importers.commands import SteerOptions
        from kinofleet.importers.csvlog import CsvImportOptions, import_csv, parse_columns
        from kinofleet.importers.resample import ResampleOptions
        from kinofleet.vehicle import VehicleSpec

        spec = VehicleSpec.create(vehicle, _parse_config(config))
        check_new_names(out, [spec.name])
        options = CsvImportOptions(
            columns=parse_columns(columns), time_unit=time_unit, angle_unit=angle_unit,
            steer=SteerOptions(steer_unit, max_steer, wheelbase),
            resample=ResampleOptions(rate_hz=rate, max_gap_s=max_gap, trajectory_length_s=trajectory_length),
        )  # fmt: skip
        t0 = time.perf_counter()
        result = import_csv(files, spec, options)
        ds = add_vehicles(out, [result.vehicle])
        _import_summary(out, ds, result, time.perf_counter() - t0)


@export_app.command("bag")
def export_bag_cmd(
    dataset: Annotated[Path, typer.Argument(help="Fleet dataset folder.")],
    vehicle: Annotated[str, typer.Option("--vehicle", help="Vehicle to export.")],
    out: Annotated[Path, typer.Option("--out", help="New bag: a .bag file (ros1) or a folder (ros2, mcap).")],
    fmt: Annotated[
        str | None, typer.Option("--format", help="ros1, ros2 (sqlite3) or mcap (default: ros1 for *.bag, else mcap).")
    ] = None,
    rate: Annotated[float, typer.Option(help="Message rate of both topics, Hz.")] = 100.0,
    pose_topic: Annotated[str, typer.Option(help="Topic of the nav_msgs/Odometry poses.")] = "/odom",
    cmd_topic: Annotated[str, typer.Option(help="Topic of the AckermannDriveStamped commands.")] = "/ackermann_cmd",
    max_steer: Annotated[float, typer.Option(help="Steering angle at full lock, rad.")] = 0.45,
) -> None:
    """Write a vehicle's trajectories as a ROS bag (Odometry + AckermannDriveStamped)."""
    with user_errors():
        from kinofleet.exporters import export_vehicle_bag

        t0 = time.perf_counter()
        s = export_vehicle_bag(
            dataset, vehicle, out, fmt, rate, pose_topic=pose_topic, cmd_topic=cmd_topic, max_steer=max_steer
        )
        table = Table(title=f"{s.path}: vehicle {vehicle!r} exported in {time.perf_counter() - t0:.1f} s")
        for col in ("format", "trajectories", "driving", "messages"):
            table.add_column(col)
        table.add_row(s.format, str(s.trajectories), f"{s.duration_s:.1f} s", f"{s.messages:,} at {rate:g} Hz")
        table.caption = f"{pose_topic} (nav_msgs/Odometry) + {cmd_topic} (ackermann_msgs/AckermannDriveStamped)"
        console.print(table)


# --- end of importers and exporters -------------------------------------------------------------


# --- mobility representation: build-kb, neighbors, plot-latent (issue 3) ------------------------
@app.command("build-kb")
def build_kb(
    fleet_dir: Annotated[Path, typer.Argument(help="Training fleet dataset.")],
    out: Annotated[Path, typer.Option("--out", help="Knowledge-base folder to create (new or empty).")],
    profile: Annotated[str, typer.Option(help="Encoder budget: quick, paper or paper-gpu.")] = "quick",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
    max_iters: Annotated[int | None, typer.Option("--max-iters", help="Cap on encoder iterations.")] = None,
    encoder: Annotated[str, typer.Option(help="conditional (AdaLN, the paper's) or simple (no conditioning).")] = (
        "conditional"
    ),
    models: Annotated[
        bool, typer.Option("--models/--no-models", help="Also train one kinodynamics model per training vehicle.")
    ] = True,
    model_steps: Annotated[
        int | None, typer.Option("--model-steps", help="Training steps of each vehicle model (default: trainer's).")
    ] = None,
    workers: Annotated[int | None, typer.Option(help="Processes for the vehicle models (default: all cores).")] = None,
    backend: Annotated[
        str, typer.Option(help="Where the vehicle models train: local (process pool) or ray.")
    ] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray).")] = None,
) -> None:
    """Train the mobility encoder (and the per-vehicle kinodynamics models) on a fleet into a knowledge base."""
    with user_errors():
        from kinofleet.backends import check_backend
        from kinofleet.encoder_training import PROFILES
        from kinofleet.knowledge_base import build_knowledge_base

        if profile not in PROFILES:
            raise KinofleetError(f"--profile {profile!r}: expected one of {', '.join(PROFILES)}")
        check_backend(backend, workers=workers, address=address)
        total = max_iters or PROFILES[profile].iterations
        state = {"sep": float("nan")}
        progress = _progress()  # started at the first training step, after the inputs are validated
        task = progress.add_task("encoder", total=total)

        def on_step(rec: dict) -> None:
            if not progress.live.is_started:
                progress.start()
            if "separation" in rec:
                state["sep"] = rec["separation"]
            progress.update(
                task,
                completed=rec["iteration"],
                description=f"encoder loss {rec['loss']:.3f} separation {state['sep']:.3f}",
            )

        def train_models(ds, tmp: Path) -> None:
            from kinofleet.fleet_models import train_fleet_models

            progress.update(task, completed=total)
            mtask = progress.add_task("vehicle models", total=len(ds.names))
            train_fleet_models(
                ds, tmp / "models", seed=seed, steps=model_steps, workers=workers, backend=backend, address=address,
                progress=lambda n: progress.advance(mtask, n),
            )  # fmt: skip

        if model_steps is not None and model_steps < 1:
            raise KinofleetError(f"--model-steps: expected a positive count, got {model_steps}")
        try:
            kb = build_knowledge_base(
                fleet_dir, out, profile=profile, seed=seed, max_iters=max_iters, variant=encoder, progress=on_step,
                extra_stage=train_models if models else None,
            )  # fmt: skip
            progress.update(task, completed=total)
        finally:
            _stop(progress)
        tr = kb.manifest["encoder_training"]
        table = Table(title=f"knowledge base {out}")
        table.add_column("item")
        table.add_column("value")
        mode = "conditional" if encoder == "conditional" else "simple"
        space = kb.latent(mode)
        rows = [
            ("training vehicles", ", ".join(kb.fleet_vehicles)),
            ("encoder", f"{encoder}, window {tr['window']}, {tr['triplets']} triplets/step"),
            (
                "iterations",
                f"{tr['iterations_run']} run, best at {tr['best_iteration']} ({tr['iterations_per_s']:.1f}/s)",
            ),
            ("validation separation", f"{tr['separation']:.3f} (mean cosine silhouette, -1..1)"),
            ("PCA dimensions (90 % variance)", str(space.pca_dim)),
            ("neighbour threshold eps", f"{space.threshold:.4f}"),
        ]
        for k, v in rows:
            table.add_row(k, v)
        console.print(table)


def _load_new(new_dir: Path, vehicle: str | None, trajectories: int):
    from kinofleet.dataset import FleetDataset

    ds = FleetDataset.open(new_dir)
    entry = ds.resolve_vehicle(vehicle)
    return entry, ds.first_transitions(entry.name, trajectories)


@app.command()
def neighbors(
    kb_dir: Annotated[Path, typer.Argument(help="Knowledge base (from build-kb).")],
    new_dir: Annotated[Path, typer.Argument(help="Fleet dataset holding the new vehicle.")],
    vehicle: Annotated[str | None, typer.Option(help="The new vehicle (default: the dataset's only one).")] = None,
    trajectories: Annotated[int, typer.Option(help="How many of its first trajectories to use.")] = 3,
    unconditional: Annotated[bool, typer.Option("--unconditional", help="Ignore the configuration.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Mobility neighbours of a new vehicle, with distances and weights, or out of distribution."""
    with user_errors():
        from kinofleet.knowledge_base import KnowledgeBase
        from kinofleet.neighbors import identify

        kb = KnowledgeBase.open(kb_dir)
        entry, trans = _load_new(new_dir, vehicle, trajectories)
        res = identify(kb, trans, entry.spec.configuration, unconditional, vehicle=entry.name)
        for w in res.warnings:
            err_console.print(f"[yellow]warning:[/] {w}", highlight=False)
        if as_json:
            sys.stdout.write(json.dumps(res.to_json(), indent=2) + "\n")
            return
        table = Table(title=f"{entry.name}: {res.mode} encoder, {trajectories} trajectories, {res.pca_dim} PCs")
        for col in ("training vehicle", "cosine distance", "within eps", "weight"):
            table.add_column(col)
        chosen = {n.name: n.weight for n in res.neighbors}
        for name, d in sorted(res.distances.items(), key=lambda kv: kv[1]):
            table.add_row(
                name, f"{d:.4f}", "yes" if d <= res.threshold else "no", f"{chosen[name]:.3f}" if name in chosen else ""
            )
        table.caption = f"threshold eps = {res.threshold:.4f}"
        console.print(table)
        if res.out_of_distribution:
            console.print(
                f"[bold red]{entry.name} is out of distribution[/]: no training vehicle is within eps; "
                "adapting from this fleet would likely hurt."
            )
        else:
            console.print(f"neighbours: {', '.join(f'{n.name} (w={n.weight:.2f})' for n in res.neighbors)}")


@app.command("plot-latent")
def plot_latent_cmd(
    kb_dir: Annotated[Path, typer.Argument(help="Knowledge base (from build-kb).")],
    new_dir: Annotated[Path | None, typer.Argument(help="Optional dataset with a new vehicle to highlight.")] = None,
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")] = Path("latent.png"),
    vehicle: Annotated[str | None, typer.Option(help="The new vehicle (default: the dataset's only one).")] = None,
    trajectories: Annotated[int, typer.Option(help="How many of its first trajectories to use.")] = 3,
    unconditional: Annotated[bool, typer.Option("--unconditional", help="Plot the unconditional space.")] = False,
) -> None:
    """The latent-space figure: fleet embeddings and centroids in two PCs, the new vehicle linked to its neighbours."""
    with user_errors():
        from kinofleet.knowledge_base import KnowledgeBase
        from kinofleet.latent_plot import plot_latent
        from kinofleet.neighbors import identify

        kb = KnowledgeBase.open(kb_dir)
        mode = "simple" if kb.embedder.variant == "simple" else ("unconditional" if unconditional else "conditional")
        kwargs = {}
        if new_dir is not None:
            entry, trans = _load_new(new_dir, vehicle, trajectories)
            res = identify(kb, trans, entry.spec.configuration, unconditional, vehicle=entry.name)
            mode = res.mode
            z = kb.embedder.embed(trans, entry.spec.configuration, unconditional=mode != "conditional")
            kwargs = {"new_z": z, "result": res, "new_name": entry.name}
        path = plot_latent(kb, out, mode=mode, **kwargs)
        console.print(f"wrote {path}")


# --- end of mobility representation -------------------------------------------------------------


# --- kinodynamics models, adaptation and evaluation: train, adapt, evaluate (issue 4) -----------
_STATE_HELP = "State kind: paper (roll, pitch, yaw rate, v) or extended (adds lateral velocity, docs/protocol.md §3)."


def _parse_state(state: str, allow_auto: bool = False) -> bool | None:
    """``--state`` -> extended (True/False), or None for ``auto``."""
    kinds = ("auto", "paper", "extended") if allow_auto else ("paper", "extended")
    if state not in kinds:
        raise KinofleetError(f"--state {state!r}: expected {' or '.join(kinds)}")
    return None if state == "auto" else state == "extended"


def _check_model_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise KinofleetError(f"{out}: is a file; give a new folder for the model")
    if out.exists() and any(out.iterdir()):
        raise KinofleetError(f"{out}: exists and is not empty; give a new folder for the model")


def _positive(value: int, option: str) -> None:
    if value < 1:
        raise KinofleetError(f"{option}: expected a positive count, got {value}")


@app.command()
def train(
    fleet_dir: Annotated[Path, typer.Argument(help="Fleet dataset holding the vehicle.")],
    vehicle: Annotated[str, typer.Option("--vehicle", help="Vehicle to model.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create (new or empty).")],
    trajectories: Annotated[
        int | None, typer.Option(help="Use its first N trajectories (default: all); 10 % are held out for validation.")
    ] = None,
    steps: Annotated[
        int, typer.Option(help="Maximum gradient steps (validation early stopping may stop sooner).")
    ] = 3000,
    batch: Annotated[int, typer.Option(help="Windows of 16 steps per gradient step.")] = 256,
    state: Annotated[str, typer.Option(help=_STATE_HELP)] = "paper",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
) -> None:
    """Train a kinodynamics model on one vehicle's data (From Scratch baseline, neighbour models)."""
    with user_errors():
        from kinofleet.dataset import FleetDataset
        from kinofleet.fleet_models import train_vehicle
        from kinofleet.supervised import TrainConfig

        extended = _parse_state(state)
        _positive(steps, "--steps")
        _positive(batch, "--batch")
        if trajectories is not None:
            _positive(trajectories, "--trajectories")
        _check_model_out(out)
        entry = FleetDataset.open(fleet_dir).vehicle(vehicle)
        n = entry.trajectories if trajectories is None else trajectories
        if n > entry.trajectories:
            raise KinofleetError(
                f"{fleet_dir / 'fleet.json'}: vehicle {vehicle!r} has {entry.trajectories} trajectories, "
                f"--trajectories asks for {n}"
            )
        config = TrainConfig(steps=steps, batch_size=batch)
        with _progress() as progress:
            task = progress.add_task(f"training {vehicle}", total=steps)
            rec = train_vehicle(
                fleet_dir, vehicle, out, seed=seed, config=config, extended=extended, trajectories=n,
                progress=lambda k: progress.advance(task, k),
            )  # fmt: skip
            progress.update(task, completed=steps)
        t = rec["training"]
        table = Table(title=f"{out}: kinodynamics model of {vehicle!r} ({'extended' if extended else 'paper'} state)")
        for col in ("trajectories (train / val)", "steps run", "best step", "validation rollout loss", "wall time"):
            table.add_column(col)
        best = "-" if t["best_val_loss"] is None else f"{t['best_val_loss']:.4f}"
        table.add_row(
            f"{t['train_trajectories']} / {t['val_trajectories']}", str(t["steps_run"]), str(t["best_step"]), best,
            f"{t['wall_s']:.1f} s",
        )  # fmt: skip
        table.caption = "validation loss: rollout MSE over 16 steps in the model's own normalised units"
        console.print(table)


def _resolve_test_vehicle(ds, vehicle: str | None, meta: dict) -> str:
    if vehicle is not None:
        return ds.vehicle(vehicle).name
    if len(ds.names) == 1:
        return ds.names[0]
    recorded = (meta.get("vehicle") or {}).get("name")
    if recorded in ds.names:
        return recorded
    raise KinofleetError(
        f"{ds.root / 'fleet.json'}: holds {len(ds.names)} vehicles ({', '.join(ds.names)}); pass --vehicle NAME"
    )


def _scales_from(path: Path):
    """Metric scales of a fleet dataset or a knowledge base folder."""
    from kinofleet.dataset import FleetDataset

    if (path / "manifest.json").is_file():
        from kinofleet.knowledge_base import KnowledgeBase

        return KnowledgeBase.open(path).metric_scales
    return FleetDataset.open(path).metric_scales


@app.command()
def evaluate(
    model_dir: Annotated[Path, typer.Argument(help="Model folder (from train or adapt, or KB_DIR/models/NAME).")],
    test_dir: Annotated[Path, typer.Argument(help="Fleet dataset with the held-out test trajectories.")],
    vehicle: Annotated[
        str | None, typer.Option(help="Vehicle to score (default: the only one, or the model's).")
    ] = None,
    scales: Annotated[
        Path | None,
        typer.Option(help="Fleet dataset or knowledge base whose metric scales to use (default: the model's fleet's)."),
    ] = None,
    min_start: Annotated[
        int | None,
        typer.Option(
            "--min-start",
            help="Score windows starting after this many transitions (default: the model's history, 0 or AnyCar's); "
            "pass the same value to compare models on the same windows (reproduce uses 100).",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Score a model on every 16-step window of a vehicle's test trajectories (rollout MSE, docs/protocol.md §8)."""
    with user_errors():
        from kinofleet.dataset import FleetDataset
        from kinofleet.evaluate import evaluate_model, load_scorable
        from kinofleet.transitions import TARGET_NAMES, read_metric_scales

        model, meta, history = load_scorable(model_dir)
        if min_start is None:
            min_start = history
        elif min_start < 0:
            raise KinofleetError(f"--min-start: expected a count >= 0, got {min_start}")
        elif min_start < history:
            raise KinofleetError(
                f"--min-start {min_start}: {model_dir} is history-conditioned and needs {history} transitions before a window"
            )
        ds = FleetDataset.open(test_dir)
        name = _resolve_test_vehicle(ds, vehicle, meta)
        if scales is not None:
            metric_scales, source = _scales_from(scales), str(scales)
        elif meta.get("metric_scales"):
            metric_scales = read_metric_scales(meta["metric_scales"], str(model_dir / "config.json"))
            source = f"recorded in the model ({meta.get('metric_scales_source', 'its training fleet')})"
        else:
            metric_scales, source = ds.metric_scales, str(test_dir)
        trajs = ds.transitions(name, extended=model.config.extended)
        try:
            score = evaluate_model(model, trajs, metric_scales, min_start=min_start)
        except KinofleetError as e:  # e.g. test trajectories too short for one window
            raise KinofleetError(f"{test_dir}: vehicle {name!r}: {e}") from None
        out = {
            "model": str(model_dir),
            "test_dir": str(test_dir),
            "vehicle": name,
            "trajectories": len(trajs),
            "state_kind": "extended" if model.config.extended else "paper",
            "method": meta.get("method", "kinodynamics"),
            "min_start": min_start,
            **score.to_json(),
            "metric_scales": {k: float(v) for k, v in zip(TARGET_NAMES, metric_scales)},
            "metric_scales_source": source,
        }
        if as_json:
            sys.stdout.write(json.dumps(out, indent=2) + "\n")
            return
        table = Table(title=f"{model_dir} on {name!r} ({len(trajs)} test trajectories, {score.windows} windows)")
        table.add_column("metric")
        table.add_column("mean ± std over windows")
        table.add_row("rollout MSE (6 dims, standardised)", f"{score.rollout_mse:.4f} ± {score.rollout_mse_std:.4f}")
        table.add_row("rollout MSE (5 dims, no dz)", f"{score.rollout_mse_5d:.4f} ± {score.rollout_mse_5d_std:.4f}")
        table.add_row(
            f"position error at the horizon ({score.horizon} steps)",
            f"{score.horizon_position_error_m:.3f} ± {score.horizon_position_error_std_m:.3f} m",
        )
        table.add_row("MSE per dimension", ", ".join(f"{k} {v:.3f}" for k, v in score.per_dimension.items()))
        table.caption = f"metric scales: {source}" + (f"; windows from transition {min_start} on" if min_start else "")
        console.print(table)


@app.command()
def adapt(
    kb_dir: Annotated[Path, typer.Argument(help="Knowledge base (from build-kb).")],
    new_dir: Annotated[Path, typer.Argument(help="Fleet dataset holding the new vehicle's few trajectories.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create (new or empty).")],
    vehicle: Annotated[str | None, typer.Option(help="The new vehicle (default: the dataset's only one).")] = None,
    trajectories: Annotated[int, typer.Option(help="How many of its first trajectories to use.")] = 3,
    steps: Annotated[int | None, typer.Option(help="Gradient steps (default: the decided default).")] = None,
    batch: Annotated[int | None, typer.Option(help="Windows per step over all neighbours (default: decided).")] = None,
    no_mn: Annotated[bool, typer.Option("--no-mn", help="Ablation: every fleet vehicle, uniform weights.")] = False,
    no_wd: Annotated[bool, typer.Option("--no-wd", help="Ablation: uniform dataset aggregation.")] = False,
    no_wl: Annotated[bool, typer.Option("--no-wl", help="Ablation: unweighted loss.")] = False,
    no_gr: Annotated[bool, typer.Option("--no-gr", help="Ablation: no gradient regulation.")] = False,
    cold_start: Annotated[
        bool, typer.Option("--cold-start", help="Start from a new model, not a neighbour's.")
    ] = False,
    unconditional: Annotated[bool, typer.Option("--unconditional", help="Ignore the configuration.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Adapt an out-of-distribution vehicle anyway.")] = False,
    new_weight: Annotated[
        float,
        typer.Option(
            "--new-weight",
            help="Beyond the paper: also train on the new trajectories with this share of batch and loss (0-0.9).",
        ),
    ] = 0.0,
    state: Annotated[str, typer.Option(help=_STATE_HELP + " auto: the knowledge base's models'.")] = "auto",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
) -> None:
    """CAR adaptation (paper §III-D): neighbours, then weighted aggregation, weighted loss and GR."""
    with user_errors():
        from kinofleet.adaptation import DEFAULT_BATCH, DEFAULT_STEPS, AdaptationConfig
        from kinofleet.car import adapt_new_vehicle
        from kinofleet.dataset import FleetDataset
        from kinofleet.knowledge_base import KnowledgeBase

        steps = DEFAULT_STEPS if steps is None else steps
        batch = DEFAULT_BATCH if batch is None else batch
        _positive(steps, "--steps")
        _positive(batch, "--batch")
        _positive(trajectories, "--trajectories")
        if not 0.0 <= new_weight <= 0.9:
            raise KinofleetError(f"--new-weight: expected a share between 0 and 0.9, got {new_weight}")
        want_extended = _parse_state(state, allow_auto=True)
        _check_model_out(out)
        new = FleetDataset.open(new_dir)
        entry = new.resolve_vehicle(vehicle)
        if trajectories > entry.trajectories:  # before opening the knowledge base: the cheap check first
            new.first_transitions(entry.name, trajectories)
        kb = KnowledgeBase.open(kb_dir)
        config = AdaptationConfig(
            steps=steps, batch_size=batch, weighted_aggregation=not no_wd, weighted_loss=not no_wl,
            gradient_regulation=not no_gr, warm_start=not cold_start, new_data_weight=new_weight,
        )  # fmt: skip
        with _step_progress(f"adapting to {entry.name}", steps) as on_steps:
            run = adapt_new_vehicle(
                kb, new, entry.name, trajectories=trajectories, seed=seed, config=config, mobility_neighbors=not no_mn,
                unconditional=unconditional, force=force, extended=want_extended,
                warn=lambda w: err_console.print(f"[yellow]warning:[/] {w}", highlight=False), progress=on_steps,
            )  # fmt: skip
        rec, result = run.record, run.identification
        run.model.save(out, record=rec)

        a = rec["adaptation"]
        mode = "all fleet vehicles, uniform (--no-mn)" if result is None else f"{result.mode} encoder"
        table = Table(title=f"{out}: {entry.name} adapted from {len(run.neighbors)} neighbour(s) ({mode})")
        for col in ("neighbour", "distance", "weight", "trajectories aggregated", "windows per step"):
            table.add_column(col)
        for n in a["neighbors"]:
            dist = "-" if n["distance"] is None else f"{n['distance']:.4f}"
            table.add_row(
                n["name"], dist, f"{n['weight']:.3f}", str(len(n["trajectories_aggregated"])), str(n["batch_windows"])
            )
        first = a["curve"][0]["new_loss"]
        proj = a["projections"]
        parts = [
            f"warm start from {a['warm_start_from']}" if a["warm_start_from"] else "cold start",
            f"{a['steps_run']} steps in {a['wall_s']:.1f} s",
            f"loss on the {trajectories} new trajectories {first:.4f} -> {a['best_new_loss']:.4f} (best at step {a['best_step']})",
            "no gradient regulation" if proj is None else f"{proj['projected']} of {proj['checked']} steps projected",
        ]
        table.caption = "; ".join(parts)
        console.print(table)


# --- end of kinodynamics ------------------------------------------------------------------------


# --- baselines: MAML and AnyCar (issue 5) -------------------------------------------------------
BASELINES = ("maml", "anycar")


@app.command()
def baseline(
    method: Annotated[str, typer.Argument(help="maml (meta-training) or anycar (pre-training).")],
    fleet_dir: Annotated[Path, typer.Argument(help="Training fleet dataset.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create (new or empty).")],
    profile: Annotated[str, typer.Option(help="Budget: quick or paper (see docs/decisions.md).")] = "paper",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
) -> None:
    """Meta-train MAML or pre-train AnyCar on a fleet (paper §VI, docs/protocol.md §9); fine-tune with `finetune`."""
    with user_errors():
        if method not in BASELINES:
            raise KinofleetError(f"baseline {method!r}: expected {' or '.join(BASELINES)}")
        _check_model_out(out)
        if method == "maml":
            from kinofleet.baselines import maml as module
        else:
            from kinofleet.baselines import anycar as module
        if profile not in module.PROFILES:
            raise KinofleetError(f"--profile {profile!r}: expected one of {', '.join(module.PROFILES)}")
        cfg = module.PROFILES[profile]
        total = cfg.meta_iterations if method == "maml" else cfg.steps
        with _step_progress(f"{method} on {fleet_dir}", total) as on_steps:
            rec = module.pretrain(fleet_dir, out, profile=profile, seed=seed, progress=on_steps)
        t = rec.get("training", {})
        console.print(
            f"{out}: {'MAML meta-initialisation' if method == 'maml' else 'pre-trained AnyCar'} "
            f"({profile} profile) on {len(rec['data']['vehicles'])} vehicles of {fleet_dir}, "
            f"{t.get('steps_run', t.get('iterations_run', '?'))} steps in {t.get('wall_s', float('nan')):.1f} s. "
            f"Next: kinofleet finetune {out} NEW_DIR --trajectories 3 --out DIR"
        )


@app.command()
def finetune(
    model_dir: Annotated[Path, typer.Argument(help="A `baseline` folder (MAML meta-initialisation or AnyCar).")],
    new_dir: Annotated[Path, typer.Argument(help="Fleet dataset holding the new vehicle.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create (new or empty).")],
    trajectories: Annotated[int, typer.Option(help="Fine-tune on its first N trajectories.")] = 3,
    vehicle: Annotated[str | None, typer.Option(help="The new vehicle (default: the dataset's only one).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
) -> None:
    """Fine-tune a MAML or AnyCar baseline on a new vehicle's first N trajectories (paper §VI)."""
    with user_errors():
        from kinofleet.dataset import FleetDataset
        from kinofleet.evaluate import load_scorable

        _positive(trajectories, "--trajectories")
        _check_model_out(out)
        _, meta, _ = load_scorable(model_dir)
        method = meta.get("method")
        if method not in BASELINES:
            raise KinofleetError(
                f"{model_dir / 'config.json'}: not a baseline folder (method {method!r}); make one with kinofleet baseline"
            )
        new = FleetDataset.open(new_dir)
        entry = new.resolve_vehicle(vehicle)
        trajs = new.first_transitions(entry.name, trajectories)
        data = {"dataset": str(new_dir.resolve()), "dataset_sha256": entry.sha256, "vehicle": entry.name,
                "trajectories": list(range(trajectories))}  # fmt: skip
        if method == "maml":
            from kinofleet.baselines import maml as module
        else:
            from kinofleet.baselines import anycar as module
        with _step_progress(f"fine-tuning {method} on {entry.name}", None) as on_steps:
            rec = module.finetune_dir(model_dir, trajs, out, seed=seed, data=data, progress=on_steps)
        ft = rec.get("finetuning") or rec.get("training") or {}
        console.print(
            f"{out}: {method} fine-tuned on {trajectories} trajectories of {entry.name} "
            f"({ft.get('steps_run', '?')} steps, best at {ft.get('best_step', '?')}, {ft.get('wall_s', float('nan')):.1f} s). "
            f"Score it: kinofleet evaluate {out} TEST_DIR --min-start 100"
        )


# --- end of baselines ---------------------------------------------------------------------------


# --- reproduce the paper, and the demo (issue 6) ------------------------------------------------
def _run_reproduce(profile, out: Path, **kwargs):
    """Run :func:`kinofleet.reproduce.reproduce` with a stage display; returns the run."""
    from kinofleet.reproduce import reproduce as run_reproduce

    progress = _progress()
    tasks: dict[str, object] = {}

    def on_event(kind: str, data: dict) -> None:
        name = data.get("stage")
        if kind == "stage-start":
            if not progress.live.is_started:
                progress.start()
            tasks[name] = progress.add_task(f"stage {name}", total=data.get("cells"))
        elif kind == "cell-done" and name in tasks:
            progress.advance(tasks[name], data["n"])
        elif kind == "stage-done":
            if name in tasks:
                t = tasks[name]
                progress.update(t, total=progress.tasks[t].total or 1, completed=progress.tasks[t].total or 1)
            else:
                err_console.print(f"stage {name}: cached", highlight=False)

    try:
        return run_reproduce(profile, out, on_event=on_event, **kwargs)
    finally:
        _stop(progress)


def _timing_table(run) -> Table:
    table = Table(title="where the time went")
    for col in ("stage", "status", "wall time", "when it ran", "detail"):
        table.add_column(col)
    for s in run.timing:
        wall = "-" if s["status"] == "cached" else f"{s['wall_s']:.1f} s"
        table.add_row(s["stage"], s["status"], wall, f"{s.get('ran_wall_s', s['wall_s']):.1f} s", s["detail"])
    return table


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", help="Results folder (created, or resumed if it holds a run).")],
    profile: Annotated[str, typer.Option(help="quick, paper, or a profile YAML file.")] = "quick",
    seeds: Annotated[int | None, typer.Option(help="Seeds per cell (default: the profile's).")] = None,
    tables: Annotated[str | None, typer.Option(help="Comma-separated subset of I,II,III,IV.")] = None,
    workers: Annotated[int | None, typer.Option(help="Worker processes (default: all cores).")] = None,
    backend: Annotated[str, typer.Option(help="local (process pool) or ray.")] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray).")] = None,
    fresh: Annotated[bool, typer.Option("--fresh", help="Ignore (and delete) the cached stages.")] = False,
) -> None:
    """Regenerate the paper's Tables I-IV and figures on our simulator (paper §VI, docs/protocol.md §10)."""
    with user_errors():
        from kinofleet.experiments import load_profile

        prof = load_profile(profile)
        wanted = None if tables is None else [t.strip() for t in tables.split(",") if t.strip()]
        run = _run_reproduce(
            prof, out, seeds=seeds, tables=wanted, workers=workers, backend=backend, address=address, fresh=fresh
        )
        console.print(_timing_table(run))
        res = run.results
        from kinofleet.report import count_reproduced

        n_ok, n_test = count_reproduced(res["claims"])
        console.print(
            f"{n_ok} of the paper's {n_test} testable claims reproduced on our simulator; "
            f"tables and verdicts in [bold]{run.results_md}[/], every number in {run.results_json}, "
            f"figures in {run.root / 'figures'}."
        )


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for the demo's outputs (resumed if it holds a demo run).")] = Path(
        "demo-out"
    ),
    vehicle: Annotated[str, typer.Option(help="The new vehicle of the paper to adapt to.")] = "new1",
    workers: Annotated[int | None, typer.Option(help="Worker processes (default: all cores).")] = None,
) -> None:
    """The main job on a built-in default: the quick profile's Table I for one new vehicle, and its latent figure."""
    with user_errors():
        from kinofleet.experiments import load_profile

        prof = load_profile("quick")
        if vehicle not in prof.tables["I"]:
            raise KinofleetError(f"--vehicle {vehicle!r}: expected one of {', '.join(prof.tables['I'])}")
        run = _run_reproduce(prof.restricted({"I": (vehicle,)}), out, workers=workers)
        res = run.results
        rows = {r["method"]: r for r in res["tables"]["I"]}
        car, scratch = rows["car"], rows["scratch"]
        nbrs = [r for m, r in rows.items() if m.startswith("neighbor-")]
        table = Table(title=f"{vehicle}: rollout MSE on its held-out test trajectories (lower is better)")
        for col in ("model", "latent distance", "rollout MSE ± std", "position error at 16 steps"):
            table.add_column(col)
        for r in res["tables"]["I"]:
            dist = "-" if r["distance"] is None else f"{r['distance']:.4f}"
            table.add_row(r["label"], dist, f"{r['mse']:.3f} ± {r['mse_std']:.3f}", f"{r['pos_err_m']:.3f} m")
        console.print(table)
        ident = res["identification"][vehicle]["conditional"]
        p = res["profile"]
        if ident["out_of_distribution"]:
            found = "no training vehicle within the threshold (out of distribution; adapted anyway for the demo)"
        else:
            found = ", ".join(f"{n['name']} (weight {n['weight']:.2f})" for n in ident["neighbors"])
        best = min(nbrs, key=lambda r: r["mse"]) if nbrs else None
        if best is not None:
            change = 1 - car["mse"] / best["mse"]
            verdict = (
                f"CAR's rollout error is {100 * change:.0f} % lower than its best neighbour's model"
                if change > 0
                else f"CAR did not improve on its best neighbour's model ({100 * -change:.0f} % higher error)"
            )
        else:
            verdict = "no neighbour model to compare with"
        console.print(
            f"Simulated the paper's 8 training vehicles ({p['fleet']['trajectories']} trajectories of "
            f"{p['fleet']['duration_s']:.0f} s each) and the new vehicle {vehicle}, trained the mobility encoder "
            f"and one kinodynamics model per training vehicle (quick budget), and from {p['new']['adapt_trajectories']} "
            f"trajectories (one minute) of {vehicle} found its mobility neighbours: {found}. {verdict} "
            f"(From Scratch on {p['new']['scratch_trajectories']} trajectories: {scratch['mse']:.3f}). "
            f"Results: [bold]{run.results_md}[/]; latent-space figure: [bold]{run.root / 'figures' / f'latent-{vehicle}.png'}[/]."
        )


# --- end of reproduce ---------------------------------------------------------------------------


@app.command()
def version() -> None:
    """Print the kinofleet version."""
    console.print(__version__)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
