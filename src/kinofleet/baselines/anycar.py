"""AnyCar baseline training (paper §V-B, docs/protocol.md §9; Xiao et al. 2025): pre-training on the
union of the fleet and fine-tuning on a new vehicle with fleet rehearsal, both through
:func:`kinofleet.training.fit`. The model is :mod:`kinofleet.models.anycar`.

    >>> record = pretrain("fleet", "anycar", profile="quick", seed=0)               # doctest: +SKIP
    >>> record = finetune_dir("anycar", new_trajs[:3], "anycar-new", seed=0)       # doctest: +SKIP
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import CONFIG_FILE
from kinofleet.data.transitions import TARGET_NAMES, Normalization, Transitions
from kinofleet.data.windows import evenly_spaced, split_trajectories
from kinofleet.errors import KinofleetError
from kinofleet.models.anycar import AnyCarConfig, AnyCarModel, HistoryWindowStore, load_anycar
from kinofleet.training import Evaluation, FitSettings, Task, fit, torch_seed, vehicle_seed, warmup_schedule

PROFILES: dict[str, AnyCarConfig] = {
    "quick": AnyCarConfig(
        history=20, steps=300, batch_size=64, warmup_steps=50, eval_every=100, val_fraction=0.1, val_windows=512,
        finetune_steps=80, finetune_batch_size=64, finetune_eval_every=10, finetune_patience=3,
        finetune_val_windows=512,
    ),
    "paper": AnyCarConfig(),
}  # fmt: skip


def profile_config(profile: str) -> AnyCarConfig:
    try:
        return PROFILES[profile]
    except KeyError:
        raise KinofleetError(f"--profile: expected one of {', '.join(PROFILES)}, got {profile!r}") from None


def window_loss(model: AnyCarModel, hist: Tensor, fut_u: Tensor, targets: Tensor) -> Tensor:
    """MSE on normalised targets over the H steps and 6 dimensions (the training loss, docs/protocol.md §9)."""
    return (model.net.forward_tokens(hist, fut_u) - targets).pow(2).mean()


@torch.no_grad()
def store_loss(model: AnyCarModel, store: HistoryWindowStore, windows: Tensor, chunk: int = 1024) -> float:
    """Mean loss of ``model`` in eval mode over ``windows`` of ``store`` (mode restored)."""
    was = model.training
    model.eval()
    total = 0.0
    for i in range(0, len(windows), chunk):
        idx = windows[i : i + chunk]
        total += float(window_loss(model, *store.gather(idx))) * len(idx)
    model.train(was)
    return total / max(1, len(windows))


def _fleet_record(fleet, names: Sequence[str]) -> dict:
    return {
        "dataset": str(Path(fleet.root).resolve()),
        "vehicles": list(names),
        "sha256": {n: fleet.vehicle(n).sha256 for n in names},
    }


def pretrain(
    fleet_dir: str | Path,
    out_dir: str | Path,
    *,
    profile: str = "paper",
    seed: int,
    vehicles: Sequence[str] | None = None,
    progress: Callable[[int], None] | None = None,
    config: AnyCarConfig | None = None,
) -> dict:
    """Pre-train AnyCar on the union of ``vehicles`` (default all) of a fleet dataset and save it (docs/protocol.md §9).

    No vehicle identity: windows of all vehicles are drawn uniformly from one pool. A seeded
    ``val_fraction`` of each vehicle's trajectories is held out; every ``eval_every`` steps the
    loss on (at most ``val_windows``) held-out windows is recorded and the best parameters are
    kept. AdamW with warm-up then the ``schedule``; one torch thread; deterministic for a seed,
    the caller's global torch RNG untouched. ``progress(n)`` gets step counts. Returns the record.
    """
    cfg = config if config is not None else profile_config(profile)
    t0 = time.perf_counter()
    fleet = FleetDataset.open(fleet_dir)
    names = list(fleet.names if vehicles is None else vehicles)
    if not names:
        raise KinofleetError("--vehicles: no vehicle to pre-train on")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise KinofleetError(f"--vehicles: {', '.join(dup)} given more than once")
    train_trajs, val_trajs, split = [], [], {}
    for name in names:
        fleet.vehicle(name)  # a KinofleetError naming the fleet for an unknown vehicle
        trajs = fleet.transitions(name, extended=cfg.extended)
        tr_idx, val_idx = split_trajectories(
            len(trajs), cfg.val_fraction, np.random.default_rng(vehicle_seed(seed, name))
        )
        if cfg.val_fraction == 0:
            tr_idx, val_idx = list(range(len(trajs))), []
        train_trajs += [trajs[i] for i in tr_idx]
        val_trajs += [trajs[i] for i in val_idx]
        split[name] = {"train": tr_idx, "val": val_idx}
    norm = Normalization.fit(train_trajs)

    def build(gen: torch.Generator) -> Task:
        model = AnyCarModel(cfg, norm)  # initial weights from the seeded RNG
        store = HistoryWindowStore.build(model, train_trajs, cfg.horizon)
        val_store = HistoryWindowStore.build(model, val_trajs, cfg.horizon, strict=False) if val_trajs else None
        val_idx = evenly_spaced(len(val_store), cfg.val_windows) if val_store is not None and len(val_store) else None
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

        def loss() -> Tensor:
            return window_loss(model, *store.gather(torch.randint(len(store), (cfg.batch_size,), generator=gen)))

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            point = {"step": step, "train_loss": sum(losses) / len(losses), "lr": opt.param_groups[0]["lr"]}
            val = None
            if val_idx is not None:
                point["val_loss"] = val = store_loss(model, val_store, val_idx)
            point["elapsed_s"] = time.perf_counter() - t_train
            return Evaluation(point, val)

        def windows() -> dict:
            return {"train_windows": len(store), "val_windows": 0 if val_idx is None else len(val_idx)}

        return Task(model, opt, evaluate, loss=loss, finish=windows)

    settings = FitSettings(
        steps=cfg.steps,
        eval_every=cfg.eval_every,
        seed=torch_seed(seed, 0),
        batch_seed=torch_seed(seed, 1),
        schedule=warmup_schedule(cfg.lr, cfg.steps, cfg.warmup_steps, cfg.schedule),
    )  # no patience: the schedule runs to its end
    t_train = time.perf_counter()
    fitted = fit(build, settings, progress=progress)
    train_s = time.perf_counter() - t_train
    model, best, step, kept = fitted.module, fitted.best, fitted.steps_run, fitted.kept
    model.eval()
    record = {
        "method": "anycar",
        "training": {
            "kind": "pretraining",
            "profile": profile if config is None else "custom",
            "seed": seed,
            "settings": cfg.to_json(),
            "steps_run": step,
            "best_step": best.step if kept else step,
            "best_val_loss": best.value if kept else None,
            "train_trajectories": len(train_trajs),
            "val_trajectories": len(val_trajs),
            **fitted.finished,  # train_windows, val_windows
            "steps_per_s": step / train_s if train_s > 0 else None,
            "wall_s": time.perf_counter() - t0,
            "curve": fitted.curve,
        },
        "data": {**_fleet_record(fleet, names), "split": split},
        "metric_scales": {k: float(v) for k, v in zip(TARGET_NAMES, fleet.metric_scales)},
        "metric_scales_source": f"fleet {Path(fleet.root).resolve()}",
    }
    model.save(out_dir, record=record)
    return record


def finetune_split(
    trajs: Sequence[Transitions], cfg: AnyCarConfig, seed: int
) -> tuple[list[int], list[tuple[int, int]], list[tuple[int, int]], str]:
    """Hold-out of the new trajectories for early stopping (docs/decisions.md).

    From ``finetune_split_trajectories`` trajectories on, a seeded ``finetune_val_trajectories``
    share of whole trajectories is held out; with fewer (the 3-trajectory setting) each trajectory
    is split in time: its last ``finetune_val_time`` share of window starts is held out, and the
    training windows end before the first held-out target (no target in both). Returns the
    trajectory order used and the per-trajectory (lo, hi) start ranges for training and validation.
    """
    k, h = cfg.history, cfg.horizon
    n_traj = len(trajs)
    if n_traj >= cfg.finetune_split_trajectories:
        tr, val = split_trajectories(n_traj, cfg.finetune_val_trajectories, np.random.default_rng(torch_seed(seed, 7)))
        order = tr + val
        train_r = [(k, 1 << 40)] * len(tr) + [(1, 0)] * len(val)
        val_r = [(1, 0)] * len(tr) + [(k, 1 << 40)] * len(val)
        return order, train_r, val_r, f"trajectories: {len(val)} of {n_traj} held out"
    train_r, val_r = [], []
    for tr in trajs:
        last = len(tr) - h  # last window start
        n_win = last - k + 1
        cut = last - max(1, round(cfg.finetune_val_time * n_win)) + 1 if n_win >= 2 else last + 1
        val_r.append((cut, last))  # held-out windows start at cut .. last
        train_r.append((k, cut - h))  # training targets end before row cut
    share = cfg.finetune_val_time
    return list(range(n_traj)), train_r, val_r, f"time: last {share:.0%} of each trajectory's windows held out"


def finetune(
    model: AnyCarModel,
    trajectories: Sequence[Transitions],
    rehearsal: Sequence[Transitions],
    *,
    seed: int,
    progress: Callable[[int], None] | None = None,
    monitor: Callable[[int, AnyCarModel], None] | None = None,
) -> tuple[AnyCarModel, dict]:
    """Fine-tune every parameter of ``model`` on a new vehicle's ``trajectories`` with fleet rehearsal (docs/protocol.md §9).

    Each step's batch is ``1 - rehearsal_share`` windows of the new vehicle and ``rehearsal_share``
    windows of ``rehearsal`` (the pre-training fleet), one MSE over the union; AdamW at
    ``finetune_lr``, for at most ``finetune_steps`` steps and ``finetune_epochs`` passes over the
    new training windows. Every ``finetune_eval_every`` steps (and at step 0) the loss on the held-out
    new windows (:func:`finetune_split`) is measured; the best parameters are returned (never
    worse there than the pre-trained model) and training stops after ``finetune_patience``
    evaluations without improvement. ``monitor(step, model)`` is called after each evaluation (for
    tuning curves; it must leave the model as it found it). Works on a copy; returns ``(model, record)``.
    """
    cfg = model.config
    trajs = list(trajectories)
    if not trajs:
        raise KinofleetError("AnyCar fine-tuning: no new trajectories")
    t0 = time.perf_counter()
    order, train_r, val_r, split_kind = finetune_split(trajs, cfg, seed)
    ordered = [trajs[i] for i in order]
    model = copy.deepcopy(model)
    new_store = HistoryWindowStore.build(model, ordered, cfg.horizon, ranges=train_r, strict=False)
    val_store = HistoryWindowStore.build(model, ordered, cfg.horizon, ranges=val_r, strict=False)
    if len(new_store) == 0 or len(val_store) == 0:
        raise KinofleetError(
            f"AnyCar fine-tuning: the new trajectories give {len(new_store)} training and {len(val_store)} held-out "
            f"windows of {cfg.horizon} steps after {cfg.history} steps of history; both must be non-empty"
        )
    reh_store = HistoryWindowStore.build(model, rehearsal, cfg.horizon) if cfg.rehearsal_share > 0 else None
    val_idx = evenly_spaced(len(val_store), cfg.finetune_val_windows)
    n_reh = round(cfg.finetune_batch_size * cfg.rehearsal_share) if reh_store is not None else 0
    n_new = max(1, cfg.finetune_batch_size - n_reh)
    max_steps = min(cfg.finetune_steps, max(1, math.ceil(cfg.finetune_epochs * len(new_store) / n_new)))

    def build(gen: torch.Generator) -> Task:
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.finetune_lr, weight_decay=cfg.weight_decay)

        def loss() -> Tensor:
            parts = [new_store.gather(torch.randint(len(new_store), (n_new,), generator=gen))]
            if n_reh:
                parts.append(reh_store.gather(torch.randint(len(reh_store), (n_reh,), generator=gen)))
            batch = [torch.cat(t) for t in zip(*parts)] if len(parts) > 1 else list(parts[0])
            return window_loss(model, *batch)

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            point: dict = {"step": step}
            if losses:
                point["train_loss"] = sum(losses) / len(losses)
            point["val_loss"] = val = store_loss(model, val_store, val_idx)
            if monitor:
                monitor(step, model)
            model.train()
            return Evaluation(point, val)

        return Task(model, opt, evaluate, loss=loss)

    settings = FitSettings(
        steps=max_steps, eval_every=cfg.finetune_eval_every, seed=torch_seed(seed, 2),  # dropout masks
        batch_seed=torch_seed(seed, 3), evaluate_start=True,
        start_is_baseline=True,  # the pre-trained model is the one to beat
        patience=cfg.finetune_patience,
    )  # fmt: skip
    fitted = fit(build, settings, progress=progress)
    best, step = fitted.best, fitted.steps_run
    model.eval()
    record = {
        "kind": "finetuning",
        "seed": seed,
        "settings": {k: v for k, v in cfg.to_json().items() if k.startswith(("finetune_", "rehearsal"))},
        "split": split_kind,
        "new_trajectories": len(trajs),
        "train_windows": len(new_store),
        "val_windows": len(val_idx),
        "rehearsal_windows": 0 if reh_store is None else len(reh_store),
        "batch": {"new": n_new, "rehearsal": n_reh},
        "max_steps": max_steps,
        "steps_run": step,
        "best_step": best.step,
        "val_loss_start": fitted.curve[0]["val_loss"],
        "best_val_loss": best.value,
        "wall_s": time.perf_counter() - t0,
        "curve": fitted.curve,
    }
    return model, record


def finetune_dir(
    model_dir: str | Path,
    trajectories: Sequence[Transitions],
    out_dir: str | Path,
    *,
    seed: int,
    progress: Callable[[int], None] | None = None,
    data: dict | None = None,
    settings: dict | None = None,
    monitor: Callable[[int, AnyCarModel], None] | None = None,
) -> dict:
    """Fine-tune a :func:`pretrain` folder on a new vehicle's ``trajectories`` and save it to ``out_dir``.

    The rehearsal data is the pre-training fleet (its training trajectories), reopened from the
    dataset recorded in the model: a missing dataset or vehicle, or a vehicle whose sha256 changed
    since pre-training, is a :class:`KinofleetError`. ``data`` (e.g. the new vehicle's dataset,
    name and trajectory indices) is stored as the record's ``data``. ``settings`` overrides the
    fine-tuning settings (``finetune_*``, ``rehearsal_share``) stored with the pre-trained model.
    Returns the record.
    """
    t0 = time.perf_counter()
    model_dir = Path(model_dir)
    model, meta = load_anycar(model_dir)
    where = model_dir / CONFIG_FILE
    if settings:
        bad = sorted(k for k in settings if not k.startswith(("finetune_", "rehearsal_")))
        if bad:
            raise KinofleetError(f"AnyCar fine-tuning settings: {', '.join(bad)} are not fine-tuning settings")
        model.config = AnyCarConfig.from_json({**model.config.to_json(), **settings}, where="fine-tuning settings")
    training = meta.get("training")
    if not isinstance(training, dict) or training.get("kind") != "pretraining" or "finetuning" in meta:
        raise KinofleetError(f"{where}: not a pre-trained AnyCar model (field 'training.kind' must be 'pretraining')")
    fleet_rec = meta.get("data")
    if (
        not isinstance(fleet_rec, dict)
        or not isinstance(fleet_rec.get("dataset"), str)
        or not isinstance(fleet_rec.get("vehicles"), list)
        or not isinstance(fleet_rec.get("sha256"), dict)
    ):
        raise KinofleetError(f"{where}: field 'data' must record the pre-training 'dataset', 'vehicles' and 'sha256'")
    root = Path(fleet_rec["dataset"])
    if not (root / "fleet.json").is_file():
        raise KinofleetError(
            f"{where}: the pre-training fleet {root} is missing; AnyCar fine-tuning rehearses its trajectories"
        )
    fleet = FleetDataset.open(root)
    split = fleet_rec.get("split") or {}
    rehearsal: list[Transitions] = []
    for name in fleet_rec["vehicles"]:
        if name not in fleet.names:
            raise KinofleetError(f"{root / 'fleet.json'}: vehicle {name!r} of the pre-training is missing")
        if fleet.vehicle(name).sha256 != fleet_rec["sha256"].get(name):
            raise KinofleetError(
                f"{root / 'fleet.json'}: vehicle {name!r} changed since pre-training (sha256 "
                f"{fleet.vehicle(name).sha256} != {fleet_rec['sha256'].get(name)}); rehearsal needs the same data"
            )
        idx = (split.get(name) or {}).get("train")
        rehearsal += fleet.transitions(name, idx, extended=model.config.extended)
    tuned, ft = finetune(model, trajectories, rehearsal, seed=seed, progress=progress, monitor=monitor)
    ft["wall_s_with_loading"] = time.perf_counter() - t0
    record = {
        "method": "anycar",
        "finetuning": ft,
        "pretraining": {"model": str(model_dir.resolve()), "training": training, "data": fleet_rec},
        "rehearsal": {k: fleet_rec[k] for k in ("dataset", "vehicles", "sha256")},
        "data": data,
        "metric_scales": meta.get("metric_scales"),
        "metric_scales_source": meta.get("metric_scales_source"),
    }
    tuned.save(out_dir, record=record)
    return record
