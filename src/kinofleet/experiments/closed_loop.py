"""The closed-loop section of ``kinofleet reproduce``: the new vehicles' models driving the same
paths with the same controller (docs/deployment.md, docs/reproduce.md).

For each new vehicle of the profile's ``closed_loop`` section, the models the run made for it —
CAR, kinofleet's method and AnyCar from the few trajectories, its best neighbour (lowest rollout
MSE, untouched) and From Scratch, seed 0, each where the run has it — drive the simulated vehicle
along every path of the section with MPPI (kinofleet's model also with the section's ``risk`` weight
on its predicted spread, :mod:`kinofleet.models.spread`) (:func:`kinofleet.control.drive.drive`, the same settings
for all). :func:`run_closed_loop` writes one row per drive (mean and max |cross-track|, lap time,
failure) and each drive's per-step log; :func:`write_closed_loop_figures` draws the driven paths.

    >>> rows = run_closed_loop(profile.closed_loop, root, cells)                # doctest: +SKIP
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from kinofleet.control.drive import LOG_COLUMNS, DriveConfig, drive
from kinofleet.control.mppi import MPPIConfig
from kinofleet.control.paths import make_path
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import atomic_write_bytes, atomic_write_json
from kinofleet.errors import KinofleetError
from kinofleet.experiments.profiles import ClosedLoopSettings
from kinofleet.models.folders import load_folder
from kinofleet.models.predictors import model_rate_hz, predictor_for
from kinofleet.models.spread import load_spread

# (cell prefix, label) of the models that drive, in table order
CLOSED_LOOP_METHODS = (
    ("car", "CAR"),
    ("kinofleet-3", "kinofleet"),
    ("anycar-3", "AnyCar (3)"),
    ("neighbor-", "Best neighbour"),
    ("scratch", "From Scratch"),
)
RESULTS_FILE = "closed-loop.json"


def closed_loop_models(cells: dict, vehicle: str) -> list[tuple[str, str, Path]]:
    """``(method, label, model folder)`` of each model of ``vehicle`` that drives (see the module docstring)."""
    out = []
    for prefix, label in CLOSED_LOOP_METHODS:
        if prefix == "neighbor-":
            nbrs = [(cid, c) for cid, c in cells.items() if cid.startswith("neighbor-") and cid.endswith(f"@{vehicle}")]
            if nbrs:
                cid, c = min(nbrs, key=lambda x: x[1]["score"]["rollout_mse"])
                method = cid.split("@")[0]
                out.append((method, f"{label} ({method.removeprefix('neighbor-')})", Path(c["model"])))
            continue
        c = cells.get(f"{prefix}@{vehicle}#s0")
        if c is not None and c.get("model"):
            out.append((prefix, label, Path(c["model"])))
    return out


def _drivers(models: list, risk: float) -> list[tuple[str, str, Path, float]]:
    """Each model without risk, and kinofleet's again with ``risk`` when it is > 0 and the folder has a spread."""
    out = []
    for method, label, model_dir in models:
        out.append((method, label, model_dir, 0.0))
        if risk > 0 and method == "kinofleet-3" and load_spread(model_dir) is not None:
            out.append((f"{method}+risk", f"{label}, risk {risk:g}", model_dir, risk))
    return out


def run_closed_loop(
    settings: ClosedLoopSettings, root: Path, cells: dict, progress: Callable[[str], None] | None = None
) -> dict:
    """Drive every model of every vehicle of ``settings`` on every path; write and return ``stages/closed-loop.json``."""
    st = root / "stages"
    new = FleetDataset.open(st / "new")
    mppi = MPPIConfig(samples=settings.samples, horizon=settings.horizon, seed=settings.seed)
    config = DriveConfig(speed=settings.speed, max_time_s=settings.max_time_s, mppi=mppi)
    rows = []
    logs = st / "closed-loop"
    for v in settings.vehicles:
        spec = new.vehicle(v).spec
        for method, label, model_dir, risk in _drivers(closed_loop_models(cells, v), settings.risk):
            model, meta, history = load_folder(model_dir)
            pred = predictor_for(model, history, meta)
            dt = 1.0 / model_rate_hz(meta, str(model_dir / "config.json"))
            spread = load_spread(model_dir) if risk else None
            if spread is not None and settings.horizon > spread.horizon:
                raise KinofleetError(
                    f"closed_loop.horizon {settings.horizon}: {model_dir}'s spread covers {spread.horizon} steps"
                )
            cfg = replace(config, mppi=replace(mppi, risk=risk))
            for path_name in settings.paths:
                path = make_path(path_name, size=settings.size)
                result = drive(pred, spec, path, cfg, dt=dt, spread=None if spread is None else spread.pose_std)
                log_file = logs / v / f"{method}-{path_name}.csv"
                lines = [",".join(LOG_COLUMNS)] + [",".join(f"{x:.6g}" for x in r) for r in result.log]
                atomic_write_bytes(log_file, ("\n".join(lines) + "\n").encode())
                s = result.summary
                rows.append({
                    "vehicle": v, "method": method, "label": label, "path": path_name, "model": str(model_dir),
                    "mean_abs_cross_track_m": s["mean_abs_cross_track_m"], "max_abs_cross_track_m": s["max_abs_cross_track_m"],
                    "lap_time_s": s["lap_time_s"], "completed": s["completed"], "failure": s["failure"],
                    "mean_speed_mps": s["mean_speed_mps"], "steps": s["steps"],
                    "log": str(log_file.relative_to(root)),
                })  # fmt: skip
                if progress is not None:
                    progress(f"{v} {label} {path_name}")
    doc = {"settings": {**settings.__dict__, "vehicles": list(settings.vehicles), "paths": list(settings.paths)},
           "controller": config.to_json(), "rows": rows}  # fmt: skip
    atomic_write_json(st / RESULTS_FILE, doc)
    return doc


def _read_log(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def write_closed_loop_figures(root: Path, doc: dict) -> list[Path]:
    """``figures/closed-loop-<vehicle>.png``: every model's driven path over each reference path."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    out = []
    settings = doc["settings"]
    for v in settings["vehicles"]:
        rows = [r for r in doc["rows"] if r["vehicle"] == v]
        if not rows:
            continue
        paths = settings["paths"]
        fig = Figure(figsize=(4.2 * len(paths), 4.2))
        axes = np.atleast_1d(fig.subplots(1, len(paths)))
        for ax, name in zip(axes, paths):
            ref = make_path(name, size=settings["size"]).points
            ax.plot(*np.vstack([ref, ref[:1]]).T if name != "slalom" else ref.T, "k--", lw=1, label="reference")
            for i, r in enumerate(x for x in rows if x["path"] == name):
                log = _read_log(root / r["log"])
                err = "-" if r["mean_abs_cross_track_m"] is None else f"{r['mean_abs_cross_track_m']:.3f} m"
                ax.plot(log[:, LOG_COLUMNS.index("x")], log[:, LOG_COLUMNS.index("y")], f"C{i}", lw=1.2,
                        label=f"{r['label']}: {err}")  # fmt: skip
            ax.set_aspect("equal")
            ax.set_title(f"{v}, {name} at {settings['speed']:g} m/s", fontsize=9)
            ax.legend(fontsize=6, loc="best")
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        path = root / "figures" / f"closed-loop-{v}.png"
        atomic_write_bytes(path, buf.getvalue())
        out.append(path)
    return out


def render_closed_loop(doc: dict) -> list[str]:
    """The ``results.md`` section: one row per vehicle, model and path."""
    s = doc["settings"]
    lines = [
        "## Closed loop: the models driving the new vehicles",
        "",
        f"MPPI ({s['samples']} samples × {s['horizon']} steps, seed {s['seed']}, the same for every model) tracking "
        f"each path at {s['speed']:g} m/s (size {s['size']:g} m) on the simulated new vehicle; mean |cross-track| after "
        "the run-up, lap time, failure (docs/deployment.md).",
        "",
        "| vehicle | model | path | mean \\|cross-track\\| (m) | max (m) | lap time (s) | failure |",
        "|---|---|---|---|---|---|---|",
    ]
    f = lambda v, d: "–" if v is None else f"{v:.{d}f}"  # noqa: E731
    for r in doc["rows"]:
        lines.append(f"| {r['vehicle']} | {r['label']} | {r['path']} | {f(r['mean_abs_cross_track_m'], 3)} | "
                     f"{f(r['max_abs_cross_track_m'], 3)} | {f(r['lap_time_s'], 2)} | {r['failure'] or 'none'} |")  # fmt: skip
    return [*lines, ""]
