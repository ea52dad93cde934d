"""The training engine: one gradient-descent loop, :func:`fit`, under every trainer of kinofleet.

The kinodynamics model (:mod:`kinofleet.fleet.vehicle_models`), CAR's adaptation (:mod:`kinofleet.adapt.car_adaptation`),
the MAML and AnyCar baselines (meta-training, pre-training and their fine-tunings), the mobility
encoder (:mod:`kinofleet.fleet.encoder_training`) and kinofleet's own method (:mod:`kinofleet.adapt.pretrained_mlp`:
pretraining and adaptation) all train through :func:`fit`. It owns what they share:

- **seeding**: the caller's global torch RNG is forked (left untouched), re-seeded with
  ``settings.seed`` (initial weights, dropout masks) and a separate generator seeded with
  ``settings.batch_seed`` draws the batches; :func:`torch_seed` derives independent seeds per purpose;
- **threads**: the loop runs on ``settings.threads`` torch threads (:func:`torch_threads`);
- the **learning-rate schedule** (:func:`cosine_schedule`, :func:`warmup_schedule`);
- **periodic evaluation and early stopping** (:class:`BestWeights`): every ``eval_every`` steps and
  at the last one (and at step 0 with ``evaluate_start``), the best weights kept and restored;
- the **loss curve** and the **progress** callback;
- an optional **average of the weights** (:class:`WeightAverage`, wrapped around a task's
  optimizer), for a trainer that returns the averaged model instead of the last iterate.

A trainer supplies, through ``build(generator) -> Task`` (called inside the seeded context, so
what it initialises draws from the forked RNG): the module, its optimizer, one step's loss (or
its gradient), an evaluation and optionally a gradient transform (CAR's GEM projection).

    >>> def build(gen):
    ...     model = Net(); opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    ...     return Task(model, opt, loss=lambda: batch_loss(model, sample(gen)),
    ...                 evaluate=lambda step, losses: Evaluation({"step": step}, val_loss(model)))
    >>> result = fit(build, FitSettings(steps=1000, eval_every=100, seed=1, batch_seed=2, patience=5))  # doctest: +SKIP
"""

from __future__ import annotations

import copy
import hashlib
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from kinofleet.errors import KinofleetError


# --- seeds and threads ------------------------------------------------------------------------
def torch_seed(seed: int, *key: int) -> int:
    """A 63-bit torch seed from ``seed`` and an optional key (independent streams per purpose)."""
    return int(np.random.SeedSequence([seed, *key]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def vehicle_seed(seed: int, name: str) -> int:
    """Seed of one vehicle's unit of work: independent of worker count and of the order of vehicles."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{name}".encode()).digest()[:4], "little")


def check_threads(threads: int, what: str = "threads") -> None:
    """A count of threads to split work over (``what``: its name in the error) must be a positive integer."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise KinofleetError(f"{what}: expected a positive integer, got {threads!r}")


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (None: leave as is), restoring the count afterwards.

    The rollout is a long chain of small operations (docs/protocol.md §7): one thread per process is as fast
    as two on an idle machine and many times faster on a busy one (measured: 60 training steps,
    batch 32, took 1.4 s with one thread and 24 s with two on a loaded 2-core machine).
    """
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def flat_grad_buffer(model: nn.Module) -> Tensor:
    """One flat (P,) gradient tensor whose slices are every parameter's ``.grad``.

    Backward accumulates into existing ``.grad`` tensors in place, so after ``buffer.zero_()`` and
    ``loss.backward()`` the buffer is the whole gradient: zeroing is one operation and the gradient
    projection of adaptation works on it directly, with no flatten/unflatten copies.
    """
    params = [p for p in model.parameters() if p.requires_grad]
    buffer = torch.zeros(sum(p.numel() for p in params), dtype=params[0].dtype)
    offset = 0
    for p in params:
        p.grad = buffer[offset : offset + p.numel()].view_as(p)
        offset += p.numel()
    return buffer


# --- early stopping -----------------------------------------------------------------------------
class BestWeights:
    """Early-stopping bookkeeping: the weights at the best held-out score.

    :meth:`update` is called at each evaluation with the score; it keeps a copy of the module's
    state when the score improves (lower, or higher with ``maximize``; by more than ``min_delta``)
    and counts the evaluations since. :attr:`exhausted` says when ``patience`` evaluations in a
    row have not improved (never, for ``patience=None``); :meth:`restore` loads the kept weights.
    ``keep_weights=False`` tracks the best score and step only (e.g. adaptation without
    selecting the best checkpoint).
    """

    def __init__(
        self, *, patience: int | None = None, maximize: bool = False, min_delta: float = 0.0, keep_weights: bool = True
    ) -> None:
        self.patience, self.maximize, self.min_delta, self.keep_weights = patience, maximize, min_delta, keep_weights
        self.value = -math.inf if maximize else math.inf
        self.step = 0
        self.state: dict[str, Tensor] | None = None
        self.since = 0  # evaluations since the best

    def update(self, step: int, value: float, module: nn.Module, *, force: bool = False) -> bool:
        """Record the score at ``step``; True (and a copy of ``module``'s state) when it is the best.

        ``force`` makes it the best whatever its value (the starting point of a fine-tuning, which
        is returned if nothing beats it — even when its score is not finite).
        """
        better = value > self.value + self.min_delta if self.maximize else value < self.value - self.min_delta
        if better or force:
            self.value, self.step, self.since = value, step, 0
            if self.keep_weights:
                self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}
        else:
            self.since += 1
        return better

    @property
    def exhausted(self) -> bool:
        return self.patience is not None and self.since >= self.patience

    def restore(self, module: nn.Module) -> bool:
        """Load the kept weights into ``module``; False when none were kept (no evaluation improved)."""
        if self.state is None:
            return False
        module.load_state_dict(self.state)
        return True


# --- learning-rate schedules (step: 1-based index of the step about to be taken) -----------------
class WeightAverage:
    """An exponential moving average of a module's parameters, updated after every optimizer step
    (through :meth:`wrap`): ``avg <- d * avg + (1 - d) * w``, started from the weights at creation
    (Polyak averaging; kinofleet's fine-tuning, ``MethodConfig.average``)."""

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = float(decay)
        self.params = list(module.parameters())
        self.values = [p.detach().clone() for p in self.params]  # the initial weights

    def update(self) -> None:
        with torch.no_grad():
            for v, p in zip(self.values, self.params):
                v.mul_(self.decay).add_(p.detach(), alpha=1.0 - self.decay)

    def wrap(self, optimizer: Optimizer) -> _AveragingOptimizer:
        return _AveragingOptimizer(optimizer, self)

    def averaged(self, module: nn.Module) -> nn.Module:
        """A copy of ``module`` holding the averaged weights."""
        out = copy.deepcopy(module)
        self.load_into(out)
        return out

    def load_into(self, module: nn.Module) -> None:
        with torch.no_grad():
            for v, p in zip(self.values, module.parameters()):
                p.copy_(v)


class _AveragingOptimizer:
    """``optimizer`` whose every ``step()`` is followed by the average's update (what :func:`fit` drives)."""

    def __init__(self, optimizer: Optimizer, average: WeightAverage) -> None:
        self.optimizer, self.average = optimizer, average
        self.param_groups = optimizer.param_groups

    def step(self) -> None:
        self.optimizer.step()
        self.average.update()


def cosine_schedule(lr: float, steps: int) -> Callable[[int], float]:
    """``lr`` at the first step, decaying on a half cosine towards 0 after ``steps`` (CAR's adaptation)."""
    return lambda step: 0.5 * lr * (1.0 + math.cos(math.pi * (step - 1) / steps))


def warmup_schedule(lr: float, steps: int, warmup: int, decay: str) -> Callable[[int], float]:
    """Linear warm-up from 0 to ``lr`` over ``warmup`` steps, then ``decay``: ``"constant"`` or
    ``"cosine"`` (to 0 at step ``steps``) (AnyCar's pre-training)."""

    def factor(step: int) -> float:
        if warmup and step <= warmup:
            return step / warmup
        if decay == "constant":
            return 1.0
        span = max(1, steps - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / span)))

    return lambda step: lr * factor(step)


# --- the loop ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Evaluation:
    """One evaluation: its point of the loss curve and the early-stopping score (None: not scored)."""

    point: dict
    score: float | None = None


@dataclass
class Task:
    """What a trainer gives :func:`fit` (built inside the seeded context by ``build(generator)``).

    Exactly one of ``loss`` (one step's batch loss; :func:`fit` zeroes the flat gradient ``grad``
    and backpropagates it) and ``gradient`` (computes the step's gradient into the parameters'
    ``.grad`` itself and returns the loss, e.g. MAML's functional meta-gradient).
    ``evaluate(step, losses)`` gets the step losses since the previous evaluation.
    """

    module: nn.Module  # trained; the weights early stopping keeps
    optimizer: torch.optim.Optimizer  # or anything with ``step()`` and ``param_groups`` (FlatAdam)
    evaluate: Callable[[int, list[float]], Evaluation]
    loss: Callable[[], Tensor] | None = None
    gradient: Callable[[], Tensor] | None = None
    transform: Callable[[Tensor], object] | None = None  # in place on ``grad`` before each step (GEM)
    grad: Tensor | None = None  # the flat gradient (default: :func:`flat_grad_buffer` of ``module``)
    finish: Callable[[], object] | None = None  # after the best weights are restored, still seeded: Fitted.finished


@dataclass(frozen=True)
class FitSettings:
    """Settings of :func:`fit`."""

    steps: int  # maximum gradient steps
    eval_every: int  # steps between evaluations (and the last step)
    seed: int  # global torch RNG inside the loop: initial weights, dropout masks
    batch_seed: int  # the generator passed to ``build``: batches
    threads: int | None = 1  # torch threads (None: leave as is)
    schedule: Callable[[int], float] | None = None  # learning rate of each (1-based) step; None: constant
    evaluate_start: bool = False  # also evaluate before the first step (step 0)
    start_is_baseline: bool = False  # the step-0 weights are the ones to beat, kept even if not finite
    patience: int | None = None  # evaluations without improvement before stopping; None: never
    maximize: bool = False  # a higher score is better
    min_delta: float = 0.0  # smallest improvement that counts
    keep_best: bool = True  # restore the best weights at the end (else track the best score only)
    eval_steps: frozenset[int] | None = None  # evaluate exactly at these steps instead (0: before the first)

    def evaluates(self, step: int) -> bool:
        """Whether ``step`` (0: before the first update) is an evaluation step."""
        if self.eval_steps is not None:
            return step in self.eval_steps
        return step == 0 or step % self.eval_every == 0 or step == self.steps


@dataclass(frozen=True)
class Fitted:
    """Outcome of :func:`fit`."""

    module: nn.Module  # the task's module, trained (best weights restored, if kept)
    steps_run: int
    curve: list[dict]
    best: BestWeights
    kept: bool  # best weights were kept and restored
    finished: object = None  # what ``Task.finish`` returned


def fit(
    build: Callable[[torch.Generator], Task],
    settings: FitSettings,
    *,
    progress: Callable[[int], None] | None = None,
    on_step: Callable[[int, float, dict | None], None] | None = None,
) -> Fitted:
    """Run one training loop (see the module doc); deterministic for the seeds and thread count.

    Step 0 (with ``evaluate_start``) is an evaluation only; steps 1.. each take one optimizer
    step and are evaluated every ``eval_every`` steps and at the last. ``progress(n)`` gets step
    counts after each evaluation; ``on_step(step, loss, point)`` is called after every step, with
    the curve point at evaluation steps (else None).
    """
    s = settings
    gen = torch.Generator().manual_seed(s.batch_seed)
    with torch.random.fork_rng(devices=[]), torch_threads(s.threads):
        torch.manual_seed(s.seed)
        task = build(gen)
        if (task.loss is None) == (task.gradient is None):
            raise ValueError("a training task gives exactly one of loss and gradient")
        grad = task.grad if task.grad is not None or task.loss is None else flat_grad_buffer(task.module)
        best = BestWeights(patience=s.patience, maximize=s.maximize, min_delta=s.min_delta, keep_weights=s.keep_best)
        curve: list[dict] = []
        losses: list[float] = []  # step losses since the last evaluation
        reported = step = 0
        first = 0 if s.evaluate_start or (s.eval_steps is not None and 0 in s.eval_steps) else 1
        for step in range(first, s.steps + 1):
            if step > 0:
                value = _train_step(task, grad, None if s.schedule is None else s.schedule(step))
                losses.append(value)
            point = None
            if s.evaluates(step):
                evaluation = task.evaluate(step, losses)
                point, losses = evaluation.point, []
                curve.append(point)
                if evaluation.score is not None:
                    best.update(step, evaluation.score, task.module, force=step == 0 and s.start_is_baseline)
                if progress and step > reported:
                    progress(step - reported)
                    reported = step
            if on_step and step > 0:
                on_step(step, value, point)
            if point is not None and best.exhausted:
                break
        kept = best.restore(task.module)
        finished = task.finish() if task.finish is not None else None
    return Fitted(task.module, step, curve, best, kept, finished)


def _train_step(task: Task, grad: Tensor | None, lr: float | None) -> float:
    """One optimizer step of ``task`` (at learning rate ``lr``, None: unchanged); its loss."""
    if lr is not None:
        for group in task.optimizer.param_groups:
            group["lr"] = lr
    if task.loss is not None:
        loss = task.loss()
        grad.zero_()
        loss.backward()
    else:
        loss = task.gradient()
    if task.transform is not None:
        task.transform(grad)
    task.optimizer.step()
    return float(loss.detach())
