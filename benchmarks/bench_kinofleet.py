"""Speed of kinofleet's own method (issue 13): one adaptation, and the model's MPPI-sized rollout.

Prints, from one run, each figure beside a baseline measured in the same run on the same data:
- the wall time of one adaptation with the default recipe (``MethodConfig()``: 2400 steps, batch
  128, half new data, half the neighbours' rehearsed) from 3 trajectories of the new vehicle and
  ``--neighbours`` neighbours (target < 60 s on 2 cores), against the paper's CAR adaptation with
  its defaults on the same data (ratio);
- the latency of one rollout of 1024 samples x 16 steps of the chosen model (plain MLP, width 128,
  extended state, conditioned on a 3-vector; eval, no_grad, one thread; target < 20 ms), against
  the paper's kinodynamics model on the same windows (ratio).

Both models are seeded initialisations and the neighbours' data are simulated here (seeded): the
timings do not depend on the weights. The library runs on one torch thread, so "2 cores" leaves the
second core to the rest of the machine. The knowledge-base steps of ``kinofleet adapt`` (embedding 3
trajectories, choosing neighbours: well under a second) and the one-off pretraining of the fleet
models are not in the adaptation figure.

Usage: ``python benchmarks/bench_kinofleet.py [--quick] [--repeats 100]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from kinofleet.adapt.car_adaptation import AdaptationConfig, NeighborData
from kinofleet.adapt.car_adaptation import adapt as car_adapt
from kinofleet.adapt.pretrained_mlp import LatentCondition, MethodConfig, Neighbour, PretrainConfig, adapt
from kinofleet.data.transitions import Normalization, make_windows, trajectory_transitions
from kinofleet.data.vehicle import PAPER_NEW, PAPER_TRAIN
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig
from kinofleet.sim.simulator import simulate_fleet
from kinofleet.training import torch_threads

HORIZON = 16
ADAPT_TARGET_S = 60.0
ROLLOUT_TARGET_MS = 20.0


def _simulated(specs, n_traj: int) -> tuple[dict, dict]:
    """Paper-state and extended-state transitions of each vehicle's seeded 20 s trajectories."""
    paper, ext = {}, {}
    for r in simulate_fleet(specs, n_traj, seed=0, duration=20.0, workers=1):
        rows = r.rows.reshape(r.n_trajectories, r.steps_per_trajectory, -1)
        paper[r.spec.name] = [trajectory_transitions(x) for x in rows]
        ext[r.spec.name] = [trajectory_transitions(x, extended=True) for x in rows]
    return paper, ext


def _models(paper_trajs, ext_trajs) -> tuple[PlainMLP, KinodynamicsModel]:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        mine = PlainMLP(
            PlainMLPConfig(state_dim=5, width=PretrainConfig().width, cond_dim=3), Normalization.fit(ext_trajs)
        )
        paper = KinodynamicsModel(KinodynamicsConfig(), Normalization.fit(paper_trajs))
    return mine, paper


def _rollout_ms(model, trajs, repeats: int) -> float:
    w = make_windows(trajs, HORIZON, stride=1)
    idx = np.arange(1024) % len(w.state0)
    s0 = torch.as_tensor(w.state0[idx], dtype=torch.float32)  # (B, S)
    u = torch.as_tensor(w.actions[idx], dtype=torch.float32)  # (B, H, 2)
    model.eval()
    times = []
    with torch_threads(1), torch.no_grad():
        for _ in range(max(5, repeats // 10)):
            model.rollout(s0, u)
        for _ in range(repeats):
            t0 = time.perf_counter()
            y = model.rollout(s0, u)  # (B, H, 6)
            times.append(time.perf_counter() - t0)
    assert y.shape == (1024, HORIZON, 6) and torch.isfinite(y).all()
    return float(np.median(times) * 1e3)


def run(quick: bool = False, repeats: int | None = None, neighbours: int = 2) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    repeats = repeats or (30 if quick else 100)
    n_traj = 4 if quick else 8
    specs = PAPER_TRAIN[:neighbours]
    paper, ext = _simulated([*specs, PAPER_NEW[1]], n_traj)
    new_name = PAPER_NEW[1].name
    mine, paper_model = _models(paper[new_name], ext[new_name])
    mine.set_condition(np.zeros(3))
    out = {}
    r_mine = _rollout_ms(mine, ext[new_name], repeats)
    r_paper = _rollout_ms(paper_model, paper[new_name], repeats)
    out["rollout_1024x16_ms"] = {
        "value": r_mine, "unit": "ms", "target": f"< {ROLLOUT_TARGET_MS:g}",
        "note": f"plain MLP 2x128, extended, conditioned; one thread, wall median; paper model {r_paper:.2f} ms",
    }  # fmt: skip
    out["rollout_ratio_vs_paper_model"] = {
        "value": r_mine / r_paper, "unit": "x", "target": None, "note": "same windows, same run",
    }  # fmt: skip
    config = MethodConfig(steps=150) if quick else MethodConfig()
    latent = LatentCondition(np.zeros(3), np.ones(3), "configuration")
    nbrs = [Neighbour(s.name, 1.0 / len(specs), ext[s.name], np.zeros((1, 3))) for s in specs]
    t0 = time.perf_counter()
    adapt(ext[new_name][:3], nbrs, mine, seed=0, config=config, latent=latent, new_embeddings=np.zeros((1, 3)))
    t_mine = time.perf_counter() - t0
    car_cfg = AdaptationConfig(steps=config.steps) if quick else AdaptationConfig()
    t0 = time.perf_counter()
    car_adapt([NeighborData(s.name, 1.0 / len(specs), paper[s.name]) for s in specs], paper[new_name][:3], seed=0,
              config=car_cfg, initial_model=paper_model)  # fmt: skip
    t_car = time.perf_counter() - t0
    out["adapt_s"] = {
        "value": t_mine, "unit": "s", "target": None if quick else f"< {ADAPT_TARGET_S:g}",
        "note": f"{config.steps} steps, {neighbours} neighbours x {n_traj} traj.; CAR ({car_cfg.steps} steps) {t_car:.1f} s",
    }  # fmt: skip
    out["adapt_ratio_vs_car"] = {
        "value": t_mine / t_car, "unit": "x", "target": None, "note": "the paper's CAR on the same data, same run",
    }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--neighbours", type=int, default=2)
    args = ap.parse_args()
    for name, f in run(args.quick, args.repeats, args.neighbours).items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:30s} {f['value']:8.2f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
