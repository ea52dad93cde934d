"""Scoring a saved model folder of any method on a test dataset (``kinofleet evaluate``,
docs/protocol.md §8; the metric itself is :mod:`kinofleet.models.scoring`).

A folder is loaded by its format (:func:`kinofleet.models.folders.load_folder`) and scored by
:func:`evaluate_folder`, which picks the test vehicle and the metric scales. The scoring names
(:func:`evaluate_model`, :class:`RolloutScore`, ...) are re-exported here for convenience.

    >>> fs = evaluate_folder("models/car-new2", "new-test")                  # doctest: +SKIP
    >>> fs.score.rollout_mse, fs.score.horizon_position_error_m               # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import TARGET_NAMES, make_windows, read_metric_scales
from kinofleet.errors import KinofleetError
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.models import spread
from kinofleet.models.folders import load_folder
from kinofleet.models.scoring import (  # noqa: F401 (re-exported)
    DZ,
    FIVE_DIMS,
    RolloutScore,
    evaluate_model,
    evaluate_windows,
    horizon_positions,
    rollout_predictions,
    score_predictions,
)


# --- scoring a saved model folder on a test dataset (``kinofleet evaluate``) ---------------------
@dataclass(frozen=True)
class FolderScore:
    """A model folder's score on one vehicle of a test dataset, and what it was scored with."""

    score: RolloutScore
    vehicle: str
    trajectories: int
    extended: bool
    method: str
    min_start: int
    metric_scales: np.ndarray  # (6,)
    metric_scales_source: str
    estimate: dict | None = None  # the model's recorded error estimate (kinofleet.fleet.estimate), if any
    spread: dict | None = None  # how well its predictive spread covers the test positions (kinofleet.models.spread)

    def to_json(self, model_dir, test_dir) -> dict:
        return {
            "model": str(model_dir),
            "test_dir": str(test_dir),
            "vehicle": self.vehicle,
            "trajectories": self.trajectories,
            "state_kind": "extended" if self.extended else "paper",
            "method": self.method,
            "min_start": self.min_start,
            **self.score.to_json(),
            "metric_scales": {k: float(v) for k, v in zip(TARGET_NAMES, self.metric_scales)},
            "metric_scales_source": self.metric_scales_source,
            "estimate": self.estimate,
            "spread": self.spread,
        }


def resolve_test_vehicle(ds: FleetDataset, vehicle: str | None, meta: dict) -> str:
    """The vehicle to score: ``vehicle``, else the dataset's only one, else the one the model was made for."""
    if vehicle is not None:
        return ds.vehicle(vehicle).name
    if len(ds.names) == 1:
        return ds.names[0]
    recorded = (meta.get("vehicle") or {}).get("name")
    if recorded in ds.names:
        return recorded
    raise KinofleetError(
        f"{ds.root / 'fleet.json'}: holds {len(ds.names)} vehicles ({', '.join(ds.names)}); pass --vehicle NAME"
    )


def metric_scales_of(path: Path) -> np.ndarray:
    """Metric scales (6,) of a fleet dataset or a knowledge base folder."""
    if (path / "manifest.json").is_file():
        return KnowledgeBase.open(path).metric_scales
    return FleetDataset.open(path).metric_scales


def choose_metric_scales(model_dir: Path, meta: dict, test: FleetDataset, scales: Path | None):
    """``(scales (6,), where from)``: ``scales``' folder, else those recorded in the model, else the test fleet's."""
    if scales is not None:
        return metric_scales_of(scales), str(scales)
    if meta.get("metric_scales"):
        found = read_metric_scales(meta["metric_scales"], str(model_dir / "config.json"))
        return found, f"recorded in the model ({meta.get('metric_scales_source', 'its training fleet')})"
    return test.metric_scales, str(test.root)


def evaluate_folder(
    model_dir: Path, test_dir: Path, *, vehicle: str | None = None, scales: Path | None = None,
    min_start: int | None = None,
) -> FolderScore:  # fmt: skip
    """Score a saved model folder on every 16-step window of a vehicle's test trajectories in ``test_dir``.

    ``min_start`` defaults to the history the model needs and may not be less; ``scales`` is a fleet
    dataset or knowledge base whose metric scales to use (default: recorded in the model, else the
    test fleet's).
    """
    model, meta, history = load_folder(model_dir)
    if min_start is None:
        min_start = history
    elif min_start < 0:
        raise KinofleetError(f"--min-start: expected a count >= 0, got {min_start}")
    elif min_start < history:
        raise KinofleetError(
            f"--min-start {min_start}: {model_dir} is history-conditioned and needs {history} transitions before a window"
        )
    ds = FleetDataset.open(test_dir)
    name = resolve_test_vehicle(ds, vehicle, meta)
    metric_scales, source = choose_metric_scales(model_dir, meta, ds, scales)
    trajs = ds.transitions(name, extended=model.config.extended)
    try:
        score = evaluate_model(model, trajs, metric_scales, min_start=min_start)
    except KinofleetError as e:  # e.g. test trajectories too short for one window
        raise KinofleetError(f"{test_dir}: vehicle {name!r}: {e}") from None
    return FolderScore(
        score, name, len(trajs), model.config.extended, meta.get("method", "kinodynamics"), min_start,
        metric_scales, source, meta.get("estimate"), spread_calibration(model_dir, trajs, min_start=min_start, model=model),
    )  # fmt: skip


def spread_calibration(
    model_dir: Path, trajectories, *, horizon: int = 16, stride: int = 1, min_start: int = 0, model=None
):  # fmt: skip
    """The calibration (:func:`kinofleet.models.spread.calibration`) of a folder's predictive spread on
    the windows of ``trajectories`` (its model's state kind), or None when the folder records none
    (or one shorter than ``horizon``); ``model``: the folder's model, if already loaded."""
    sm = spread.load_spread(model_dir, model)
    if sm is None or horizon > sm.horizon:  # no spread, or none that far ahead
        return None
    w = make_windows(list(trajectories), horizon, stride, min_start)
    mean, std = spread.predict(sm.model, sm.members, sm.tables, w.state0, w.actions)
    return {**spread.calibration(mean, std, w.targets), "rule": sm.tables.rule, "members": sm.tables.members}
