"""``kinofleet train``, ``evaluate``, ``adapt``, ``baseline`` and ``finetune``: models of a new vehicle.

Every command dispatches through the method registry (:mod:`kinofleet.methods`).
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from kinofleet.adapt.config import DEFAULT_BATCH, DEFAULT_STEPS, AdaptationConfig
from kinofleet.cli.common import (
    OOD_RULE_HELP,
    STATE_HELP,
    app,
    console,
    default_threads,
    err_console,
    parse_state,
    positive,
    print_estimate,
    progress_bar,
    step_progress,
    user_errors,
)
from kinofleet.errors import KinofleetError
from kinofleet.fleet.config import DEFAULT_RULE, RULES, TrainConfig

# The method registry and the library modules (torch, pyarrow) are imported inside the commands, so that
# `kinofleet --help` and every `--help` start at once (tests/test_cli_start.py); the settings above are light.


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
    ] = TrainConfig.steps,
    batch: Annotated[int, typer.Option(help="Windows of 16 steps per gradient step.")] = TrainConfig.batch_size,
    state: Annotated[str, typer.Option(help=STATE_HELP)] = "paper",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
    no_estimate: Annotated[
        bool,
        typer.Option(
            "--no-estimate",
            help="Skip the model's error estimate (one more training per fold of trajectories, at most 3 folds).",
        ),
    ] = False,
) -> None:
    """Train a kinodynamics model on one vehicle's data (From Scratch baseline, neighbour models)."""
    from kinofleet import methods
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.methods import NewVehicle, check_model_out, kinodynamics

    with user_errors():
        extended = parse_state(state)
        positive(steps, "--steps")
        positive(batch, "--batch")
        if trajectories is not None:
            positive(trajectories, "--trajectories")
        check_model_out(out)
        ds = FleetDataset.open(fleet_dir)
        entry = ds.vehicle(vehicle)
        n = entry.trajectories if trajectories is None else trajectories
        if n > entry.trajectories:
            raise KinofleetError(
                f"{fleet_dir / 'fleet.json'}: vehicle {vehicle!r} has {entry.trajectories} trajectories, "
                f"--trajectories asks for {n}"
            )
        settings = kinodynamics.Settings(
            config=TrainConfig(steps=steps, batch_size=batch), extended=extended, estimate=not no_estimate
        )
        with progress_bar() as progress:
            task = progress.add_task(f"training {vehicle}{'' if no_estimate else ' (then its estimate)'}", total=steps)
            adapted = methods.get("kinodynamics").adapt(
                NewVehicle(ds, vehicle, n), out, seed=seed, settings=settings,
                progress=lambda k: progress.advance(task, k),
            )  # fmt: skip
            progress.update(task, completed=steps)
        t = adapted.record["training"]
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
        print_estimate(out, adapted.record)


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
    from kinofleet.fleet.evaluate import evaluate_folder

    with user_errors():
        res = evaluate_folder(model_dir, test_dir, vehicle=vehicle, scales=scales, min_start=min_start)
        score, name, source, min_start = res.score, res.vehicle, res.metric_scales_source, res.min_start
        out = res.to_json(model_dir, test_dir)
        if as_json:
            sys.stdout.write(json.dumps(out, indent=2) + "\n")
            return
        table = Table(title=f"{model_dir} on {name!r} ({res.trajectories} test trajectories, {score.windows} windows)")
        est = res.estimate
        table.add_column("metric")
        table.add_column("mean ± std over windows")
        if est is not None:
            table.add_column("estimated when made (measured / estimated)")

        def row(label: str, measured: str, value: float | None = None, key: str | None = None, unit: str = "") -> None:
            cells = [label, measured]
            if est is not None:
                cells.append("-" if key is None else f"{est[key]:.4f}{unit} ({value / est[key]:.2f}x)")
            table.add_row(*cells)

        row("rollout MSE (6 dims, standardised)", f"{score.rollout_mse:.4f} ± {score.rollout_mse_std:.4f}",
            score.rollout_mse, "rollout_mse")  # fmt: skip
        row("rollout MSE (5 dims, no dz)", f"{score.rollout_mse_5d:.4f} ± {score.rollout_mse_5d_std:.4f}",
            score.rollout_mse_5d, "rollout_mse_5d")  # fmt: skip
        row(
            f"position error at the horizon ({score.horizon} steps)",
            f"{score.horizon_position_error_m:.3f} ± {score.horizon_position_error_std_m:.3f} m",
            score.horizon_position_error_m, "position_error_m", " m",
        )  # fmt: skip
        row("MSE per dimension", ", ".join(f"{k} {v:.3f}" for k, v in score.per_dimension.items()))
        if (sp := res.spread) is not None:
            rx, ry = sp["radius_90_m"]
            row(f"predictive spread: 90 % region of the position at {score.horizon} steps",
                f"covers {100 * sp['coverage_90']:.0f} % of windows (NLL {sp['nll']:.2f}; mean radii {rx:.2f} x {ry:.2f} m)")  # fmt: skip
        table.caption = f"metric scales: {source}" + (f"; windows from transition {min_start} on" if min_start else "")
        if est is not None:
            folds = "" if "fold" in est["method"] else f", {len(est['folds'])} folds"  # "3-fold by trajectory" says it
            table.caption += f"; estimate: {est['method']}{folds}"
        console.print(table)


@app.command()
def adapt(
    kb_dir: Annotated[Path, typer.Argument(help="Knowledge base (from build-kb).")],
    new_dir: Annotated[Path, typer.Argument(help="Fleet dataset holding the new vehicle's few trajectories.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create (new or empty).")],
    vehicle: Annotated[str | None, typer.Option(help="The new vehicle (default: the dataset's only one).")] = None,
    trajectories: Annotated[
        int | None,
        typer.Option(help="How many of its first trajectories to use (default 3; with --from, all of them)."),
    ] = None,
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
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            help="Out of distribution: paper, adapt anyway (else refused); kinofleet, fine-tune from the fleet "
            "anyway (else the most accurate of it, a bicycle fit and a model from scratch, by held-out estimate).",
        ),
    ] = False,
    strict: Annotated[
        bool,
        typer.Option("--strict", help="kinofleet: refuse an out-of-distribution vehicle (exit 2), as the paper does."),
    ] = False,
    ood_rule: Annotated[str, typer.Option("--ood-rule", help=OOD_RULE_HELP)] = DEFAULT_RULE,
    new_weight: Annotated[
        float,
        typer.Option(
            "--new-weight",
            help="Beyond the paper: also train on the new trajectories with this share of batch and loss (0-0.9).",
        ),
    ] = 0.0,
    state: Annotated[str, typer.Option(help=STATE_HELP + " auto: the knowledge base's models'.")] = "auto",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
    method: Annotated[
        str,
        typer.Option(
            help="kinofleet (default: kinofleet's own method, the most accurate measured) or paper (the paper's CAR)."
        ),
    ] = "kinofleet",
    pretrained: Annotated[
        Path | None,
        typer.Option(
            help="kinofleet's pretrained fleet models (default: KB_DIR/kinofleet, trained on first use; "
            "with --from, the ones MODEL was adapted from)."
        ),
    ] = None,
    no_estimate: Annotated[
        bool,
        typer.Option(
            "--no-estimate",
            help="Skip the model's error estimate (leave one trajectory out: one more adaptation per trajectory).",
        ),
    ] = False,
    from_model: Annotated[
        Path | None,
        typer.Option(
            "--from",
            help="kinofleet: update this model of the same vehicle with NEW_DIR's newly imported logs, also "
            "training on its old data (weighted below the new); it is only written if --out names it.",
        ),
    ] = None,
    old_weight: Annotated[
        float | None,
        typer.Option("--old-weight", help="With --from: old : new windows per batch (default: the decided default)."),
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            help="kinofleet: CPU threads to train the model and its estimate's folds on, split over them (the same "
            "model on any count; default: 2, or 1 on a one-core machine).",
        ),
    ] = None,
) -> None:
    """Adapt a model to a new vehicle from its few trajectories: kinofleet's method, or the paper's CAR (§III-D)."""
    from kinofleet import methods
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.fleet.knowledge_base import KnowledgeBase
    from kinofleet.methods import NewVehicle, car, check_model_out

    with user_errors():
        if method not in ("kinofleet", "paper"):
            raise KinofleetError(f"--method {method!r}: expected kinofleet or paper")
        if ood_rule not in RULES:
            raise KinofleetError(f"--ood-rule {ood_rule!r}: expected one of {', '.join(RULES)}")
        if old_weight is not None and from_model is None:
            raise KinofleetError("--old-weight: weighs a model's old data in an update; add --from MODEL")
        if from_model is not None and method != "kinofleet":
            raise KinofleetError("--from: updates a model of kinofleet's method; drop --method paper")
        if threads is not None and method != "kinofleet":
            raise KinofleetError("--threads: an option of kinofleet's method; drop --method paper")
        threads = default_threads() if threads is None else threads
        if from_model is not None:
            from kinofleet.cli.update import update_kinofleet

            update_kinofleet(kb_dir, new_dir, out, from_model, vehicle=vehicle, trajectories=trajectories,
                             steps=steps, batch=batch, strict=strict, ood_rule=ood_rule, pretrained=pretrained,
                             seed=seed, estimate=not no_estimate, old_weight=old_weight, threads=threads,
                             paper_only={"--no-mn": no_mn, "--no-wd": no_wd, "--no-wl": no_wl, "--no-gr": no_gr,
                                         "--cold-start": cold_start, "--unconditional": unconditional,
                                         "--new-weight": new_weight != 0.0, "--state": state != "auto"},
                             force=force)  # fmt: skip
            return
        trajectories = 3 if trajectories is None else trajectories
        if method == "kinofleet":
            _adapt_kinofleet(kb_dir, new_dir, out, vehicle=vehicle, trajectories=trajectories, steps=steps,
                             batch=batch, force=force, strict=strict, ood_rule=ood_rule, pretrained=pretrained,
                             seed=seed, estimate=not no_estimate, threads=threads,
                             paper_only={"--no-mn": no_mn, "--no-wd": no_wd, "--no-wl": no_wl, "--no-gr": no_gr,
                                         "--cold-start": cold_start, "--unconditional": unconditional,
                                         "--new-weight": new_weight != 0.0, "--state": state != "auto"})  # fmt: skip
            return
        if strict:
            raise KinofleetError("--strict: the paper's CAR refuses an out-of-distribution vehicle already")
        steps = DEFAULT_STEPS if steps is None else steps
        batch = DEFAULT_BATCH if batch is None else batch
        positive(steps, "--steps")
        positive(batch, "--batch")
        positive(trajectories, "--trajectories")
        if not 0.0 <= new_weight <= 0.9:
            raise KinofleetError(f"--new-weight: expected a share between 0 and 0.9, got {new_weight}")
        want_extended = parse_state(state, allow_auto=True)
        check_model_out(out)
        new = FleetDataset.open(new_dir)
        entry = new.resolve_vehicle(vehicle)
        if trajectories > entry.trajectories:  # before opening the knowledge base: the cheap check first
            new.first_transitions(entry.name, trajectories)
        kb = KnowledgeBase.open(kb_dir)
        config = AdaptationConfig(
            steps=steps, batch_size=batch, weighted_aggregation=not no_wd, weighted_loss=not no_wl,
            gradient_regulation=not no_gr, warm_start=not cold_start, new_data_weight=new_weight,
        )  # fmt: skip
        settings = car.Settings(
            config=config,
            mobility_neighbors=not no_mn,
            unconditional=unconditional,
            force=force,
            ood_rule=ood_rule,
            extended=want_extended,
            estimate=not no_estimate,
        )
        with step_progress(f"adapting to {entry.name}", steps) as on_steps:
            adapted = methods.get("car").adapt(
                NewVehicle(new, entry.name, trajectories, kb=kb), out, seed=seed, settings=settings,
                warn=lambda w: err_console.print(f"[yellow]warning:[/] {w}", highlight=False), progress=on_steps,
            )  # fmt: skip
        rec, ident = adapted.record, adapted.record["identification"]

        a = rec["adaptation"]
        mode = "all fleet vehicles, uniform (--no-mn)" if ident is None else f"{ident['mode']} encoder"
        table = Table(
            title=f"{out}: {entry.name} adapted from {len(adapted.summary['neighbors'])} neighbour(s) ({mode})"
        )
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
        print_estimate(out, rec)


def _adapt_kinofleet(
    kb_dir, new_dir, out, *, vehicle, trajectories, steps, batch, force, strict, ood_rule, pretrained, seed,
    paper_only, estimate, threads,
):  # fmt: skip
    """``adapt --method kinofleet``: the fleet model fine-tuned with rehearsal (kinofleet.methods.kinofleet)."""
    from kinofleet import methods
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.fleet.knowledge_base import KnowledgeBase
    from kinofleet.methods import NewVehicle, check_model_out, kinofleet

    given = [opt for opt, on in paper_only.items() if on]
    if given:
        raise KinofleetError(f"{', '.join(given)}: options of the paper's CAR; add --method paper")
    if force and strict:
        raise KinofleetError("--force and --strict contradict each other: give one")
    base = kinofleet.Settings().config
    config = replace(
        base, steps=base.steps if steps is None else steps, batch_size=base.batch_size if batch is None else batch
    )
    positive(config.steps, "--steps")
    positive(trajectories, "--trajectories")
    check_model_out(out)
    new = FleetDataset.open(new_dir)
    entry = new.resolve_vehicle(vehicle)
    if trajectories > entry.trajectories:
        new.first_transitions(entry.name, trajectories)
    kb = KnowledgeBase.open(kb_dir)
    with step_progress(f"adapting to {entry.name}", config.steps) as on_steps:
        adapted = methods.get("kinofleet").adapt(
            NewVehicle(new, entry.name, trajectories, kb=kb, pretrained=pretrained), out, seed=seed,
            settings=kinofleet.Settings(config=config, force=force, strict=strict, ood_rule=ood_rule,
                                        estimate=estimate, threads=threads),  # fmt: skip
            progress=on_steps,
            warn=lambda w: err_console.print(escape(w), highlight=False, soft_wrap=True),
        )  # fmt: skip
    choice = adapted.record.get("choice") or {}
    if choice.get("chosen", "fleet") != "fleet":  # out of distribution: a fleet-free model was more accurate
        console.print(f"{out}: {kinofleet.CANDIDATES[choice['chosen']]} of {entry.name} on {trajectories} trajectories")
        print_estimate(out, adapted.record)
        return
    a = adapted.record["adaptation"]
    table = Table(title=f"{out}: {entry.name} adapted by kinofleet's method from {len(a['neighbors'])} neighbour(s)")
    for col in ("neighbour", "distance", "weight"):
        table.add_column(col)
    for n in a["neighbors"]:
        table.add_row(n["name"], "-" if n["distance"] is None else f"{n['distance']:.4f}", f"{n['weight']:.3f}")
    cond = "configuration" if a["settings"]["condition"] == "configuration" else "mobility latent"
    table.caption = (
        f"fleet model conditioned on the {cond}; {a['settings']['steps']} steps in {a['wall_s']:.1f} s, "
        f"half of each batch from the {trajectories} new trajectories, half rehearsing the neighbours"
    )
    console.print(table)
    print_estimate(out, adapted.record)


@app.command()
def baseline(
    method: Annotated[str, typer.Argument(help="maml (meta-training) or anycar (pre-training).")],
    fleet_dir: Annotated[Path, typer.Argument(help="Training fleet dataset.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create (new or empty).")],
    profile: Annotated[str, typer.Option(help="Budget: quick or paper (see docs/decisions.md).")] = "paper",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
) -> None:
    """Meta-train MAML or pre-train AnyCar on a fleet (paper §VI, docs/protocol.md §9); fine-tune with `finetune`."""
    from kinofleet import methods
    from kinofleet.methods import check_model_out, pretrained_methods

    with user_errors():
        baselines = pretrained_methods()
        if method not in baselines:
            raise KinofleetError(f"baseline {method!r}: expected {' or '.join(baselines)}")
        check_model_out(out)
        pre = methods.get(method).pretraining
        if profile not in pre.profiles:
            raise KinofleetError(f"--profile {profile!r}: expected one of {', '.join(pre.profiles)}")
        with step_progress(f"{method} on {fleet_dir}", pre.steps(profile)) as on_steps:
            rec = pre.run(fleet_dir, out, profile=profile, seed=seed, progress=on_steps)
        t = rec.get("training", {})
        console.print(
            f"{out}: {pre.label} "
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
    no_estimate: Annotated[
        bool,
        typer.Option(
            "--no-estimate",
            help="Skip the model's error estimate (one more fine-tuning per trajectory held out, at most 3 folds).",
        ),
    ] = False,
) -> None:
    """Fine-tune a MAML or AnyCar baseline on a new vehicle's first N trajectories (paper §VI)."""
    from kinofleet import methods
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.methods import NewVehicle, check_model_out, pretrained_methods
    from kinofleet.methods.base import FinetuneSettings
    from kinofleet.models.folders import load_folder

    with user_errors():
        positive(trajectories, "--trajectories")
        check_model_out(out)
        meta = load_folder(model_dir).meta
        method = meta.get("method")
        if method not in pretrained_methods():
            raise KinofleetError(
                f"{model_dir / 'config.json'}: not a baseline folder (method {method!r}); make one with kinofleet baseline"
            )
        new = FleetDataset.open(new_dir)
        entry = new.resolve_vehicle(vehicle)
        target = NewVehicle(new, entry.name, trajectories, pretrained=model_dir)
        with step_progress(f"fine-tuning {method} on {entry.name}", None) as on_steps:
            settings = FinetuneSettings(estimate=not no_estimate)
            rec = methods.get(method).adapt(target, out, seed=seed, settings=settings, progress=on_steps).record
        ft = rec.get("finetuning") or rec.get("training") or {}
        console.print(
            f"{out}: {method} fine-tuned on {trajectories} trajectories of {entry.name} "
            f"({ft.get('steps_run', '?')} steps, best at {ft.get('best_step', '?')}, {ft.get('wall_s', float('nan')):.1f} s). "
            f"Score it: kinofleet evaluate {out} TEST_DIR --min-start 100"
        )
        print_estimate(out, rec)


@app.command()
def fit(
    method: Annotated[str, typer.Argument(help="bicycle (a dynamic bicycle model, least squares).")],
    new_dir: Annotated[Path, typer.Argument(help="Fleet dataset holding the new vehicle.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create (new or empty).")],
    trajectories: Annotated[int, typer.Option(help="Fit to its first N trajectories.")] = 3,
    vehicle: Annotated[str | None, typer.Option(help="The new vehicle (default: the dataset's only one).")] = None,
    scales: Annotated[
        Path | None,
        typer.Option(help="Fleet dataset or knowledge base whose metric scales the fit uses (default: NEW_DIR's)."),
    ] = None,
    state: Annotated[
        str, typer.Option(help=STATE_HELP + " The bicycle model reads v_lat from the extended one.")
    ] = "extended",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.", min=0)] = 0,
    no_estimate: Annotated[
        bool,
        typer.Option(
            "--no-estimate",
            help="Skip the model's error estimate (one more fit per trajectory held out, at most 3 folds).",
        ),
    ] = False,
) -> None:
    """Fit a physics baseline to a new vehicle's first N trajectories (no fleet; docs/protocol.md §12)."""
    from kinofleet import methods
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.fleet.evaluate import metric_scales_of
    from kinofleet.fleet.knowledge_base import KnowledgeBase
    from kinofleet.methods import NewVehicle, bicycle, check_model_out

    with user_errors():
        if method != "bicycle":
            raise KinofleetError(f"fit {method!r}: expected bicycle")
        positive(trajectories, "--trajectories")
        extended = parse_state(state)
        check_model_out(out)
        new = FleetDataset.open(new_dir)
        entry = new.resolve_vehicle(vehicle)
        given = None if scales is None else tuple(float(x) for x in metric_scales_of(scales))
        fleet = None  # of the given scales: the estimate's coverage is of its driving, where it is at hand
        if scales is not None:
            fleet = KnowledgeBase.open(scales).fleet_path if (scales / "manifest.json").is_file() else scales
            fleet = fleet if (fleet / "fleet.json").is_file() else None
        settings = bicycle.Settings(
            extended=extended, metric_scales=given, metric_scales_source=None if scales is None else str(scales),
            estimate=not no_estimate, fleet=fleet,
        )  # fmt: skip
        with step_progress(f"fitting a bicycle model to {entry.name}", None) as on_steps:
            adapted = methods.get("bicycle").adapt(
                NewVehicle(new, entry.name, trajectories), out, seed=seed, settings=settings, progress=on_steps
            )
        f = adapted.summary["fit"]
        console.print(
            f"{out}: bicycle model of {entry.name} fitted on {trajectories} trajectories ({f['state_kind']} state, "
            f"{f['windows']} windows, {f['nfev']} evaluations, {f['wall_s']:.1f} s; fit 5-D MSE {f['fit_mse_5d']:.4f}). "
            f"Score it: kinofleet evaluate {out} TEST_DIR"
        )
        print_estimate(out, adapted.record)
