"""One training step of each rollout model class, today's path against the one before it (issue 25, item 2).

A training step (16-step rollout loss, backward, Adam) of kinofleet's plain MLP (2 × 128, conditioned),
the paper's model and the history MLP (K = 4) on a batch of 128 windows, one thread. The rollouts
take the per-step slice of their all-steps action term from ``unbind`` (the backward stacks the H
gradients once); the path before indexed it per step (``act[:, k]``), whose backward filled a zero
(B, H, W) tensor per step — a third of the plain MLP's step. The old path is run from the same model
code with ``Tensor.unbind`` replaced, inside :func:`indexed_steps`, by a view that selects a step
when indexed (exactly the old ``act[:, k]``). Both paths train from the same weights on the same
batches for ``steps`` steps; the benchmark prints ms per step, the speed-up and the largest weight
difference (bitwise equal: the old backward only added zeros).

Usage: ``OMP_NUM_THREADS=1 python -m benchmarks.bench_train_step [--steps 60] [--rounds 5]`` (or in the
suite: ``python -m benchmarks --only train_step``)
"""

from __future__ import annotations

import argparse
import copy
import time
from contextlib import contextmanager

import numpy as np
import torch

from kinofleet.data.transitions import Normalization
from kinofleet.models.history_mlp import HistoryMLP, HistoryMLPConfig
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig

B, H, A, K, C = 128, 16, 2, 4, 3


class _Steps:
    """A lazy ``unbind``: indexing selects one slice of ``t`` along ``dim`` (the path before, per step)."""

    def __init__(self, t: torch.Tensor, dim: int) -> None:
        self.t, self.dim = t, dim

    def __getitem__(self, k: int) -> torch.Tensor:
        return self.t.select(self.dim, k)

    def __len__(self) -> int:
        return self.t.shape[self.dim]

    def __iter__(self):
        return (self.t.select(self.dim, k) for k in range(len(self)))


@contextmanager
def indexed_steps():
    """Run the block with ``Tensor.unbind`` selecting per index (the rollouts' path before this change)."""
    original = torch.Tensor.unbind
    torch.Tensor.unbind = lambda self, dim=0: _Steps(self, dim)
    try:
        yield
    finally:
        torch.Tensor.unbind = original


def _norm(s: int) -> Normalization:
    rng = np.random.default_rng(0)
    return Normalization(rng.normal(size=s), rng.uniform(0.5, 2, s), rng.normal(size=A), rng.uniform(0.5, 2, A),
                         rng.normal(size=6) * 0.1, rng.uniform(0.05, 0.2, 6))  # fmt: skip


def _cases() -> dict:
    """``{name: (model, batch maker)}``: each batch maker draws one batch from a generator."""
    torch.manual_seed(0)
    plain = PlainMLP(PlainMLPConfig(width=128, cond_dim=C), _norm(5))
    paper = KinodynamicsModel(KinodynamicsConfig(), _norm(4))
    hist = HistoryMLP(HistoryMLPConfig(hidden=(256, 256), history=K), _norm(5))

    def plain_batch(g):
        s, a, y, c = torch.randn(B, 5, generator=g), torch.randn(B, H, A, generator=g), torch.randn(B, H, 6, generator=g), torch.randn(B, C, generator=g)  # fmt: skip
        return lambda m: (m.rollout_normalized(s, a, c) - y).pow(2).mean()

    def paper_batch(g):
        s, a, y = torch.randn(B, 4, generator=g), torch.randn(B, H, A, generator=g), torch.randn(B, H, 6, generator=g)
        return lambda m: (m.rollout_normalized(s, a) - y).pow(2).mean()

    def hist_batch(g):
        st, pa = torch.randn(B, K + 1, 5, generator=g), torch.randn(B, K, A, generator=g)
        a, y = torch.randn(B, H, A, generator=g), torch.randn(B, H, 6, generator=g)
        return lambda m: (m.rollout_normalized(st, pa, a) - y).pow(2).mean()

    return {"plain MLP 2x128 (kinofleet)": (plain, plain_batch), "paper model (CAR)": (paper, paper_batch),
            "history MLP K=4, 2x256": (hist, hist_batch)}  # fmt: skip


def _train(model, batch, steps: int, old: bool) -> tuple[torch.nn.Module, float]:
    """``steps`` Adam steps from a copy of ``model``; (trained copy, seconds)."""
    m = copy.deepcopy(model).train()
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(1)
    batches = [batch(gen) for _ in range(steps)]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(2)  # dropout masks: the same draws on both paths
        t0 = time.perf_counter()
        with indexed_steps() if old else _nothing():
            for loss in batches:
                opt.zero_grad()
                loss(m).backward()
                opt.step()
        return m, time.perf_counter() - t0


@contextmanager
def _nothing():
    yield


def measure(steps: int = 60, rounds: int = 5) -> dict:
    out = {}
    for name, (model, batch) in _cases().items():
        _train(model, batch, 5, False)  # warm-up
        best = {"before": float("inf"), "today": float("inf")}
        for _ in range(rounds):  # interleaved: a slow moment of the machine hits both alike
            m_old, t_old = _train(model, batch, steps, True)
            m_new, t_new = _train(model, batch, steps, False)
            best["before"], best["today"] = min(best["before"], t_old), min(best["today"], t_new)
        diff = max(float((a - b).abs().max()) for a, b in zip(m_old.state_dict().values(), m_new.state_dict().values()))
        out[name] = {"ms_before": 1e3 * best["before"] / steps, "ms_today": 1e3 * best["today"] / steps,
                     "speedup": best["before"] / best["today"], "max_weight_difference": diff}  # fmt: skip
    return out


def run(quick: bool = False) -> dict:
    """The suite's figures: per model class the speed-up of a training step and the weight difference."""
    r = measure(steps=15 if quick else 60, rounds=2 if quick else 5)
    figs = {}
    for name, v in r.items():
        note = f"batch {B} x {H} steps, one thread; {v['ms_before']:.1f} -> {v['ms_today']:.1f} ms"
        figs[f"training step, {name}, before / today"] = {"value": v["speedup"], "unit": "x", "target": None,
                                                          "note": note}  # fmt: skip
        figs[f"training step, {name}, largest weight difference"] = {
            "value": v["max_weight_difference"],
            "unit": "",
            "target": "<= 1e-6",
            "note": "after the same steps",
        }
    return figs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(1)
    r = measure(a.steps, a.rounds)
    print(f"one training step, batch {B} x {H}-step rollout + backward + Adam, one thread (best of {a.rounds} rounds)")
    for name, v in r.items():
        print(f"  {name:28s} before {v['ms_before']:6.2f} ms  today {v['ms_today']:6.2f} ms  "
              f"{v['speedup']:.2f}x  largest weight difference {v['max_weight_difference']:.1e}")  # fmt: skip


if __name__ == "__main__":
    main()
