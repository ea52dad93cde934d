"""Separation against iterations for the encoder's CPU budget (docs/protocol.md §4, issue 3).

Trains the encoder on a fleet dataset (the knowledge base's 90/10 trajectory split) for a fixed
number of iterations without early stopping, and writes the curve (iteration, loss, separation,
elapsed seconds) as JSON. ``docs/encoder-budget.md`` shows the curve that chose the ``paper``
profile.

Usage: ``python benchmarks/encoder_budget.py FLEET_DIR --iterations 16000 --triplets 16 --out curve.json``
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from kinofleet.data.dataset import FleetDataset
from kinofleet.fleet.encoder_training import EncoderTrainingConfig, VehicleTrajectories, train_encoder
from kinofleet.fleet.knowledge_base import split_trajectories


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fleet")
    ap.add_argument("--iterations", type=int, default=16000)
    ap.add_argument("--triplets", type=int, default=16)
    ap.add_argument("--window", type=int, default=32)
    ap.add_argument("--eval-interval", type=int, default=500)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="encoder-curve.json")
    args = ap.parse_args()
    ds = FleetDataset.open(args.fleet)
    train, val = [], []
    for name in ds.names:
        trajs = ds.transitions(name)
        tr, va = split_trajectories(len(trajs))
        cfg = ds.vehicle(name).spec.configuration
        train.append(VehicleTrajectories(name, [trajs[i] for i in tr], cfg))
        val.append(VehicleTrajectories(name, [trajs[i] for i in va], cfg))
    cfg = EncoderTrainingConfig(
        window=args.window,
        triplets=args.triplets,
        iterations=args.iterations,
        eval_interval=args.eval_interval,
        lr=args.lr,
        patience=10**9,
    )
    t0 = time.perf_counter()
    curve = []

    def log(rec):
        if "separation" in rec:
            curve.append(rec)
            print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in rec.items()}), flush=True)
            with open(args.out, "w") as f:
                json.dump({"settings": vars(args), "threads": torch.get_num_threads(), "curve": curve}, f, indent=1)

    train_encoder(train, val, cfg, seed=args.seed, progress=log)
    print(f"wall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
