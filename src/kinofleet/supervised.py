"""Supervised training of one vehicle's kinodynamics model (paper §IV-C, docs/protocol.md §6).

Minimises the H-step rollout MSE on targets normalised by the training data's statistics
(:func:`kinofleet.dynamics.rollout_sample_losses`) with Adam, and stops early on the validation
rollout loss. The From Scratch baseline and every fleet vehicle's model (the knowledge base's
mobility-neighbour models, :mod:`kinofleet.fleet_models`) are trained this way.

    >>> trajs = FleetDataset.open("fleet").transitions("train1")          # doctest: +SKIP
    >>> result = train_model(trajs[:-20], trajs[-20:], seed=0)            # doctest: +SKIP
    >>> result.model.save("models/train1", record=result.record)          # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import torch

from kinofleet.dynamics import KinodynamicsConfig, KinodynamicsModel, evaluate_loss, rollout_sample_losses
from kinofleet.errors import KinofleetError
from kinofleet.training import Evaluation, FitSettings, Task, fit, torch_seed
from kinofleet.transitions import Normalization, Transitions
from kinofleet.windows import HORIZON, WindowStore, evenly_spaced


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :func:`train_model` (docs/protocol.md §6); recorded in the checkpoint."""

    steps: int = 3000  # maximum gradient steps (docs/protocol.md §6 prototype: 3000 at batch 256)
    batch_size: int = 256  # windows per step
    lr: float = 1e-3  # Adam (paper §IV-C)
    horizon: int = HORIZON  # rollout steps of the loss (paper: T_pred = 16)
    eval_every: int = 100  # steps between validation evaluations
    patience: int = 10  # evaluations without improvement before stopping early
    val_fraction: float = 0.1  # share of trajectories held out for validation (at least one)
    val_windows: int = 4096  # at most this many validation windows (evenly spaced, for speed)

    def to_json(self) -> dict:
        return asdict(self)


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
