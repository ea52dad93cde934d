"""kinofleet's model rollout against its matmul floor, on one core (issue 25, item 3).

One 1024 × 16 rollout of a conditioned plain MLP (2 × ``width``, GELU, the shape ``kinofleet
adapt`` writes) three ways, in one run, interleaved over ``rounds`` so that a slow moment of the
machine hits all three alike: the **floor** (per step the three layers as bare ``torch.addmm`` +
GELU on a ready (B, S + A + C) input: the matrix products and activations alone), today's
**training path** (:meth:`PlainMLP.rollout_normalized`, what the rollout ran before the inference
layout, and what training still runs) and the **inference path** (:meth:`PlainMLP.rollout` without
autograd, what scoring and MPPI run), each with the normalisation of its call. Prints each as ms
(the least median over the rounds) and as a ratio to the floor, and the largest difference of the
two paths (target: inference ≤ 1.2× the floor, equal to the training path within 1e-5).

Usage: ``OMP_NUM_THREADS=1 python -m benchmarks.bench_rollout_floor [--width 128] [--rounds 15]`` (or in the
suite: ``python -m benchmarks --only rollout_floor``)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from kinofleet.data.transitions import Normalization
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig

B, H, S, A, C = 1024, 16, 5, 2, 3


def _model(width: int) -> PlainMLP:
    rng = np.random.default_rng(0)
    norm = Normalization(rng.normal(size=S), rng.uniform(0.5, 2, S), rng.normal(size=A), rng.uniform(0.5, 2, A),
                         rng.normal(size=6) * 0.1, rng.uniform(0.05, 0.2, 6))  # fmt: skip
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = PlainMLP(PlainMLPConfig(width=width, cond_dim=C), norm).eval()
    model.set_condition(rng.normal(size=C))
    return model


def _median_ms(fn, calls: int) -> float:
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def measure(width: int = 128, rounds: int = 15, calls: int = 40) -> dict:
    model = _model(width)
    gen = torch.Generator().manual_seed(1)
    s0, u = torch.randn(B, S, generator=gen), torch.randn(B, H, A, generator=gen)  # (B, S), (B, H, A)
    x_in = torch.randn(B, S + A + C, generator=gen)  # (B, S + A + C): the floor's ready input
    w1, w2, w3 = (lin.weight.t().contiguous() for lin in (model.fc1, model.fc2, model.out))

    def floor():
        for _ in range(H):
            x = F.gelu(torch.addmm(model.fc1.bias, x_in, w1))
            x = F.gelu(torch.addmm(model.fc2.bias, x, w2))
            torch.addmm(model.out.bias, x, w3)

    def training_path():
        s_n, a_n = (s0 - model.state_mean) / model.state_std, (u - model.action_mean) / model.action_std
        return model.rollout_normalized(s_n, a_n) * model.target_std + model.target_mean

    def inference_path():
        return model.rollout(s0, u)

    paths = {"floor": floor, "training path": training_path, "inference path": inference_path}
    ms: dict[str, list[float]] = {k: [] for k in paths}
    with torch.no_grad():
        diff = float((training_path() - inference_path()).abs().max())
        for fn in paths.values():  # warm-up
            _median_ms(fn, 10)
        for _ in range(rounds):
            for k, fn in paths.items():
                ms[k].append(_median_ms(fn, calls))
    best = {k: min(v) for k, v in ms.items()}
    return {"width": width, "batch": B, "horizon": H, "ms": best, "max_abs_difference": diff,
            "ratio_to_floor": {k: best[k] / best["floor"] for k in best}}  # fmt: skip


def run(quick: bool = False) -> dict:
    """The suite's figures (``python -m benchmarks``): both paths over the floor, at width 128."""
    r = measure(128, rounds=4 if quick else 15, calls=10 if quick else 40)
    note = f"1024 x 16, one thread; floor {r['ms']['floor']:.2f} ms"
    return {
        "inference rollout over its matmul floor": {"value": r["ratio_to_floor"]["inference path"], "unit": "x",
                                                    "target": "<= 1.2", "note": note},
        "training-path rollout over its matmul floor": {"value": r["ratio_to_floor"]["training path"], "unit": "x",
                                                        "target": None, "note": note},
        "inference path vs training path, largest difference": {"value": r["max_abs_difference"], "unit": "",
                                                                "target": "<= 1e-5", "note": ""},
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=15)
    a = ap.parse_args()
    torch.set_num_threads(1)
    r = measure(a.width, a.rounds)
    print(
        f"plain MLP 2 x {r['width']}, {r['batch']} x {r['horizon']} rollout, one thread (least median of {a.rounds} rounds)"
    )
    for k, v in r["ms"].items():
        print(f"  {k:15s} {v:6.2f} ms  {r['ratio_to_floor'][k]:.2f}x the floor")
    print(f"  inference path vs training path: largest difference {r['max_abs_difference']:.1e}")
    tp, ip = r["ms"]["training path"], r["ms"]["inference path"]
    print(f"  inference / training path: {ip / tp:.2f}x")


if __name__ == "__main__":
    main()
