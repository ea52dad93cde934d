"""Controller speed (issue 16): one MPPI step of 1024 samples × 16 steps on one core, PyTorch and onnxruntime.

Prints, from one run, for the paper's kinodynamics model (CAR, From Scratch, MAML) and kinofleet's
plain MLP (width 128, extended state):
- the wall and this thread's CPU time of one :meth:`kinofleet.control.mppi.MPPIController.command`
  (sampling, the model's rollout of every sample, the lift to world poses, the tracking cost,
  the weighting), with the model in PyTorch and exported to ONNX run by onnxruntime (one thread);
- each as a ratio to the 20 ms budget of a 50 Hz controller, and to a baseline measured in the
  same run: the bare PyTorch rollout of the same batch (what the model alone costs);
- before: the PyTorch step with ``pytorch_mppi``'s own ``MPPI`` (its per-step rollout loop) instead
  of :class:`kinofleet.control.mppi.SequenceMPPI` (the same commands, bitwise), over the same bare rollout;
- before the packed search: the PyTorch step with the nearest-path-point search of 2026-12-21
  (:class:`FloatMinPath`: a float ``min(-1)`` with indices over the (16384, 51) distances instead
  of :func:`kinofleet.control.paths.nearest_column`), over the same bare rollout.

The models are untrained (their cost does not depend on the weights); the path is the oval and
the vehicle sits on it at the reference speed. One torch thread, one onnxruntime thread.

Usage: ``python benchmarks/bench_control.py [--samples 1024] [--horizon 16] [--repeats 30] [--quick]``
(``--samples 16 --horizon 4 --repeats 2`` checks that it runs).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from pytorch_mppi import MPPI

from kinofleet.control.mppi import MPPIConfig, MPPIController
from kinofleet.control.onnx_export import OnnxPredictor, export_onnx
from kinofleet.control.paths import ReferencePath, make_path
from kinofleet.data.transitions import Normalization
from kinofleet.models.folders import load_folder
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel
from kinofleet.models.plain_mlp import PlainMLP, PlainMLPConfig
from kinofleet.models.predictors import predictor_for

BUDGET_MS = 20.0  # 50 Hz


def _norm(s: int) -> Normalization:
    """A normalisation of the data's scale (speeds ~5 m/s, 50 ms steps)."""
    sm, ss = np.array([0.0, 0.0, 0.0, 5.0, 0.0][:s]), np.array([0.02, 0.02, 1.0, 2.0, 0.3][:s])
    return Normalization(sm, ss, np.array([0.0, 5.0]), np.array([0.5, 2.0]),
                         np.array([0.25, 0.0, 0.0, 0.0, 0.0, 0.0]), np.array([0.1, 0.02, 0.002, 0.02, 0.02, 0.05]))  # fmt: skip


class FloatMinPath(ReferencePath):
    """The path search before the packed minimum (the baseline of ``*_search_before_*``): the squared
    distances less the query's own norm in one ``addmm``, the nearest by a float ``min(-1)``."""

    def locate(self, xy, start, count):
        win = self.window(start, count)
        pts = torch.as_tensor(self.points[win], dtype=xy.dtype)  # (W, 2)
        head = torch.as_tensor(self.headings[win], dtype=xy.dtype)  # (W,)
        x, q = xy - pts[0], pts - pts[0]
        d2 = torch.addmm((q * q).sum(-1), x.reshape(-1, 2), q.T, alpha=-2.0)  # (Q, W)
        nearest = d2.min(-1).indices.view(xy.shape[:-1])
        off, h = xy - pts[nearest], head[nearest]
        return torch.as_tensor(win)[nearest], -torch.sin(h) * off[..., 0] + torch.cos(h) * off[..., 1], h


def _timed(fns: dict, repeats: int) -> dict[str, tuple[float, float]]:
    """``{name: (wall median, thread CPU median)}`` in ms of each ``fns[name]()`` over ``repeats``
    calls after two warm-ups, the calls interleaved (one of each per round), so that a change in
    the machine's speed during the run moves every figure alike and their ratios stay fair."""
    for fn in fns.values():
        fn(), fn()
    wall, cpu = {k: [] for k in fns}, {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.thread_time() - c0)
    return {k: (float(np.median(wall[k]) * 1e3), float(np.median(cpu[k]) * 1e3)) for k in fns}


def run(quick: bool = False, samples: int = 1024, horizon: int = 16, repeats: int | None = None) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    repeats = repeats or (10 if quick else 30)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    models = {
        "paper": KinodynamicsModel(KinodynamicsConfig(), _norm(4)),
        "plain_mlp": PlainMLP(PlainMLPConfig(), _norm(5)),
    }
    path = make_path("oval")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, model in models.items():
            model.save(Path(tmp) / name)
            export_onnx(Path(tmp) / name, Path(tmp) / f"{name}.onnx")
            m, meta, k = load_folder(Path(tmp) / name)
            preds = {"torch": predictor_for(m, k, meta), "onnx": OnnxPredictor.open(Path(tmp) / f"{name}.onnx")}
            s = preds["torch"].state_dim
            state = np.zeros(s)
            state[3] = 5.0
            s0 = torch.tensor(state, dtype=torch.float32).expand(samples, -1)
            acts = torch.zeros(samples, horizon, 2)
            acts[..., 1] = 5.0
            config = MPPIConfig(samples=samples, horizon=horizon)
            ctrls = {backend: MPPIController(pred, path, config, speed=5.0) for backend, pred in preds.items()}
            # before: the same controller on pytorch_mppi's own MPPI (its per-step loop), the same commands
            ctrls["before"] = MPPIController(preds["torch"], path, config, speed=5.0)
            ctrls["before"].mppi.__class__ = MPPI
            float_min = FloatMinPath(**{f.name: getattr(path, f.name) for f in dataclasses.fields(path)})
            ctrls["search_before"] = MPPIController(preds["torch"], float_min, config, speed=5.0)
            fns = {"bare": lambda p=preds["torch"], s0=s0, a=acts: p.rollout(s0, a)}
            fns.update({k: (lambda c=c, x=state: c.command([0.0, 0.0, 0.0], x)) for k, c in ctrls.items()})
            times = _timed(fns, repeats)
            bare_wall, bare_cpu = times["bare"]
            out[f"rollout_{name}_torch_ms"] = {
                "value": bare_cpu, "unit": "ms", "target": None,
                "note": f"baseline: the bare PyTorch rollout of {samples}×{horizon} (thread CPU; wall {bare_wall:.2f})",
            }  # fmt: skip
            for key, what in (
                ("before", "before: pytorch_mppi's MPPI with its per-step loop"),
                ("search_before", "before the packed path search (a float min over the distances)"),
            ):
                cpu = times[key][1]
                out[f"mppi_{name}_torch_{key}_over_rollout"] = {
                    "value": cpu / bare_cpu, "unit": "×", "target": None,
                    "note": f"{what}, {cpu:.2f} ms (thread CPU), over the bare rollout, same run",
                }  # fmt: skip
            for backend in preds:
                wall, cpu = times[backend]
                out[f"mppi_{name}_{backend}_ms"] = {
                    "value": cpu, "unit": "ms", "target": f"< {BUDGET_MS:g}",
                    "note": f"one MPPI step, {samples}×{horizon}, thread CPU median (wall {wall:.2f}); "
                    f"{cpu / BUDGET_MS:.2f}× the {BUDGET_MS:g} ms budget, {cpu / bare_cpu:.2f}× the bare rollout",
                }  # fmt: skip
                out[f"mppi_{name}_{backend}_over_rollout"] = {
                    "value": cpu / bare_cpu, "unit": "×", "target": None,
                    "note": "MPPI step over the bare PyTorch rollout of the same batch, same run",
                }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=None, help="timed steps per case (default 30, quick 10)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    print(f"torch {torch.__version__}")
    for name, f in run(args.quick, args.samples, args.horizon, args.repeats).items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:34s} {f['value']:8.2f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
