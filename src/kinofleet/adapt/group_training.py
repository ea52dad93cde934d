"""The training loop of kinofleet's plain MLPs (pretraining, adaptation, online updates): batches that mix
groups of windows by their shares, the H-step rollout loss, and M models trained together.

Stacking M models of one architecture (:class:`~kinofleet.models.plain_mlp.PlainMLPStack`) runs one
batched rollout and one Adam step for all; each member draws its batches from its own generator as it
would alone, so it ends with the weights it would have alone (bitwise, on one thread:
``tests/test_kinofleet_method.py``). An estimate's folds and the model they estimate train this way
(``python -m benchmarks.bench_train_step`` times it), split over the idle cores by :func:`train_split`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from kinofleet.adapt.car_adaptation import largest_remainder
from kinofleet.data.transitions import Normalization, Transitions
from kinofleet.data.windows import HORIZON, WindowStore
from kinofleet.errors import KinofleetError
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPStack
from kinofleet.training import (
    Evaluation,
    FitSettings,
    Task,
    WeightAverage,
    check_threads,
    cosine_schedule,
    fit,
    torch_seed,
    torch_threads,
)


@dataclass(frozen=True)
class Group:
    """Training data of one vehicle: its trajectories and its conditioning vectors (K, C), one drawn per window."""

    name: str
    trajectories: Sequence[Transitions]
    conditions: np.ndarray  # (K, C); (1, 0) for an unconditioned model
    share: float  # share of every batch


# --- the training loop shared by pretraining and adaptation ---------------------------------
def train_groups(
    model: PlainMLP,
    groups: Sequence[Group],
    *,
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    horizon: int = HORIZON,
    cosine: bool = False,
    null_prob: float = 0.0,
    params: Sequence[torch.nn.Parameter] | None = None,
    average: float = 0.0,
    checkpoints: Sequence[int] = (),
    on_checkpoint: Callable[[int, PlainMLP], dict | None] | None = None,
) -> list[dict]:
    """Minimise the H-step rollout MSE (normalised targets) on batches mixing ``groups`` by their shares.

    Each batch holds ``largest_remainder(batch_size, shares)`` windows of each group, drawn
    uniformly from its windows, each with one of the group's conditioning vectors (or the null
    vector, probability ``null_prob``). Adam on ``params`` (default all), constant or cosine
    learning rate. ``average`` > 0: an exponential moving average of the weights (decay
    ``average``, started from the initial weights) is kept after every step; it is what the
    checkpoints score and what the model holds at the end. ``on_checkpoint(step, model)`` runs at
    each of ``checkpoints`` (model in eval mode, RNG streams untouched); returns the curve of
    recorded points. Trains in place. :func:`train_together` with one member.
    """
    head = None if params is None else [k for k, p in model.named_parameters() if any(p is q for q in params)]
    return train_together([model], [groups], steps=steps, batch_size=batch_size, lr=lr, seeds=[seed],
                          horizon=horizon, cosine=cosine, null_prob=null_prob, trainable=head, average=average,
                          checkpoints=checkpoints, on_checkpoint=on_checkpoint)[0]  # fmt: skip


def train_together(
    models: Sequence[PlainMLP],
    groups: Sequence[Sequence[Group]],
    *,
    steps: int,
    batch_size: int,
    lr: float,
    seeds: Sequence[int],
    horizon: int = HORIZON,
    cosine: bool = False,
    null_prob: float = 0.0,
    trainable: Sequence[str] | None = None,
    average: float = 0.0,
    checkpoints: Sequence[int] = (),
    on_checkpoint: Callable[[int, PlainMLP], dict | None] | None = None,
) -> list[list[dict]]:
    """:func:`train_groups` for M models at once: ``models[i]`` on ``groups[i]`` with seed ``seeds[i]``,
    stacked (:class:`~kinofleet.models.plain_mlp.PlainMLPStack`: one batched rollout and one Adam step
    for all), each member drawing its batches from its own generator exactly as it would alone, so
    each ends with the weights it would have alone (same architecture; the rest — weights, condition,
    normalisation, data — may differ). ``trainable``: names of the parameters trained (default all);
    ``on_checkpoint`` needs one member. Returns each member's curve; trains in place.
    """
    models = list(models)
    m_count = len(models)
    if not (len(groups) == len(seeds) == m_count) or m_count == 0:
        raise ValueError("train_together needs one group list and one seed per model")
    if on_checkpoint is not None and m_count > 1:
        raise ValueError("checkpoint callbacks score one model: train it alone")
    c_dim = models[0].config.cond_dim
    built: dict[tuple[int, bytes], WindowStore] = {}  # a group shared by members (the rehearsal): windowed once

    def store(g: Group, norm: Normalization) -> WindowStore:
        key = (id(g.trajectories), b"".join(np.asarray(getattr(norm, f)).tobytes() for f in norm.__dataclass_fields__))
        if key not in built:
            built[key] = WindowStore.build(g.trajectories, norm, horizon)
        return built[key]

    stores = [[store(g, m.normalization) for g in gs] for m, gs in zip(models, groups)]
    counts = [largest_remainder(batch_size, [g.share for g in gs], minimum=0) for gs in groups]
    conds = [[torch.as_tensor(np.asarray(g.conditions, dtype=np.float32)) for g in gs] for gs in groups]
    if any(c.shape[1] != c_dim for cs in conds for c in cs):
        raise KinofleetError(f"conditioning vectors must have {c_dim} values, the model's cond_dim")
    stack = PlainMLPStack(models)
    ema = WeightAverage(stack, average) if average > 0 else None
    gens = [torch.Generator().manual_seed(torch_seed(s, 11)) for s in seeds]  # member i's batches, as alone
    curves: list[list[dict]] = [[] for _ in models]
    sums = torch.zeros(m_count, dtype=torch.float64)  # per-member step losses since the last evaluation
    taken = [0]

    def batch(i: int) -> tuple[torch.Tensor, ...]:
        gen, s0, acts, ys, cs = gens[i], [], [], [], []
        for st, cond, n in zip(stores[i], conds[i], counts[i]):
            if n == 0:
                continue
            s, a, y = st.gather(torch.randint(len(st), (int(n),), generator=gen))
            s0.append(s)
            acts.append(a)
            ys.append(y)
            cs.append(cond[torch.randint(len(cond), (int(n),), generator=gen)])  # (n, C)
        c = torch.cat(cs)  # (B, C)
        if null_prob > 0 and c_dim:
            c = c * (torch.rand(len(c), 1, generator=gen) >= null_prob)
        return torch.cat(s0), torch.cat(acts), torch.cat(ys), c

    def build(_gen: torch.Generator) -> Task:
        trained = stack.parameters_of(trainable) if trainable is not None else stack.parameters()
        opt = torch.optim.Adam(list(trained), lr=lr)
        if ema is not None:
            opt = ema.wrap(opt)

        def loss() -> torch.Tensor:
            s0, acts, ys, cs = (torch.stack(x) for x in zip(*(batch(i) for i in range(m_count))))  # (M, B, ...)
            pred = stack.rollout_normalized(s0, acts, cs if c_dim else None)  # (M, B, H, 6)
            per = torch.stack([(p - y).pow(2).mean() for p, y in zip(pred.unbind(0), ys.unbind(0))])  # (M,)
            sums.add_(per.detach().double())
            taken[0] += 1
            return per.sum()

        def evaluate(step: int, _losses: list[float]) -> Evaluation:
            for i, curve in enumerate(curves):
                point: dict = {"step": step}
                if taken[0]:
                    point["train_loss"] = float(sums[i]) / taken[0]
                curve.append(point)
            sums.zero_()
            taken[0] = 0
            if on_checkpoint is not None:
                with torch.no_grad(), torch.random.fork_rng(devices=[]):
                    (ema.averaged(stack) if ema is not None else stack).load_into(models)
                    models[0].eval()
                    curves[0][-1].update(on_checkpoint(step, models[0]) or {})
            return Evaluation(curves[0][-1])

        return Task(stack, opt, evaluate, loss=loss)

    settings = FitSettings(
        steps=steps, eval_every=max(1, steps), seed=torch_seed(seeds[0], 12), batch_seed=torch_seed(seeds[0], 11),
        threads=None, schedule=cosine_schedule(lr, steps) if cosine else None, eval_steps=frozenset(checkpoints),
    )  # fmt: skip
    fit(build, settings)
    if ema is not None:
        ema.load_into(stack)
    stack.load_into(models)
    for m in models:
        m.eval()
    return curves


def train_split(
    models: Sequence[PlainMLP],
    groups: Sequence[Sequence[Group]],
    *,
    threads: int | None,
    seeds: Sequence[int],
    **kwargs,
) -> list[list[dict]]:
    """:func:`train_together` with the members split over ``threads`` Python threads (contiguous parts,
    each one stack on one torch thread; the first part on the calling thread): every member ends with
    the weights and curve it has in one stack, bitwise, in about ``1/threads`` of the time on as many
    idle cores — torch releases the GIL inside its kernels, and a member's result depends on neither
    its stack nor the thread count (``tests/test_kinofleet_method.py``). ``threads`` None: one stack
    on torch's threads as they are. ``kwargs`` as :func:`train_together`'s."""
    models, groups, seeds = list(models), list(groups), list(seeds)
    if threads is None:
        return train_together(models, groups, seeds=seeds, **kwargs)
    check_threads(threads)
    parts = [p.tolist() for p in np.array_split(np.arange(len(models)), min(threads, max(1, len(models))))]
    curves: list[list[dict]] = [[] for _ in models]
    errors: list[BaseException] = []

    def run(part: list[int]) -> None:
        out = train_together([models[i] for i in part], [groups[i] for i in part],
                             seeds=[seeds[i] for i in part], **kwargs)  # fmt: skip
        for i, curve in zip(part, out):
            curves[i] = curve

    def run_caught(part: list[int]) -> None:  # a worker's error, re-raised on the calling thread
        try:
            run(part)
        except BaseException as e:
            errors.append(e)

    with torch_threads(1):
        workers = [threading.Thread(target=run_caught, args=(p,), daemon=True) for p in parts[1:]]
        for w in workers:
            w.start()
        try:
            run(parts[0])
        except Exception:
            for w in workers:  # no model is still training when the error reaches the caller
                w.join()
            raise
        # an interrupt leaves at once: the (daemon) workers end with the process
        for w in workers:
            w.join()
    if errors:
        raise errors[0]
    return curves
