"""Encoder speed (issue 3): training iterations per second, and embedding + neighbour search.

Prints, from one run on this machine:
- training steps per second at the `quick` and `paper` profile sizes, for kinofleet's step (both
  paths in one batched call, fused scaled-dot-product attention) and for a straightforward
  baseline measured in the same run (one call per path, attention written out with matmul and
  softmax) — their ratio is the speed-up of the implementation;
- the projected wall time of the `paper` profile's iteration cap;
- the time to embed three 20 s trajectories of a new vehicle and identify its neighbours
  (target < 1 s).

Usage: ``python benchmarks/bench_encoder.py [--steps 40] [--rounds 5] [--quick]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from kinofleet.data.transitions import Transitions
from kinofleet.fleet.encoder_training import PROFILES, TrajectoryEmbedder, _triplet, dual_path_null_mask
from kinofleet.fleet.neighbors import LatentSpace
from kinofleet.models.encoder import MobilityEncoder, MobilityEncoderConfig, TransformerBlock


def _naive_attention(self, h):
    b, n, d = h.shape
    q, k, v = self.qkv(h).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
    w = torch.softmax(q @ k.transpose(-1, -2) / (q.shape[-1] ** 0.5), dim=-1)
    return self.out((w @ v).transpose(1, 2).reshape(b, n, d))


def steps_per_second(triplets: int, window: int, steps: int, baseline: bool) -> float:
    torch.manual_seed(0)
    enc = MobilityEncoder(MobilityEncoderConfig())
    opt = torch.optim.Adam(enc.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    tokens = torch.randn(3 * triplets, window, 12)
    config = torch.tensor([[1.0, 0.75, 1.0]]).expand(3 * triplets, 3).contiguous()
    known = torch.ones(3 * triplets, dtype=torch.bool)
    original = TransformerBlock.attention
    if baseline:
        TransformerBlock.attention = _naive_attention
    try:
        for i in range(steps + 5):
            if i == 5:
                t0 = time.perf_counter()
            mask = dual_path_null_mask(known, 0.1, gen)
            if baseline:
                z_u = enc(tokens, None)
                z_c = enc(tokens, config, mask[3 * triplets :])
                loss = _triplet(z_u, 4.0) + _triplet(z_c, 4.0)
            else:
                z = enc(tokens.repeat(2, 1, 1), config.repeat(2, 1), mask)
                loss = _triplet(z[: 3 * triplets], 4.0) + _triplet(z[3 * triplets :], 4.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
        return steps / (time.perf_counter() - t0)
    finally:
        TransformerBlock.attention = original


def embed_and_search() -> float:
    rng = np.random.default_rng(0)
    enc = MobilityEncoder(MobilityEncoderConfig())
    emb = TrajectoryEmbedder(enc, np.zeros(12), np.ones(12), window=32)
    fleet = [rng.normal(i, 1.0, (50, 16)) for i in range(8)]
    space = LatentSpace.fit([f"v{i}" for i in range(8)], fleet)
    trajs = [
        Transitions(rng.normal(size=(398, 4)), rng.normal(size=(398, 2)), rng.normal(size=(398, 6))) for _ in range(3)
    ]
    _ = space.identify(emb.embed(trajs, (1.0, 0.75, 1.0)))  # warm-up
    t0 = time.perf_counter()
    for _ in range(10):
        space.identify(emb.embed(trajs, (1.0, 0.75, 1.0)))
    return (time.perf_counter() - t0) / 10


def run(quick: bool = False, steps: int | None = None, rounds: int | None = None) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    steps = steps or (10 if quick else 40)
    rounds = rounds or (2 if quick else 5)
    threads = torch.get_num_threads()
    out = {}
    for name in ("quick", "paper") if quick else ("quick", "paper", "paper-gpu"):
        p = PROFILES[name]
        n = steps if name != "paper-gpu" else max(4, steps // 10)
        # alternate the two implementations over several rounds and keep the medians, so a burst of
        # load from another process does not land on one side only
        pairs = [(steps_per_second(p.triplets, p.window, n, False), steps_per_second(p.triplets, p.window, n, True))
                 for _ in range(rounds)]  # fmt: skip
        fast, slow = (float(np.median([r[i] for r in pairs])) for i in (0, 1))
        size = f"{p.triplets} triplets x 2 paths, L={p.window}, {threads} torch threads"
        out[f"train_steps_per_s_{name}"] = {"value": fast, "unit": "steps/s", "target": None, "note": size}
        out[f"train_speedup_{name}"] = {
            "value": fast / slow, "unit": "x", "target": None,
            "note": "vs one call per path + unfused attention, same run",
        }  # fmt: skip
        out[f"profile_minutes_{name}"] = {
            "value": p.iterations / fast / 60, "unit": "min", "target": None,
            "note": f"{p.iterations} iterations, before evaluations",
        }  # fmt: skip
    t = embed_and_search()
    out["embed_and_search_ms"] = {
        "value": 1000 * t, "unit": "ms", "target": "< 1000", "note": "3 x 20 s trajectories + neighbour search",
    }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=None, help="timed steps per round (default 40, quick 10)")
    ap.add_argument("--rounds", type=int, default=None, help="alternating rounds (default 5, quick 2)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for name, f in run(args.quick, args.steps, args.rounds).items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:28s} {f['value']:8.2f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
