"""Figures of a reproduce run (paper §V): latent spaces, rollout overlays, the Table III bar chart.

- ``latent-VEHICLE.png``: the paper's latent-space figure (:mod:`kinofleet.fleet.latent_plot`) with the
  new vehicle and its mobility neighbours;
- ``rollouts-VEHICLE.png``: predicted against true paths over the horizon for CAR, the best
  neighbour and From Scratch on the same test windows (seed 0's models);
- ``table3-ablations.png``: Table III as bars relative to CAR, ours beside the paper's numbers
  (why numbers: docs/decisions.md, 'Reproducing the paper (issue 6)').

Paths are chained from body-frame targets exactly as the metric's horizon position is
(:func:`window_paths`). Every figure is written to a temporary file and renamed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import make_windows
from kinofleet.experiments.cells import test_trajectories
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.fleet.latent_plot import plot_latent, save_figure
from kinofleet.fleet.neighbors import Neighbor, NeighborResult
from kinofleet.models.kinodynamics import load_model
from kinofleet.models.scoring import rollout_predictions


def window_paths(targets: np.ndarray) -> np.ndarray:
    """(W, H, 6) targets -> (W, H + 1, 2) planar positions in the yaw frame of each window's start.

    Step h's ``(dx, dy)`` is in the body frame at t+h, rotated by the yaw accumulated before it;
    the last point equals :func:`kinofleet.fleet.evaluate.horizon_positions`' x, y.
    """
    dyaw = targets[..., 5]
    yaw = np.cumsum(dyaw, axis=1) - dyaw  # (W, H): yaw before each step
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = targets[..., 0], targets[..., 1]
    steps = np.stack([c * dx - s * dy, s * dx + c * dy], axis=-1)  # (W, H, 2)
    zero = np.zeros((len(targets), 1, 2))
    return np.concatenate([zero, np.cumsum(steps, axis=1)], axis=1)


def _save(fig, out: Path) -> Path:

    return save_figure(fig, out)


def plot_rollouts(out: Path, true_targets: np.ndarray, predictions: dict[str, np.ndarray], title: str) -> Path:
    """Overlay of true and predicted paths on a few windows: one panel per window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    true = window_paths(true_targets)  # (W, H+1, 2)
    paths = {k: window_paths(v) for k, v in predictions.items()}
    w = len(true)
    fig, axes = plt.subplots(1, w, figsize=(3.2 * w, 3.4), dpi=110, squeeze=False)
    styles = ["-", "--", ":", "-."]
    for i, ax in enumerate(axes[0]):
        ax.plot(true[i, :, 0], true[i, :, 1], "k-", lw=2.5, label="true")
        for j, (name, p) in enumerate(paths.items()):
            ax.plot(p[i, :, 0], p[i, :, 1], styles[j % len(styles)], lw=1.6, label=name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        if i == 0:
            ax.set_ylabel("y (m)")
        ax.set_title(f"window {i + 1}", fontsize=9)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, out)


def plot_ablations(out: Path, rows: list[dict]) -> Path:
    """Table III as MSE relative to CAR: ours (with the seed range) beside the paper's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    car = rows[0]
    labels = [r["label"].replace("CAR (proposed)", "CAR") for r in rows]
    ours = np.array([r["mse"] / car["mse"] for r in rows])
    lo = np.array([r["seed_min"] / car["mse"] for r in rows])
    hi = np.array([r["seed_max"] / car["mse"] for r in rows])
    paper = np.array([r["paper_mse"] / car["paper_mse"] if r["paper_mse"] else np.nan for r in rows])
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    ax.bar(x - 0.2, ours, 0.4, yerr=[ours - lo, hi - ours], capsize=3, label="ours (kinofleet simulator)")
    ax.bar(x + 0.2, paper, 0.4, label="paper", color="lightgray", edgecolor="black")
    ax.axhline(1.0, color="black", lw=0.8)
    ax.set_xticks(x, labels)
    ax.set_ylabel("rollout MSE relative to CAR")
    ax.set_title(f"Table III — adaptation ablations on {car['vehicle']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out)


def write_figures(root: Path, profile, cells: dict, identification: dict, tables: dict) -> list[Path]:
    """Every figure of the run into ``root/figures``; returns their paths (``identification``: seed 0's,
    whose models the figures show)."""

    figs = root / "figures"
    kb = KnowledgeBase.open(root / "stages" / "kb")
    new = FleetDataset.open(root / "stages" / "new")
    out: list[Path] = []
    for v in profile.tables.get("I", profile.new_vehicles[:1]):
        trans = new.first_transitions(v, profile.new.adapt_trajectories)
        z = kb.embedder.embed(trans, new.vehicle(v).spec.configuration)
        res = identification[v]["conditional"]
        result = NeighborResult(
            neighbors=[_nb(n) for n in res["neighbors"]], threshold=res["threshold"], pca_dim=res["pca_dim"],
            out_of_distribution=res["out_of_distribution"], distances=res["distances"], mode=res["mode"], vehicle=v,
        )  # fmt: skip
        mode = res["mode"] if res["mode"] in ("conditional", "unconditional", "simple") else "conditional"
        out.append(plot_latent(kb, figs / f"latent-{v}.png", mode=mode, new_z=z, result=result, new_name=v))
    for v in profile.tables.get("I", ()):
        car, scratch = cells.get(f"car@{v}#s0"), cells.get(f"scratch@{v}#s0")
        own = {f"neighbor-{n['name']}" for n in identification[v]["conditional"]["neighbors"]}  # seed 0's, as CAR's
        nbrs = [r for r in tables["I"] if r["vehicle"] == v and r["method"] in own]
        if car is None or scratch is None:
            continue
        test = test_trajectories(new, v, {"scratch_trajectories": profile.new.scratch_trajectories,
                                           "test_trajectories": profile.new.test_trajectories})  # fmt: skip
        w = make_windows(test, profile.horizon, profile.stride, profile.min_start)
        pick = np.linspace(0, len(w) - 1, 4).round().astype(int)
        s0, acts = w.state0[pick], w.actions[pick]
        models = {"CAR": car["model"], "From Scratch": scratch["model"]}
        if nbrs:
            best = min(nbrs, key=lambda r: r["mse"])
            name = best["method"].removeprefix("neighbor-")
            models = {
                "CAR": car["model"],
                f"neighbour {name}": str(kb.model_dir(name)),
                "From Scratch": scratch["model"],
            }
        preds = {label: rollout_predictions(load_model(path)[0], s0, acts) for label, path in models.items()}
        title = f"{v}: predicted vs true paths over {profile.horizon} steps (test windows)"
        out.append(plot_rollouts(figs / f"rollouts-{v}.png", w.targets[pick], preds, title))
    if "III" in tables:
        v = tables["III"][0]["vehicle"]
        out.append(plot_ablations(figs / "table3-ablations.png", [r for r in tables["III"] if r["vehicle"] == v]))
    return out


def _nb(n: dict):

    return Neighbor(n["name"], n["distance"], n["weight"])
