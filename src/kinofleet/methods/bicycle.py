"""Dynamic bicycle baseline: a planar single-track model fitted to the new vehicle's few trajectories.

The practitioner's physics baseline (docs/protocol.md §12): no fleet, no learning, a handful of
physical parameters identified by least squares on the 16-step rollout error in the metric's own
standardised units (:mod:`kinofleet.baselines.bicycle_fit`), on the extended state by default (each
window starts from the logged ``v_lat``). Why: docs/decisions.md, 'Bicycle baseline (issue 13)'.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinofleet.baselines.bicycle_fit import fit_bicycle
from kinofleet.data.dataset import FleetDataset
from kinofleet.fleet.envelope import fleet_envelope
from kinofleet.fleet.estimate import k_fold
from kinofleet.methods.base import Adapted, CellInputs, NewVehicle
from kinofleet.models.bicycle import FORMAT

name = "bicycle"
formats = (FORMAT,)
pretraining = None


@dataclass(frozen=True)
class Settings:
    extended: bool = True  # fit (and score) on the extended state: the model's v_lat starts from the log
    metric_scales: tuple[float, ...] | None = None  # (6,) units of the fit; None: the new dataset's own
    metric_scales_source: str | None = None  # where they came from (recorded in the folder)
    estimate: bool = False  # record a held-out error estimate (k-fold by trajectory: up to 3 more fits; `fit` sets it)
    fleet: Path | None = None  # the fleet dataset of the given metric_scales: the estimate's coverage is of its driving


def adapt(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    settings: Settings | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Fit the bicycle model to ``new``'s first trajectories; saved to ``out_dir`` (one config.json).

    With ``settings.estimate`` (and two trajectories or more), the record's ``estimate`` is the
    held-out error estimate (:func:`kinofleet.fleet.estimate.k_fold`: the same fit, same seed, on the
    other trajectories) in the fit's metric scales, with the coverage of the driving envelope of
    their fleet: ``settings.fleet``, or the new dataset when its own scales are used (else none).
    """
    s = settings or Settings()
    if s.metric_scales is None:
        scales, source = new.dataset.metric_scales, str(Path(new.dataset.root))
    else:
        scales, source = np.asarray(s.metric_scales, dtype=np.float64), s.metric_scales_source or "given"
    trajs = new.transitions(s.extended)
    fit = fit_bicycle(trajs, scales, seed=seed)
    fit.model.metric_scales = np.asarray(scales, dtype=np.float64)
    record = {**fit.record, "metric_scales_source": source, "data": new.provenance()}
    if s.estimate and len(trajs) >= 2:
        fleet = new.dataset if s.metric_scales is None else None if s.fleet is None else FleetDataset.open(s.fleet)
        est = k_fold(
            lambda idx: fit_bicycle([trajs[i] for i in idx], scales, seed=seed).model, trajs, scales,
            fleet_envelope=None if fleet is None else fleet_envelope(fleet),
            reach=trajs if s.extended else new.transitions(extended=True),
        )  # fmt: skip
        record["estimate"] = est.to_json()
    fit.model.save(out_dir, record=record)
    if progress is not None:
        progress(1)
    r = fit.record
    summary = {"fit": {**r["fit"], **{k: r[k] for k in ("fit_mse_5d", "nfev", "wall_s", "cpu_s")}}}
    return Adapted(fit.model, record, summary)


def cell(vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Settings]:
    """A reproduce ``bicycle`` cell: fitted on ``trajectories`` trajectories in the knowledge base's scales."""
    scales = tuple(float(x) for x in inputs.kb.metric_scales)
    return NewVehicle(inputs.new, vehicle, params["trajectories"]), Settings(
        metric_scales=scales, metric_scales_source="the knowledge base's training fleet"
    )
