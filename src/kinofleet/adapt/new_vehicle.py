"""kinofleet's method for one new vehicle of a dataset (what ``kinofleet adapt`` runs, docs/adaptation.md):
CAR's mobility neighbours and the out-of-distribution verdict, the start model and condition from
the pretrained fleet models, the fine-tuning with rehearsal of :mod:`kinofleet.adapt.pretrained_mlp`,
and the held-out error estimate (:mod:`kinofleet.fleet.estimate`) with its fold models.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from kinofleet.adapt.car import choose_neighbors
from kinofleet.adapt.pretrained_mlp import (
    VEHICLE_MODELS,
    MethodConfig,
    Neighbour,
    adapt,
    adapt_together,
    configuration_rows,
    fleet_model_folder,
    kb_embeddings,
    load_pretrained,
)
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import TARGET_NAMES
from kinofleet.errors import KinofleetError
from kinofleet.fleet import ood
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import fitted_with_estimate
from kinofleet.models.plain_mlp import PlainMLP, load_plain_mlp


def adapt_new_vehicle(
    kb,
    pretrained: str | Path | Callable[[], Path],
    new,
    vehicle: str | None,
    *,
    trajectories: int = 3,
    seed: int,
    config: MethodConfig = MethodConfig(),  # noqa: B008
    force: bool = False,
    ood_rule: str = ood.DEFAULT_RULE,
    threads: int | None = 1,
    estimate: bool = False,
    estimate_if_out: bool = False,
    fold_models: list | None = None,
) -> tuple[PlainMLP, dict]:
    """kinofleet's method for vehicle ``vehicle`` of dataset ``new`` from its first ``trajectories``.

    Neighbours as CAR identifies them (:func:`kinofleet.adapt.car.choose_neighbors`; a vehicle ``ood_rule``
    flags out of distribution is refused unless ``force``); the start model from ``pretrained`` (a :func:`pretrain` folder, or a
    callable giving one, called once the vehicle is known not to be refused). With ``estimate`` (or
    ``estimate_if_out`` and a vehicle found out of distribution), the record's ``estimate`` is the
    held-out error estimate (:func:`kinofleet.fleet.estimate.leave_one_out`: the same recipe from the
    same start on all but one trajectory, the neighbours kept) and the coverage of the fleet's driving
    envelope by the new trajectories; ``fold_models``, a list, receives the estimate's fold models in
    fold order (the members of the model's spread, :mod:`kinofleet.models.spread`). ``threads``: the
    model and its folds split over that many threads, each on one torch thread (the same models on
    any count; a model without an estimate trains on one).
    """
    entry = new.resolve_vehicle(vehicle)
    new_paper = new.first_transitions(entry.name, trajectories)
    new_ext = new.first_transitions(entry.name, trajectories, extended=True)
    chosen, result, verdict = choose_neighbors(
        kb, new_paper, entry.spec.configuration, force=force, vehicle=entry.name, ood_rule=ood_rule,
        new_trajectories_of=lambda e: new_ext if e else new_paper,
        refusal_hint="Without --strict, adapt writes the most accurate model it can, with a warning",
    )  # fmt: skip
    if callable(pretrained):
        pretrained = pretrained()
    fleet = FleetDataset.open(kb.fleet_path)
    condition = config.condition
    if condition == "auto":  # the configuration where it is known (and pretrained), else the latent
        known = entry.spec.configuration is not None
        condition = (
            "configuration" if known and (Path(pretrained) / fleet_model_folder("configuration")).is_dir() else "latent"
        )
        config = replace(config, condition=condition)
    if condition == "configuration" and config.start == "fleet":
        if entry.spec.configuration is None:
            raise KinofleetError(
                f"new vehicle {entry.name!r} has no configuration; the configuration-conditioned fleet model needs it"
            )
        emb = configuration_rows(kb, [c.name for c in chosen])
    else:
        emb = kb_embeddings(kb)
    neighbours = [Neighbour(n.name, n.weight, fleet.transitions(n.name, extended=True), emb[n.name], n.distance)
                  for n in chosen]  # fmt: skip
    if config.start == "neighbor":
        top = max(chosen, key=lambda n: n.weight)
        start, _ = load_plain_mlp(Path(pretrained) / VEHICLE_MODELS / top.name)
        latent, z_new = None, None
    else:
        start, latent = load_pretrained(pretrained, config.condition)
        if config.condition == "configuration":
            z_new = np.asarray(entry.spec.configuration, dtype=np.float64)[None]
        else:
            z_new = kb.embedder.embed(new_paper, unconditional=True, where=f"new vehicle {entry.name!r}, trajectory")

    def embeddings_of(indices: Sequence[int]):  # a subset's own latent (a fold's condition)
        if latent is None or config.condition == "configuration":
            return z_new
        return kb.embedder.embed([new_paper[i] for i in indices], unconditional=True,
                                 where=f"new vehicle {entry.name!r}, trajectory")  # fmt: skip

    estimating = estimate or (estimate_if_out and verdict is not None and verdict.out_of_distribution)
    if not estimating:
        model, record = adapt(new_ext, neighbours, start, seed=seed, config=config, latent=latent,
                              new_embeddings=z_new, threads=None if threads is None else 1)  # fmt: skip
    else:  # the model and every leave-one-out fold, trained together (each as it would be alone)

        def train(index_sets):  # the first is all the trajectories: their latent is z_new
            sets = [([new_ext[j] for j in r], z_new if i == 0 else embeddings_of(r)) for i, r in enumerate(index_sets)]
            return adapt_together(sets, neighbours, start, seed=seed, config=config, latent=latent, threads=threads)

        model, record, est = fitted_with_estimate(train, new_ext, kb.metric_scales, keep=fold_models,
                                                  fleet_envelope=fleet_envelope(fleet))  # fmt: skip
        record["estimate"] = est.to_json()
    record["identification"] = None if result is None else result.to_json()
    record["out_of_distribution"] = {**verdict.to_json(), "forced": verdict.out_of_distribution}
    record["vehicle"] = {
        "name": entry.name,
        "embodiment": entry.spec.embodiment,
        "configuration": None if entry.spec.configuration is None else list(entry.spec.configuration),
    }
    record["data"] = {"dataset": str(Path(new.root).resolve()), "dataset_sha256": entry.sha256,
                      "vehicle": entry.name, "trajectories": list(range(trajectories))}  # fmt: skip
    record["pretrained"] = str(Path(pretrained).resolve())
    record["metric_scales"] = {k: float(v) for k, v in zip(TARGET_NAMES, kb.metric_scales)}
    record["metric_scales_source"] = f"training fleet {kb.fleet_path}"
    json.dumps(record)  # the record must be JSON
    return model, record
