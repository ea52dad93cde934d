"""``kinofleet build-kb``, ``neighbors`` and ``plot-latent``: the mobility representation (paper §III-B, §III-C)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from kinofleet.cli.common import OOD_RULE_HELP, app, console, err_console, progress_bar, stop, user_errors
from kinofleet.errors import KinofleetError
from kinofleet.fleet.config import DEFAULT_RULE, RULES

# The library modules that load torch or pyarrow are imported inside the commands (fast --help).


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
    from kinofleet.backends import check_backend, runs_in_workers
    from kinofleet.fleet.encoder_training import PROFILES
    from kinofleet.fleet.knowledge_base import build_knowledge_base
    from kinofleet.fleet.vehicle_models import train_fleet_models

    with user_errors():
        if profile not in PROFILES:
            raise KinofleetError(f"--profile {profile!r}: expected one of {', '.join(PROFILES)}")
        check_backend(backend, workers=workers, address=address)
        total = max_iters or PROFILES[profile].iterations
        state = {"sep": float("nan")}
        progress = progress_bar()  # started at the first training step, after the inputs are validated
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
                extra_stage=train_models if models else None, beside=runs_in_workers(backend, workers),
            )  # fmt: skip
            progress.update(task, completed=total)
        finally:
            stop(progress)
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
    from kinofleet.data.dataset import FleetDataset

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
    ood_rule: Annotated[str, typer.Option("--ood-rule", help=OOD_RULE_HELP)] = DEFAULT_RULE,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON (with the verdict's evidence).")] = False,
) -> None:
    """Mobility neighbours of a new vehicle, with distances and weights, and the out-of-distribution verdict."""
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.fleet import ood
    from kinofleet.fleet.knowledge_base import KnowledgeBase
    from kinofleet.fleet.neighbors import identify

    with user_errors():
        if ood_rule not in RULES:
            raise KinofleetError(f"--ood-rule {ood_rule!r}: expected one of {', '.join(RULES)}")
        kb = KnowledgeBase.open(kb_dir)
        ds = FleetDataset.open(new_dir)
        entry = ds.resolve_vehicle(vehicle)
        trans = ds.first_transitions(entry.name, trajectories)
        res = identify(kb, trans, entry.spec.configuration, unconditional, vehicle=entry.name)
        config = None if unconditional else entry.spec.configuration
        verdict = ood.judge(kb, res, ood_rule, lambda e: ds.first_transitions(entry.name, trajectories, e), config)
        for w in res.warnings:
            err_console.print(f"[yellow]warning:[/] {w}", highlight=False)
        if as_json:
            doc = {**res.to_json(), "out_of_distribution": verdict.out_of_distribution, "verdict": verdict.to_json()}
            sys.stdout.write(json.dumps(doc, indent=2) + "\n")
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
        if res.neighbors:
            console.print(f"neighbours: {', '.join(f'{n.name} (w={n.weight:.2f})' for n in res.neighbors)}")
        if verdict.out_of_distribution:
            console.print(
                f"[bold red]{entry.name} is out of distribution[/] ({escape(verdict.describe())}); "
                "adapting from this fleet would likely hurt.", highlight=False,
            )  # fmt: skip
        else:
            console.print(f"in distribution ({escape(verdict.describe())})", highlight=False)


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
    from kinofleet.fleet.knowledge_base import KnowledgeBase
    from kinofleet.fleet.latent_plot import plot_kb_latent

    with user_errors():
        kb = KnowledgeBase.open(kb_dir)
        new = None if new_dir is None else _load_new(new_dir, vehicle, trajectories)
        path = plot_kb_latent(kb, out, unconditional=unconditional, new=new)
        console.print(f"wrote {path}")
