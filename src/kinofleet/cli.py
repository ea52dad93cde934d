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
console = Console()
err_console = Console(stderr=True)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a :class:`KinofleetError` into a one-line message and exit code 2."""
    try:
        yield
    except KinofleetError as e:
        err_console.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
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


def load_fleet_file(path: Path):
    """Read a fleet YAML file: a list (or ``vehicles:`` list) of {name, configuration, embodiment}."""
    import yaml

    from kinofleet.vehicle import VehicleSpec

    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as e:
        raise KinofleetError(f"{path}: cannot read ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise KinofleetError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    items = doc.get("vehicles") if isinstance(doc, dict) else doc
    if not isinstance(items, list) or not items:
        raise KinofleetError(f"{path}: expected a non-empty list 'vehicles' of {{name, configuration}} entries")
    specs = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "name" not in item or "configuration" not in item:
            raise KinofleetError(f"{path}: vehicles[{i}] must have 'name' and 'configuration' [alpha_m, mu_f, alpha_s]")
        try:
            specs.append(
                VehicleSpec.create(str(item["name"]), item["configuration"], item.get("embodiment", "four_wheel"))
            )
        except KinofleetError as e:
            raise KinofleetError(f"{path}: vehicles[{i}]: {e}") from None
    return specs


def _resolve_fleet(vehicles: list[str], fleets: list[str]):
    from kinofleet.vehicle import NAMED_FLEETS, parse_vehicle_arg

    specs = [parse_vehicle_arg(v) for v in vehicles]
    for f in fleets:
        if f in NAMED_FLEETS:
            specs += list(NAMED_FLEETS[f])
        else:
            path = Path(f)
            if path.suffix.lower() not in (".yaml", ".yml") and not path.exists():
                raise KinofleetError(f"--fleet {f!r}: expected {' or '.join(NAMED_FLEETS)} or a YAML file")
            specs += load_fleet_file(path)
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
    seed: Annotated[int, typer.Option(help="Seed of every random draw.")] = 0,
    workers: Annotated[int | None, typer.Option(help="Worker processes (default: all cores).")] = None,
) -> None:
    """Simulate vehicles with the exploration driver and write (or append to) a fleet dataset."""
    with user_errors():
        import mujoco

        from kinofleet.dataset import NewVehicle, add_vehicles, check_new_names
        from kinofleet.simulator import default_workers, simulate_fleet

        specs = _resolve_fleet(vehicle, fleet)
        check_new_names(out_dir, [s.name for s in specs])
        n_workers = default_workers() if workers is None else workers
        t0 = time.perf_counter()
        with _progress() as progress:
            task = progress.add_task(f"simulating ({n_workers} workers)", total=len(specs) * trajectories)
            results = simulate_fleet(
                specs, trajectories, seed=seed, duration=duration, workers=n_workers,
                progress=lambda n: progress.advance(task, n),
            )  # fmt: skip
        wall = time.perf_counter() - t0
        source = {
            "kind": "simulated",
            "simulator": f"mujoco {mujoco.__version__}",
            "driver": "sinusoidal exploration (paper §V-A)",
            "seed": seed,
            "duration_s": duration,
            "kinofleet_version": __version__,
        }
        ds = add_vehicles(
            out_dir,
            [
                NewVehicle(r.spec, r.rows, (r.steps_per_trajectory,) * r.n_trajectories, source, r.discarded)
                for r in results
            ],
        )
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
# --- end of importers and exporters -------------------------------------------------------------


@app.command()
def version() -> None:
    """Print the kinofleet version."""
    console.print(__version__)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
