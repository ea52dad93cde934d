"""The Python API: the few functions a notebook needs, each a thin call into the library (docs/python-api.md).

``import kinofleet as kf`` exposes these names lazily (:mod:`kinofleet`); this module imports
torch and mujoco (pyarrow once a dataset is read). Every function takes keyword arguments after
its first ones, accepts paths as ``str`` or :class:`~pathlib.Path` (or the opened object where
one exists: a :class:`FleetDataset`, a :class:`KnowledgeBase`), never prints, and raises a
one-line :class:`KinofleetError` on bad input — the same calls and checks as the ``kinofleet``
command of the same name (:mod:`kinofleet.cli`).

    >>> import kinofleet as kf                                                        # doctest: +SKIP
    >>> kb = kf.build_kb("fleet", "kb")                                               # doctest: +SKIP
    >>> kf.adapt_vehicle(kb, "new", "mycar-model", vehicle="mycar")                   # doctest: +SKIP
    >>> kf.evaluate("mycar-model", "new", vehicle="mycar-test").score.rollout_mse     # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kinofleet import methods
from kinofleet.adapt.car import ablation_config
from kinofleet.adapt.car_adaptation import DEFAULT_BATCH, DEFAULT_STEPS, AdaptationConfig
from kinofleet.backends import check_backend
from kinofleet.control.drive import DriveConfig, DriveResult, write_drive
from kinofleet.control.drive import drive as drive_loop
from kinofleet.control.mppi import MPPIConfig
from kinofleet.control.onnx_export import OnnxPredictor, Sidecar
from kinofleet.control.onnx_export import export_onnx as export_graph
from kinofleet.control.paths import make_path
from kinofleet.data.dataset import FleetDataset, add_vehicles, check_new_names, simulated_vehicles
from kinofleet.data.vehicle import VehicleSpec, fleet_specs, parse_vehicle_arg
from kinofleet.errors import KinofleetError
from kinofleet.fleet import ood
from kinofleet.fleet.evaluate import FolderScore, evaluate_folder
from kinofleet.fleet.knowledge_base import KnowledgeBase, build_knowledge_base
from kinofleet.fleet.neighbors import Neighbor, NeighborResult, identify
from kinofleet.fleet.vehicle_models import TrainConfig, train_fleet_models
from kinofleet.methods import Adapted, NewVehicle, car, check_model_out, kinodynamics
from kinofleet.methods import kinofleet as kinofleet_method
from kinofleet.models.folders import Loaded, load_folder
from kinofleet.models.predictors import History, Predictor, lift_to_world, model_rate_hz, predictor_for
from kinofleet.sim.simulator import check_simulation_args, simulate_fleet

__all__ = [
    "KinofleetError", "NeighborReport", "Rollout", "VehicleSpec", "adapt_vehicle", "build_kb", "drive", "evaluate",
    "export_onnx", "load_model", "neighbors", "open_fleet", "open_kb", "rollout", "simulate", "train",
]  # fmt: skip

PathLike = str | Path
DatasetLike = str | Path | FleetDataset
KBLike = str | Path | KnowledgeBase
ModelLike = str | Path | Loaded | Predictor  # a model folder, an exported FILE.onnx, or a loaded model
ADAPT_METHODS = {"kinofleet": "kinofleet", "car": "car", "paper": "car"}  # "paper": the CLI's name of CAR


# --- opening what is on disk ---------------------------------------------------------------------
def _dataset(data: DatasetLike) -> FleetDataset:
    return data if isinstance(data, FleetDataset) else FleetDataset.open(data)


def _root(data: DatasetLike | KBLike) -> Path:
    return Path(data.root) if isinstance(data, FleetDataset | KnowledgeBase) else Path(data)


def _kb(kb: KBLike) -> KnowledgeBase:
    return kb if isinstance(kb, KnowledgeBase) else KnowledgeBase.open(kb)


def _positive(value: int, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise KinofleetError(f"{name}: expected a positive count, got {value!r}")


def open_fleet(path: PathLike) -> FleetDataset:
    """Open a fleet dataset folder (docs/data-format.md): ``.names``, ``.vehicle(name)``,
    ``.transitions(name, extended=...)``, ``.trajectories(name)``, ``.summary(name)``, ``.metric_scales``."""
    return FleetDataset.open(path)


def open_kb(path: PathLike) -> KnowledgeBase:
    """Open a knowledge base folder made by :func:`build_kb` (docs/knowledge-base.md; paper §III-B, §III-C)."""
    return KnowledgeBase.open(path)


def load_model(path: PathLike) -> Loaded:
    """Load any model folder kinofleet writes, whatever the method (by its ``config.json`` format, docs/data-format.md).

    Returns ``Loaded(model, meta, history)``: the model (callable as ``model(state (B, S), action
    (B, A)) -> target (B, 6)`` in physical units, or history-conditioned), its ``config.json`` and the
    transitions of history it needs before a window (0 for all but AnyCar and history MLPs).
    """
    return load_folder(path)


# --- data ----------------------------------------------------------------------------------------
def simulate(
    out: PathLike,
    *,
    vehicles: Sequence[VehicleSpec | str] = (),
    fleet: PathLike | None = None,
    trajectories: int = 10,
    duration: float = 20.0,
    seed: int = 0,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> FleetDataset:
    """Simulate vehicles in MuJoCo with the exploration driver and write (or append to) the fleet dataset ``out``
    (paper §IV-A, docs/protocol.md §2; ``kinofleet simulate``).

    ``vehicles``: :class:`VehicleSpec` objects or the CLI's ``"NAME=ALPHA_M,MU_F,ALPHA_S"`` /
    ``"NAME=EMBODIMENT[:ALPHA_M,MU_F,ALPHA_S]"`` strings; ``fleet``: a named fleet (``paper-train``,
    ``paper-new``, ``physical-train``, ``physical-new``) or a fleet YAML file, added after them.
    ``trajectories`` per vehicle of ``duration`` logged seconds; ``workers`` processes (default: all
    cores, at most one per trajectory; 1 runs in this process); ``backend`` ``"local"`` or ``"ray"``
    (at ``address``); ``progress(n)`` after every ``n`` finished trajectories. Returns the dataset.
    """
    specs = [v if isinstance(v, VehicleSpec) else parse_vehicle_arg(v) for v in vehicles]
    if fleet is not None:
        specs += fleet_specs(fleet, option="fleet")
    if not specs:
        raise KinofleetError("no vehicles: give vehicles=['NAME=ALPHA_M,MU_F,ALPHA_S', ...] or fleet=")
    n_workers = check_simulation_args(trajectories, duration, workers)
    check_new_names(out, [s.name for s in specs])
    # local: no more processes than trajectories; ray: None = every CPU of the cluster
    n_workers = workers if backend == "ray" else min(n_workers, len(specs) * trajectories)
    results = simulate_fleet(
        specs, trajectories, seed=seed, duration=duration, workers=n_workers, backend=backend, address=address,
        progress=progress,
    )  # fmt: skip
    return add_vehicles(out, simulated_vehicles(results, seed=seed, duration=duration))


# --- knowledge base and neighbours ---------------------------------------------------------------
def build_kb(
    fleet: DatasetLike,
    out: PathLike,
    *,
    profile: str = "quick",
    seed: int = 0,
    max_iters: int | None = None,
    encoder: str = "conditional",
    models: bool = True,
    model_steps: int | None = None,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: Callable[[dict], None] | None = None,
) -> KnowledgeBase:
    """Train the mobility encoder on a training fleet (and one kinodynamics model per vehicle) into a new
    knowledge base folder ``out`` (paper §III-B, §IV-B; ``kinofleet build-kb``).

    ``profile``: the encoder budget (``quick``, ``paper`` or ``paper-gpu``), ``max_iters`` a cap on
    its iterations; ``encoder``: ``conditional`` (AdaLN on the configuration, the paper's) or
    ``simple``. ``models``: also train the per-vehicle models that CAR warm-starts from and the
    out-of-distribution rule needs, ``model_steps`` each (default: the trainer's), on ``workers``
    processes of ``backend``. ``progress(record)`` hears every encoder iteration. Returns the
    knowledge base.
    """
    check_backend(backend, workers=workers, address=address)
    if model_steps is not None:
        _positive(model_steps, "model_steps")

    def train_models(ds: FleetDataset, tmp: Path) -> None:
        train_fleet_models(
            ds, tmp / "models", seed=seed, steps=model_steps, workers=workers, backend=backend, address=address
        )

    return build_knowledge_base(
        _root(fleet), out, profile=profile, seed=seed, max_iters=max_iters, variant=encoder, progress=progress,
        extra_stage=train_models if models else None,
    )  # fmt: skip


@dataclass(frozen=True)
class NeighborReport:
    """A new vehicle's mobility neighbours (:class:`NeighborResult`: distances to every training
    centroid, the threshold, the chosen neighbours and their weights) and the out-of-distribution
    :class:`~kinofleet.fleet.ood.Verdict` with its evidence."""

    vehicle: str
    result: NeighborResult
    verdict: ood.Verdict

    @property
    def neighbors(self) -> list[Neighbor]:
        """The chosen neighbours (``name``, ``distance``, ``weight``), highest weight first, weights summing to 1."""
        return self.result.neighbors

    @property
    def out_of_distribution(self) -> bool:
        return self.verdict.out_of_distribution

    def to_json(self) -> dict:
        """What ``kinofleet neighbors --json`` prints."""
        return {
            **self.result.to_json(),
            "out_of_distribution": self.verdict.out_of_distribution,
            "verdict": self.verdict.to_json(),
        }


def neighbors(
    kb: KBLike,
    new: DatasetLike,
    *,
    vehicle: str | None = None,
    trajectories: int = 3,
    unconditional: bool = False,
    ood_rule: str = ood.DEFAULT_RULE,
) -> NeighborReport:
    """Mobility neighbours of a new vehicle from its first ``trajectories`` trajectories, and the
    out-of-distribution verdict (paper §III-C, docs/protocol.md §5; ``kinofleet neighbors``).

    ``vehicle``: the new vehicle in ``new`` (default: its only one); ``unconditional``: embed without
    its configuration; ``ood_rule``: ``calibrated`` (the default: the fleet's models must predict
    the new trajectories, and a known configuration must lie near the fleet's) or ``paper`` (the
    paper's latent-distance test). Warnings (e.g. a configuration outside the encoder's ranges) are
    in ``report.result.warnings``.
    """
    if ood_rule not in ood.RULES:
        raise KinofleetError(f"ood_rule {ood_rule!r}: expected one of {', '.join(ood.RULES)}")
    _positive(trajectories, "trajectories")
    kb, ds = _kb(kb), _dataset(new)
    entry = ds.resolve_vehicle(vehicle)
    trans = ds.first_transitions(entry.name, trajectories)
    res = identify(kb, trans, entry.spec.configuration, unconditional, vehicle=entry.name)
    config = None if unconditional else entry.spec.configuration
    verdict = ood.judge(kb, res, ood_rule, lambda e: ds.first_transitions(entry.name, trajectories, e), config)
    return NeighborReport(entry.name, res, verdict)


# --- models of a new vehicle ---------------------------------------------------------------------
def adapt_vehicle(
    kb: KBLike,
    new: DatasetLike,
    out: PathLike,
    *,
    method: str = "kinofleet",
    vehicle: str | None = None,
    trajectories: int = 3,
    steps: int | None = None,
    batch: int | None = None,
    force: bool = False,
    strict: bool = False,
    ood_rule: str = ood.DEFAULT_RULE,
    estimate: bool = True,
    seed: int = 0,
    threads: int = 1,
    pretrained: PathLike | None = None,
    without: Sequence[str] = (),
    cold_start: bool = False,
    unconditional: bool = False,
    new_weight: float = 0.0,
    extended: bool | None = None,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Adapted:
    """Adapt a model to a new vehicle from its first ``trajectories`` trajectories, saved to the new
    folder ``out`` (``kinofleet adapt``; docs/adaptation.md).

    ``method``: ``"kinofleet"`` (the default, beyond the paper: the knowledge base's fleet-wide MLP
    conditioned on the vehicle, fine-tuned on the new trajectories while rehearsing its mobility
    neighbours' data; its fleet models come from ``pretrained``, default ``KB/kinofleet``, pretrained
    there on first use) or ``"car"`` (the paper's CAR, paper §III-D: mobility neighbours, weighted
    aggregation, weighted loss, gradient regulation; ``"paper"`` is the same). ``steps`` and ``batch``
    default to the method's decided values. A vehicle the ``ood_rule`` finds out of distribution:
    kinofleet's method writes the most accurate of the fine-tuned fleet model, a bicycle model fitted
    without the fleet and a plain MLP from scratch, by held-out estimate, and tells ``warn`` (``force``:
    the fleet model regardless; ``strict``: refused, :class:`~kinofleet.fleet.ood.OutOfDistributionError`);
    CAR refuses it unless ``force``. ``estimate`` records the model's held-out error estimate (one more
    adaptation per trajectory; kinofleet's method estimates an out-of-distribution vehicle's anyway).
    ``threads`` (kinofleet's method): the model and its estimate's folds split over that many threads
    (the same model on any count; ``kinofleet adapt`` uses 2).

    CAR only: ``without`` ablates components (any of ``"MN"``, ``"WD"``, ``"WL"``, ``"GR"``, paper
    Table III), ``cold_start`` starts from a new model instead of the top neighbour's,
    ``unconditional`` ignores the configuration, ``new_weight`` (0-0.9) also trains on the new
    trajectories (beyond the paper), ``extended`` the state kind of a cold start (None: the
    knowledge base models'). ``progress(k)`` after k steps; ``warn(message)`` hears warnings and that
    pretraining started (pass ``print`` to see them). Returns ``Adapted(model, record, summary)``.
    """
    key = ADAPT_METHODS.get(method)
    if key is None:
        raise KinofleetError(f"method {method!r}: expected kinofleet or car")
    if ood_rule not in ood.RULES:
        raise KinofleetError(f"ood_rule {ood_rule!r}: expected one of {', '.join(ood.RULES)}")
    _positive(trajectories, "trajectories")
    for name, value in (("steps", steps), ("batch", batch)):
        if value is not None:
            _positive(value, name)
    out = Path(out)
    if key == "kinofleet":
        car_only = {"without": bool(without), "cold_start": cold_start, "unconditional": unconditional,
                    "new_weight": new_weight != 0.0, "extended": extended is not None}  # fmt: skip
        given = [k for k, on in car_only.items() if on]
        if given:
            raise KinofleetError(f"{', '.join(given)}: options of the paper's CAR; pass method='car'")
        base = kinofleet_method.Settings().config
        config = replace(
            base, steps=base.steps if steps is None else steps, batch_size=base.batch_size if batch is None else batch
        )
        settings: Any = kinofleet_method.Settings(
            config=config, force=force, strict=strict, ood_rule=ood_rule, estimate=estimate, threads=threads
        )
    else:
        if pretrained is not None or strict or threads != 1:
            what = "pretrained" if pretrained is not None else "strict" if strict else "threads"
            raise KinofleetError(f"{what}: an option of kinofleet's method (CAR refuses out of distribution already)")
        if not 0.0 <= new_weight <= 0.9:
            raise KinofleetError(f"new_weight: expected a share between 0 and 0.9, got {new_weight}")
        config = AdaptationConfig(
            steps=DEFAULT_STEPS if steps is None else steps, batch_size=DEFAULT_BATCH if batch is None else batch,
            warm_start=not cold_start, new_data_weight=new_weight,
        )  # fmt: skip
        with_mn = True
        for component in without:
            config, keep = ablation_config(config, component)
            with_mn = with_mn and keep
        settings = car.Settings(
            config=config, mobility_neighbors=with_mn, unconditional=unconditional, force=force, ood_rule=ood_rule,
            extended=extended, estimate=estimate,
        )  # fmt: skip
    check_model_out(out)
    ds = _dataset(new)
    entry = ds.resolve_vehicle(vehicle)
    if trajectories > entry.trajectories:  # before opening the knowledge base: the cheap check first
        ds.first_transitions(entry.name, trajectories)
    target = NewVehicle(
        ds, entry.name, trajectories, kb=_kb(kb), pretrained=None if pretrained is None else Path(pretrained)
    )
    return methods.get(key).adapt(target, out, seed=seed, settings=settings, progress=progress, warn=warn)


def train(
    fleet: DatasetLike,
    vehicle: str,
    out: PathLike,
    *,
    trajectories: int | None = None,
    steps: int = TrainConfig.steps,
    batch: int = TrainConfig.batch_size,
    extended: bool = False,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> Adapted:
    """Train the paper's kinodynamics MLP on one vehicle's own first ``trajectories`` trajectories
    (default: all; 10 % held out for early stopping) into the new folder ``out``: the From Scratch
    baseline (paper §IV-C, §V; ``kinofleet train``). ``extended``: the extended state (adds the
    lateral velocity, docs/protocol.md §3). Returns ``Adapted(model, record, summary)``.
    """
    _positive(steps, "steps")
    _positive(batch, "batch")
    if trajectories is not None:
        _positive(trajectories, "trajectories")
    out = Path(out)
    check_model_out(out)
    ds = _dataset(fleet)
    entry = ds.vehicle(vehicle)
    n = entry.trajectories if trajectories is None else trajectories
    settings = kinodynamics.Settings(config=TrainConfig(steps=steps, batch_size=batch), extended=extended)
    return methods.get("kinodynamics").adapt(
        NewVehicle(ds, entry.name, n), out, seed=seed, settings=settings, progress=progress
    )


# --- using a model -------------------------------------------------------------------------------
def evaluate(
    model: PathLike,
    test: DatasetLike,
    *,
    vehicle: str | None = None,
    scales: DatasetLike | KBLike | None = None,
    min_start: int | None = None,
) -> FolderScore:
    """Score a model folder on every 16-step window of a vehicle's test trajectories: rollout MSE in
    fleet-standardised units and the position error at the horizon (paper §V, docs/protocol.md §8;
    ``kinofleet evaluate``).

    ``vehicle``: the one to score (default: the dataset's only one, or the model's); ``scales``: a
    fleet dataset or knowledge base whose metric scales to use (default: those recorded in the
    model); ``min_start``: score windows from this transition on (default: the model's history).
    Returns a :class:`~kinofleet.fleet.evaluate.FolderScore` (``.score.rollout_mse``,
    ``.score.horizon_position_error_m``, ``.to_json(model, test)``).
    """
    return evaluate_folder(
        Path(model), _root(test), vehicle=vehicle, scales=None if scales is None else _root(scales),
        min_start=min_start,
    )  # fmt: skip


def _predictor(model: ModelLike) -> tuple[Predictor, float, dict]:
    """``(predictor, rate in Hz, source)`` of a model folder, an exported ``.onnx`` file, a loaded model or a predictor."""
    if isinstance(model, Predictor):
        rate = model.sidecar.rate_hz if isinstance(model, OnnxPredictor) else model_rate_hz({}, "predictor")
        return model, rate, {"predictor": type(model).__name__}
    if isinstance(model, Loaded):
        pred = predictor_for(model.model, model.history, model.meta)
        return pred, model_rate_hz(model.meta, "loaded model"), {"model_class": type(model.model).__name__}
    path = Path(model)
    if path.suffix == ".onnx":
        pred = OnnxPredictor.open(path)
        return pred, pred.sidecar.rate_hz, pred.sidecar.source
    m, meta, history = load_folder(path)
    return (
        predictor_for(m, history, meta),
        model_rate_hz(meta, str(path / "config.json")),
        {"model_dir": str(path.resolve())},
    )


@dataclass(frozen=True)
class Rollout:
    """A model's open-loop prediction: ``targets`` (N, T, 6) — per step ``dx, dy, dz`` (m, in the
    gravity-aligned frame at that step), ``droll, dpitch, dyaw`` (rad) — and ``poses`` (N, T, 3),
    world ``x, y, yaw`` after each step from the start pose (without the leading N for one sequence)."""

    targets: np.ndarray
    poses: np.ndarray


def rollout(
    model: ModelLike,
    state0: Any,
    actions: Any,
    *,
    history: History | None = None,
    pose0: Any = None,
) -> Rollout:
    """Roll a model out autoregressively from ``state0`` under ``actions`` (paper §IV-C; docs/protocol.md §3:
    each predicted target becomes the next state, as in the metric).

    ``model``: a model folder, an exported ``FILE.onnx``, what :func:`load_model` returned, or a
    predictor. ``state0``: (S,) or (N, S) states (``roll, pitch, yaw rate, v`` and, for an extended
    model, ``v_lat``: ``Transitions.states`` rows); ``actions``: (T, 2) or (N, T, 2) ``steer_cmd,
    speed_cmd``. ``history``: the transitions before ``state0`` for a history-conditioned model
    (:class:`~kinofleet.models.predictors.History`). ``pose0``: the start pose ``x, y, yaw``
    (default: the origin heading along x). Returns a :class:`Rollout` in physical units.
    """
    pred, _, _ = _predictor(model)
    s0 = torch.as_tensor(np.asarray(state0, dtype=np.float64), dtype=torch.float32)
    acts = torch.as_tensor(np.asarray(actions, dtype=np.float64), dtype=torch.float32)
    single = s0.ndim == 1
    if single:
        s0, acts = s0[None], acts[None]
    if s0.ndim != 2 or s0.shape[1] != pred.state_dim:
        raise KinofleetError(f"state0: expected (N, {pred.state_dim}) or ({pred.state_dim},), got {tuple(s0.shape)}")
    if acts.ndim != 3 or acts.shape[0] != s0.shape[0] or acts.shape[2] != 2 or acts.shape[1] < 1:
        n = "" if single else f"{s0.shape[0]}, "
        raise KinofleetError(f"actions: expected ({n}T, 2) with T >= 1, got {tuple(np.shape(actions))}")
    if pred.max_steps is not None and acts.shape[1] > pred.max_steps:
        raise KinofleetError(f"actions: this model rolls out at most {pred.max_steps} steps, got {acts.shape[1]}")
    p0 = torch.zeros(3) if pose0 is None else torch.as_tensor(np.asarray(pose0, dtype=np.float64), dtype=torch.float32)
    with torch.no_grad():
        targets = pred.rollout(s0, acts, history)
        poses = lift_to_world(targets, p0)
    targets, poses = targets.double().numpy(), poses.double().numpy()
    return Rollout(targets[0], poses[0]) if single else Rollout(targets, poses)


def export_onnx(model: PathLike, out: PathLike, *, seed: int = 0) -> Sidecar:
    """Export a model folder of any method as a single-file ONNX graph ``out`` (``FILE.onnx``, the
    normalisation folded in) and its JSON sidecar ``FILE.json`` beside it, after checking
    onnxruntime against PyTorch within 1e-5 on random inputs (beyond the paper, docs/deployment.md;
    ``kinofleet export onnx``; needs ``pip install 'kinofleet[export]'``). Returns the sidecar
    (inputs, output, state kind, rate, the check's ``max_abs_error``).
    """
    return export_graph(model, out, seed=seed)


def drive(
    model: ModelLike,
    vehicle: VehicleSpec | str,
    *,
    path: str = "figure8",
    speed: float = 5.0,
    size: float = 6.0,
    samples: int = 1024,
    horizon: int = 16,
    seed: int = 0,
    max_time_s: float | None = None,
    out: PathLike | None = None,
    progress: Callable[[int], None] | None = None,
) -> DriveResult:
    """Drive a simulated vehicle along a reference path in closed loop with MPPI over the model (beyond
    the paper, docs/deployment.md; ``kinofleet drive``).

    ``model``: a model folder, an exported ``FILE.onnx``, or what :func:`load_model` returned;
    ``vehicle``: the simulated vehicle, a :class:`VehicleSpec` or ``"NAME=ALPHA_M,MU_F,ALPHA_S"``;
    ``path``: ``figure8``, ``oval`` or ``slalom`` of scale ``size`` m, at ``speed`` m/s; MPPI with
    ``samples`` sequences of ``horizon`` steps, seeded by ``seed``. The drive ends at a lap, a failure
    or the time limit (``max_time_s``, if sooner). ``out``: a folder to write ``tracking.csv``,
    ``summary.json`` and ``path.png`` into. Returns a :class:`~kinofleet.control.drive.DriveResult`:
    ``.log`` (one row per step, ``.column("cross_track")``) and ``.summary``.
    """
    spec = vehicle if isinstance(vehicle, VehicleSpec) else parse_vehicle_arg(vehicle)
    ref = make_path(path, size=size)
    pred, rate, source = _predictor(model)
    out = None if out is None else Path(out)
    if out is not None and out.exists() and not out.is_dir():
        raise KinofleetError(f"out {out}: is a file; give a folder")
    config = DriveConfig(
        speed=speed, max_time_s=max_time_s, mppi=MPPIConfig(samples=samples, horizon=horizon, seed=seed)
    )
    result = drive_loop(pred, spec, ref, config, dt=1.0 / rate, progress=progress)
    if out is not None:
        write_drive(result, out, {"model": source, "vehicle": spec.to_json(), "title": spec.name})
    return result
