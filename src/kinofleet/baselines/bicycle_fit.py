"""Identification of the dynamic bicycle baseline (docs/protocol.md §12): bounded least squares on the
H-step rollout error, in the metric's standardised units, over windows of a few trajectories.

The residuals are exactly what the evaluator scores (docs/protocol.md §8): each window is rolled out
from its true initial state with its true actions, and the predicted ``dx, dy, roll, pitch, dyaw``
of all H steps are compared with the true ones divided by the metric scales (``dz`` is predicted
as 0, so its residual does not depend on the parameters and is left out). The search runs in the
unit box (each parameter mapped linearly, or logarithmically where :data:`PARAMS` says so, onto
[0, 1]) with ``scipy.optimize.least_squares`` (trust-region reflective); the finite-difference
Jacobian evaluates all perturbed parameter vectors in one vectorised rollout
(:func:`kinofleet.models.bicycle.simulate` runs P parameter sets on W windows at once).

Multi-start: the nominal parameters (with roll and pitch offsets from the data's means) and
``starts - 1`` seeded perturbations of them each get ``start_nfev`` evaluations; the best is then
continued up to ``max_nfev``. The evaluation caps bound the work (and keep a fit deterministic);
an optional ``time_limit_s`` also stops new starts after half of it and skips the continuation
after all of it (then the result depends on the machine's speed). Cost of a fit: docs/decisions.md,
'Bicycle baseline (issue 13)' and 'Baselines: notes moved from their docstrings (issue 21)'.

    >>> fit = fit_bicycle(new_trajs[:3], fleet.metric_scales, seed=0)   # doctest: +SKIP
    >>> fit.record["fit_mse_5d"], fit.record["nfev"], fit.record["wall_s"]  # doctest: +SKIP
    >>> fit.model.save("models/bicycle-new1", record=fit.record)         # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from kinofleet.data.transitions import Transitions, Windows, make_windows
from kinofleet.errors import KinofleetError
from kinofleet.models.bicycle import (
    LOWER,
    NOMINAL,
    PARAM_NAMES,
    PARAMS,
    UPPER,
    BicycleModel,
    params_array,
    simulate,
)

FIT_DIMS = (0, 1, 3, 4, 5)  # dx, dy, roll, pitch, dyaw (dz is predicted as 0)
_LOG = np.array([p.log for p in PARAMS.values()])
_LO = np.where(_LOG, np.log(np.maximum(LOWER, 1e-12)), LOWER)
_HI = np.where(_LOG, np.log(UPPER), UPPER)


def to_unit(x: np.ndarray) -> np.ndarray:
    """Physical parameters (..., n) -> the unit box the search runs in."""
    x = np.asarray(x, dtype=np.float64)
    return (np.where(_LOG, np.log(np.maximum(x, 1e-12)), x) - _LO) / (_HI - _LO)


def from_unit(u: np.ndarray) -> np.ndarray:
    """Unit-box coordinates (..., n) -> physical parameters (clipped onto the bounds)."""
    v = _LO + np.clip(u, 0.0, 1.0) * (_HI - _LO)
    return np.clip(np.where(_LOG, np.exp(v), v), LOWER, UPPER)


@dataclass(frozen=True)
class BicycleFit:
    """A fitted model and its record (parameters, costs, evaluations, wall time, settings)."""

    model: BicycleModel
    record: dict


def fit_bicycle(
    trajectories: Sequence[Transitions],
    scales: Sequence[float],
    *,
    horizon: int = 16,
    stride: int = 2,
    min_start: int = 0,
    **settings,
) -> BicycleFit:
    """Fit the bicycle model to the ``horizon``-step windows (start every ``stride`` from
    ``min_start``) of ``trajectories``, minimising the rollout error in units of ``scales`` (6,).

    Windows from transition 0 by default: the model needs no history, so every window of the few
    adaptation trajectories is data; stride 2 halves the cost of a fit at almost no loss (windows
    one step apart overlap in 15 of their 16 steps). ``settings`` go to :func:`fit_windows`. Same seed, same fit.
    """
    trajectories = list(trajectories)
    fit = fit_windows(make_windows(trajectories, horizon, stride, min_start), scales, **settings)
    fit.record["fit"].update(trajectories=len(trajectories), stride=stride, min_start=min_start)
    return fit


def fit_windows(
    win: Windows,
    scales: Sequence[float],
    *,
    starts: int = 4,
    start_nfev: int = 25,
    max_nfev: int = 150,
    substeps: int = 5,
    time_limit_s: float | None = None,
    seed: int = 0,
    fd_step: float = 1e-4,
    x0: Mapping[str, float] | None = None,
) -> BicycleFit:
    """Fit the bicycle model to prepared windows (``win.state0`` (W, 4 or 5), ``win.actions`` (W, H, 2),
    ``win.targets`` (W, H, 6)); ``x0`` replaces the nominal first start."""
    scales = np.asarray(scales, dtype=np.float64)
    if scales.shape != (6,) or not (np.isfinite(scales).all() and (scales > 0).all()):
        raise KinofleetError(f"metric scales: expected six positive numbers, got {scales.tolist()}")
    for name, v in (("starts", starts), ("start_nfev", start_nfev), ("max_nfev", max_nfev), ("substeps", substeps)):
        if not (isinstance(v, int) and v >= 1):
            raise KinofleetError(f"{name}: expected a positive integer, got {v!r}")
    if len(win) == 0:
        raise KinofleetError("no windows to fit the bicycle model on")
    t0, c0 = time.perf_counter(), time.process_time()
    dims = list(FIT_DIMS)
    true = win.targets[..., dims] / scales[dims]  # (W, H, 5)
    n_res = true.size

    # v_lat's initial rule only acts on paper states: with extended ones it stays at its start value
    free = np.array([not (k == "vy_per_yaw_rate" and win.state0.shape[1] == 5) for k in PARAM_NAMES])

    def residuals_batch(v: np.ndarray) -> np.ndarray:  # (P, n_free) -> (P, W*H*5)
        u = np.repeat(u_start[None], len(v), axis=0)
        u[:, free] = v
        pred = simulate(from_unit(u), win.state0, win.actions, substeps=substeps)[..., dims] / scales[dims]
        r = (pred - true).reshape(len(u), -1)
        return np.where(np.isfinite(r), r, 1e3)  # a diverged rollout is a large, finite residual

    def fun(u: np.ndarray) -> np.ndarray:
        return residuals_batch(u[None])[0]

    def jac(u: np.ndarray) -> np.ndarray:
        step = np.where(u + fd_step <= 1.0, fd_step, -fd_step)  # stay inside the box
        pert = u[None, :] + np.diag(step)  # (n, n)
        r = residuals_batch(np.vstack([u[None], pert]))  # (n + 1, M)
        return ((r[1:] - r[0]) / step[:, None]).T  # (M, n)

    # starts: the nominal car with the data's mean roll and pitch as offsets, then seeded perturbations
    if x0 is not None:
        x0 = params_array(x0)
    else:
        x0 = NOMINAL.copy()
        for col, name in ((0, "roll0"), (1, "pitch0")):
            i = PARAM_NAMES.index(name)
            x0[i] = np.clip(win.state0[:, col].mean(), LOWER[i], UPPER[i])
    rng = np.random.default_rng(seed)
    u_start = to_unit(x0)
    inits = [u_start[free]] + [
        np.clip(u_start[free] + rng.normal(0.0, 0.2, int(free.sum())), 0.02, 0.98) for _ in range(starts - 1)
    ]
    runs, nfev, njev = [], 0, 0
    for i, u_init in enumerate(inits):
        if i > 0 and time_limit_s is not None and time.perf_counter() - t0 > time_limit_s / 2:
            break  # keep the rest of the budget for continuing the best start
        res = least_squares(fun, u_init, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=start_nfev)
        nfev, njev = nfev + res.nfev, njev + (res.njev or 0)
        runs.append((float(2 * res.cost / n_res), res))
    best_i = int(np.argmin([c for c, _ in runs]))
    best = runs[best_i][1]
    polished = False
    in_time = time_limit_s is None or time.perf_counter() - t0 < time_limit_s
    if max_nfev > start_nfev and best.status == 0 and in_time:
        res = least_squares(fun, best.x, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=max_nfev - start_nfev)
        nfev, njev = nfev + res.nfev, njev + (res.njev or 0)
        if res.cost <= best.cost:
            best, polished = res, True
    u_best = u_start.copy()
    u_best[free] = best.x
    x = from_unit(u_best)
    state_kind = "extended" if win.state0.shape[1] == 5 else "paper"
    model = BicycleModel(dict(zip(PARAM_NAMES, x)), substeps=substeps, state_kind=state_kind, metric_scales=scales)
    fit_mse_5d = float(2 * best.cost / n_res)
    dz_mse = float(((win.targets[..., 2] / scales[2]) ** 2).mean())  # dz predicted as 0
    record = {
        "fit": {
            "method": "scipy.optimize.least_squares (trf, bounded, unit box, batched finite-difference Jacobian)",
            "objective": "16-step rollout squared error in metric-scale units (dx, dy, roll, pitch, dyaw)",
            "state_kind": state_kind,
            "windows": len(win),
            "horizon": int(win.actions.shape[1]),
            "substeps": substeps,
            "starts": len(runs),
            "start_nfev": start_nfev,
            "max_nfev": max_nfev,
            "seed": seed,
            "time_limit_s": time_limit_s,
            "fixed": [k for k, f in zip(PARAM_NAMES, free) if not f],
        },
        "params": model.params,
        "fit_mse_5d": fit_mse_5d,
        "fit_mse_6d": float((5 * fit_mse_5d + dz_mse) / 6),
        "start_costs_5d": [c for c, _ in runs],
        "best_start": best_i,
        "polished": polished,
        "nfev": int(nfev),
        "njev": int(njev),
        "status": int(best.status),
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,  # this process's CPU time: the cost on one free core
    }
    return BicycleFit(model=model, record=record)
