"""One kinodynamics model per fleet vehicle: the knowledge base's mobility-neighbour models
(docs/protocol.md §6), trained on a backend (:mod:`kinofleet.backends`) one vehicle per unit of work.

    >>> records = train_fleet_models(FleetDataset.open("fleet"), "models", seed=0)   # doctest: +SKIP
    >>> record = train_vehicle("fleet", "train1", "models/train1", seed=0)          # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kinofleet.backends import map_on
from kinofleet.dataset import FleetDataset
from kinofleet.dynamics import KinodynamicsConfig
from kinofleet.errors import KinofleetError
from kinofleet.supervised import TrainConfig, train_model
from kinofleet.training import torch_threads
from kinofleet.transitions import TARGET_NAMES
from kinofleet.windows import split_trajectories


def vehicle_seed(seed: int, name: str) -> int:
    """Seed of one vehicle's model: independent of worker count and of the order of vehicles."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{name}".encode()).digest()[:4], "little")


def train_vehicle(
    fleet_root: str | Path,
    name: str,
    out_dir: str | Path,
    *,
    seed: int,
    config: TrainConfig = TrainConfig(),  # noqa: B008
    extended: bool = False,
    trajectories: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Train the model of vehicle ``name`` of the fleet at ``fleet_root`` and save it to ``out_dir``.

    Uses the first ``trajectories`` trajectories (default all), of which a seeded ``val_fraction``
    is held out for early stopping. Returns the training record.
    """
    fleet = FleetDataset.open(fleet_root)
    entry = fleet.vehicle(name)
    n = entry.trajectories if trajectories is None else trajectories
    if not 1 <= n <= entry.trajectories:
        raise KinofleetError(
            f"{Path(fleet_root) / 'fleet.json'}: vehicle {name!r} has {entry.trajectories} trajectories, "
            f"--trajectories asks for {n}"
        )
    trajs = fleet.transitions(name, list(range(n)), extended=extended)
    vseed = vehicle_seed(seed, name)
    tr_idx, val_idx = split_trajectories(n, config.val_fraction, np.random.default_rng(vseed))
    try:
        result = train_model(
            [trajs[i] for i in tr_idx], [trajs[i] for i in val_idx], seed=vseed, config=config,
            model_config=KinodynamicsConfig.for_state(extended), progress=progress,
        )  # fmt: skip
    except KinofleetError as e:  # e.g. trajectories too short for one window: say whose
        raise KinofleetError(f"{Path(fleet_root)}: vehicle {name!r}: {e}") from None
    rec = result.record
    rec["training"].update(seed=seed, vehicle_seed=vseed)
    rec["vehicle"] = {
        "name": name,
        "embodiment": entry.spec.embodiment,
        "configuration": None if entry.spec.configuration is None else list(entry.spec.configuration),
    }
    rec["data"] = {
        "dataset": str(Path(fleet_root).resolve()),
        "dataset_sha256": entry.sha256,
        "vehicle": name,
        "train_trajectories": tr_idx,
        "val_trajectories": val_idx,
    }
    rec["metric_scales"] = {k: float(v) for k, v in zip(TARGET_NAMES, fleet.metric_scales)}
    rec["metric_scales_source"] = f"fleet {Path(fleet_root).resolve()}"
    result.model.save(out_dir, record=rec)
    return rec


def _train_vehicle_unit(args: tuple) -> dict:
    """One unit of work for a backend: train one vehicle's model on one torch thread."""
    fleet_root, name, out_dir, seed, config, extended = args
    with torch_threads(1):
        return train_vehicle(fleet_root, name, out_dir, seed=seed, config=config, extended=extended)


def train_fleet_models(
    fleet,
    out_dir: str | Path,
    *,
    seed: int,
    steps: int | None = None,
    extended: bool = False,
    workers: int | None = None,
    config: TrainConfig | None = None,
    progress: Callable[[int], None] | None = None,
    backend=None,
    address: str | None = None,
) -> dict[str, dict]:
    """Train one model per vehicle of ``fleet`` (a FleetDataset) into ``out_dir/NAME/``.

    Each vehicle's model sees only its own trajectories (a seeded validation split held out for
    early stopping) — the knowledge base's mobility-neighbour models (docs/protocol.md §6). Vehicles are the
    units of work of ``backend`` (:func:`kinofleet.backends.map_on`: an open backend, ``"local"``
    — default, a process pool of ``workers`` — or ``"ray"`` at ``address``), one torch thread each
    (docs/protocol.md §6: faster than two threads in one process), so results are identical for any
    ``workers`` and backend; a vehicle whose worker dies is retried, then named. Workers read the
    fleet and write the models at these paths (on a cluster: storage every node mounts).
    ``progress(n)`` is called with 1 after each finished vehicle. Returns ``{name: record}``.
    """
    config = config or TrainConfig()
    if steps is not None:
        if steps < 1:
            raise KinofleetError(f"--steps: expected a positive count, got {steps}")
        config = TrainConfig(**{**config.to_json(), "steps": steps})
    out_dir = Path(out_dir)
    tasks = [(str(fleet.root), name, str(out_dir / name), seed, config, extended) for name in fleet.names]
    records = map_on(
        backend, _train_vehicle_unit, tasks, workers=workers, address=address, preload=["kinofleet.fleet_models"],
        describe=lambda t: f"vehicle {t[1]} (model training)", progress=(lambda _i: progress(1)) if progress else None,
    )  # fmt: skip
    return dict(zip(fleet.names, records))
