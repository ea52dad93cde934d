"""Online adaptation while driving (``kinofleet drive --online``, issue 24): learn in the background, swap between steps.

:class:`BackgroundUpdates` keeps the vehicle's most recent transitions (``buffer_s`` seconds, built
from the poses and commands the closed loop sees, exactly as the data defines them:
docs/protocol.md §3) and, every ``period_s`` of drive time once ``min_s`` are buffered, hands
a copy of the buffer to a :class:`Learner` running in **one worker process**. The learner
fine-tunes its own copy of the model on it (kinofleet's method: with the fleet rehearsal it uses
offline, :mod:`kinofleet.adapt.online`) and returns the new weights; the controller swaps them
in at the next period boundary, between two control steps. Control never runs the learning: the
worker has its own core on the 2-core machine and its own torch thread, runs at a lower priority
(``nice`` 10: where cores are shared, control goes first), and is started, with the learner's
data, before the drive begins.

The swap schedule is in *drive time* (job ``j`` starts at step ``s_j`` and its weights drive from
``s_j + period`` on), so a simulated drive is reproducible: the same seeds give the same drive,
however fast the machine. On a robot the period is wall time; there the learner must finish
within one period, which :meth:`BackgroundUpdates.report` measures (``learner_wall_s`` per
update against ``period_s``; a simulated drive that runs faster than real time waits for a late
learner at the boundary and counts it in ``late``, never inside a control step).

This module holds no learning code (``control`` imports no ``adapt``): the learner is handed in.
"""

from __future__ import annotations

import math
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any, Protocol

import numpy as np

from kinofleet.backends import init_worker
from kinofleet.data.schema import DT
from kinofleet.data.transitions import next_state, trajectory_targets
from kinofleet.errors import KinofleetError
from kinofleet.models.predictors import Predictor


class OnlineUpdates(Protocol):
    """What the closed loop (:func:`kinofleet.control.drive.drive`) calls: see every pose, maybe get a model."""

    def observe(self, pose: np.ndarray, action: np.ndarray | None) -> None:
        """The pose (6,) now, and the command (2,) held since the last pose (None at the start)."""

    def poll(self, step: int) -> Predictor | None:
        """Before control step ``step``: a new model to plan with from now on, or None."""

    def report(self) -> dict:
        """What happened: updates, their wall time, late ones, the swap cost."""


class Learner(Protocol):
    """A picklable learner: ``update`` runs in the worker process (it keeps its model between calls),
    ``predictor`` in the controller's, from the weights ``update`` returned."""

    def update(self, states: np.ndarray, actions: np.ndarray, targets: np.ndarray) -> dict[str, np.ndarray]:
        """Fine-tune on the buffer — states (N, S), actions (N, 2), targets (N, 6), one contiguous
        stretch of driving in time order — and return the new weights."""

    def predictor(self, weights: dict[str, np.ndarray]) -> Predictor:
        """The model with ``weights``, ready to drive."""


@dataclass(frozen=True)
class OnlineConfig:
    """How often to learn and on what: defaults chosen in docs/decisions.md ("Online adaptation")."""

    period_s: float = 4.0  # a fine-tune starts every period; its weights drive from one period later
    buffer_s: float = 30.0  # the most recent driving it learns from
    min_s: float = 4.0  # the first fine-tune once this much is buffered
    nice: int = 10  # the learner's priority below the control loop's (0: the same)

    def __post_init__(self) -> None:
        for name in ("period_s", "buffer_s", "min_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise KinofleetError(f"online {name} {v!r}: expected a positive number of seconds")
        if self.min_s > self.buffer_s:
            raise KinofleetError(f"online min_s {self.min_s:g} s exceeds the buffer of {self.buffer_s:g} s")

    def to_json(self) -> dict:
        return {"period_s": self.period_s, "buffer_s": self.buffer_s, "min_s": self.min_s, "nice": self.nice}


_WORKER_LEARNER: Any = None


def _init_worker(driver_alive, learner: Learner, nice: int) -> None:
    """One torch thread, exit with the drive's process (:func:`kinofleet.backends.init_worker`), lower priority."""
    import os

    init_worker(driver_alive)
    if nice:
        os.nice(nice)  # background work: where cores are shared, the control loop goes first
    global _WORKER_LEARNER
    _WORKER_LEARNER = learner


def _ready() -> bool:
    return _WORKER_LEARNER is not None


def _run_update(states: np.ndarray, actions: np.ndarray, targets: np.ndarray) -> tuple[dict, float]:
    t0 = time.perf_counter()
    weights = _WORKER_LEARNER.update(states, actions, targets)
    return weights, time.perf_counter() - t0


class TransitionBuffer:
    """The most recent ``buffer_s`` seconds of a drive as transitions (docs/protocol.md §3)."""

    def __init__(self, buffer_s: float, *, extended: bool, dt: float = DT) -> None:
        self.extended, self.dt = extended, dt
        n = int(round(buffer_s / dt))
        self._poses: deque = deque(maxlen=n + 2)  # n transitions need n + 2 poses
        self._actions: deque = deque(maxlen=n + 1)

    def __len__(self) -> int:
        """Commands seen (at most the buffer's length + 1)."""
        return len(self._actions)

    def observe(self, pose: np.ndarray, action: np.ndarray | None) -> None:
        """The pose (6,) now, and the command (2,) held since the last pose (None at the start)."""
        if action is not None:
            self._actions.append(np.asarray(action, dtype=np.float64))
        self._poses.append(np.asarray(pose, dtype=np.float64))

    def transitions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States (N, S), actions (N, 2), targets (N, 6): ``s_j`` from poses j-1, j; ``u_j`` the
        command from pose j to j+1; ``y_j`` the body-frame step between them — as a logged
        trajectory's (:func:`kinofleet.data.transitions.trajectory_transitions`)."""
        n_act = len(self._actions)
        poses = np.asarray(self._poses)[-(n_act + 1) :]  # (P, 6): the poses the kept commands connect
        y = trajectory_targets(poses)  # (P-1, 6): y_j from pose j to j+1
        s = next_state(y, self.dt, self.extended)  # (P-1, S): s_{j+1}, from y_j
        actions = np.asarray(self._actions)  # (P-1, 2): u_j
        return s[:-1], actions[1:], y[1:]  # s_j, u_j, y_j for j = 1 .. P-2


class BackgroundUpdates:
    """Buffer, schedule and worker of online adaptation (see the module docstring). Use as a context
    manager (the worker process is stopped on exit)."""

    def __init__(self, learner: Learner, config: OnlineConfig = OnlineConfig(), *, extended: bool,  # noqa: B008
                 dt: float = DT) -> None:  # fmt: skip
        self.learner, self.config = learner, config
        self.period = max(1, int(round(config.period_s / dt)))
        self.min_steps = max(3, int(round(config.min_s / dt)))
        self.buffer = TransitionBuffer(config.buffer_s, extended=extended, dt=dt)
        ctx = get_context("forkserver")  # the simulator's pools' server: imports paid once per process
        self._alive = ctx.Pipe(duplex=False)  # its write end's close (our exit, even killed) stops the worker
        self._pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=_init_worker,
                                         initargs=(self._alive[0], learner, config.nice))  # fmt: skip
        self._pool.submit(_ready).result()  # start the worker (imports, learner) before the drive, not during it
        self._job: tuple[int, Future] | None = None  # (swap step, the running fine-tune)
        self._next_start: int | None = None
        self.updates: list[dict] = []

    def __enter__(self) -> BackgroundUpdates:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        for conn in self._alive:
            conn.close()

    def observe(self, pose: np.ndarray, action: np.ndarray | None) -> None:
        self.buffer.observe(pose, action)

    def poll(self, step: int) -> Predictor | None:
        new = None
        if self._job is not None and step >= self._job[0]:
            swap_step, fut = self._job
            t0 = time.perf_counter()
            weights, learn_s = fut.result()  # a simulated drive outruns real time: wait here, outside control
            waited = time.perf_counter() - t0
            t1 = time.perf_counter()
            new = self.learner.predictor(weights)
            self.updates[-1].update({"swap_step": step, "learner_wall_s": learn_s, "waited_s": waited,
                                     "swap_ms": (time.perf_counter() - t1) * 1e3})  # fmt: skip
            self._job = None
        if self._next_start is None and len(self.buffer) >= self.min_steps:
            self._next_start = step
        if self._job is None and self._next_start is not None and step >= self._next_start:
            s, a, y = self.buffer.transitions()
            self._job = (step + self.period, self._pool.submit(_run_update, s, a, y))
            self.updates.append({"start_step": step, "transitions": int(len(s))})
            self._next_start = step + self.period
        return new

    def report(self) -> dict:
        done = [u for u in self.updates if "learner_wall_s" in u]
        walls = [u["learner_wall_s"] for u in done]
        return {
            "config": self.config.to_json(),
            "updates_started": len(self.updates),
            "updates_swapped": len(done),
            "learner_wall_s_max": max(walls) if walls else None,
            "learner_wall_s_mean": float(np.mean(walls)) if walls else None,
            "late": sum(w > self.config.period_s for w in walls),  # would have missed a real-time period
            "swap_ms_max": max((u["swap_ms"] for u in done), default=None),
            "updates": self.updates,
        }
