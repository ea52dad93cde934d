"""Training and fine-tuning of :class:`kinofleet.models.history_mlp.HistoryMLP` on :func:`kinofleet.training.fit`.

From Scratch on one vehicle (or a fleet, conditioned) with the 16-step rollout loss, Adam with
cosine decay and held-out early stopping; fine-tuning a trained model on a few new trajectories
with optional rehearsal and a trainable subset of parameters (the model study's entries,
``benchmarks/model_study.py``; its results: docs/decisions.md, "kinofleet's method (issue 13)").
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

from kinofleet.data.transitions import (
    Normalization,
    Transitions,
)
from kinofleet.data.windows import evenly_spaced
from kinofleet.errors import KinofleetError
from kinofleet.models.history_mlp import (
    HORIZON,
    HistoryMLP,
    HistoryMLPConfig,
    HistoryStore,
    _count,
    store_loss,
    window_losses,
)
from kinofleet.training import Evaluation, FitSettings, Task, cosine_schedule, fit, torch_seed, torch_threads


# --- training -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MLPTrainConfig:
    """Settings of :func:`train_history_mlp` and :func:`finetune_history_mlp`; recorded in the checkpoint."""

    steps: int = 3000  # maximum gradient steps; the cosine decay spans them
    batch_size: int = 256  # windows per step
    lr: float = 1e-3  # Adam peak learning rate, cosine-decayed to 0 over ``steps``
    horizon: int = HORIZON  # rollout steps of the loss (paper: 16)
    eval_every: int = 100  # steps between held-out evaluations (the best parameters are kept)
    patience: int = 10  # evaluations without improvement before stopping early
    val_windows: int = 4096  # at most this many held-out windows (evenly spaced)
    rehearsal_share: float = 0.0  # fine-tuning: share of each batch drawn from the rehearsal data

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "horizon", "eval_every", "patience", "val_windows"):
            if not _count(getattr(self, name)):
                raise KinofleetError(
                    f"training setting {name!r}: expected a positive integer, got {getattr(self, name)!r}"
                )
        if not isinstance(self.lr, int | float) or not math.isfinite(self.lr) or self.lr <= 0:
            raise KinofleetError(f"training setting 'lr': expected a positive number, got {self.lr!r}")
        if not isinstance(self.rehearsal_share, int | float) or not 0 <= self.rehearsal_share < 1:
            raise KinofleetError(f"training setting 'rehearsal_share': expected [0, 1), got {self.rehearsal_share!r}")

    def replace(self, **changes) -> MLPTrainConfig:
        return MLPTrainConfig(**{**asdict(self), **changes})

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class MLPTrainResult:
    model: HistoryMLP
    record: dict  # training record, stored with the model by ``model.save(dir, record=record)``


def fit_condition_normalization(conditions: Sequence, min_std: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Mean/std of the per-trajectory conditioning vectors (one per trajectory, so weighted by trajectories).

    The std floor ``min_std`` keeps a feature that barely varies over the training vehicles (one
    vehicle, or a fleet sharing a value) from blowing up another vehicle's normalised input.
    """
    c = np.asarray(conditions, dtype=np.float64)
    return c.mean(0), np.maximum(c.std(0), min_std)


def _run(
    model: HistoryMLP, store: HistoryStore, val_store: HistoryStore | None, config: MLPTrainConfig, *, seed: int,
    rehearsal: HistoryStore | None = None, start_best: bool = False,
    progress: Callable[[int], None] | None = None,
) -> tuple[dict, int]:  # fmt: skip
    """The training loop on :func:`kinofleet.training.fit`: Adam, cosine decay, rollout loss, held-out
    early stopping (best weights restored); ``start_best``: the starting model is the one to beat."""
    val_idx = evenly_spaced(len(val_store), config.val_windows) if val_store is not None and len(val_store) else None
    n_reh = round(config.batch_size * config.rehearsal_share) if rehearsal is not None and len(rehearsal) else 0
    n_new = config.batch_size - n_reh

    def build(gen: torch.Generator) -> Task:
        opt = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=config.lr)

        def loss() -> Tensor:
            batch = store.gather(torch.randint(len(store), (n_new,), generator=gen))
            if n_reh:
                extra = rehearsal.gather(torch.randint(len(rehearsal), (n_reh,), generator=gen))
                batch = tuple(None if a is None else torch.cat([a, b]) for a, b in zip(batch, extra))
            return window_losses(model, batch).mean()

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            point: dict = {"step": step}
            if losses:
                point["train_loss"] = sum(losses) / len(losses)
            if val_idx is None:
                return Evaluation(point)
            point["val_loss"] = val = store_loss(model, val_store, val_idx)
            return Evaluation(point, val)

        model.train()
        return Task(model, opt, evaluate, loss=loss)

    fitted = fit(
        build,
        FitSettings(
            steps=config.steps, eval_every=config.eval_every, seed=torch_seed(seed, 4), batch_seed=torch_seed(seed, 1),  # no global draws in the loop
            threads=None, schedule=cosine_schedule(config.lr, config.steps),
            evaluate_start=start_best and val_idx is not None, start_is_baseline=True, patience=config.patience,
        ),
        progress=progress,
    )  # fmt: skip
    model.eval()
    step, best, kept = fitted.steps_run, fitted.best, fitted.kept
    return {
        "steps_run": step,
        "best_step": best.step if kept else step,
        "best_val_loss": best.value if kept else None,
        "train_windows": len(store),
        "val_windows": 0 if val_idx is None else len(val_idx),
        "rehearsal_windows": 0 if rehearsal is None else len(rehearsal),
        "batch": {"new": n_new, "rehearsal": n_reh},
        "curve": fitted.curve,
    }, step


def train_history_mlp(
    train_trajs: Sequence[Transitions],
    val_trajs: Sequence[Transitions] = (),
    *,
    seed: int,
    model_config: HistoryMLPConfig | None = None,
    config: MLPTrainConfig = MLPTrainConfig(),  # noqa: B008
    conditions: Sequence | None = None,
    val_conditions: Sequence | None = None,
    threads: int | None = 1,
    progress: Callable[[int], None] | None = None,
) -> MLPTrainResult:
    """Train a :class:`HistoryMLP` from scratch on ``train_trajs`` (one vehicle, or a fleet with ``conditions``).

    The 16-step rollout MSE on targets normalised by the training data (docs/protocol.md §6), Adam with
    cosine decay, batch 256; every ``eval_every`` steps the loss on windows of ``val_trajs`` (held-out
    trajectories) is measured, the best parameters kept, and training stops after ``patience``
    evaluations without improvement (without ``val_trajs`` all ``steps`` run). ``conditions`` (one
    vector per training trajectory; ``val_conditions`` likewise) for a conditioned model: their
    normalisation is fitted on them. Deterministic for ``seed`` and thread count; the caller's global
    torch RNG is left untouched.
    """
    train_trajs, val_trajs = list(train_trajs), list(val_trajs)
    if not train_trajs:
        raise KinofleetError("no training trajectories")
    s_dim = train_trajs[0].states.shape[1]
    model_config = model_config or HistoryMLPConfig(state_dim=s_dim)
    if model_config.state_dim != s_dim:
        raise KinofleetError(f"model expects {model_config.state_dim} state features, data has {s_dim}")
    if bool(model_config.condition_dim) != (conditions is not None):
        raise KinofleetError("conditions must be given exactly when the model is conditioned (condition_dim > 0)")
    t0 = time.perf_counter()
    norm = Normalization.fit(train_trajs)
    cn = fit_condition_normalization(conditions) if conditions is not None else None
    with torch.random.fork_rng(devices=[]), torch_threads(threads):
        torch.manual_seed(torch_seed(seed, 0))  # initial weights
        model = HistoryMLP(model_config, norm, cn)
        store = HistoryStore.build(model, train_trajs, config.horizon, conditions=conditions)
        val_store = (
            HistoryStore.build(model, val_trajs, config.horizon, conditions=val_conditions, strict=False)
            if val_trajs else None
        )  # fmt: skip
        rec, _ = _run(model, store, val_store, config, seed=seed, progress=progress)
    record = {
        "training": {
            "kind": "supervised",
            "seed": seed,
            "settings": config.to_json(),
            **rec,
            "train_trajectories": len(train_trajs),
            "val_trajectories": len(val_trajs),
            "wall_s": time.perf_counter() - t0,
        }
    }
    return MLPTrainResult(model, record)


def finetune_history_mlp(
    model: HistoryMLP,
    trajectories: Sequence[Transitions],
    val_trajs: Sequence[Transitions] = (),
    *,
    seed: int,
    config: MLPTrainConfig = MLPTrainConfig(steps=1000, lr=3e-4, rehearsal_share=0.0),  # noqa: B008
    condition=None,
    rehearsal: Sequence[Transitions] = (),
    rehearsal_conditions: Sequence | None = None,
    trainable: Sequence[str] | None = None,
    threads: int | None = 1,
    progress: Callable[[int], None] | None = None,
) -> tuple[HistoryMLP, dict]:
    """Fine-tune every parameter of a trained ``model`` on a few new ``trajectories`` (works on a copy).

    The normalisation stays the trained model's. ``condition`` binds the new vehicle (conditioned
    models; default the model's bound one). Each batch draws ``rehearsal_share`` of its windows from
    ``rehearsal`` (e.g. the fleet the model was trained on, with ``rehearsal_conditions``), the rest
    from the new trajectories; Adam at ``config.lr`` with cosine decay. With ``val_trajs`` the
    starting model is scored first and the best parameters on them are returned (never worse there
    than the start), stopping after ``patience`` evaluations without improvement. ``trainable``:
    prefixes of the parameter names to train (e.g. ``("net.out",)`` for the output layer only, or
    ``("net.layers.0",)``); the others stay frozen; None trains all. Returns ``(model, record)``.
    """
    trajs = list(trajectories)
    if not trajs:
        raise KinofleetError("fine-tuning: no new trajectories")
    if model.config.condition_dim and rehearsal and config.rehearsal_share > 0 and rehearsal_conditions is None:
        raise KinofleetError("fine-tuning a conditioned model with rehearsal needs rehearsal_conditions")
    t0 = time.perf_counter()
    model = model.with_condition(condition) if condition is not None else copy.deepcopy(model)
    if trainable is not None:
        names = [name for name, _ in model.named_parameters()]
        chosen = [name for name in names if name.startswith(tuple(trainable))]
        if not chosen:
            raise KinofleetError(f"fine-tuning: no parameter name starts with {list(trainable)}; names: {names}")
        for name, q in model.named_parameters():
            q.requires_grad_(name in chosen)
    with torch.random.fork_rng(devices=[]), torch_threads(threads):
        store = HistoryStore.build(model, trajs, config.horizon)
        val_store = HistoryStore.build(model, list(val_trajs), config.horizon, strict=False) if val_trajs else None
        reh = None
        if rehearsal and config.rehearsal_share > 0:
            reh = HistoryStore.build(model, list(rehearsal), config.horizon, conditions=rehearsal_conditions)
        torch.manual_seed(torch_seed(seed, 2))
        rec, _ = _run(model, store, val_store, config, seed=torch_seed(seed, 3), rehearsal=reh, start_best=True,
                      progress=progress)  # fmt: skip
    record = {
        "kind": "finetuning",
        "seed": seed,
        "settings": config.to_json(),
        **rec,
        "trainable": None if trainable is None else list(trainable),
        "new_trajectories": len(trajs),
        "val_trajectories": len(val_trajs),
        "wall_s": time.perf_counter() - t0,
    }
    for q in model.parameters():
        q.requires_grad_(True)  # the returned model trains as a whole again
    return model, record
