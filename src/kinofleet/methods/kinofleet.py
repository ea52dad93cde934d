"""kinofleet's own method, the default of ``kinofleet adapt`` (beyond the paper; docs/adaptation.md).

A fleet-wide plain MLP on the extended state, conditioned on the vehicle (its configuration where
known, else the mobility latent of its trajectories), pretrained once per knowledge base; for a new
vehicle it starts from the fleet model with the new vehicle's condition and fine-tunes on the few
new trajectories, rehearsing CAR's mobility neighbours' data in proportion to their weights
(:mod:`kinofleet.adapt.pretrained_mlp`). Every default was chosen by leave-one-vehicle-out on the
training fleet (docs/results/lovo-method/results.md); why: docs/decisions.md, "kinofleet's method (issue 13)".
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from kinofleet.adapt.pretrained_mlp import MethodConfig, PretrainConfig, adapt_new_vehicle, pretrain
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import temp_dir_for
from kinofleet.errors import KinofleetError
from kinofleet.fleet import ood
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle, Pretraining
from kinofleet.models.plain_mlp import FORMAT

name = "kinofleet"
formats = (FORMAT,)
PRETRAINED = "kinofleet"  # the pretraining folder inside a knowledge base (made on first use)
QUICK_STEPS = 1200  # the quick profile's adaptation steps (its fleet has 10 trajectories a vehicle)


def _pretrain_kb(kb_dir: Path, out_dir: Path, *, profile: str, seed: int, progress=None) -> dict:
    """The fleet-wide models of the knowledge base ``kb_dir`` (its fleet and embeddings) into ``out_dir``."""
    kb = KnowledgeBase.open(kb_dir)
    pretrain(FleetDataset.open(kb.fleet_path), kb, out_dir, seed=seed, config=PROFILES[profile])
    if progress is not None:
        progress(PROFILES[profile].steps)
    return {"training": {"steps_run": PROFILES[profile].steps, "profile": profile, "seed": seed}}


# pre-training budgets, chosen by leave-one-vehicle-out on the training fleet (docs/decisions.md): 1,000 steps
# on the quick profile's fleet (10 trajectories a vehicle); 5,000 on the paper profile's (400 a vehicle:
# 1,000 steps are a tenth of one pass over its windows) and for `kinofleet adapt`'s first-use pretraining
PROFILES = {"quick": PretrainConfig(), "paper": PretrainConfig(steps=5000)}
# adaptation recipes, chosen the same way (docs/decisions.md): `MethodConfig()` is the paper size's and
# `kinofleet adapt`'s default; a reproduce cell runs its profile's (the recipe is in the cell's key)
ADAPTATION = {"quick": MethodConfig(steps=QUICK_STEPS), "paper": MethodConfig()}
pretraining = Pretraining(
    label="kinofleet fleet models",
    profiles=PROFILES,
    steps=lambda profile: PROFILES[profile].steps,
    run=_pretrain_kb,
    inputs="kb",
)


@dataclass(frozen=True)
class Settings:
    config: MethodConfig = MethodConfig()  # noqa: RUF009 (frozen)
    force: bool = False  # adapt an out-of-distribution vehicle anyway
    ood_rule: str = ood.DEFAULT_RULE  # the out-of-distribution rule (kinofleet.fleet.ood)
    estimate: bool = True  # record a held-out error estimate (leave one trajectory out: one adaptation per fold)


def ensure_pretrained(kb: KnowledgeBase, *, seed: int = 0, announce: Callable[[str], None] | None = None) -> Path:
    """``KB_DIR/kinofleet``: the knowledge base's pretrained fleet models, trained (atomically) on first use."""
    folder = Path(kb.root) / PRETRAINED
    if not folder.is_dir():
        if announce is not None:
            announce(f"pretraining kinofleet's fleet models into {folder} (once per knowledge base)")
        tmp = temp_dir_for(folder)  # one per process
        try:
            _pretrain_kb(Path(kb.root), tmp, profile="paper", seed=seed)
            tmp.rename(folder)
        except OSError:  # another process finished the same (seeded, identical) pretraining first
            if not folder.is_dir():
                raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)  # gone after the rename; a failed run leaves no half folder
    return folder


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Adapt the pretrained fleet model to ``new`` (needs ``new.kb``; ``new.pretrained`` or the KB's own,
    pretrained on first use once the vehicle is known not to be out of distribution; ``warn`` hears of it)."""
    s = settings or Settings()
    if new.kb is None:
        raise KinofleetError("kinofleet's method adapts from a knowledge base (make one with kinofleet build-kb)")
    kb = new.kb
    pretrained = new.pretrained if new.pretrained is not None else (lambda: ensure_pretrained(kb, announce=warn))
    model, record = adapt_new_vehicle(
        new.kb, pretrained, new.dataset, new.vehicle, trajectories=new.trajectories, seed=seed, config=s.config,
        force=s.force, ood_rule=s.ood_rule, estimate=s.estimate and new.trajectories >= 2,
    )  # fmt: skip
    record["method"] = name
    model.save(out_dir, record=record)
    if progress is not None:
        progress(s.config.steps)
    a = record.get("adaptation", {})
    summary = {
        "neighbors": [
            {"name": n["name"], "distance": n.get("distance"), "weight": n["weight"]} for n in a.get("neighbors", [])
        ],
        "adaptation": {k: v for k, v in a.items() if k not in ("curve", "neighbors")},
        "estimate": record.get("estimate"),
    }
    return Adapted(model, record, summary)


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce ``kinofleet`` cell: ``trajectories`` trajectories, from ``models/kinofleet-pretrain``,
    with the ``recipe`` (:class:`MethodConfig` fields) of the cell's profile (:data:`ADAPTATION`)."""
    pretrained = inputs.models_dir / f"{name}-pretrain"
    new = NewVehicle(inputs.new, vehicle, params["trajectories"], kb=inputs.kb, pretrained=pretrained)
    return new, Settings(config=MethodConfig(**params["recipe"]), force=True)
