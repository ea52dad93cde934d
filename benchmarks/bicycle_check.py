"""Dynamic bicycle baseline on a profile's new vehicles (issue 13, item 3): fit on the adaptation
trajectories, score on the held-out test trajectories with the project's evaluator.

Data, exactly as ``kinofleet reproduce --profile PROFILE`` makes it (same seeds, same trajectory
indices): the training fleet's metric scales (``--fleet DATASET``, or the profile's fleet
simulated here), each new vehicle's first ``adapt_trajectories`` trajectories to fit on and its
``test_trajectories`` after the ``scratch_trajectories`` to score on (``--new DATASET``, e.g. a
reproduce run's ``stages/new``, or only those trajectories simulated here). Scored on the
profile's windows (horizon 16, windows every ``stride`` from transition ``min_start``), for the
paper state and the extended state (``v_lat``), beside a constant-velocity model (speed, yaw rate
and ``v_lat`` held). Each fit's CPU time is reported (its cost on one free core; wall time on a
shared machine is not a benchmark).

Usage: ``python -m benchmarks.bicycle_check [--profile quick] [--fleet DIR] [--new DIR] [--out FILE]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from kinofleet.baselines.bicycle_fit import fit_bicycle
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import Transitions, metric_scales, trajectory_transitions
from kinofleet.data.vehicle import fleet_specs
from kinofleet.experiments.profiles import load_profile
from kinofleet.fleet.evaluate import evaluate_model
from kinofleet.sim.simulator import TrajectoryChunk, simulate_chunk, simulate_fleet


class ConstantVelocity:
    """Speed, yaw rate and (extended state) ``v_lat`` held; roll and pitch held; ``dz = 0``."""

    def rollout(self, state0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        s = state0.double()
        v_lat = s[:, 4] if s.shape[1] == 5 else torch.zeros_like(s[:, 0])
        y = torch.stack([s[:, 3] * 0.05, v_lat * 0.05, 0 * s[:, 0], s[:, 0], s[:, 1], s[:, 2] * 0.05], dim=1)
        return y[:, None, :].expand(-1, actions.shape[1], -1)


def _simulated(spec, indices, seed: int, duration: float) -> list[np.ndarray]:
    return [r.rows for r in simulate_chunk(TrajectoryChunk(spec, tuple(indices), seed, duration))]


def _data(profile, fleet_dir: Path | None, new_dir: Path | None):
    """(scales (6,), {vehicle: (adapt rows, test rows)}) of the profile."""
    nw = profile.new
    adapt_idx = list(range(nw.adapt_trajectories))
    test_idx = list(range(nw.scratch_trajectories, nw.scratch_trajectories + nw.test_trajectories))
    if fleet_dir is not None:
        scales = FleetDataset.open(fleet_dir).metric_scales
    else:
        fl = profile.fleet
        print(f"simulating the {profile.name} training fleet for its metric scales ...", file=sys.stderr, flush=True)
        results = simulate_fleet(fleet_specs(fl.vehicles), fl.trajectories, seed=fl.seed, duration=fl.duration_s)
        trajs = [
            trajectory_transitions(rows)
            for r in results
            for rows in np.split(r.rows, r.n_trajectories)  # trajectory after trajectory
        ]
        scales = metric_scales(trajs)
    data = {}
    for spec in fleet_specs(nw.vehicles, option="new.vehicles"):
        if new_dir is not None:
            ds = FleetDataset.open(new_dir)
            data[spec.name] = (ds.trajectories(spec.name, adapt_idx), ds.trajectories(spec.name, test_idx))
        else:
            print(f"simulating {spec.name}'s adaptation and test trajectories ...", file=sys.stderr, flush=True)
            data[spec.name] = (
                _simulated(spec, adapt_idx, nw.seed, nw.duration_s),
                _simulated(spec, test_idx, nw.seed, nw.duration_s),
            )
    return scales, data


def _score(model, trajs: list[Transitions], scales, profile) -> dict:
    s = evaluate_model(
        model, trajs, scales, horizon=profile.horizon, stride=profile.stride, min_start=profile.min_start
    )
    return {
        "rollout_mse": s.rollout_mse,
        "rollout_mse_5d": s.rollout_mse_5d,
        "position_error_m": s.horizon_position_error_m,
        "windows": s.windows,
        "per_dimension": s.per_dimension,
    }


def run(profile_name: str, fleet_dir: Path | None, new_dir: Path | None, seed: int) -> dict:
    profile = load_profile(profile_name)
    scales, data = _data(profile, fleet_dir, new_dir)
    doc = {
        "profile": profile.name,
        "scales": "training fleet" + (f" ({fleet_dir})" if fleet_dir else " (simulated here)"),
        "metric_scales": scales.tolist(),
        "windows": {"horizon": profile.horizon, "stride": profile.stride, "min_start": profile.min_start},
        "fit_windows": "every window of the adaptation trajectories from transition 0, stride 2",
        "seed": seed,
        "vehicles": {},
    }
    for name, (adapt_rows, test_rows) in data.items():
        entry = {}
        for state in ("paper", "extended"):
            ext = state == "extended"
            adapt = [trajectory_transitions(r, extended=ext) for r in adapt_rows]
            test = [trajectory_transitions(r, extended=ext) for r in test_rows]
            t0 = time.perf_counter()
            fit = fit_bicycle(adapt, scales, stride=2, seed=seed)
            wall = time.perf_counter() - t0
            entry[state] = {
                "bicycle": _score(fit.model, test, scales, profile),
                "constant_velocity": _score(ConstantVelocity(), test, scales, profile),
                "fit": {k: fit.record[k] for k in ("fit_mse_5d", "nfev", "njev", "start_costs_5d", "params", "cpu_s")},
                "fit_wall_s": wall,
            }
            b, c = entry[state]["bicycle"], entry[state]["constant_velocity"]
            print(
                f"{name} {state:8s} bicycle MSE {b['rollout_mse']:.3f} 5-d {b['rollout_mse_5d']:.3f} "
                f"pos {b['position_error_m']:.3f} m | constant velocity {c['rollout_mse']:.3f} / "
                f"{c['rollout_mse_5d']:.3f} / {c['position_error_m']:.3f} m | fit {wall:.1f} s "
                f"({fit.record['cpu_s']:.1f} s CPU), "
                f"{fit.record['nfev']} evaluations, {b['windows']} windows",
                file=sys.stderr,
                flush=True,
            )
        doc["vehicles"][name] = entry
    return doc


def format_table(doc: dict) -> str:
    lines = [
        f"profile {doc['profile']}; scales: {doc['scales']}; windows {doc['windows']}",
        "| vehicle | state | model | rollout MSE | 5-d MSE | position error at 16 steps (m) | fit CPU (s) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, entry in doc["vehicles"].items():
        for state, e in entry.items():
            for model in ("bicycle", "constant_velocity"):
                s = e[model]
                wall = f"{e['fit']['cpu_s']:.1f}" if model == "bicycle" else "–"
                lines.append(
                    f"| {name} | {state} | {model.replace('_', ' ')} | {s['rollout_mse']:.3f} | "
                    f"{s['rollout_mse_5d']:.3f} | {s['position_error_m']:.3f} | {wall} |"
                )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bicycle_check", description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="quick", help="reproduce profile whose data and windows to use")
    ap.add_argument("--fleet", type=Path, help="training fleet dataset for the metric scales (default: simulate it)")
    ap.add_argument("--new", type=Path, help="dataset holding the new vehicles (default: simulate what is needed)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the fit's multi-start")
    ap.add_argument("--out", type=Path, help="also write the results as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    doc = run(args.profile, args.fleet, args.new, args.seed)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(args.out)
    print(format_table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
