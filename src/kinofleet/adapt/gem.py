"""Gradient regulation of CAR (paper §III-D): GEM's projection and Adam with a projected update.

:class:`GradientProjector` projects a training gradient so that it increases none of the
constraint losses (Gradient Episodic Memory, Lopez-Paz & Ranzato 2017; the constraints are the
new vehicle's per-trajectory gradients, :func:`kinofleet.adapt.car_adaptation.constraint_gradients`).
:class:`FlatAdam` is Adam on one flat parameter vector, so that the projection can act on the
step Adam takes (``projection="update"``) rather than on the raw gradient, which is why it is
hand-written (docs/decisions.md, 'Adaptation (paper §III-D, docs/protocol.md §7)').
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from kinofleet.training import flat_grad_buffer


class GradientProjector:
    """GEM-style projection of a training gradient onto the gradients that do not conflict with
    any constraint (paper §III-D; Lopez-Paz & Ranzato, "Gradient Episodic Memory", 2017).

    With constraint gradients ``G`` (K, P), a gradient ``g`` with ``G g >= 0`` is left unchanged;
    otherwise it becomes ``g~ = g + G^T v``, the solution of ``min ||g~ - g||² s.t. G g~ >= 0``,
    where ``v >= 0`` solves the dual ``min_v ||G^T v + g||²`` — a non-negative least-squares
    problem. It is solved in the K-dimensional form ``||A v - b||`` with ``A^T A = G G^T`` (from an
    eigendecomposition of the Gram matrix, computed once per refresh) and ``A^T b = -G g``, so a
    projection costs one (K, P) product, a K×K ``nnls`` and one (P,) update.

        >>> proj = GradientProjector(torch.stack([c1, c2, c3]))   # doctest: +SKIP
        >>> changed = proj.project_(flat_grad)                     # in place; True if projected
    """

    def __init__(self, constraints: Tensor | np.ndarray | None = None, rank_tol: float = 1e-10) -> None:
        self.rank_tol = rank_tol
        self.checked = 0
        self.projected = 0
        self.G: Tensor | None = None
        if constraints is not None:
            self.set_constraints(constraints)

    def set_constraints(self, constraints: Tensor | np.ndarray) -> None:
        """Constraint gradients (K, P), e.g. one per new-vehicle trajectory."""
        G = torch.as_tensor(constraints).detach().to(torch.float64)
        if G.ndim != 2 or G.shape[0] < 1:
            raise ValueError(f"constraints must be a (K, P) matrix with K >= 1, got {tuple(G.shape)}")
        self.G = G  # (K, P)
        gram = (G @ G.T).numpy()  # (K, K)
        lam, u = np.linalg.eigh(gram)
        keep = lam > self.rank_tol * max(float(lam.max()), 1e-300)
        lam, u = lam[keep], u[:, keep]  # rank-r part: gram = u diag(lam) u^T
        self._A = np.sqrt(lam)[:, None] * u.T  # (r, K): A^T A = gram
        self._B = u.T / np.sqrt(lam)[:, None]  # (r, K): b = -B q gives A^T b = -q for q in range(gram)

    def dots(self, g: Tensor) -> Tensor:
        """``G g`` (K,) in float64."""
        return self.G @ g.to(torch.float64)

    def dual(self, q: np.ndarray) -> np.ndarray:
        """``v >= 0`` minimising ``||G^T v + g||²`` given ``q = G g`` (K,)."""
        from scipy.optimize import nnls  # scipy takes a second to import: only when GR is on

        if len(self._A) == 0:  # every constraint is the zero vector: nothing to satisfy
            return np.zeros(len(q))
        v, _ = nnls(self._A, -self._B @ q)
        return v

    def project(self, g: Tensor) -> Tensor:
        """The projected copy of ``g`` (P,) (``g`` itself if it conflicts with no constraint)."""
        q = self.dots(g)
        self.checked += 1
        if bool((q >= 0).all()):
            return g
        self.projected += 1
        v = torch.as_tensor(self.dual(q.numpy()))
        return (g.to(torch.float64) + self.G.T @ v).to(g.dtype)

    def project_(self, g: Tensor) -> bool:
        """Project ``g`` (P,) in place; returns whether it was changed."""
        out = self.project(g)
        if out is g:
            return False
        g.copy_(out)
        return True


class FlatAdam:
    """Adam on the model's parameters as one flat vector, with a slot to project the update.

    The same arithmetic as ``torch.optim.Adam`` (bias-corrected moments, ``eps`` outside the square
    root). GEM's guarantee — a first-order non-increase of every constraint loss — holds for the
    step actually taken, so with ``projection="update"`` the projector acts on Adam's step
    ``m_hat / (sqrt(v_hat) + eps)`` instead of on the raw gradient, whose direction Adam's
    per-parameter scaling would change again. The model's parameters become views of
    :attr:`params` and their gradients views of :attr:`grad`. Like a torch optimizer, the
    learning rate is ``param_groups[0]["lr"]`` (what :func:`kinofleet.training.fit` schedules).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        lr: float,
        betas=(0.9, 0.999),
        eps: float = 1e-8,
        projector: GradientProjector | None = None,
    ) -> None:
        params = [p for p in model.parameters() if p.requires_grad]
        self.params = torch.cat([p.detach().reshape(-1) for p in params])  # (P,)
        offset = 0
        for p in params:
            p.data = self.params[offset : offset + p.numel()].view_as(p)
            offset += p.numel()
        self.grad = flat_grad_buffer(model)  # (P,)
        self.m = torch.zeros_like(self.params)
        self.v = torch.zeros_like(self.params)
        self.param_groups = [{"lr": lr}]
        self.betas, self.eps, self.t, self.projector = betas, eps, 0, projector

    def step(self) -> bool:
        """One Adam step from :attr:`grad`; returns whether :attr:`projector` changed the update."""
        b1, b2 = self.betas
        self.t += 1
        self.m.mul_(b1).add_(self.grad, alpha=1 - b1)
        self.v.mul_(b2).addcmul_(self.grad, self.grad, value=1 - b2)
        denom = (self.v / (1 - b2**self.t)).sqrt_().add_(self.eps)
        update = self.m.div(denom).div_(1 - b1**self.t)  # (P,): the step is -lr * update
        projected = self.projector.project_(update) if self.projector is not None else False
        self.params.sub_(update, alpha=self.param_groups[0]["lr"])
        return projected
