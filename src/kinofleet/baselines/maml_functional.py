"""MAML's functional core (Finn et al. 2017; paper §V-B, docs/protocol.md §9): pure functions of
explicit parameters, the task sampler and the BatchNorm recomputation; the meta-training and
fine-tuning loops that use them are :mod:`kinofleet.baselines.maml`.

:func:`torch.func.functional_call` runs the same :class:`~kinofleet.models.kinodynamics.KinodynamicsModel`
with explicit parameters, :func:`torch.func.grad` gives the inner gradient (differentiable:
second-order MAML; detached with ``first_order``: FOMAML) and :func:`torch.func.vmap` runs the
tasks side by side, each normalised by its own batch (:func:`meta_learning_copy`).

    >>> learner = RolloutLoss(meta_learning_copy(model))                               # doctest: +SKIP
    >>> params, buffers = split_state(learner)                                         # doctest: +SKIP
    >>> grads, loss = meta_gradient(learner, params, buffers, support, query, steps=1, lr=0.03)  # doctest: +SKIP
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, grad_and_value, vmap

from kinofleet.data.transitions import Normalization, Transitions
from kinofleet.data.windows import WindowStore
from kinofleet.errors import KinofleetError
from kinofleet.models.kinodynamics import KinodynamicsModel, rollout_sample_losses

Batch = tuple[Tensor, Tensor, Tensor]  # s0 (..., B, S), actions (..., B, H, A), targets (..., B, H, 6)


# --- the functional core (pure functions of explicit parameters) -------------------------------
class RolloutLoss(nn.Module):
    """The H-step rollout loss of a :class:`KinodynamicsModel` as a module, the entry point of
    :func:`torch.func.functional_call`: ``(s0 (B, S), actions (B, H, A), targets (B, H, 6)) ->
    mean rollout MSE`` on normalised targets (docs/protocol.md §6). Parameter names are the model's with the
    prefix ``model.``.

        >>> learner = RolloutLoss(meta_learning_copy(model))          # doctest: +SKIP
        >>> params, buffers = split_state(learner)                        # doctest: +SKIP
        >>> loss = functional_call(learner, (params, buffers), support)   # doctest: +SKIP
    """

    def __init__(self, model: KinodynamicsModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, s0: Tensor, actions: Tensor, targets: Tensor) -> Tensor:
        return rollout_sample_losses(self.model, s0, actions, targets).mean()


class BatchStatisticsNorm(nn.Module):
    """BatchNorm that always normalises by the batch's own statistics (no running statistics),
    written in primitive operations: ``(x - mean_B(x)) / sqrt(var_B(x) + eps) * weight + bias``,
    x (B, D)."""

    def __init__(self, bn: nn.BatchNorm1d) -> None:
        super().__init__()
        self.eps = bn.eps
        self.weight = nn.Parameter(bn.weight.detach().clone())
        self.bias = nn.Parameter(bn.bias.detach().clone())

    def forward(self, x: Tensor) -> Tensor:
        mean = x.mean(0)  # (D,)
        var = (x - mean).pow(2).mean(0)  # (D,) biased, as BatchNorm normalises
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias  # (B, D)


class PrimitiveLayerNorm(nn.Module):
    """``nn.LayerNorm`` over the last dimension in primitive operations (same parameters)."""

    def __init__(self, ln: nn.LayerNorm) -> None:
        super().__init__()
        self.eps = ln.eps
        self.weight = nn.Parameter(ln.weight.detach().clone())
        self.bias = nn.Parameter(ln.bias.detach().clone())

    def forward(self, x: Tensor) -> Tensor:
        mean = x.mean(-1, keepdim=True)  # (..., 1)
        var = (x - mean).pow(2).mean(-1, keepdim=True)  # (..., 1)
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias  # (..., D)


def meta_learning_copy(model: KinodynamicsModel) -> KinodynamicsModel:
    """A copy of ``model`` for the functional inner loop: the same parameters under the same names,
    its BatchNorm layers normalising by each batch's own statistics and keeping none.

    Under ``vmap`` every task is then normalised by its own batch and nothing is written in place
    (what ``torch.func.replace_all_batch_norm_modules_`` is for). BatchNorm and LayerNorm are
    re-expressed in primitive operations because in torch 2.13 the second-order gradient of the
    fused ``batch_norm``/``layer_norm`` kernels with respect to their *bias* is wrong under
    ``vmap`` (measured: relative error 75-220 against the same computation looped over tasks; the
    finite-difference test of :func:`meta_gradient` catches it). The copy's forward equals the
    model's in training mode. The original keeps its running statistics.
    """
    twin = copy.deepcopy(model)
    for parent in list(twin.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.BatchNorm1d):
                setattr(parent, name, BatchStatisticsNorm(child))
            elif isinstance(child, nn.LayerNorm):
                if len(child.normalized_shape) != 1 or not child.elementwise_affine:
                    raise ValueError(f"unsupported LayerNorm {child}")
                setattr(parent, name, PrimitiveLayerNorm(child))
    return twin


def split_state(learner: nn.Module) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Detached ``(parameters, buffers)`` dicts of ``learner`` for :func:`functional_call`."""
    params = {k: v.detach() for k, v in learner.named_parameters()}
    buffers = {k: v.detach() for k, v in learner.named_buffers()}
    return params, buffers


def task_loss(learner: nn.Module, params: dict[str, Tensor], buffers: dict[str, Tensor], batch: Batch) -> Tensor:
    """Rollout loss of ``learner`` with ``params``/``buffers`` on one task's ``batch`` (a scalar)."""
    return functional_call(learner, (params, buffers), batch)


def inner_adapt(
    learner: nn.Module,
    params: dict[str, Tensor],
    buffers: dict[str, Tensor],
    support: Batch,
    *,
    steps: int,
    lr: float,
    create_graph: bool = True,
) -> dict[str, Tensor]:
    """The MAML inner loop (pure): ``steps`` SGD steps ``θ ← θ - lr ∇θ L_support(θ)`` from ``params``.

    With ``create_graph`` the adapted parameters stay differentiable functions of ``params``
    through the inner gradients (second-order MAML); without it the inner gradients are detached,
    so the adapted parameters depend on ``params`` only through the identity (first-order MAML).
    """
    loss_grad = grad(task_loss, argnums=1)
    for _ in range(steps):
        g = loss_grad(learner, params, buffers, support)
        if not create_graph:
            g = {k: v.detach() for k, v in g.items()}
        params = {k: params[k] - lr * g[k] for k in params}
    return params


def adapted_query_loss(
    learner: nn.Module,
    params: dict[str, Tensor],
    buffers: dict[str, Tensor],
    support: Batch,
    query: Batch,
    *,
    steps: int,
    lr: float,
    first_order: bool = False,
) -> Tensor:
    """One task's meta-objective: the query loss after the inner loop on its support batch."""
    adapted = inner_adapt(learner, params, buffers, support, steps=steps, lr=lr, create_graph=not first_order)
    return task_loss(learner, adapted, buffers, query)


def meta_loss(
    learner: nn.Module,
    params: dict[str, Tensor],
    buffers: dict[str, Tensor],
    support: Batch,
    query: Batch,
    *,
    steps: int,
    lr: float,
    first_order: bool = False,
) -> Tensor:
    """Mean over tasks of :func:`adapted_query_loss`; ``support``/``query`` carry a leading task
    dimension T (``s0 (T, B, S)``, ``actions (T, B, H, A)``, ``targets (T, B, H, 6)``), mapped by
    ``vmap`` (each task gets its own dropout masks and BatchNorm batch statistics)."""

    def one(sup: Batch, qry: Batch) -> Tensor:
        return adapted_query_loss(learner, params, buffers, sup, qry, steps=steps, lr=lr, first_order=first_order)

    return vmap(one, randomness="different")(support, query).mean()


def meta_gradient(
    learner: nn.Module,
    params: dict[str, Tensor],
    buffers: dict[str, Tensor],
    support: Batch,
    query: Batch,
    *,
    steps: int,
    lr: float,
    first_order: bool = False,
) -> tuple[dict[str, Tensor], Tensor]:
    """``(∇θ meta_loss, meta_loss)`` at ``params`` (Finn et al. 2017, eq. 1; FOMAML with ``first_order``)."""

    def objective(p: dict[str, Tensor]) -> Tensor:
        return meta_loss(learner, p, buffers, support, query, steps=steps, lr=lr, first_order=first_order)

    return grad_and_value(objective)(params)


@torch.no_grad()
def recompute_batch_norm(model: KinodynamicsModel, stores: Sequence[WindowStore], *, batches: int, batch: int,
                         generator: torch.Generator) -> None:  # fmt: skip
    """Reset ``model``'s BatchNorm running statistics to the cumulative average over ``batches``
    training-mode rollouts of ``batch`` windows each (drawn evenly from ``stores``), as ordinary
    training would estimate them; the layers' momentum is restored afterwards."""
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm1d)]
    momenta = [m.momentum for m in bns]
    was = model.training
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average
    model.train()
    try:
        per_store = max(1, batch // len(stores))
        for _ in range(batches):
            parts = [st.gather(torch.randint(len(st), (per_store,), generator=generator)) for st in stores]
            s0, actions, _ = (torch.cat(x) for x in zip(*parts))  # (B, S), (B, H, A)
            model.rollout_normalized(s0, actions)
    finally:
        for m, mom in zip(bns, momenta):
            m.momentum = mom
        model.train(was)


# --- task sampling -----------------------------------------------------------------------------
class TaskSampler:
    """Support and query windows of one vehicle, from disjoint sets of its trajectories.

    Each draw picks ``support_trajectories`` of the vehicle's trajectories at random; support
    windows are drawn uniformly from those, query windows uniformly from the windows of the rest.
    """

    def __init__(self, trajs: Sequence[Transitions], norm: Normalization, horizon: int, support_trajectories: int):
        self.store = WindowStore.build(trajs, norm, horizon)
        counts = torch.bincount(self.store.window_traj, minlength=len(trajs))  # (N,)
        if (counts == 0).any():
            raise KinofleetError(f"every trajectory needs at least {horizon + 2} logged steps for a window")
        self.first = torch.cumsum(counts, 0) - counts  # (N,) first window of each trajectory
        self.counts = counts
        self.n = len(trajs)
        self.k = min(support_trajectories, self.n - 1)

    def _windows(self, trajs: Tensor, size: int, gen: torch.Generator) -> Tensor:
        t = trajs[torch.randint(len(trajs), (size,), generator=gen)]  # (B,) trajectory of each window
        offset = (torch.rand(size, generator=gen, dtype=torch.float64) * self.counts[t]).long()
        return self.first[t] + offset  # (B,)

    def draw(self, n_support: int, n_query: int, gen: torch.Generator) -> tuple[Batch, Batch]:
        perm = torch.randperm(self.n, generator=gen)
        sup = self.store.gather(self._windows(perm[: self.k], n_support, gen))
        qry = self.store.gather(self._windows(perm[self.k :], n_query, gen))
        return sup, qry


def stack_batches(batches: Sequence[Batch]) -> Batch:
    return tuple(torch.stack(x) for x in zip(*batches))  # type: ignore[return-value]
