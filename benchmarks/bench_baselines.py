"""Baselines' training cost (issue 5): MAML meta-training and AnyCar pre-training throughput, fine-tuning time.

Measured on simulated paper-fleet data (seeded) with the ``paper`` profiles' settings, one torch
thread each:

- **MAML meta-iteration** (first order, 8 vehicles x 64 support + 64 query windows) and **AnyCar
  pre-training step** (batch 128, history 100): the cost per step is the difference between two
  runs of different lengths divided by the step difference, so loading and set-up cancel out;
- the **baseline measured in the same run**: one supervised training step of the kinodynamics
  model (batch 256, the From Scratch / neighbour-model trainer), reported as ratios;
- the **projected paper-profile training** of both baselines (meta-iterations and steps of the
  paper profiles times the step costs): reproduce runs the two as parallel cells, so the wall
  time on 2 cores is the larger of the two (target: under 30 minutes together);
- **fine-tuning** on a new vehicle's 3 trajectories with the paper profiles' settings, to early
  stopping (targets: under a minute each).

Usage: ``python benchmarks/bench_baselines.py [--quick]``
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from kinofleet.baselines import anycar, maml
from kinofleet.data.dataset import FleetDataset, add_vehicles, simulated_vehicles
from kinofleet.data.vehicle import PAPER_NEW, PAPER_TRAIN
from kinofleet.fleet.vehicle_models import TrainConfig, train_model
from kinofleet.sim.simulator import simulate_fleet


def _fleet(root: Path, specs, n: int, seed: int) -> FleetDataset:
    results = simulate_fleet(specs, n, seed=seed, duration=20.0, workers=2)
    return add_vehicles(root, simulated_vehicles(results, seed=seed, duration=20.0))


def _per_step(run, short: int, long: int) -> float:
    """Seconds per step from two runs (``run(steps) -> wall seconds``), set-up cancelled."""
    a, b = run(short), run(long)
    return max(b - a, 1e-9) / (long - short)


def run(quick: bool = False) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    torch.set_num_threads(1)
    n_traj = 6 if quick else 10
    short, long = (5, 15) if quick else (20, 60)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fleet = _fleet(tmp / "fleet", PAPER_TRAIN, n_traj, seed=0)
        new = _fleet(tmp / "new", PAPER_NEW[1:2], 3, seed=1)
        trajs = [t for name in fleet.names for t in fleet.transitions(name)]

        def supervised(steps: int) -> float:
            t0 = time.perf_counter()
            train_model(trajs, seed=0, config=TrainConfig(steps=steps, eval_every=steps))
            return time.perf_counter() - t0

        maml_cfg = maml.PROFILES["paper"]

        def maml_run(steps: int) -> float:
            cfg = dataclasses.replace(maml_cfg, meta_iterations=steps, eval_every=steps)
            t0 = time.perf_counter()
            maml.pretrain(fleet.root, tmp / f"maml-{steps}", seed=0, config=cfg)
            return time.perf_counter() - t0

        any_cfg = anycar.PROFILES["paper"]

        def anycar_run(steps: int) -> float:
            cfg = dataclasses.replace(
                any_cfg, steps=steps, eval_every=steps, warmup_steps=min(any_cfg.warmup_steps, steps)
            )
            t0 = time.perf_counter()
            anycar.pretrain(fleet.root, tmp / f"anycar-{steps}", seed=0, config=cfg)
            return time.perf_counter() - t0

        t_sup = _per_step(supervised, short, long)
        t_maml = _per_step(maml_run, short, long)
        t_any = _per_step(anycar_run, short, long)
        out["supervised_step_ms"] = {"value": 1e3 * t_sup, "unit": "ms", "target": None,
                                     "note": "baseline: one kinodynamics-model training step, batch 256"}  # fmt: skip
        out["maml_meta_iterations_per_s"] = {
            "value": 1 / t_maml, "unit": "it/s", "target": None,
            "note": f"first order, {maml_cfg.meta_batch} vehicles x {maml_cfg.support_windows}+{maml_cfg.query_windows} "
            f"windows; {t_maml / t_sup:.1f}x a supervised step",
        }  # fmt: skip
        out["anycar_pretrain_steps_per_s"] = {
            "value": 1 / t_any, "unit": "steps/s", "target": None,
            "note": f"batch {any_cfg.batch_size}, history {any_cfg.history}; {t_any / t_sup:.1f}x a supervised step",
        }  # fmt: skip
        maml_min = maml_cfg.meta_iterations * t_maml / 60
        any_min = any_cfg.steps * t_any / 60
        out["paper_baselines_projected_min"] = {
            "value": max(maml_min, any_min), "unit": "min", "target": "< 30",
            "note": f"paper profiles as two parallel cells on 2 cores: MAML {maml_cfg.meta_iterations} it = "
            f"{maml_min:.1f} min, AnyCar {any_cfg.steps} steps = {any_min:.1f} min (one core each)",
        }  # fmt: skip

        # fine-tuning on 3 trajectories, the paper profiles' settings, to early stopping
        few = new.first_transitions(new.names[0], 3)
        for name, module, pre in (("maml", maml, tmp / f"maml-{long}"), ("anycar", anycar, tmp / f"anycar-{long}")):
            t0 = time.perf_counter()
            rec = module.finetune_dir(pre, few, tmp / f"{name}-ft", seed=0)
            wall = time.perf_counter() - t0
            ft = rec.get("finetuning") or rec.get("training") or {}
            out[f"{name}_finetune_3_trajectories_s"] = {
                "value": wall, "unit": "s", "target": "< 60",
                "note": f"{ft.get('steps_run', '?')} steps to early stopping (best {ft.get('best_step', '?')}), "
                "rehearsal loading included" if name == "anycar" else f"{ft.get('steps_run', '?')} steps to early stopping",
            }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    for name, fig in run(quick=args.quick).items():
        target = f" (target {fig['target']})" if fig["target"] else ""
        print(f"{name}: {fig['value']:.3f} {fig['unit']}{target} — {fig['note']}")


if __name__ == "__main__":
    main()
