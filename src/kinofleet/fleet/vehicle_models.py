"""One vehicle's kinodynamics model, and one per fleet vehicle (paper §IV-C, docs/protocol.md §6).

:func:`train_model` minimises the H-step rollout MSE on normalised targets with Adam and stops
early on the validation rollout loss; From Scratch and the knowledge base's mobility-neighbour
models (:func:`train_fleet_models`, one vehicle per unit of work on a backend) are trained so.

    >>> trajs = FleetDataset.open("fleet").transitions("train1")          # doctest: +SKIP
    >>> result = train_model(trajs[:-20], trajs[-20:], seed=0)            # doctest: +SKIP
    >>> records = train_fleet_models(FleetDataset.open("fleet"), "models", seed=0)   # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from kinofleet.backends import TORCH_PRELOAD, map_on
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import TARGET_NAMES, Normalization, Transitions
from kinofleet.data.windows import WindowStore, evenly_spaced, split_trajectories
from kinofleet.errors import KinofleetError
from kinofleet.fleet.config import TrainConfig  # the settings live there (re-exported)
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel, evaluate_loss, rollout_sample_losses
from kinofleet.training import Evaluation, FitSettings, Task, fit, torch_seed, torch_threads, vehicle_seed


@dataclass(frozen=True)
class TrainResult:
    model: KinodynamicsModel
    record: dict  # training record, stored under "training" in config.json


def train_model(
    train_trajs: Sequence[Transitions],
    val_trajs: Sequence[Transitions] = (),
    *,
    seed: int,
    config: TrainConfig = TrainConfig(),  # noqa: B008
    model_config: KinodynamicsConfig | None = None,
    progress: Callable[[int], None] | None = None,
    threads: int | None = 1,
) -> TrainResult:
    """Train a kinodynamics model on one vehicle's trajectories (paper §IV-C, docs/protocol.md §6).

    Minimises the H-step rollout MSE on targets normalised by the training data's statistics, with
    Adam; every ``eval_every`` steps the validation rollout loss is measured, the best parameters
    are kept and training stops after ``patience`` evaluations without improvement (without
    validation trajectories it runs all ``steps``). Runs on ``threads`` torch threads (see
    :func:`kinofleet.training.torch_threads`); deterministic for a given ``seed`` and thread count,
    and the caller's global torch RNG is left untouched. ``progress(n)`` gets step counts.
    """
    train_trajs = list(train_trajs)
    val_trajs = list(val_trajs)
    if not train_trajs:
        raise KinofleetError("no training trajectories")
    extended = train_trajs[0].states.shape[1] == 5
    model_config = model_config or KinodynamicsConfig.for_state(extended)
    if model_config.state_dim != train_trajs[0].states.shape[1]:
        raise ValueError(
            f"model expects {model_config.state_dim} state features, data has {train_trajs[0].states.shape[1]}"
        )
    t0 = time.perf_counter()
    norm = Normalization.fit(train_trajs)
    store = WindowStore.build(train_trajs, norm, config.horizon)
    val_store = val_idx = None
    if val_trajs:
        val_store = WindowStore.build(val_trajs, norm, config.horizon)
        val_idx = evenly_spaced(len(val_store), config.val_windows)

    def build(gen: torch.Generator) -> Task:
        model = KinodynamicsModel(model_config, norm)  # initial weights from the seeded RNG
        model.train()

        def loss() -> torch.Tensor:
            windows = torch.randint(len(store), (config.batch_size,), generator=gen)
            return rollout_sample_losses(model, *store.gather(windows)).mean()

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            point = {"step": step, "train_loss": sum(losses) / len(losses)}
            if val_store is None:
                return Evaluation(point)
            point["val_loss"] = val = evaluate_loss(model, val_store, val_idx)
            return Evaluation(point, val)

        return Task(model, torch.optim.Adam(model.parameters(), lr=config.lr, fused=True), evaluate, loss=loss)

    settings = FitSettings(
        steps=config.steps, eval_every=config.eval_every, seed=torch_seed(seed, 0), batch_seed=torch_seed(seed, 1),
        threads=threads, patience=config.patience,
    )  # fmt: skip
    fitted = fit(build, settings, progress=progress)
    model, best = fitted.module, fitted.best
    model.eval()
    record = {
        "training": {
            "kind": "supervised",
            "seed": seed,
            "settings": config.to_json(),
            "steps_run": fitted.steps_run,
            "best_step": best.step if fitted.kept else fitted.steps_run,
            "best_val_loss": best.value if fitted.kept else None,
            "train_trajectories": len(train_trajs),
            "val_trajectories": len(val_trajs),
            "train_windows": len(store),
            "wall_s": time.perf_counter() - t0,
            "curve": fitted.curve,
        }
    }
    return TrainResult(model, record)


def train_on(
    trajectories: Sequence[Transitions],
    name: str,
    *,
    seed: int,
    config: TrainConfig = TrainConfig(),  # noqa: B008
    extended: bool = False,
    progress: Callable[[int], None] | None = None,
):
    """Vehicle ``name``'s seeded validation split of ``trajectories`` and the model trained on the rest
    (what :func:`train_vehicle` saves; an error estimate's fold without a folder):
    ``(training result, train indices, validation indices, vehicle seed)``."""
    vseed = vehicle_seed(seed, name)
    tr_idx, val_idx = split_trajectories(len(trajectories), config.val_fraction, np.random.default_rng(vseed))
    result = train_model(
        [trajectories[i] for i in tr_idx], [trajectories[i] for i in val_idx], seed=vseed, config=config,
        model_config=KinodynamicsConfig.for_state(extended), progress=progress,
    )  # fmt: skip
    return result, tr_idx, val_idx, vseed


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
    try:
        result, tr_idx, val_idx, vseed = train_on(trajs, name, seed=seed, config=config, extended=extended,
                                                  progress=progress)  # fmt: skip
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
        backend, _train_vehicle_unit, tasks, workers=workers, address=address, preload=[*TORCH_PRELOAD, "kinofleet.fleet.vehicle_models"],
        describe=lambda t: f"vehicle {t[1]} (model training)", progress=(lambda _i: progress(1)) if progress else None,
    )  # fmt: skip
    return dict(zip(fleet.names, records))
