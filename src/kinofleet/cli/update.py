"""``kinofleet adapt --from MODEL``: update a kinofleet model with newly imported logs (kinofleet.methods.kinofleet.update).

A helper of the ``adapt`` command (:mod:`kinofleet.cli.models`), which parses the options.
"""

from __future__ import annotations

from pathlib import Path

from rich.markup import escape
from rich.table import Table

from kinofleet.cli.common import console, err_console, positive, print_estimate, step_progress
from kinofleet.errors import KinofleetError


def update_kinofleet(
    kb_dir: Path, new_dir: Path, out: Path, from_model: Path, *, vehicle, trajectories, steps, batch, strict, ood_rule,
    pretrained, seed, estimate, old_weight, paper_only, force, threads=1,
) -> None:  # fmt: skip
    """Check the options, update ``from_model`` with ``new_dir``'s trajectories into ``out`` and print what it did."""
    from kinofleet.data.dataset import FleetDataset
    from kinofleet.fleet.knowledge_base import KnowledgeBase
    from kinofleet.methods import NewVehicle, kinofleet

    given = [opt for opt, on in paper_only.items() if on]
    if given:
        raise KinofleetError(f"{', '.join(given)}: options of the paper's CAR; add --method paper (without --from)")
    if force:
        raise KinofleetError("--force: an update keeps the fine-tuned fleet model anyway; --strict refuses instead")
    for value, option in ((steps, "--steps"), (batch, "--batch"), (trajectories, "--trajectories")):
        if value is not None:
            positive(value, option)
    settings = kinofleet.UpdateSettings(
        steps=steps, batch_size=batch, strict=strict, ood_rule=ood_rule, estimate=estimate, threads=threads,
        **({} if old_weight is None else {"old_weight": old_weight}),
    )  # fmt: skip
    _, meta = kinofleet.updatable(from_model)  # the cheap checks first: the folder, then the new data
    new = FleetDataset.open(new_dir)
    if vehicle is None and (meta.get("vehicle") or {}).get("name") in new.names:
        vehicle = meta["vehicle"]["name"]  # the model's vehicle, where the new dataset holds it
    entry = new.resolve_vehicle(vehicle)
    n = entry.trajectories if trajectories is None else trajectories
    new.first_transitions(entry.name, n)  # a count beyond the recorded ones: the one-line error, before the KB
    kb = KnowledgeBase.open(kb_dir)
    with step_progress(f"updating {from_model} with {n} trajectories of {entry.name}", None) as on_steps:
        adapted = kinofleet.update(
            NewVehicle(new, entry.name, n, kb=kb, pretrained=pretrained), from_model, out, seed=seed,
            settings=settings, progress=on_steps,
            warn=lambda w: err_console.print(escape(w), highlight=False, soft_wrap=True),
        )  # fmt: skip
    rec = adapted.record
    u, a = rec["update"], rec["adaptation"]
    w = u["weights"]
    table = Table(title=f"{out}: {from_model} updated with {n} new trajectories of {entry.name}")
    for col in ("data", "trajectories", "share of each batch"):
        table.add_column(col)
    table.add_row(f"new: {entry.name} of {new_dir}", str(n), f"{w['new']:.2f}")
    used = [s for s in u["old_data"] if s["used"]]
    olds = ", ".join(f"{s['vehicle']} of {s['dataset']}" for s in used) or "none readable"
    table.add_row(f"old: {olds}", str(u["old_trajectories_used"]), f"{w['old']:.2f} (old weight {w['old_weight']:g})")
    nbrs = ", ".join(f"{x['name']} {x['weight']:.2f}" for x in a["neighbors"])
    table.add_row(f"rehearsal: {nbrs}", "-", f"{w['rehearsal']:.2f}")
    table.caption = (
        f"from {from_model}'s weights and condition; {a['settings']['steps']} steps in {a['wall_s']:.1f} s; "
        "neighbours identified again on the new trajectories"
        + ("; the old folder replaced" if u["in_place"] else f"; {from_model} unchanged")
    )
    console.print(table)
    print_estimate(out, rec)
