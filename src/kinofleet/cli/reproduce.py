"""``kinofleet reproduce``, ``demo`` and ``version``: the paper's experiments on our simulator (paper §VI)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from kinofleet._version import __version__
from kinofleet.cli.common import app, console, err_console, progress_bar, stop, user_errors
from kinofleet.errors import KinofleetError

# The experiments (torch, mujoco, pyarrow) are imported inside the commands (fast --help).


def _run_reproduce(profile, out: Path, **kwargs):
    """Run :func:`kinofleet.experiments.reproduce.reproduce` with a stage display; returns the run."""
    from kinofleet.experiments.reproduce import reproduce as run_reproduce

    progress = progress_bar()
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
        stop(progress)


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
    profile: Annotated[str, typer.Option(help="quick, paper, physical, or a profile YAML file.")] = "quick",
    seeds: Annotated[
        int | None,
        typer.Option(
            help="Seeds (default: the profile's); each trains its own encoder, fleet models and pretrainings."
        ),
    ] = None,
    tables: Annotated[str | None, typer.Option(help="Comma-separated subset of I,II,III,IV,V,beyond.")] = None,
    methods: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated methods of the beyond table (default: all of "
            "kinofleet,car,anycar,maml,bicycle,oracle; oracle: kinofleet's model on all of the vehicle's data)."
        ),
    ] = None,
    workers: Annotated[int | None, typer.Option(help="Worker processes (default: all cores).")] = None,
    backend: Annotated[str, typer.Option(help="local (process pool) or ray.")] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray).")] = None,
    fresh: Annotated[bool, typer.Option("--fresh", help="Ignore (and delete) the cached stages.")] = False,
) -> None:
    """Regenerate the paper's Tables I-IV and figures on our simulator (paper §VI, docs/protocol.md §10)."""
    from kinofleet.experiments.profiles import load_profile
    from kinofleet.experiments.report import count_reproduced
    from kinofleet.experiments.seeds import per_seed_counts

    with user_errors():
        prof = load_profile(profile)
        wanted = None if tables is None else [t.strip() for t in tables.split(",") if t.strip()]
        few = None if methods is None else [m.strip() for m in methods.split(",") if m.strip()]
        run = _run_reproduce(
            prof,
            out,
            seeds=seeds,
            tables=wanted,
            methods=few,
            workers=workers,
            backend=backend,
            address=address,
            fresh=fresh,
        )
        console.print(_timing_table(run))
        res = run.results

        n_ok, n_test = count_reproduced(res["claims"])
        per_seed = res.get("claims_per_seed", [])  # several seeds: each seed's own count too
        each = f" (per seed {per_seed_counts(per_seed)})" if per_seed else ""
        console.print(
            f"{n_ok} of the paper's {n_test} testable claims reproduced on our simulator{each}; "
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
    """The main job on a built-in default: for one new vehicle of the quick profile, kinofleet's method (the
    default of `kinofleet adapt`) beside CAR, the best neighbour model and From Scratch, and its latent figure."""
    from kinofleet.experiments.profiles import load_profile
    from kinofleet.experiments.report import best_neighbor_comparison, kinofleet_comparison

    with user_errors():
        prof = load_profile("quick")
        if vehicle not in prof.tables["I"]:
            raise KinofleetError(f"--vehicle {vehicle!r}: expected one of {', '.join(prof.tables['I'])}")
        # Table I (CAR, its neighbours, From Scratch) and, of the beyond table, kinofleet's method only: the
        # same cells as a full quick run's, so a demo in a full run's folder only re-renders its report
        demo_prof = prof.restricted({"I": (vehicle,), "beyond": (vehicle,)}, beyond_methods=("kinofleet",))
        run = _run_reproduce(demo_prof, out, workers=workers)
        res = run.results
        cmp = best_neighbor_comparison(res["tables"]["I"])
        mine = kinofleet_comparison(res["tables"]["beyond"])
        table = Table(title=f"{vehicle}: rollout MSE on its held-out test trajectories (lower is better)")
        for col in ("model", "latent distance", "rollout MSE ± std", "position error at 16 steps"):
            table.add_column(col)
        for key in ("kinofleet", "car", "best_neighbor", "scratch"):
            if (r := mine[key]) is not None:
                dist = "-" if r["distance"] is None else f"{r['distance']:.4f}"
                table.add_row(r["label"], dist, f"{r['mse']:.3f} ± {r['mse_std']:.3f}", f"{r['pos_err_m']:.3f} m")
        table.caption = "kinofleet: the default of `kinofleet adapt`; CAR: `kinofleet adapt --method paper`"
        console.print(table)
        ident = res["identification"][vehicle]["conditional"]
        p = res["profile"]
        if ident["out_of_distribution"]:
            found = "no training vehicle within the threshold (out of distribution; adapted anyway for the demo)"
        else:
            found = ", ".join(f"{n['name']} (weight {n['weight']:.2f})" for n in ident["neighbors"])
        change = cmp["change"]
        if change is not None:
            verdict = (
                f"CAR's rollout error is {100 * change:.0f} % lower than its best neighbour's model"
                if change > 0
                else f"CAR did not improve on its best neighbour's model ({100 * -change:.0f} % higher error)"
            )
        else:
            verdict = "no neighbour model to compare with"
        n3, n_many = p["new"]["adapt_trajectories"], p["new"]["scratch_trajectories"]
        refs = {"car": "CAR's", "best_neighbor": "its best neighbour's model",
                "scratch": f"From Scratch on {n_many} trajectories"}  # fmt: skip
        versus = [_versus(mine["change"][k], name, mine[k]["mse"]) for k, name in refs.items() if k in mine["change"]]
        ours = (
            f"kinofleet's own method (the default of `kinofleet adapt`), from the same {n3} trajectories, has a rollout "
            f"error of {mine['kinofleet']['mse']:.3f}: {_joined(versus)}."
            if mine["kinofleet"] is not None
            else "kinofleet's own method did not run."
        )
        console.print(
            f"Simulated the paper's 8 training vehicles ({p['fleet']['trajectories']} trajectories of "
            f"{p['fleet']['duration_s']:.0f} s each) and the new vehicle {vehicle}, trained the mobility encoder "
            f"and one kinodynamics model per training vehicle (quick budget), and from {n3} "
            f"trajectories (one minute) of {vehicle} found its mobility neighbours: {found}. {verdict}. {ours} "
            f"Results: [bold]{run.results_md}[/]; latent-space figure: [bold]{run.root / 'figures' / f'latent-{vehicle}.png'}[/]."
        )


def _versus(change: float, name: str, mse: float) -> str:
    """``21 % lower than CAR's (0.089)``: a relative change of the rollout error, in words."""
    if abs(change) < 0.005:
        return f"on par with {name} ({mse:.3f})"
    return f"{100 * abs(change):.0f} % {'lower' if change > 0 else 'higher'} than {name} ({mse:.3f})"


def _joined(parts: list[str]) -> str:
    if not parts:
        return "nothing to compare with"
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]


@app.command()
def version() -> None:
    """Print the kinofleet version."""
    console.print(__version__)
