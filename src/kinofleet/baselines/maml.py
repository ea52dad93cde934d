"""MAML baseline (Finn et al. 2017; paper §V-B, docs/protocol.md §9): a meta-learned initialisation of the
kinodynamics model, fine-tuned on a new vehicle's few (3) or many (400) trajectories.

Tasks are training vehicles. One meta-step draws ``meta_batch`` vehicles; for each, a support
batch of H = 16 windows from ``support_trajectories`` of its trajectories (as many as a new
vehicle brings) and a query batch from its *other* trajectories (disjoint, so the query loss
measures generalisation to new driving of the same vehicle). The inner loop takes
``inner_steps`` plain SGD steps (``inner_lr``) on the support rollout loss; the meta-objective is
the query rollout loss at the adapted parameters, averaged over tasks, minimised by Adam
(``meta_lr``). The inner loop and meta-gradient are pure :mod:`torch.func` functions
(:mod:`kinofleet.baselines.maml_functional`: second-order MAML, or FOMAML with ``first_order``);
this module holds the settings and the meta-training and fine-tuning loops, both run by
:func:`kinofleet.training.fit`, and the model folders.

BatchNorm: while meta-learning each task is normalised by its own batch and no running statistic
is tracked (:func:`~kinofleet.baselines.maml_functional.meta_learning_copy`); the saved
meta-initialisation is an ordinary ``KinodynamicsModel`` whose running statistics are recomputed on
fleet windows, and fine-tuning recomputes them on the new vehicle's training windows first, so
every saved model works in eval mode. Why: docs/decisions.md, 'MAML (docs/protocol.md §9)' and
'Baselines: notes moved from their docstrings (issue 21)'.

    >>> init, record = meta_train(fleet_trajs, seed=0, config=PROFILES["paper"])    # doctest: +SKIP
    >>> model, ft = finetune(init, new_trajs[:3], seed=0, config=PROFILES["paper"])   # doctest: +SKIP
    >>> pretrain("fleet", "models/maml", seed=0)                                      # doctest: +SKIP
    >>> finetune_dir("models/maml", new_trajs[:3], "models/maml-new1", seed=0)         # doctest: +SKIP
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from kinofleet.baselines.maml_functional import (
    RolloutLoss,
    TaskSampler,
    meta_gradient,
    meta_learning_copy,
    meta_loss,
    recompute_batch_norm,
    split_state,
    stack_batches,
)
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import CONFIG_FILE
from kinofleet.data.transitions import TARGET_NAMES, Normalization, Transitions
from kinofleet.data.windows import HORIZON, WindowStore, evenly_spaced, split_trajectories
from kinofleet.errors import KinofleetError
from kinofleet.models.kinodynamics import (
    KinodynamicsConfig,
    KinodynamicsModel,
    evaluate_loss,
    load_model,
    rollout_sample_losses,
)
from kinofleet.training import Evaluation, FitSettings, Task, fit, torch_seed

META_KIND = "maml-meta-training"  # training.kind of a meta-initialisation folder
FINETUNE_KIND = "maml-finetune"  # training.kind of a fine-tuned folder
OPTIMIZERS = ("sgd", "adam")


@dataclass(frozen=True)
class MAMLConfig:
    """Settings of MAML meta-training and fine-tuning (docs/protocol.md §9); stored in every MAML checkpoint.

    The defaults are plain MAML (second order, SGD fine-tuning at the inner rate); the tuned
    settings are :data:`PROFILES` (``paper`` chosen by leave-one-vehicle-out on the training
    fleet, docs/decisions.md).
    """

    # -- meta-training --
    inner_steps: int = 1  # SGD steps of the inner loop (adaptation to one task's support batch)
    inner_lr: float = 0.1  # inner-loop SGD learning rate
    meta_batch: int = 8  # tasks (vehicles) per meta-step, drawn without replacement (capped at the fleet size)
    support_windows: int = 64  # support windows per task
    support_trajectories: int = 3  # trajectories the support windows come from (a new vehicle brings 3)
    query_windows: int = 64  # query windows per task, from the task's other trajectories
    meta_lr: float = 1e-3  # Adam learning rate of the meta-update
    meta_iterations: int = 2500  # maximum meta-steps
    first_order: bool = False  # FOMAML: drop the second-order term of the meta-gradient
    eval_every: int = 100  # meta-steps between meta-validation evaluations
    patience: int = 5  # evaluations without improvement before meta-training stops early
    val_fraction: float = 0.1  # share of each vehicle's trajectories held out for meta-validation (>= 2 of them)
    val_query_windows: int = 512  # query windows per vehicle in meta-validation (fixed, seeded)
    horizon: int = HORIZON  # rollout steps of every loss (paper: 16)
    bn_batches: int = 32  # batches of windows that recompute the BatchNorm running statistics
    bn_batch: int = 256  # windows per such batch
    # -- fine-tuning on a new vehicle --
    finetune_optimizer: str = "sgd"  # "sgd" (the inner loop's rule, as MAML adapts) or "adam"
    finetune_steps: int = 500  # maximum fine-tuning steps
    finetune_lr: float = 0.1  # fine-tuning learning rate
    finetune_batch: int = 64  # windows per fine-tuning step
    finetune_eval_every: int = 20  # steps between held-out evaluations
    finetune_patience: int = 5  # evaluations without improvement before fine-tuning stops
    finetune_holdout: float = 0.2  # few trajectories: held-out tail share of each trajectory
    finetune_holdout_min_trajectories: int = 10  # from this many trajectories on, whole trajectories are held out
    finetune_holdout_trajectories: float = 0.1  # many trajectories: held-out share (as supervised training)
    finetune_val_windows: int = 4096  # at most this many held-out windows (evenly spaced)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "int" and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
                raise KinofleetError(f"MAML setting {f.name!r}: expected a positive integer, got {v!r}")
            if f.type == "float" and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise KinofleetError(f"MAML setting {f.name!r}: expected a positive number, got {v!r}")
        if not isinstance(self.first_order, bool):
            raise KinofleetError(f"MAML setting 'first_order': expected true or false, got {self.first_order!r}")
        if self.finetune_optimizer not in OPTIMIZERS:
            raise KinofleetError(
                f"MAML setting 'finetune_optimizer': expected one of {', '.join(OPTIMIZERS)}, "
                f"got {self.finetune_optimizer!r}"
            )
        for name in ("val_fraction", "finetune_holdout", "finetune_holdout_trajectories"):
            if not getattr(self, name) < 1:
                raise KinofleetError(f"MAML setting {name!r}: expected a fraction in (0, 1), got {getattr(self, name)}")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: Mapping, source: str = "MAML settings") -> MAMLConfig:
        if not isinstance(d, Mapping):
            raise KinofleetError(f"{source}: expected an object of MAML settings, got {type(d).__name__}")
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise KinofleetError(f"{source}: unknown MAML settings {unknown}")
        return cls(**d)


# Chosen by leave-one-vehicle-out on the training fleet (docs/decisions.md): first-order, because
# the second-order term of this rollout loss is 100-1000x the first-order gradient and almost
# orthogonal to it (BatchNorm with batch statistics over a 16-step autoregressive rollout), and
# second-order meta-training reached a much worse meta-validation loss at 2.3x the cost per step.
PAPER = MAMLConfig(
    first_order=True, inner_steps=1, inner_lr=0.03, meta_batch=8, support_windows=64, query_windows=64,
    meta_lr=1e-3, meta_iterations=2500, eval_every=100, patience=5,
    finetune_optimizer="adam", finetune_lr=3e-4, finetune_batch=64, finetune_steps=3000,
    finetune_eval_every=20, finetune_patience=10,
)  # fmt: skip
PROFILES: dict[str, MAMLConfig] = {
    "paper": PAPER,
    # the test-suite fleet (8 vehicles x ~10 short trajectories): meta-training <= 40 s, fine-tuning <= 10 s
    "quick": dataclasses.replace(
        PAPER,
        meta_batch=4,
        support_windows=32,
        query_windows=32,
        meta_iterations=150,
        eval_every=25,
        patience=3,
        val_query_windows=128,
        bn_batches=8,
        finetune_steps=150,
        finetune_patience=5,
    ),  # fmt: skip
}


def _val_split(n: int, fraction: float, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """(train, validation) trajectories of one vehicle: validation needs 2 (support + query), and
    training keeps at least 2; too few trajectories -> no validation for that vehicle."""
    if n < 4:
        return list(range(n)), []
    n_val = min(n - 2, max(2, round(n * fraction)))
    perm = rng.permutation(n)
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


# --- meta-training -------------------------------------------------------------------------------
def meta_train(
    fleet: Mapping[str, Sequence[Transitions]],
    *,
    seed: int,
    config: MAMLConfig = PAPER,  # noqa: B008
    progress: Callable[[int], None] | None = None,
    threads: int | None = 1,
) -> tuple[KinodynamicsModel, dict]:
    """Meta-train a kinodynamics model on ``fleet`` (``{vehicle: trajectories}``) with MAML.

    The normalisation is fitted on the union of the fleet's trajectories. A seeded
    ``val_fraction`` of each vehicle's trajectories (at least two) is held out: every
    ``eval_every`` meta-steps the meta-objective (first-order inner loop, eval mode) on fixed
    support/query batches of those trajectories is measured, the best parameters are kept and
    meta-training stops after ``patience`` evaluations without improvement. Returns the
    meta-initialisation (eval mode, BatchNorm statistics recomputed on fleet windows) and the
    training record. Deterministic for ``seed`` and thread count; the caller's RNG is untouched.
    """
    names = list(fleet)
    if len(names) < 2:
        raise KinofleetError(f"MAML needs at least 2 training vehicles (tasks), got {len(names)}")
    trajs = {name: list(fleet[name]) for name in names}
    for name, tr in trajs.items():
        if len(tr) < 2:
            raise KinofleetError(
                f"vehicle {name!r}: MAML needs at least 2 trajectories per vehicle (support and query), got {len(tr)}"
            )
    dims = {tr.states.shape[1] for t in trajs.values() for tr in t}
    if len(dims) != 1:
        raise KinofleetError(f"the fleet's trajectories mix state sizes {sorted(dims)}; use one state kind")
    t0 = time.perf_counter()
    norm = Normalization.fit([tr for t in trajs.values() for tr in t])
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    splits = {name: _val_split(len(trajs[name]), config.val_fraction, rng) for name in names}
    samplers = [
        TaskSampler([trajs[n][i] for i in splits[n][0]], norm, config.horizon, config.support_trajectories)
        for n in names
    ]
    val_names = [n for n in names if splits[n][1]]
    val_samplers = [
        TaskSampler([trajs[n][i] for i in splits[n][1]], norm, config.horizon, config.support_trajectories)
        for n in val_names
    ]
    meta_batch = min(config.meta_batch, len(names))
    step_kw = {"steps": config.inner_steps, "lr": config.inner_lr}

    def build(gen: torch.Generator) -> Task:
        model = KinodynamicsModel(KinodynamicsConfig.for_state(dims.pop() == 5), norm)  # seeded initial weights
        learner = RolloutLoss(meta_learning_copy(model))
        opt = torch.optim.Adam(learner.parameters(), lr=config.meta_lr)
        _, buffers = split_state(learner)
        val_batches = None
        if val_samplers:  # fixed support/query batches of the held-out trajectories
            vgen = torch.Generator().manual_seed(torch_seed(seed, 3))
            drawn = [s.draw(config.support_windows, config.val_query_windows, vgen) for s in val_samplers]
            val_batches = (stack_batches([d[0] for d in drawn]), stack_batches([d[1] for d in drawn]))
        learner.train()

        def gradient() -> Tensor:
            tasks = torch.randperm(len(names), generator=gen)[:meta_batch].tolist()
            drawn = [samplers[k].draw(config.support_windows, config.query_windows, gen) for k in tasks]
            params, _ = split_state(learner)
            grads, loss = meta_gradient(
                learner, params, buffers, stack_batches([d[0] for d in drawn]), stack_batches([d[1] for d in drawn]),
                first_order=config.first_order, **step_kw,
            )  # fmt: skip
            for k, p in learner.named_parameters():
                p.grad = grads[k]
            return loss

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            point: dict = {"iteration": step}
            if losses:
                point["train_meta_loss"] = sum(losses) / len(losses)
            if val_batches is None:
                return Evaluation(point)
            learner.eval()  # no dropout; BatchNorm keeps using batch statistics
            params, _ = split_state(learner)
            with torch.no_grad():
                point["val_loss"] = v = float(meta_loss(learner, params, buffers, *val_batches, first_order=True,
                                                        **step_kw))  # fmt: skip
            learner.train()
            return Evaluation(point, v)

        def finish() -> KinodynamicsModel:
            """The (best) meta-learned weights in ``model``, BatchNorm statistics recomputed on fleet windows."""
            prefix = "model."
            weights = {k[len(prefix) :]: v for k, v in learner.state_dict().items() if k.startswith(prefix)}
            missing, unexpected = model.load_state_dict(weights, strict=False)
            if unexpected or not all("running_" in k or "num_batches" in k for k in missing):
                raise RuntimeError(f"meta-learned weights do not map onto the model: {missing[:3]}, {unexpected[:3]}")
            recompute_batch_norm(model, [s.store for s in samplers], batches=config.bn_batches, batch=config.bn_batch,
                                 generator=gen)  # fmt: skip
            return model

        return Task(learner, opt, evaluate, gradient=gradient, finish=finish)

    settings = FitSettings(
        steps=config.meta_iterations, eval_every=config.eval_every, seed=torch_seed(seed, 0),
        batch_seed=torch_seed(seed, 1), threads=threads, evaluate_start=bool(val_samplers), start_is_baseline=True,
        patience=config.patience,
    )  # fmt: skip
    fitted = fit(build, settings, progress=progress)
    model, best, it, kept = fitted.finished, fitted.best, fitted.steps_run, fitted.kept
    model.eval()
    record = {
        "kind": META_KIND,
        "seed": seed,
        "settings": config.to_json(),
        "iterations_run": it,
        "best_iteration": best.step if kept else it,
        "best_val_loss": best.value if kept else None,
        "meta_batch": meta_batch,
        "vehicles": names,
        "train_trajectories": {n: splits[n][0] for n in names},
        "val_trajectories": {n: splits[n][1] for n in names},
        "batch_norm": f"running statistics recomputed on {config.bn_batches} x {config.bn_batch} fleet windows",
        "wall_s": time.perf_counter() - t0,
        "curve": fitted.curve,
    }
    return model, record


# --- fine-tuning ------------------------------------------------------------------------------
def finetune_split(
    trajectories: Sequence[Transitions], config: MAMLConfig, rng: np.random.Generator
) -> tuple[list[Transitions], list[Transitions], dict]:
    """(train, held-out, description) of a new vehicle's trajectories for early stopping.

    From ``finetune_holdout_min_trajectories`` trajectories on, a seeded
    ``finetune_holdout_trajectories`` share of whole trajectories is held out (as supervised
    training holds out 10 %); with fewer (the 3-trajectory setting) each trajectory is cut
    in two, the first ``1 - finetune_holdout`` of its transitions for training and the rest held
    out, so no held-out window overlaps a training window.
    """
    trajs = list(trajectories)
    h = config.horizon
    if len(trajs) >= config.finetune_holdout_min_trajectories:
        tr, va = split_trajectories(len(trajs), config.finetune_holdout_trajectories, rng)
        return [trajs[i] for i in tr], [trajs[i] for i in va], {"held_out": "trajectories", "val_trajectories": va}
    train, val, cuts = [], [], []
    for i, t in enumerate(trajs):
        cut = round(len(t) * (1 - config.finetune_holdout))
        if cut < h or len(t) - cut < h:
            raise KinofleetError(
                f"new trajectory {i}: {len(t)} transitions are too few to hold out its last "
                f"{config.finetune_holdout:.0%} for early stopping (both parts need {h} transitions)"
            )
        train.append(Transitions(t.states[:cut], t.actions[:cut], t.targets[:cut]))
        val.append(Transitions(t.states[cut:], t.actions[cut:], t.targets[cut:]))
        cuts.append(cut)
    return train, val, {"held_out": "trajectory tails", "cut_transitions": cuts}


def finetune(
    model: KinodynamicsModel,
    trajectories: Sequence[Transitions],
    *,
    seed: int,
    config: MAMLConfig = PAPER,  # noqa: B008
    progress: Callable[[int], None] | None = None,
    threads: int | None = 1,
) -> tuple[KinodynamicsModel, dict]:
    """Fine-tune a meta-initialisation on a new vehicle's trajectories (MAML's test-time adaptation).

    Trains a copy of ``model`` (its normalisation kept: the parameters live in its units) on the
    H-step rollout loss with ``finetune_optimizer`` at ``finetune_lr``; BatchNorm running
    statistics are first recomputed on the training windows. Every ``finetune_eval_every`` steps
    (and at step 0) the held-out loss (eval mode; :func:`finetune_split`) is measured, the best
    parameters are kept and training stops after ``finetune_patience`` evaluations without
    improvement. Returns the fine-tuned model (eval mode) and the record.
    """
    trajs = list(trajectories)
    if not trajs:
        raise KinofleetError("MAML fine-tuning needs at least one trajectory of the new vehicle")
    if trajs[0].states.shape[1] != model.config.state_dim:
        raise KinofleetError(
            f"the new trajectories have {trajs[0].states.shape[1]} state features, the MAML model "
            f"{model.config.state_dim} ({model.config.state_kind} state)"
        )
    t0 = time.perf_counter()
    train, val, split = finetune_split(trajs, config, np.random.default_rng(np.random.SeedSequence([seed, 2])))
    norm = model.normalization
    store = WindowStore.build(train, norm, config.horizon)
    val_store = WindowStore.build(val, norm, config.horizon)
    val_idx = evenly_spaced(len(val_store), config.finetune_val_windows)

    def build(gen: torch.Generator) -> Task:
        tuned = copy.deepcopy(model)
        recompute_batch_norm(tuned, [store], batches=config.bn_batches, batch=config.bn_batch, generator=gen)
        tuned.train()
        if config.finetune_optimizer == "adam":
            opt = torch.optim.Adam(tuned.parameters(), lr=config.finetune_lr)
        else:
            opt = torch.optim.SGD(tuned.parameters(), lr=config.finetune_lr)

        def loss() -> Tensor:
            windows = torch.randint(len(store), (config.finetune_batch,), generator=gen)
            return rollout_sample_losses(tuned, *store.gather(windows)).mean()

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            point: dict = {"step": step}
            if losses:
                point["train_loss"] = sum(losses) / len(losses)
            point["val_loss"] = v = evaluate_loss(tuned, val_store, val_idx)
            return Evaluation(point, v)

        return Task(tuned, opt, evaluate, loss=loss)

    settings = FitSettings(
        steps=config.finetune_steps, eval_every=config.finetune_eval_every, seed=torch_seed(seed, 0),  # dropout masks
        batch_seed=torch_seed(seed, 1), threads=threads, evaluate_start=True,
        start_is_baseline=True,  # the meta-learned model is the one to beat
        patience=config.finetune_patience,
    )  # fmt: skip
    fitted = fit(build, settings, progress=progress)
    model, best, step = fitted.module, fitted.best, fitted.steps_run
    model.eval()
    record = {
        "kind": FINETUNE_KIND,
        "seed": seed,
        "settings": config.to_json(),
        "trajectories": len(trajs),
        "split": split,
        "train_windows": len(store),
        "val_windows": len(val_idx),
        "steps_run": step,
        "best_step": best.step,
        "initial_val_loss": fitted.curve[0]["val_loss"],
        "best_val_loss": best.value,
        "batch_norm": "running statistics recomputed on the training windows, then updated by training",
        "wall_s": time.perf_counter() - t0,
        "curve": fitted.curve,
    }
    return model, record


# --- folders ----------------------------------------------------------------------------------
def pretrain(
    fleet_dir: str | Path,
    out_dir: str | Path,
    *,
    profile: str = "paper",
    seed: int,
    vehicles: Sequence[str] | None = None,
    progress: Callable[[int], None] | None = None,
    config: MAMLConfig | None = None,
    threads: int | None = 1,
) -> dict:
    """Meta-train on the fleet at ``fleet_dir`` (``vehicles``, default all) and save the
    meta-initialisation to ``out_dir`` as an ordinary kinodynamics model folder (method
    ``maml``). ``config`` overrides ``profile``. Returns the record stored in ``config.json``."""
    if config is None:
        if profile not in PROFILES:
            raise KinofleetError(f"--profile: unknown MAML profile {profile!r}; expected one of {', '.join(PROFILES)}")
        config = PROFILES[profile]
    else:
        profile = "custom"
    fleet = FleetDataset.open(fleet_dir)
    names = list(fleet.names if vehicles is None else vehicles)
    if len(set(names)) != len(names):
        raise KinofleetError(f"--vehicles: a vehicle is named twice in {names}")
    entries = {n: fleet.vehicle(n) for n in names}
    data = {n: fleet.transitions(n) for n in names}
    try:
        model, training = meta_train(data, seed=seed, config=config, progress=progress, threads=threads)
    except KinofleetError as e:  # too few vehicles or trajectories: say in which dataset
        raise KinofleetError(f"{fleet_dir}: {e}") from None
    root = str(Path(fleet_dir).resolve())
    record = {
        "method": "maml",
        "profile": profile,
        "training": training,
        "maml": config.to_json(),
        "data": {"dataset": root, "vehicles": names, "sha256": {n: e.sha256 for n, e in entries.items()}},
        "metric_scales": {k: float(v) for k, v in zip(TARGET_NAMES, fleet.metric_scales)},
        "metric_scales_source": f"fleet {root}",
    }
    model.save(out_dir, record=record)
    return record


def finetune_dir(
    model_dir: str | Path,
    trajectories: Sequence[Transitions],
    out_dir: str | Path,
    *,
    seed: int,
    progress: Callable[[int], None] | None = None,
    data: dict | None = None,
    threads: int | None = 1,
) -> dict:
    """Fine-tune the meta-initialisation saved by :func:`pretrain` in ``model_dir`` on
    ``trajectories`` with the MAML settings recorded there; save an ordinary kinodynamics model
    folder to ``out_dir`` (method ``maml``, the fine-tuning record, ``data`` = the caller's
    description of the new data) and return its record."""
    model_dir = Path(model_dir)
    model, meta = load_model(model_dir)
    path = model_dir / CONFIG_FILE
    kind = meta.get("training", {}).get("kind") if isinstance(meta.get("training"), dict) else None
    if meta.get("method") != "maml" or kind != META_KIND:
        raise KinofleetError(
            f"{path}: not a MAML meta-initialisation (method {meta.get('method')!r}, training kind {kind!r}; "
            f"expected 'maml' and {META_KIND!r}, as written by MAML pretraining)"
        )
    config = MAMLConfig.from_json(meta.get("maml"), source=f"{path}: field 'maml'")
    model, training = finetune(model, trajectories, seed=seed, config=config, progress=progress, threads=threads)
    record = {
        "method": "maml",
        "training": training,
        "maml": config.to_json(),
        "meta_initialisation": {
            "model_dir": str(model_dir.resolve()),
            "weights_sha256": meta["weights"].get("sha256"),
            "seed": meta["training"].get("seed"),
            "data": meta.get("data"),
        },
        "data": data or {},
        "metric_scales": meta.get("metric_scales"),
        "metric_scales_source": meta.get("metric_scales_source"),
    }
    model.save(out_dir, record=record)
    return record
