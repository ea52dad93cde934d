"""Training data as H-step windows: flat window stores, evenly spaced subsets and held-out splits.

A window is ``H = 16`` consecutive transitions of one trajectory (paper §IV-C: the rollout loss
predicts ``T_pred = 16`` steps); :class:`WindowStore` keeps a set of trajectories as flat
normalised tensors and gathers batches of windows by index (docs/protocol.md §6).

    >>> store = WindowStore.build(trajs, model.normalization)                 # doctest: +SKIP
    >>> s0, actions, targets = store.gather(torch.tensor([0, 5, 9]))          # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from kinofleet.data.schema import HORIZON  # H: steps of a window (defined with the schema: no torch to read it)
from kinofleet.data.transitions import Normalization, Transitions
from kinofleet.errors import KinofleetError


@dataclass(frozen=True)
class WindowStore:
    """H-step windows of a set of trajectories, as flat normalised tensors plus window starts.

    Storing transitions once (N rows) instead of materialised windows (W × H rows) keeps a
    400-trajectory vehicle at a few MB; :meth:`gather` builds a batch of windows with three
    ``index_select``-like operations.
    """

    states: Tensor  # (N, S) normalised
    actions: Tensor  # (N, A) normalised
    targets: Tensor  # (N, 6) normalised
    starts: Tensor  # (W,) int64: row of each window's first transition
    window_traj: Tensor  # (W,) int64: index (in the given list) of each window's trajectory
    horizon: int
    offsets: Tensor  # (H,) int64: 0..H-1

    @classmethod
    def build(cls, trajs: Sequence[Transitions], norm: Normalization, horizon: int = HORIZON, stride: int = 1):
        s, a, y, starts, owner = [], [], [], [], []
        row = 0
        for i, tr in enumerate(trajs):
            n = len(tr)
            if n >= horizon:
                st = np.arange(0, n - horizon + 1, stride) + row
                starts.append(st)
                owner.append(np.full(len(st), i))
            s.append((tr.states - norm.state_mean) / norm.state_std)
            a.append((tr.actions - norm.action_mean) / norm.action_std)
            y.append((tr.targets - norm.target_mean) / norm.target_std)
            row += n
        if not starts:
            raise KinofleetError(f"no trajectory has the {horizon + 2} logged steps one {horizon}-step window needs")
        f32 = lambda x: torch.as_tensor(np.concatenate(x), dtype=torch.float32)  # noqa: E731
        return cls(
            f32(s), f32(a), f32(y),
            torch.as_tensor(np.concatenate(starts), dtype=torch.int64),
            torch.as_tensor(np.concatenate(owner), dtype=torch.int64),
            horizon, torch.arange(horizon),
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.starts)

    def gather(self, windows: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Window indices (B,) -> s0 (B, S), actions (B, H, A), targets (B, H, 6), normalised."""
        first = self.starts[windows]  # (B,)
        rows = first[:, None] + self.offsets  # (B, H)
        return self.states[first], self.actions[rows], self.targets[rows]


def split_trajectories(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Seeded split of trajectory indices 0..n-1 into (train, validation); no validation if n < 2."""
    if n < 2:
        return list(range(n)), []
    n_val = min(n - 1, max(1, round(n * val_fraction)))
    perm = rng.permutation(n)
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def evenly_spaced(n: int, k: int) -> Tensor:
    """At most ``k`` indices spread evenly over 0..n-1 (all of them if n <= k)."""
    if n <= k:
        return torch.arange(n)
    return torch.as_tensor(np.linspace(0, n - 1, k).round().astype(np.int64))
