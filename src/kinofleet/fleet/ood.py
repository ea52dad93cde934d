"""The out-of-distribution verdict: may the fleet be trusted for a new vehicle? (paper §III-C,
docs/protocol.md §5; the calibrated rule is beyond the paper).

Two rules, each giving a :class:`Verdict` (rule, statistic, threshold, verdict, evidence):

- ``paper`` — the paper's latent test: out of distribution when no training centroid lies within
  ``eps = mean + 2·std`` of the inter-centroid cosine distances (:mod:`kinofleet.fleet.neighbors`).
  Statistic: the cosine distance to the nearest centroid.
- ``calibrated`` (the default) — up to three tests, each calibrated on the training fleet by
  leave-one-vehicle-out (each training vehicle ``j`` in turn plays the new vehicle against the
  rest, with groups of :data:`GROUP` of its trajectories — any of them, its own model is never
  used — up to :data:`MAX_GROUPS`, the worst group counting) with the threshold ``MARGIN ×`` the
  largest value any training vehicle reaches; the vehicle is out of distribution when any test
  exceeds its threshold:

  1. *prediction* — the fleet's own kinodynamics models (the knowledge base's one model per
     vehicle) predict the new vehicle's few trajectories. For each fleet model ``i``,
     ``r_i = L_i(new) / L_i(own)``: its 16-step rollouts' fraction of variance unexplained (per
     target dimension, ``dz`` left out, :func:`rollout_loss`) on the new trajectories over the
     same on held-out trajectories of its own vehicle.
     Statistic: ``r = min_i r_i``, how much worse than at home the best-fitting fleet model does;
  2. *disagreement* (with at least three fleet models) — how much the fleet's models disagree
     about the new trajectories, relative to how much the vehicle moves: per lateral dimension
     ``d`` in :data:`DISAGREEMENT_DIMS` (``dy, dyaw``), the variance across the models of their
     16-step rollout predictions (mean over windows and steps) over the variance of the true
     targets, each dimension with its own threshold. Needs no home loss and no configuration; it
     flags a vehicle whose lateral motion the fleet's knowledge does not pin down (a heavy,
     low-grip one turns and slips far less than any training vehicle under the same driving
     while the models' disagreement stays about the same). ``dx`` is left out: its variance is
     mostly that of the commanded speed, so the ratio measured the driving rather than the
     vehicle (docs/decisions.md);
  3. *configuration* (only when the new vehicle's configuration is known) — how far it lies
     beyond the range of the training vehicles' configurations, per parameter in units of the
     encoder's range for it (``CONFIG_RANGES``), the largest over parameters (0 inside the range).

The calibration needs the fleet dataset once; it is cached beside the knowledge base
(``KB_DIR/ood.json``, with the fleet fingerprint, written atomically). Why two rules, why this
default and its margin: docs/decisions.md, 'Out of distribution (issue 14)', 'Fleet modules:
notes moved from their docstrings (issue 21)' and the disagreement test's entry (issue 22); the
measured false alarms and misses: docs/results/ood-study/.

    >>> v = calibrated_verdict(kb, lambda extended: new.first_transitions("new2", 3, extended))  # doctest: +SKIP
    >>> v.out_of_distribution, v.statistic, v.threshold                                          # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import atomic_write_json
from kinofleet.data.transitions import TARGET_NAMES, Transitions, make_windows
from kinofleet.data.vehicle import CONFIG_FIELDS, CONFIG_RANGES
from kinofleet.errors import KinofleetError
from kinofleet.fleet.config import DEFAULT_RULE, RULES  # noqa: F401  (re-exported)
from kinofleet.fleet.neighbors import NeighborResult
from kinofleet.models.kinodynamics import load_model
from kinofleet.models.scoring import rollout_predictions

MARGIN = 1.5  # threshold = MARGIN x the worst leave-one-vehicle-out value (docs/decisions.md: measured)
MIN_CONFIG_EXCESS = 0.05  # floor of the configuration threshold (5 % of a parameter's range)
GROUP = 3  # trajectories per leave-one-out group: the few trajectories `adapt` uses by default
MAX_GROUPS = 3  # groups per training vehicle (its first trajectories)
OWN_TRAJECTORIES = 9  # held-out trajectories of its own vehicle that give a model's home loss
HORIZON, STRIDE = 16, 2
LOSS_DIMS = ("dx", "dy", "roll", "pitch", "dyaw")  # the prediction test's (dz, flat-ground noise, left out)
DISAGREEMENT_DIMS = ("dy", "dyaw")  # the disagreement test's: the lateral motion (docs/decisions.md, issue 22)
MIN_DISAGREEMENT_MODELS = 3  # the disagreement test needs two models on each training vehicle left out
CALIBRATION_FILE = "ood.json"
CALIBRATION_FORMAT = "kinofleet-ood-calibration"
CALIBRATION_VERSION = 3  # 3: the disagreement test; leave-one-out groups from any of a vehicle's trajectories


class OutOfDistributionError(KinofleetError):
    """The new vehicle is out of distribution and ``force`` was not given (CLI exit code 2)."""


@dataclass(frozen=True)
class Verdict:
    """One rule's verdict on one new vehicle, with its evidence (``neighbors --json``, model configs)."""

    rule: str
    statistic: float
    threshold: float
    out_of_distribution: bool
    evidence: dict

    def to_json(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        """One line naming the evidence (the refusal message of ``adapt``)."""
        e = self.evidence
        if self.rule == "paper":
            return (
                f"paper rule: nearest training centroid {e['nearest']} at cosine distance {self.statistic:.4f}, "
                f"threshold eps = {self.threshold:.4f}"
            )
        parts = []
        tests = (("prediction", e["prediction"]), ("disagreement", e.get("disagreement", "absent")),
                 ("configuration", e.get("configuration")))  # fmt: skip
        for name, c in tests:
            if isinstance(c, str):  # a verdict recorded before the disagreement test
                continue
            if c is None:
                why = (
                    "configuration unknown"
                    if name == "configuration"
                    else "disagreement (fewer than three fleet models)"
                )
                parts.append(f"{why}: not checked")
                continue
            flag = "over" if c["statistic"] > c["threshold"] else "within"
            if name == "prediction":
                parts.append(
                    f"prediction {flag} threshold: the best-fitting fleet model ({c['best_model']}'s) predicts the "
                    f"{c['trajectories']} new trajectories {c['statistic']:.2f}x worse than its own vehicle's held-out "
                    f"ones (unexplained variance {c['new_loss']:.4f} vs {c['own_loss']:.4f}; threshold {c['threshold']:.2f}x)"
                )
            elif name == "disagreement":
                parts.append(
                    f"disagreement {flag} threshold: across the {c['models']} fleet models the variance of their "
                    f"{c['dimension']} predictions is {100 * c['statistic']:.0f} % of {c['dimension']}'s variance on the "
                    f"new trajectories (threshold {100 * c['threshold']:.0f} %)"
                )
            else:
                parts.append(
                    f"configuration {flag} threshold: {c['parameter']} = {c['value']:g} lies {100 * c['statistic']:.0f} % "
                    f"of its range beyond the fleet's (threshold {100 * c['threshold']:.0f} %)"
                )
        return "calibrated rule: " + "; ".join(parts)


def paper_verdict(result: NeighborResult) -> Verdict:
    """The paper's rule from an identification (no centroid within ``eps``)."""
    nearest = min(result.distances, key=result.distances.get)
    return Verdict(
        "paper", float(result.distances[nearest]), float(result.threshold), bool(result.out_of_distribution),
        {"nearest": nearest, "mode": result.mode, "pca_dim": result.pca_dim},
    )  # fmt: skip


_LOSS = [TARGET_NAMES.index(d) for d in LOSS_DIMS]
_DISAGREEMENT = [TARGET_NAMES.index(d) for d in DISAGREEMENT_DIMS]


def _fvu(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(6,) fraction of variance unexplained per target dimension of (W, H, 6) predictions."""
    return ((pred - true) ** 2).mean(axis=(0, 1)) / np.maximum(true.var(axis=(0, 1)), 1e-12)


def rollout_loss(model, trajectories: Sequence[Transitions]) -> float:
    """The prediction test's loss: the fraction of variance unexplained by ``model``'s 16-step rollouts
    on ``trajectories`` — per target dimension (``dz``, flat-ground noise, left out) the MSE over
    the variance of the true targets of the same windows, averaged over the five dimensions.

    Scale-free, so a sluggish vehicle (small motions, small absolute errors) is judged as strictly as
    an agile one (docs/decisions.md).
    """
    windows = make_windows(list(trajectories), HORIZON, STRIDE)
    pred = rollout_predictions(model, windows.state0, windows.actions)  # (W, H, 6)
    return float(_fvu(pred, windows.targets)[_LOSS].mean())


def disagreement(preds: Sequence[np.ndarray], true: np.ndarray) -> np.ndarray:
    """The disagreement test's statistic per dimension of :data:`DISAGREEMENT_DIMS`: the variance across
    the models of their predictions ``preds`` (each (W, H, 6); unbiased, at least two models), mean
    over windows and steps, over the variance of the true targets ``true`` (W, H, 6)."""
    p = np.stack(list(preds))  # (M, W, H, 6)
    if len(p) < 2:
        raise ValueError(f"the disagreement of models needs at least two of them, got {len(p)}")
    spread = p.var(axis=0, ddof=1).mean(axis=(0, 1))
    return (spread / np.maximum(true.var(axis=(0, 1)), 1e-12))[_DISAGREEMENT]


@dataclass(frozen=True)
class Scores:
    """Every fleet model's rollouts on one set of trajectories, reduced to what the tests need."""

    losses: dict[str, float]  # rollout_loss per model
    per_dimension: dict[str, list[float]]  # per model, the unexplained variance per LOSS_DIMS
    disagreement: list[float] | None  # per DISAGREEMENT_DIMS (None: fewer than two models)


def score(models: dict[str, object], trajectories: Callable[[bool], Sequence[Transitions]]) -> Scores:
    """Roll out every model of ``models`` (``{name: model}``) on ``trajectories(extended)`` (16 steps,
    every :data:`STRIDE` th window). The state kinds give the same windows and targets."""
    by_kind: dict[bool, object] = {}
    preds, losses, per_dim, true = [], {}, {}, None
    for n, m in models.items():
        e = m.config.extended
        if e not in by_kind:
            by_kind[e] = make_windows(list(trajectories(e)), HORIZON, STRIDE)
        w = by_kind[e]
        true = w.targets
        pred = rollout_predictions(m, w.state0, w.actions)
        f = _fvu(pred, true)[_LOSS]
        losses[n], per_dim[n] = float(f.mean()), [float(x) for x in f]
        preds.append(pred)
    spread = [float(x) for x in disagreement(preds, true)] if len(preds) >= 2 else None
    return Scores(losses, per_dim, spread)


@dataclass(frozen=True)
class Calibration:
    """Leave-one-vehicle-out calibration of the calibrated rule on a knowledge base's fleet."""

    vehicles: list[str]
    own_loss: dict[str, float]  # each fleet model on held-out trajectories of its own vehicle
    lovo_ratio: dict[str, float]  # r_j: vehicle j as the new one, the others' models, worst group
    lovo_best_model: dict[str, str]  # which other model fitted j best (in its worst group)
    configurations: dict[str, list[float] | None]  # the training vehicles' (None: unknown)
    lovo_config_excess: dict[str, float]  # j's configuration beyond the others' range (configured vehicles)
    margin: float
    group: int
    fingerprint: str | None
    # j's disagreement per DISAGREEMENT_DIMS, each dimension's worst group ({}: too few models for the test)
    lovo_disagreement: dict[str, list[float]] = dataclasses.field(default_factory=dict)

    @property
    def worst_vehicle(self) -> str:
        return max(self.lovo_ratio, key=self.lovo_ratio.get)

    @property
    def worst(self) -> float:
        return self.lovo_ratio[self.worst_vehicle]

    @property
    def threshold(self) -> float:
        return self.margin * self.worst

    @property
    def disagreement_threshold(self) -> list[float] | None:
        """Per :data:`DISAGREEMENT_DIMS`, ``margin ×`` the largest value a training vehicle reaches (None: the
        test needs at least :data:`MIN_DISAGREEMENT_MODELS` fleet models)."""
        if not self.lovo_disagreement:
            return None
        return [max(1e-12, self.margin * float(x)) for x in np.max(list(self.lovo_disagreement.values()), axis=0)]

    @property
    def config_threshold(self) -> float | None:
        """Threshold of the configuration test (None: fewer than two configured training vehicles)."""
        if not self.lovo_config_excess:
            return None
        return max(MIN_CONFIG_EXCESS, self.margin * max(self.lovo_config_excess.values()))

    def to_json(self) -> dict:
        return {"format": CALIBRATION_FORMAT, "format_version": CALIBRATION_VERSION, **asdict(self),
                "worst": self.worst, "threshold": self.threshold, "disagreement_dims": list(DISAGREEMENT_DIMS),
                "disagreement_threshold": self.disagreement_threshold, "config_threshold": self.config_threshold}  # fmt: skip


def _fleet_models(kb) -> dict[str, object]:
    missing = [n for n in kb.fleet_vehicles if not (kb.model_dir(n) / "config.json").is_file()]
    if missing:
        raise KinofleetError(
            f"{kb.model_dir(missing[0])}: missing; the calibrated out-of-distribution rule needs the knowledge base's "
            "kinodynamics models (rebuild it with build-kb, or use --ood-rule paper)"
        )
    return {n: load_model(kb.model_dir(n)) for n in kb.fleet_vehicles}


def held_out(meta: dict, where: Path) -> list[int]:
    """A fleet model's held-out trajectory indices (from its training record)."""
    try:
        idx = [int(i) for i in meta["data"]["val_trajectories"]]
    except (KeyError, TypeError, ValueError):
        raise KinofleetError(
            f"{where / 'config.json'}: field 'data.val_trajectories' must list trajectory indices"
        ) from None
    if not idx:
        raise KinofleetError(f"{where / 'config.json'}: field 'data.val_trajectories' is empty")
    return idx


def lovo_groups(trajectories: int, group: int = GROUP) -> list[list[int]]:
    """A training vehicle's leave-one-out groups: consecutive runs of ``group`` of its ``trajectories``
    from the first, at most :data:`MAX_GROUPS` (one group of all of them when fewer). Any of its
    trajectories serves: only the other vehicles' models score them."""
    k = max(1, min(MAX_GROUPS, trajectories // group))
    return [list(range(g * group, min(trajectories, (g + 1) * group))) for g in range(k)]


def best_ratio(losses: dict[str, float], own: dict[str, float]) -> tuple[str, float]:
    """``(i, r_i)`` minimising ``r_i = losses[i] / own[i]`` (first in order among equals): the best-fitting model."""
    ratios = {i: losses[i] / own[i] for i in losses}
    best = min(ratios, key=ratios.get)
    return best, float(ratios[best])


def leave_one_out(groups: dict[str, list[dict[str, float]]], own: dict[str, float]) -> dict[str, tuple[str, float]]:
    """``{j: (i, r_j)}``: vehicle ``j`` as the new one, its worst group's best ratio over the *other* models.

    ``groups[j][g][i]`` is model ``i``'s loss on group ``g`` of ``j``'s trajectories; ``j``'s own
    model is never used for ``j``.
    """
    out = {}
    for j, gs in groups.items():
        scored = [best_ratio({i: x for i, x in g.items() if i != j}, own) for g in gs]
        out[j] = max(scored, key=lambda t: t[1])
    return out


def configuration_excess(config: Sequence[float], others: Sequence[Sequence[float]]) -> tuple[str, float]:
    """``(parameter, amount)``: how far ``config`` lies beyond the range of ``others`` (each parameter
    in units of its ``CONFIG_RANGES`` width; 0 inside), the largest over parameters."""
    lo, hi = np.min(np.asarray(others, float), axis=0), np.max(np.asarray(others, float), axis=0)
    width = np.array([b - a for a, b in CONFIG_RANGES.values()])
    c = np.asarray(config, float)
    excess = np.maximum(0.0, np.maximum(lo - c, c - hi)) / width  # (3,)
    k = int(np.argmax(excess))
    return CONFIG_FIELDS[k], float(excess[k])


def configuration_lovo(configs: dict[str, Sequence[float] | None]) -> dict[str, float]:
    """Each configured training vehicle's :func:`configuration_excess` against the other configured ones."""
    known = {n: c for n, c in configs.items() if c is not None}
    if len(known) < 2:
        return {}
    return {j: configuration_excess(c, [o for i, o in known.items() if i != j])[1] for j, c in known.items()}


def calibrate(
    kb, *, margin: float | None = None, group: int = GROUP, exclude: Sequence[str] = (), models: dict | None = None
) -> Calibration:
    """Leave-one-vehicle-out calibration (module docstring) over the fleet minus ``exclude`` (margin: :data:`MARGIN`;
    ``models``: the fleet models already loaded, ``{name: (model, meta)}``)."""
    margin = MARGIN if margin is None else margin
    fleet = FleetDataset.open(kb.fleet_path)
    loaded = {n: mv for n, mv in (models or _fleet_models(kb)).items() if n not in exclude}
    if len(loaded) < 2:
        raise KinofleetError(f"{kb.root}: the calibrated rule's calibration needs at least two fleet models")
    val = {n: held_out(meta, kb.model_dir(n)) for n, (_, meta) in loaded.items()}
    own = {
        n: rollout_loss(m, fleet.transitions(n, val[n][:OWN_TRAJECTORIES], extended=m.config.extended))
        for n, (m, _) in loaded.items()
    }
    groups, spreads = {}, {}
    for j in loaded:
        others = {i: m for i, (m, _) in loaded.items() if i != j}
        scored = [
            score(others, lambda e, j=j, idx=idx: fleet.transitions(j, idx, extended=e))
            for idx in lovo_groups(fleet.vehicle(j).trajectories, group)
        ]
        groups[j] = [s.losses for s in scored]
        if len(loaded) >= MIN_DISAGREEMENT_MODELS:
            spreads[j] = [float(x) for x in np.max([s.disagreement for s in scored], axis=0)]
    lovo = leave_one_out(groups, own)
    configs = {n: (None if (c := kb.vehicle_configuration(n)) is None else list(c)) for n in loaded}
    return Calibration(list(loaded), own, {j: r for j, (_, r) in lovo.items()}, {j: i for j, (i, _) in lovo.items()},
                       configs, configuration_lovo(configs), margin, group, kb.manifest.get("fingerprint"),
                       spreads)  # fmt: skip


def calibration(kb, models: dict | None = None) -> Calibration:
    """The knowledge base's calibration: ``KB_DIR/ood.json`` when it matches the fleet, else computed (from
    ``models`` where given) and cached."""
    path = Path(kb.root) / CALIBRATION_FILE
    if path.is_file():
        try:
            d = json.loads(path.read_text())
            if d.get("format") == CALIBRATION_FORMAT and d.get("format_version") == CALIBRATION_VERSION and \
                    d.get("fingerprint") == kb.manifest.get("fingerprint") and d.get("margin") == MARGIN and \
                    d.get("disagreement_dims") == list(DISAGREEMENT_DIMS):  # fmt: skip
                return Calibration(**{f.name: d[f.name] for f in dataclasses.fields(Calibration)})
        except (OSError, json.JSONDecodeError, KeyError, TypeError):
            pass  # stale or broken: recompute below (the cache is derived data)
    cal = calibrate(kb, models=models)
    with contextlib.suppress(OSError):  # a read-only knowledge base: use it uncached
        atomic_write_json(path, cal.to_json())
    return cal


def calibrated_verdict(
    kb,
    new_trajectories: Callable[[bool], Sequence[Transitions]],
    configuration: Sequence[float] | None = None,
    *,
    cal: Calibration | None = None,
) -> Verdict:
    """The calibrated rule on the new vehicle: ``new_trajectories(extended)`` gives its few trajectories,
    ``configuration`` its configuration when known. ``statistic`` is the largest of the tests'
    statistic/threshold ratios (threshold 1); ``evidence['fired']`` names the tests over their threshold."""
    loaded = _fleet_models(kb)
    cal = cal or calibration(kb, loaded)
    models = {n: m for n, (m, _) in loaded.items() if n in cal.own_loss}
    cache: dict[bool, list[Transitions]] = {}
    s = score(models, lambda e: cache.setdefault(e, list(new_trajectories(e))))
    best, stat = best_ratio(s.losses, cal.own_loss)
    prediction = {
        "statistic": stat,
        "threshold": float(cal.threshold),
        "best_model": best,
        "new_loss": float(s.losses[best]),
        "own_loss": float(cal.own_loss[best]),
        "new_loss_per_dimension": dict(zip(LOSS_DIMS, s.per_dimension[best])),
        "trajectories": len(next(iter(cache.values()))),
        "ratios": {n: float(s.losses[n] / cal.own_loss[n]) for n in s.losses},
        "calibration_worst": cal.worst,
        "calibration_worst_vehicle": cal.worst_vehicle,
        "calibration_ratios": cal.lovo_ratio,
        "loss": f"{HORIZON}-step rollout fraction of variance unexplained, 5 dimensions (no dz), stride {STRIDE}",
    }
    disagreement_test = None
    thresholds = cal.disagreement_threshold
    if thresholds is not None and s.disagreement is not None:
        ratios = [v / t for v, t in zip(s.disagreement, thresholds)]
        k = int(np.argmax(ratios))
        lovo = cal.lovo_disagreement
        disagreement_test = {
            "statistic": s.disagreement[k],
            "threshold": thresholds[k],
            "dimension": DISAGREEMENT_DIMS[k],
            "models": len(models),
            "per_dimension": {
                d: {"statistic": v, "threshold": t} for d, v, t in zip(DISAGREEMENT_DIMS, s.disagreement, thresholds)
            },
            "calibration_worst_vehicle": {
                d: max(lovo, key=lambda j, i=i: lovo[j][i]) for i, d in enumerate(DISAGREEMENT_DIMS)
            },
            "calibration": lovo,
            "measure": f"variance across the fleet models of their {HORIZON}-step rollout predictions over the "
            "variance of the true targets, per dimension",
        }
    configuration_test = None
    known = [c for c in cal.configurations.values() if c is not None]
    if configuration is not None and cal.config_threshold is not None:
        param, excess = configuration_excess(configuration, known)
        configuration_test = {
            "statistic": excess,
            "threshold": cal.config_threshold,
            "parameter": param,
            "value": float(configuration[CONFIG_FIELDS.index(param)]),
            "calibration_excess": cal.lovo_config_excess,
        }
    tests = {"prediction": prediction, "disagreement": disagreement_test, "configuration": configuration_test}
    ratio = {k: t["statistic"] / t["threshold"] for k, t in tests.items() if t is not None}
    worst = max(ratio.values())
    fired = [k for k, r in ratio.items() if r > 1.0]  # which tests, and which dimension or parameter
    if "disagreement" in fired:
        over = [d for d, x in disagreement_test["per_dimension"].items() if x["statistic"] > x["threshold"]]
        fired[fired.index("disagreement")] = f"disagreement ({', '.join(over)})"
    if "configuration" in fired:
        fired[fired.index("configuration")] = f"configuration ({configuration_test['parameter']})"
    evidence = {"prediction": prediction, "disagreement": disagreement_test, "configuration": configuration_test,
                "fired": fired, "margin": cal.margin}  # fmt: skip
    return Verdict("calibrated", float(worst), 1.0, worst > 1.0, evidence)


def judge(
    kb,
    result: NeighborResult | None,
    rule: str,
    new_trajectories: Callable[[bool], Sequence[Transitions]],
    configuration: Sequence[float] | None = None,
) -> Verdict:
    """The verdict of ``rule`` (one of :data:`RULES`); ``result`` is the latent identification (paper rule)."""
    if rule not in RULES:
        raise KinofleetError(f"--ood-rule {rule!r}: expected one of {', '.join(RULES)}")
    if rule == "paper":
        if result is None:
            raise KinofleetError("--ood-rule paper needs the mobility-neighbour identification (drop --no-mn)")
        return paper_verdict(result)
    return calibrated_verdict(kb, new_trajectories, configuration)
