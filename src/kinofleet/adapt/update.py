"""Updating an adapted kinofleet model with newly imported logs of the same vehicle (``kinofleet adapt --from``, issue 24).

The update starts from the model's weights, condition and normalisation, and fine-tunes them with
the method's recipe (:func:`kinofleet.adapt.pretrained_mlp.adapt`: the model's recorded recipe) on
batches of which the vehicle's share holds the new trajectories and, at ``old_weight`` of their
share, the old data the model was trained on (its recorded provenance, where it still resolves to
the same trajectories); the rest rehearses the mobility neighbours, identified again on the new
trajectories (the vehicle as it drives now). The estimate leaves one new trajectory out at a
time, the old data in every fold's training set, each fold from the model's weights. Why, with the
measurement of :data:`DEFAULT_OLD_WEIGHT`: docs/decisions.md, "Updating a model from new logs
(`adapt --from`)".

    >>> model, meta = load_plain_mlp("mycar-model")                                       # doctest: +SKIP
    >>> recipe = recorded_recipe(meta, "mycar-model/config.json")                          # doctest: +SKIP
    >>> new, record = update_model(kb, meta["pretrained"], model, meta, logs, "mycar",     # doctest: +SKIP
    ...                            trajectories=3, seed=0, config=recipe)
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinofleet.adapt.car import choose_neighbors
from kinofleet.adapt.pretrained_mlp import (
    MethodConfig,
    Neighbour,
    adapt_together,
    configuration_rows,
    fleet_model_folder,
    kb_embeddings,
    load_pretrained,
)
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import CONFIG_FILE, read_json_or_empty
from kinofleet.data.transitions import TARGET_NAMES, Transitions
from kinofleet.errors import KinofleetError
from kinofleet.fleet import ood
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import fitted_with_estimate
from kinofleet.models.plain_mlp import PlainMLP

DEFAULT_OLD_WEIGHT = 0.3  # old : new windows per batch (docs/decisions.md, "Updating a model from new logs")
SOURCE_KEYS = ("dataset", "dataset_sha256", "vehicle", "trajectories")


@dataclass(frozen=True)
class OldData:
    """The old data of an update: its trajectories (extended state) and every recorded source, each
    with ``used`` and, where it could not be read, ``why``."""

    trajectories: list[Transitions]
    sources: list[dict]

    def unread(self) -> list[dict]:
        return [s for s in self.sources if not s["used"]]


def data_sources(meta: dict) -> list[dict]:
    """The data a kinofleet model folder's config ``meta`` was trained on, as provenance records
    (dataset, its sha256, vehicle, trajectory indices): its ``data`` and, for an update, the old data
    its update recorded (so that an update of an update keeps all of it)."""
    old = (meta.get("update") or {}).get("old_data") or []
    out: list[dict] = []
    for s in [meta.get("data"), *old]:
        if isinstance(s, dict) and all(k in s for k in ("dataset", "vehicle", "trajectories")):
            rec = {k: s.get(k) for k in SOURCE_KEYS}
            if rec not in out:
                out.append(rec)
    return out


def _read_source(s: dict) -> tuple[list[Transitions] | None, str | None]:
    """``(trajectories, None)`` of a provenance record, or ``(None, why not)``."""
    root = Path(str(s["dataset"]))
    if not (root / "fleet.json").is_file():
        return None, f"no dataset at {root}"
    try:
        ds = FleetDataset.open(root)
        if s["vehicle"] not in ds.names:
            return None, f"{root} holds no vehicle {s['vehicle']!r}"
        if s.get("dataset_sha256") and ds.vehicle(s["vehicle"]).sha256 != s["dataset_sha256"]:
            return None, f"{s['vehicle']!r} of {root} changed since (sha256 differs)"
        return ds.transitions(s["vehicle"], [int(i) for i in s["trajectories"]], extended=True), None
    except (KinofleetError, ValueError, TypeError) as e:
        return None, str(e)


def resolve_old_data(sources: Sequence[dict]) -> OldData:
    """The trajectories of every readable source (unchanged since: same sha256), in order."""
    trajs, recs = [], []
    for s in sources:
        got, why = _read_source(s)
        trajs += got or []
        recs.append({**s, "used": got is not None, **({"why": why} if why else {})})
    return OldData(trajs, recs)


def _same_data(a: dict, b: dict) -> bool:
    """Whether two provenance records name the same vehicle's file (its sha256, else the dataset's path)."""
    if a.get("vehicle") != b.get("vehicle"):
        return False
    if a.get("dataset_sha256") and b.get("dataset_sha256"):
        return a["dataset_sha256"] == b["dataset_sha256"]
    return Path(str(a["dataset"])).resolve() == Path(str(b["dataset"])).resolve()


def check_new_data(new: dict, sources: Sequence[dict], from_dir: str | Path) -> None:
    """Refuse new trajectories that are among the old ones (counted twice, and once as new)."""
    for s in sources:
        common = sorted(set(new["trajectories"]) & {int(i) for i in s["trajectories"]})
        if common and _same_data(new, s):
            raise KinofleetError(
                f"{new['dataset']}: trajectories {', '.join(map(str, common))} of {new['vehicle']!r} are among the "
                f"ones {from_dir} was trained on; --from takes newly imported logs (a dataset of their own), "
                "or adapt without --from on all the trajectories at once"
            )


def condition_rows(kb, pretrained: Path, kind: str, cond_dim: int, names: Sequence[str]) -> tuple:
    """``(latent standardisation, condition rows of the fleet vehicles)`` of the fleet model conditioned on
    ``kind`` (the configuration of each of ``names``, or every vehicle's trajectory embeddings)."""
    folder = Path(pretrained) / fleet_model_folder(kind)
    vehicles = (read_json_or_empty(folder / CONFIG_FILE).get("pretraining") or {}).get("vehicles")
    if vehicles is not None and list(vehicles) != list(kb.fleet_vehicles):
        raise KinofleetError(
            f"{folder}: pretrained on {', '.join(vehicles)}, not on the fleet of {kb.root} "
            f"({', '.join(kb.fleet_vehicles)}); give the knowledge base the model was adapted from"
        )
    _, latent = load_pretrained(pretrained, kind)
    if len(latent.mean) != cond_dim:
        raise KinofleetError(f"{folder}: its condition has {len(latent.mean)} values, the model takes {cond_dim}")
    return latent, configuration_rows(kb, names) if kind == "configuration" else kb_embeddings(kb)


def update_model(
    kb,
    pretrained: str | Path,
    start: PlainMLP,
    meta: dict,
    new: FleetDataset,
    vehicle: str | None,
    *,
    trajectories: int,
    seed: int,
    config: MethodConfig,
    old_weight: float = DEFAULT_OLD_WEIGHT,
    ood_rule: str = ood.DEFAULT_RULE,
    strict: bool = False,
    estimate: bool = True,
    fold_models: list | None = None,
    warn: Callable[[str], None] | None = None,
    origin: dict | None = None,
    threads: int = 1,
) -> tuple[PlainMLP, dict]:
    """``start`` (a kinofleet model, its config ``meta``) updated with the first ``trajectories`` of
    ``vehicle`` in ``new`` (see the module doc); ``(model, record)``.

    ``config`` is the recipe (the model's recorded one, ``condition`` resolved); ``pretrained`` the
    fleet models it was adapted from (their latent standardisation conditions the rehearsal). An
    out-of-distribution verdict on the new trajectories is refused with ``strict``, else ``warn``
    hears it; so it does old data that cannot be read (the update then trains on the new data
    alone). ``fold_models`` receives the estimate's fold models; ``origin`` (the folder's path and
    identity) goes into the record's ``update``.
    """
    from_dir = (origin or {}).get("from", "the model")
    recorded = meta.get("metric_scales")
    scales = [recorded.get(k, np.nan) for k in TARGET_NAMES] if isinstance(recorded, dict) else None
    if scales is not None and not np.allclose(scales, kb.metric_scales):
        raise KinofleetError(
            f"{kb.root}: its fleet's metric scales are not the ones {from_dir} records; "
            "give the knowledge base the model was adapted from"
        )
    entry = new.resolve_vehicle(vehicle)
    new_paper = new.first_transitions(entry.name, trajectories)
    new_ext = new.first_transitions(entry.name, trajectories, extended=True)
    provenance = {"dataset": str(Path(new.root).resolve()), "dataset_sha256": entry.sha256, "vehicle": entry.name,
                  "trajectories": list(range(trajectories))}  # fmt: skip
    sources = data_sources(meta)
    check_new_data(provenance, sources, from_dir)
    old = resolve_old_data(sources)
    if old.unread() and warn is not None:
        why = "; ".join(f"{s['vehicle']} trajectories {s['trajectories']}: {s['why']}" for s in old.unread())
        rest = (
            "on the new trajectories and the rest of its old data"
            if old.trajectories
            else "on the new trajectories only"
        )
        warn(f"warning: old data of {from_dir} cannot be read ({why}); updating {rest}")
    chosen, result, verdict = choose_neighbors(
        kb, new_paper, entry.spec.configuration, force=not strict, vehicle=entry.name, ood_rule=ood_rule,
        new_trajectories_of=lambda e: new_ext if e else new_paper,
        refusal_hint="Without --strict, adapt --from updates the model anyway, with a warning",
    )  # fmt: skip
    if verdict is not None and verdict.out_of_distribution and warn is not None:
        warn(f"warning: {entry.name}'s new trajectories are out of distribution for the fleet ({verdict.describe()}); "
             "updated the fine-tuned fleet model anyway (--strict refuses; adapt without --from also weighs a "
             "bicycle fit and a model from scratch)")  # fmt: skip
    conditioned = start.config.cond_dim > 0 and config.start != "fleet-null"
    names = [n.name for n in chosen]
    latent, rows = (
        condition_rows(kb, pretrained, config.condition, start.config.cond_dim, names) if conditioned else (None, {})
    )
    fleet = FleetDataset.open(kb.fleet_path)
    neighbours = [Neighbour(n.name, n.weight, fleet.transitions(n.name, extended=True), rows.get(n.name), n.distance)
                  for n in chosen]  # fmt: skip
    condition = start.condition.detach().numpy().copy()  # (C,): the model's own, as it was fine-tuned

    # from the model, the old data in every fit; with an estimate, its folds trained together with it

    def train(index_sets):
        return adapt_together([([new_ext[j] for j in r], None) for r in index_sets], neighbours, start, seed=seed,
                              config=config, latent=latent, condition=condition, old_trajectories=old.trajectories,
                              old_weight=old_weight, threads=threads)  # fmt: skip

    if estimate and len(new_ext) >= 2:
        model, record, est = fitted_with_estimate(train, new_ext, kb.metric_scales, keep=fold_models,
                                                  fleet_envelope=fleet_envelope(fleet),
                                                  reach=new_ext + old.trajectories)  # fmt: skip
        record["estimate"] = est.to_json()
    else:
        ((model, record),) = train([tuple(range(len(new_ext)))])
    shares = {g["name"]: g["batch_share"] for g in record["adaptation"]["groups"]}
    a_old = meta.get("adaptation") or {}
    record["update"] = {
        **(origin or {}),
        "old_data": old.sources,
        "old_trajectories_used": len(old.trajectories),
        "weights": {
            "old_weight": old_weight,
            "new": shares["new"],
            "old": shares.get("old", 0.0),
            "rehearsal": float(sum(v for k, v in shares.items() if k not in ("new", "old"))),
        },
        "neighbors": "identified again on the new trajectories",
        "previous": {
            "neighbors": [{k: n.get(k) for k in ("name", "weight")} for n in a_old.get("neighbors", [])],
            "out_of_distribution": (meta.get("out_of_distribution") or {}).get("out_of_distribution"),
            "estimate_rollout_mse": (meta.get("estimate") or {}).get("rollout_mse"),
            "updates": int((meta.get("update") or {}).get("updates", 0)),
        },
        "updates": int((meta.get("update") or {}).get("updates", 0)) + 1,
    }
    record["identification"] = None if result is None else result.to_json()
    record["out_of_distribution"] = {**verdict.to_json(), "forced": verdict.out_of_distribution}
    record["vehicle"] = {
        "name": entry.name,
        "embodiment": entry.spec.embodiment,
        "configuration": None if entry.spec.configuration is None else list(entry.spec.configuration),
    }
    record["data"] = provenance
    record["pretrained"] = str(Path(pretrained).resolve())
    record["metric_scales"] = {k: float(v) for k, v in zip(TARGET_NAMES, kb.metric_scales)}
    record["metric_scales_source"] = f"training fleet {kb.fleet_path}"
    json.dumps(record)  # the record must be JSON
    return model, record


def recorded_recipe(meta: dict, where: str, **overrides) -> MethodConfig:
    """The recipe a kinofleet model's ``adaptation`` record ran (``where`` names its config in errors),
    with ``overrides`` (e.g. ``steps``) where not None."""
    settings = (meta.get("adaptation") or {}).get("settings")
    try:
        recipe = MethodConfig(**{**settings, **{k: v for k, v in overrides.items() if v is not None}})
    except (TypeError, KinofleetError) as e:
        raise KinofleetError(f"{where}: field 'adaptation.settings' is not a kinofleet recipe ({e})") from None
    if recipe.condition == "auto":  # a resolved recipe records its condition; "auto" never reaches a model
        raise KinofleetError(
            f"{where}: field 'adaptation.settings.condition' is 'auto', expected latent or configuration"
        )
    return recipe
