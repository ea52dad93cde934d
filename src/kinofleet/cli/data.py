"""``kinofleet simulate``, ``inspect``, ``import bag|csv`` and ``export bag``: fleet datasets in and out."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from kinofleet.cli.common import app, console, fmt_config, fmt_range, progress_bar, user_errors
from kinofleet.data.vehicle import EMBODIMENTS, VehicleSpec, fleet_specs, parse_vehicle_arg, validate_configuration
from kinofleet.errors import KinofleetError

# The library modules that load mujoco, torch or pyarrow are imported inside the commands, so that
# `kinofleet --help` and every `--help` start at once (tests/test_cli_start.py); data.vehicle is light.


def _resolve_fleet(vehicles: list[str], fleets: list[str]):

    specs = [parse_vehicle_arg(v) for v in vehicles]
    for f in fleets:
        specs += fleet_specs(f, option="--fleet")
    if not specs:
        raise KinofleetError("no vehicles: give --vehicle NAME=ALPHA_M,MU_F,ALPHA_S (or NAME=EMBODIMENT) or --fleet")
    return specs


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(help="Fleet dataset folder to create or append to.")],
    vehicle: Annotated[
        list[str],
        typer.Option(
            "--vehicle",
            help="NAME=ALPHA_M,MU_F,ALPHA_S, or NAME=EMBODIMENT[:ALPHA_M,MU_F,ALPHA_S] (four_wheel, "
            "rear_right_wheel_removed, tracked, heavy_payload; no configuration = unknown); repeatable.",
        ),
    ] = [],  # noqa: B006
    fleet: Annotated[
        list[str],
        typer.Option("--fleet", help="paper-train, paper-new, physical-train, physical-new or a fleet YAML file."),
    ] = [],  # noqa: B006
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
    from kinofleet.backends import open_backend
    from kinofleet.data.dataset import add_vehicles, check_new_names, simulated_vehicles
    from kinofleet.sim.simulator import check_simulation_args, simulate_fleet

    with user_errors():
        specs = _resolve_fleet(vehicle, fleet)
        n_workers = check_simulation_args(trajectories, duration, workers)
        check_new_names(out_dir, [s.name for s in specs])
        t0 = time.perf_counter()
        # local: no more processes than trajectories; ray: None = every CPU of the cluster
        n_workers = workers if backend == "ray" else min(n_workers, len(specs) * trajectories)
        with (
            open_backend(backend, workers=n_workers, address=address, preload=["kinofleet.sim.simulator"]) as runner,
            progress_bar() as progress,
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
        cols = ("vehicle", "embodiment", "configuration", "trajectories", "discarded", "speed m/s", "|yaw rate| max")
        for col in cols:
            table.add_column(col)
        for r in results:
            s = ds.summary(r.spec.name)
            yr = s["yaw_rate_rps"]
            table.add_row(
                r.spec.name, r.spec.embodiment, fmt_config(r.spec.configuration), str(r.n_trajectories),
                str(r.discarded_total), fmt_range(s["speed_mps"]), f"{max(abs(yr[0]), abs(yr[1])):.2f} rad/s",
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
    from kinofleet.data.dataset import FleetDataset

    with user_errors():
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
                s["name"], s["embodiment"], fmt_config(s["configuration"]), str(s["trajectories"]),
                f"{s['duration_s'] / 60:.1f} min", fmt_range(s["speed_mps"]), fmt_range(s["yaw_rate_rps"]),
                fmt_range(s["roll_deg"], ".1f"), fmt_range(s["pitch_deg"], ".1f"), str(s["discarded"]),
            )  # fmt: skip
        console.print(table)


# --- importers and exporters of real logs (issue 7) --------------------------------------------
import_app = typer.Typer(
    help="Import real vehicle logs (ROS 1/ROS 2 bags, CSV) into a fleet dataset.", no_args_is_help=True
)
export_app = typer.Typer(help="Export a vehicle's data as a ROS bag, or a model as ONNX.", no_args_is_help=True)
app.add_typer(import_app, name="import")
app.add_typer(export_app, name="export")


EMBODIMENT_HELP = "The vehicle's embodiment, recorded in fleet.json: " + ", ".join(EMBODIMENTS) + "."


def _parse_config(text: str | None):
    """``--config A,M,S`` -> a validated configuration; absent or ``unknown`` -> None (docs/protocol.md §1)."""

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
        fmt_range(s["speed_mps"]), src["velocities"],
    )  # fmt: skip
    if src["kind"] == "csv":
        notes = [f"{len(src['files'])} CSV file(s), {'/'.join(src['orientation'])} orientation"]
    else:
        notes = [f"{src['pose_topic']} ({src['pose_type']}) + {src['cmd_topic']} ({src['cmd_type']})"]
    unit = f"angle / {src['max_steer_rad']:g} rad" if src["steer_unit"] == "angle" else src["steer_unit"]
    notes += [f"configuration {fmt_config(v.spec.configuration)}", f"steering {unit}"]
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


def _new_vehicle(out: Path, vehicle: str, config: str | None, embodiment: str) -> VehicleSpec:
    """The imported vehicle's VehicleSpec, its name checked to be new in the dataset ``out``."""
    from kinofleet.data.dataset import check_new_names

    spec = VehicleSpec.create(vehicle, _parse_config(config), embodiment)
    check_new_names(out, [spec.name])
    return spec


def _import_into(out: Path, run_import) -> None:
    """Run an importer, append its vehicle to ``out`` atomically and print the summary."""
    from kinofleet.data.dataset import add_vehicles

    t0 = time.perf_counter()
    result = run_import()
    ds = add_vehicles(out, [result.vehicle])
    _import_summary(out, ds, result, time.perf_counter() - t0)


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
    embodiment: Annotated[str, typer.Option(help=EMBODIMENT_HELP)] = "four_wheel",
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
    from kinofleet.data.importers.bag import BagImportOptions, import_bag
    from kinofleet.data.importers.resample import ResampleOptions

    with user_errors():
        spec = _new_vehicle(out, vehicle, config, embodiment)
        options = BagImportOptions(
            pose_topic=pose_topic, cmd_topic=cmd_topic, steer_field=steer_field, speed_field=speed_field,
            steer_unit=steer_unit, max_steer=max_steer, wheelbase=wheelbase, time_source=time_source,
            resample=ResampleOptions(rate_hz=rate, max_gap_s=max_gap, trajectory_length_s=trajectory_length),
        )  # fmt: skip
        _import_into(out, lambda: import_bag(bags, spec, options))


@import_app.command("csv")
def import_csv_cmd(
    files: Annotated[list[Path], typer.Argument(help="CSV files, one log each.")],
    out: Annotated[Path, typer.Option("--out", help="Fleet dataset folder to create or append to.")],
    vehicle: Annotated[str, typer.Option("--vehicle", help="Name of the new vehicle.")],
    config: Annotated[str | None, typer.Option(help="ALPHA_M,MU_F,ALPHA_S if known (default: unknown).")] = None,
    embodiment: Annotated[str, typer.Option(help=EMBODIMENT_HELP)] = "four_wheel",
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
    from kinofleet.data.importers.commands import SteerOptions
    from kinofleet.data.importers.csvlog import CsvImportOptions, import_csv, parse_columns
    from kinofleet.data.importers.resample import ResampleOptions

    with user_errors():
        spec = _new_vehicle(out, vehicle, config, embodiment)
        options = CsvImportOptions(
            columns=parse_columns(columns), time_unit=time_unit, angle_unit=angle_unit,
            steer=SteerOptions(steer_unit, max_steer, wheelbase),
            resample=ResampleOptions(rate_hz=rate, max_gap_s=max_gap, trajectory_length_s=trajectory_length),
        )  # fmt: skip
        _import_into(out, lambda: import_csv(files, spec, options))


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
    from kinofleet.data.exporters import export_vehicle_bag

    with user_errors():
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
