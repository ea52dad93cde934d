"""``kinofleet adapt``'s training: the model and its leave-one-out folds, together against one at a time (issue 25).

kinofleet's method writes a model fitted on all 3 new trajectories and estimates its error from 3
folds fitted on 2 each (``kinofleet.fleet.estimate``): four adaptations with the default recipe
(2400 steps, half new data, half rehearsal of 2 neighbours). Before, they ran one after another;
now they train together (:func:`kinofleet.adapt.pretrained_mlp.adapt_together`: one stacked rollout
and one Adam step for all four), and split over two threads (``threads=2``: two stacks of two, each
on one torch thread, what ``kinofleet adapt`` does on a 2-core machine). All three in one run, on
the same simulated data (seeded): prints each wall time, the ratios, and the largest weight
difference between the ways (bitwise equal expected: each member draws the batches it would draw
alone, and its stack does not change its numbers).

Usage: ``OMP_NUM_THREADS=1 python -m benchmarks.bench_adapt_estimate [--quick]`` (or in the suite:
``python -m benchmarks --only adapt_estimate``)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from benchmarks.bench_kinofleet import _models, _simulated
from kinofleet.adapt.pretrained_mlp import LatentCondition, MethodConfig, Neighbour, adapt, adapt_together
from kinofleet.data.vehicle import PAPER_NEW, PAPER_TRAIN
from kinofleet.fleet.estimate import leave_one_out_sets
from kinofleet.training import torch_threads


def measure(quick: bool = False) -> dict:
    specs = PAPER_TRAIN[:2]
    paper, ext = _simulated([*specs, PAPER_NEW[1]], 4 if quick else 8)
    new = ext[PAPER_NEW[1].name][:3]
    start, _ = _models(paper[PAPER_NEW[1].name], new)
    config = MethodConfig(steps=150) if quick else MethodConfig()
    latent = LatentCondition(np.zeros(3), np.ones(3), "configuration")
    nbrs = [Neighbour(s.name, 0.5, ext[s.name], np.zeros((1, 3))) for s in specs]
    z = np.array([[0.3, -0.2, 0.1]])
    sets = [(new, z)] + [([new[j] for j in r], z) for r in leave_one_out_sets(len(new))]
    with torch_threads(1):
        t0 = time.perf_counter()
        alone = [adapt(t, nbrs, start, seed=0, config=config, latent=latent, new_embeddings=e)[0] for t, e in sets]
        t_alone = time.perf_counter() - t0
        t0 = time.perf_counter()
        together = [m for m, _ in adapt_together(sets, nbrs, start, seed=0, config=config, latent=latent)]
        t_together = time.perf_counter() - t0
        t0 = time.perf_counter()
        split = [m for m, _ in adapt_together(sets, nbrs, start, seed=0, config=config, latent=latent, threads=2)]
        t_split = time.perf_counter() - t0
    diff = max(float((a - b).abs().max()) for x, y, w in zip(alone, together, split)
               for a, b, c in zip(x.state_dict().values(), y.state_dict().values(), w.state_dict().values())
               for a, b in ((a, b), (a, c)))  # fmt: skip
    return {"steps": config.steps, "models": len(sets), "alone_s": t_alone, "together_s": t_together,
            "speedup": t_alone / t_together, "split_s": t_split, "split_speedup": t_together / t_split,
            "max_weight_difference": diff}  # fmt: skip


def run(quick: bool = False) -> dict:
    """The suite's figures: the four adaptations together, one at a time, and their difference."""
    r = measure(quick)
    note = f"{r['models']} adaptations x {r['steps']} steps, one thread; one at a time {r['alone_s']:.1f} s"
    return {
        "adapt + estimate folds, trained together": {"value": r["together_s"], "unit": "s", "target": None,
                                                     "note": note},
        "adapt + estimate folds, one at a time / together": {"value": r["speedup"], "unit": "x", "target": None,
                                                             "note": "same run, same data"},
        "adapt + estimate folds, split over 2 threads": {"value": r["split_s"], "unit": "s", "target": "<= 15",
                                                         "note": f"{r['split_speedup']:.2f}x faster than together "
                                                         "on one thread, same run"},
        "adapt + estimate folds, largest weight difference": {"value": r["max_weight_difference"], "unit": "",
                                                              "target": "<= 1e-6", "note": "together vs alone"},
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    r = measure(a.quick)
    print(
        f"the model and its {r['models'] - 1} leave-one-out folds, {r['steps']} steps each (one torch thread a stack):"
    )
    print(f"  one at a time {r['alone_s']:6.1f} s")
    print(f"  together      {r['together_s']:6.1f} s   {r['speedup']:.2f}x")
    print(f"  split over 2 threads {r['split_s']:6.1f} s   {r['split_speedup']:.2f}x over together")
    print(f"  largest weight difference {r['max_weight_difference']:.1e}")


if __name__ == "__main__":
    main()
