"""A held-out error estimate for a model fitted on a few trajectories (issue 22).

Leave one trajectory out: fit the same way on all but one of the new vehicle's trajectories,
score the left-out one (windows from ``min_start``, as the test trajectories are scored), and
average over the folds, weighted by windows. With more trajectories than :data:`MAX_FOLDS` (a
``train`` on hundreds), :func:`k_fold` holds out contiguous groups of the trajectory list instead,
so the estimate costs at most ``MAX_FOLDS`` more fits; on up to ``MAX_FOLDS`` trajectories it is
leave-one-out exactly. The estimate says how good the written model is
where its data went; how far that data reaches against the fleet's usual driving is reported
beside it (:mod:`kinofleet.fleet.envelope`), because test driving beyond it is worse than any
fold can show.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from kinofleet.data.transitions import Transitions
from kinofleet.errors import KinofleetError
from kinofleet.fleet.envelope import Envelope, coverage, envelope
from kinofleet.models.scoring import evaluate_model

METHOD = "leave-one-trajectory-out"
MAX_FOLDS = 3  # k_fold's default: at most this many more fits for an estimate


@dataclass(frozen=True)
class ErrorEstimate:
    """The estimated test error of a model and how it was obtained (recorded in its ``config.json``)."""

    rollout_mse: float  # 6-D, docs/protocol.md §8 units
    rollout_mse_5d: float
    position_error_m: float  # after ``horizon`` steps
    folds: list[dict]  # per fold: the held-out trajectory, its windows and scores
    coverage: dict[str, float] | None  # of the fleet's envelope by the fitted trajectories (None: no fleet)
    horizon: int
    stride: int
    min_start: int
    method: str = METHOD

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> ErrorEstimate:
        return cls(**d)

    def line(self) -> str:
        """``estimated rollout MSE 0.061 (5-D 0.052), 0.17 m after 16 steps (leave-one-trajectory-out, 3 folds)``
        (K-fold: ``(3-fold by trajectory, 40 trajectories)``)."""
        held = [f["held_out"] for f in self.folds]
        if held and isinstance(held[0], list):  # groups: the method names the folds; say how many trajectories
            how = f"{self.method}, {sum(len(h) for h in held)} trajectories"
        else:
            how = f"{self.method}, {len(self.folds)} folds"
        text = (
            f"estimated rollout MSE {self.rollout_mse:.3f} (5-D {self.rollout_mse_5d:.3f}), "
            f"{self.position_error_m:.2f} m after {self.horizon} steps ({how})"
        )
        low = self.narrow()
        if low:
            text += f"; the data covers {', '.join(f'{100 * c:.0f} % of the fleet’s {q} range' for q, c in low)}"
        return text

    def narrow(self, below: float = 0.6) -> list[tuple[str, float]]:
        """Quantities whose fleet range the fitted data covers less than ``below`` of."""
        return [] if self.coverage is None else [(q, c) for q, c in self.coverage.items() if c < below]


def trajectory_groups(n: int, folds: int = MAX_FOLDS) -> list[list[int]]:
    """The held-out groups of :func:`k_fold`: ``0..n-1`` in ``min(n, folds)`` contiguous groups whose
    sizes differ by at most one (the larger first); one trajectory each when ``n <= folds``."""
    if folds < 2:
        raise ValueError(f"an estimate needs at least 2 folds, got {folds}")
    return [g.tolist() for g in np.array_split(np.arange(n), min(n, folds))] if n else []


def group_method(groups: Sequence[Sequence[int]]) -> str:
    """``leave-one-trajectory-out`` for groups of one trajectory, else ``K-fold by trajectory``."""
    return METHOD if all(len(g) == 1 for g in groups) else f"{len(groups)}-fold by trajectory"


def leave_one_out_sets(n: int) -> list[tuple[int, ...]]:
    """What each fold of :func:`leave_one_out` fits on, in its order: all of ``0..n-1`` but ``i``."""
    return [tuple(j for j in range(n) if j != i) for i in range(n)]


def fitted_beforehand(models: dict[tuple[int, ...], object], keep: list | None = None) -> Callable:
    """A ``fit`` for :func:`leave_one_out` that returns models fitted before (e.g. trained together),
    keyed by the indices they were fitted on; ``keep`` receives each in the order the estimate uses it."""

    def fit(indices: Sequence[int]) -> object:
        model = models[tuple(indices)]
        if keep is not None:
            keep.append(model)
        return model

    return fit


def fitted_with_estimate(
    train: Callable[[list[tuple[int, ...]]], list],
    trajectories: Sequence[Transitions],
    scales: Sequence[float],
    *,
    keep: list | None = None,
    **estimate: object,
) -> tuple[object, dict, ErrorEstimate]:
    """A model fitted on all of ``trajectories`` and its :func:`leave_one_out` estimate, the folds fitted
    in the same call: ``train(index_sets)`` fits one ``(model, record)`` per index set (all of
    ``0..n-1`` first, then :func:`leave_one_out_sets`' folds in order; e.g. trained together) and
    returns them in that order. ``keep`` receives the fold models in the estimate's order;
    ``estimate`` goes to :func:`leave_one_out`. Refuses fewer than two trajectories before fitting.
    Returns ``(model, record, estimate)``.
    """
    trajectories = list(trajectories)
    _enough(trajectories)
    rests = leave_one_out_sets(len(trajectories))
    (model, record), *fits = train([tuple(range(len(trajectories))), *rests])
    est = leave_one_out(fitted_beforehand({r: m for r, (m, _) in zip(rests, fits)}, keep), trajectories, scales,
                        **estimate)  # fmt: skip
    return model, record, est


def _enough(trajectories: Sequence[Transitions]) -> None:
    if len(trajectories) < 2:
        raise KinofleetError(f"an error estimate leaves one trajectory out: needs at least 2, got {len(trajectories)}")


def leave_one_out(
    fit: Callable[[Sequence[int]], object],
    trajectories: Sequence[Transitions],
    scales: Sequence[float],
    *,
    fleet_envelope: Envelope | None = None,
    reach: Sequence[Transitions] | None = None,
    horizon: int = 16,
    stride: int = 4,
    min_start: int = 100,
) -> ErrorEstimate:
    """Estimate the test error of what ``fit`` makes from all of ``trajectories``.

    ``fit(indices)`` fits on the trajectories at ``indices`` and returns a model that
    :func:`kinofleet.models.scoring.evaluate_model` scores (``trajectories`` must be of its state
    kind); each trajectory is held out once. Needs at least two trajectories, each with one window
    after ``min_start`` (a shorter one is scored from its start, where it has one). The coverage of
    ``fleet_envelope`` is that of ``reach`` (the same trajectories with extended states; default
    ``trajectories`` when they are extended).
    """
    trajectories = list(trajectories)
    groups = [[i] for i in range(len(trajectories))]
    return _held_out(fit, trajectories, groups, scales, fleet_envelope=fleet_envelope, reach=reach, horizon=horizon,
                     stride=stride, min_start=min_start, history=0)  # fmt: skip


def k_fold(
    fit: Callable[[Sequence[int]], object],
    trajectories: Sequence[Transitions],
    scales: Sequence[float],
    *,
    folds: int = MAX_FOLDS,
    fleet_envelope: Envelope | None = None,
    reach: Sequence[Transitions] | None = None,
    horizon: int = 16,
    stride: int = 4,
    min_start: int = 100,
    history: int = 0,
) -> ErrorEstimate:
    """:func:`leave_one_out` with at most ``folds`` folds: the held-out groups are
    :func:`trajectory_groups` (contiguous in ``trajectories``' order), each held out once from a fit on
    the rest; on up to ``folds`` trajectories it is :func:`leave_one_out` exactly. ``history``: the
    transitions a model needs before a window (AnyCar's), where a trajectory too short for a window
    after ``min_start`` is scored from instead of 0 (and not at all when too short for that).
    A fold's ``held_out`` is its group, ``min_start`` the start of each held-out trajectory's windows
    (None: too short to score).
    """
    trajectories = list(trajectories)
    return _held_out(fit, trajectories, trajectory_groups(len(trajectories), folds), scales,
                     fleet_envelope=fleet_envelope, reach=reach, horizon=horizon, stride=stride, min_start=min_start,
                     history=history)  # fmt: skip


def _held_out(
    fit: Callable[[Sequence[int]], object],
    trajectories: list[Transitions],
    groups: list[list[int]],
    scales: Sequence[float],
    *,
    fleet_envelope: Envelope | None,
    reach: Sequence[Transitions] | None,
    horizon: int,
    stride: int,
    min_start: int,
    history: int,
) -> ErrorEstimate:
    """The loop of both: each group held out once from a fit on the rest, scored, folds window-weighted."""
    _enough(trajectories)
    single = all(len(g) == 1 for g in groups)

    def start_of(t: Transitions) -> int | None:  # where its windows start; None: no window at all
        if len(t) >= min_start + horizon:
            return min_start
        return history if len(t) >= history + horizon else None

    folds, weights = [], []
    for group in groups:
        starts = [start_of(trajectories[i]) for i in group]
        if all(s is None for s in starts):
            continue  # too short for one window: nothing to score, so no fit for it
        held = set(group)
        rest = [i for i in range(len(trajectories)) if i not in held]
        model = fit(rest)
        scores = []
        for start in sorted({s for s in starts if s is not None}):  # one call per start (one for a single)
            scored = [trajectories[i] for i, s in zip(group, starts) if s == start]
            scores.append(evaluate_model(model, scored, scales, horizon=horizon, stride=stride, min_start=start))
        windows = sum(s.windows for s in scores)

        def pooled(key: str, scores=scores, windows=windows) -> float:  # the mean over all the group's windows
            if len(scores) == 1:
                return getattr(scores[0], key)
            return float(sum(s.windows * getattr(s, key) for s in scores) / windows)

        folds.append({"held_out": group[0] if single else list(group), "fitted_on": rest, "windows": windows,
                      "min_start": starts[0] if single else starts, "rollout_mse": pooled("rollout_mse"),
                      "rollout_mse_5d": pooled("rollout_mse_5d"),
                      "position_error_m": pooled("horizon_position_error_m")})  # fmt: skip
        weights.append(windows)
    if not folds:
        raise KinofleetError(f"an error estimate needs trajectories of at least {history + horizon + 1} transitions")
    w = np.asarray(weights, dtype=np.float64) / sum(weights)

    def mean(key: str) -> float:
        return float(sum(wi * f[key] for wi, f in zip(w, folds)))

    cov = None
    reach = trajectories if reach is None else list(reach)
    if fleet_envelope is not None and reach[0].states.shape[1] == 5:
        cov = coverage(envelope(reach), fleet_envelope)
    return ErrorEstimate(
        rollout_mse=mean("rollout_mse"), rollout_mse_5d=mean("rollout_mse_5d"),
        position_error_m=mean("position_error_m"), folds=folds, coverage=cov, horizon=horizon, stride=stride,
        min_start=min_start, method=group_method(groups),
    )  # fmt: skip
