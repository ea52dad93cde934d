"""Execution backends: run independent units of work (trajectory chunks, experiment cells) in parallel.

A backend maps a top-level (picklable) function over items and returns the results **in item
order**; the driver writes every file itself, so no output depends on the backend, the worker
count or the completion order. ``local``: a ``forkserver`` process pool, one torch thread per
worker (in-process when ``workers == 1``); its workers exit when the driver dies, ``kill -9``
included. ``ray`` (extra ``kinofleet[ray]``): Ray tasks of one CPU on a cluster at ``address`` or
a local instance it starts; every node needs the same kinofleet and the paths in the items
(docs/ray.md). ``progress(i)`` is called as item ``i`` finishes; ``describe(item)`` names a unit.

Failures, alike for both kinds: a unit whose worker dies or that raises is re-run at most
``retries`` more times, then :class:`BackendError` names it (``vehicle train3, trajectories 8-15
failed after 3 attempts: its worker process died``), outstanding units are cancelled and nothing
is returned; a :class:`~kinofleet.errors.KinofleetError` is re-raised at once, without retries;
``KeyboardInterrupt`` cancels outstanding units, ends the pool's workers and shuts Ray down only
if this backend started or connected it. Test hook: ``faults`` or ``KINOFLEET_FAULTS`` (JSON list
of ``{"unit": ..., "mode": "exit"|"raise", "runs": N}``) makes the first ``N`` runs of a unit die
or raise. Why: docs/decisions.md, 'Backends and benchmarks (issue 8)' and 'Workers die with their
parent (issue 14)'.

    >>> with open_backend("local", workers=2) as backend:                          # doctest: +SKIP
    ...     squares = backend.map(square, [1, 2, 3], describe=lambda x: f"item {x}")
    >>> squares                                                                    # doctest: +SKIP
    [1, 4, 9]
    >>> with open_backend("ray", address="auto") as backend:                       # doctest: +SKIP
    ...     cells = backend.map(run_cell, cells, describe=lambda c: f"cell {c.name}")
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from kinofleet.errors import KinofleetError

T = TypeVar("T")
R = TypeVar("R")

KINDS = ("local", "ray")
DEFAULT_RETRIES = 2  # re-runs after a unit's first failure: 3 attempts in all
FAULTS_ENV = "KINOFLEET_FAULTS"
FAULT_EXIT_CODE = 70  # exit status of a worker killed by an injected "exit" fault
FAULT_MODES = ("exit", "raise")
PARENT_GONE_EXIT_CODE = 71  # exit status of a pool worker that outlived its driver (it exits at once)
RAY_MISSING = "--backend ray needs Ray, kinofleet's optional 'ray' extra: pip install ray==2.60.0"
_REASON_CHARS = 300  # longest failure reason quoted in an error message


# What a worker that trains needs imported: torch, and torch._dynamo, which torch.optim imports on an
# optimizer's first use (1.2-2.6 s a worker otherwise; docs/decisions.md, "Fast start and the test budget")
TORCH_PRELOAD = ("torch", "torch._dynamo")
_always_preload: tuple[str, ...] = ()  # preload_forkserver's modules, kept in every pool's own list


def preload_forkserver(modules: Sequence[str]) -> None:
    """Name modules the local forkserver imports when it starts, whatever pool starts it.

    The forkserver starts once per process, with the preload list of the first pool that needs it;
    a later pool's list is ignored. A run whose pools first simulate and then train (``reproduce``)
    names what all of them need here, before its first pool, so that every training worker forks
    with torch already imported.
    """
    global _always_preload
    _always_preload = tuple(dict.fromkeys(modules))
    import multiprocessing as mp

    mp.get_context("forkserver").set_forkserver_preload(list(_always_preload))


class BackendError(KinofleetError):
    """A unit of work failed after its retries (the message names the unit and the last failure)."""


class InjectedFault(RuntimeError):
    """Raised by a unit that a ``raise`` fault targets (fault injection, tests only)."""


@dataclass(frozen=True)
class Fault:
    """A failure to inject into a unit of work (the backend's test hook; see the module docstring)."""

    unit: str  # describe(item) of the unit to fail, exactly
    mode: str = "exit"  # "exit": the worker process dies (os._exit); "raise": the unit raises InjectedFault
    runs: int = 1  # how many of the unit's first runs fail (1: only the first; large: every attempt)

    def __post_init__(self) -> None:
        if self.mode not in FAULT_MODES:
            raise KinofleetError(
                f"fault for {self.unit!r}: mode must be one of {', '.join(FAULT_MODES)}, got {self.mode!r}"
            )
        if not isinstance(self.runs, int) or self.runs < 0:
            raise KinofleetError(f"fault for {self.unit!r}: runs must be a non-negative integer, got {self.runs!r}")


def faults_from_env(text: str | None = None) -> tuple[Fault, ...]:
    """Parse ``KINOFLEET_FAULTS`` (or ``text``): a JSON list of ``{unit, mode, runs}`` objects."""
    text = os.environ.get(FAULTS_ENV, "") if text is None else text
    if not text.strip():
        return ()
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise KinofleetError(f"{FAULTS_ENV}: not valid JSON ({e.msg} at character {e.pos})") from None
    if not isinstance(doc, list) or not all(isinstance(f, dict) and isinstance(f.get("unit"), str) for f in doc):
        raise KinofleetError(
            f'{FAULTS_ENV}: expected a JSON list of {{"unit": str, "mode": "exit"|"raise", "runs": int}}'
        )
    extra = {k for f in doc for k in f} - {"unit", "mode", "runs"}
    if extra:
        raise KinofleetError(f"{FAULTS_ENV}: unknown field(s) {', '.join(sorted(extra))}; expected unit, mode, runs")
    return tuple(Fault(**f) for f in doc)


class Backend(Protocol):
    """What every backend offers (``open_backend`` returns one)."""

    name: str  # "local" or "ray"
    workers: int  # units that run at the same time

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        *,
        describe: Callable[[T], str] = str,
        retries: int = DEFAULT_RETRIES,
        progress: Callable[[int], None] | None = None,
    ) -> list[R]:
        """``[fn(item) for item in items]``, run in parallel; results in item order.

        ``fn`` must be a top-level function (or a ``functools.partial`` of one) and items and
        results picklable; ``describe(item)`` names a unit in errors and in fault injection;
        ``progress(i)`` is called in the driver when item ``i`` has finished (in completion order).
        Raises :class:`BackendError` once a unit has failed ``retries + 1`` times.
        """
        ...


def default_workers() -> int:
    """The cores this process may run on."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def _reason(exc: BaseException) -> str:
    """One line for an error message: the exception's type and first line, shortened."""
    text = str(exc).strip().splitlines()
    line = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
    return line if len(line) <= _REASON_CHARS else line[: _REASON_CHARS - 1] + "…"


def _one_torch_thread() -> None:
    """Worker set-up: one thread for the BLAS/OpenMP pools and for torch (docs/protocol.md §6)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _exit_with_driver(driver_alive) -> None:
    """Worker watchdog thread: block until the driver's end of the pipe is closed, then exit now.

    The driver never writes, so the read end becomes ready only at end-of-file: when the driver
    has died (its descriptors are closed by the kernel, SIGKILL included) or has closed the pool.
    """
    from multiprocessing.connection import wait

    wait([driver_alive])
    os._exit(PARENT_GONE_EXIT_CODE)  # a unit may be running: no clean-up, the driver is gone


def init_worker(driver_alive) -> None:
    """Pool worker set-up (also of :mod:`kinofleet.control.online`'s learner): one torch thread, and exit as soon as the driver is gone (issue 14).

    Without the watchdog a worker outlives a killed driver: it waits for its next unit on a queue
    whose writing end every worker holds too, so it never sees end-of-file; and while it lives the
    forkserver and the resource tracker live on, because each stops only at end-of-file on a pipe
    that every worker holds a writing end of. ``parent_process()`` is no help: under forkserver a
    worker's parent is the forkserver, and its sentinel is the set-up pipe, closed at start.
    """
    _one_torch_thread()
    threading.Thread(target=_exit_with_driver, args=(driver_alive,), name="kinofleet-driver-watch", daemon=True).start()


def run_unit(fn: Callable[[T], R], item: T, inject: str | None) -> R:
    """Run one unit in a worker: apply an injected fault if the driver sent one, else ``fn(item)``."""
    if inject == "exit":
        os._exit(FAULT_EXIT_CODE)
    if inject == "raise":
        raise InjectedFault("injected fault (fault injection hook)")
    torch = sys.modules.get("torch")  # fn may have imported torch since the worker started
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    return fn(item)


def _run_unit_pickled(fn: Callable[[T], R], item: T, inject: str | None) -> bytes:
    """:func:`run_unit` for Ray: the result pickled in-band, so the driver owns its memory.

    Ray hands numpy arrays back as zero-copy views into its object store; those must not outlive
    ``ray.shutdown``, which the backend may call before the caller is done with its results.
    """
    return pickle.dumps(run_unit(fn, item, inject), protocol=pickle.HIGHEST_PROTOCOL)


class _Ledger:
    """Attempt counts per unit, the retry decision and the failure message (shared by all backends)."""

    def __init__(self, items: Sequence, describe: Callable, retries: int, faults: Sequence[Fault]) -> None:
        if not isinstance(retries, int) or retries < 0:
            raise KinofleetError(f"retries: expected a non-negative integer, got {retries!r}")
        self.items, self.describe, self.retries = items, describe, retries
        self.runs = [0] * len(items)  # times each unit was started
        self.failures = [0] * len(items)  # failures charged to each unit
        self.faults = {f.unit: f for f in faults}
        if self.faults:
            known = {describe(x) for x in items}
            self.faults = {u: f for u, f in self.faults.items() if u in known}

    def start(self, i: int) -> str | None:
        """Count a run of unit ``i``; returns the fault to inject into it, if any."""
        run = self.runs[i]
        self.runs[i] += 1
        fault = self.faults.get(self.describe(self.items[i])) if self.faults else None
        return fault.mode if fault is not None and run < fault.runs else None

    def failed(self, i: int, reason: str) -> None:
        """Charge a failure to unit ``i``; raises :class:`BackendError` when it has no retries left."""
        self.failures[i] += 1
        n = self.failures[i]
        if n > self.retries:
            raise BackendError(f"{self.describe(self.items[i])} failed after {n} attempt{'s' * (n > 1)}: {reason}")


# --- local ------------------------------------------------------------------------------------
class SerialBackend:
    """Runs every unit in this process, in order (``open_backend("local", workers=1)``)."""

    name = "local"
    workers = 1

    def __init__(self, faults: Sequence[Fault] = ()) -> None:
        self.faults = tuple(faults)

    def map(self, fn, items, *, describe=str, retries=DEFAULT_RETRIES, progress=None) -> list:
        ledger = _Ledger(items, describe, retries, self.faults)
        if any(f.mode == "exit" for f in ledger.faults.values()):
            raise KinofleetError("fault injection: an 'exit' fault kills the process running the unit; "
                                 "it needs worker processes (local with workers >= 2, or ray)")  # fmt: skip
        results = []
        for i, item in enumerate(items):
            while True:
                inject = ledger.start(i)
                try:
                    result = run_unit(fn, item, inject) if inject else fn(item)  # no thread change in-process
                except KinofleetError:
                    raise
                except Exception as e:
                    ledger.failed(i, _reason(e))
                    continue
                break
            results.append(result)
            if progress:
                progress(i)
        return results

    def close(self) -> None:
        pass


class ProcessPoolBackend:
    """A ``forkserver`` process pool on this machine, one torch thread per worker.

    At most ``workers`` units are submitted at a time, so when a worker dies (the pool breaks and
    takes every running unit with it) the suspects are the few units that were running. The pool is
    created on the first :meth:`map` and re-created after a break.
    """

    name = "local"

    def __init__(self, workers: int, preload: Sequence[str] = (), faults: Sequence[Fault] = ()) -> None:
        import multiprocessing as mp

        self.workers = workers
        self.faults = tuple(faults)
        self._ctx = mp.get_context("forkserver")
        if preload or _always_preload:  # takes effect when the forkserver starts (once per driver process)
            self._ctx.set_forkserver_preload(list(dict.fromkeys([*_always_preload, *preload])))
        self._pool = None
        self._alive_pipe: tuple | None = None  # (read end sent to the workers, write end kept here)

    def _get_pool(self):
        from concurrent.futures import ProcessPoolExecutor

        if self._pool is None:
            # the write end stays in this process only (forkserver workers get just the fds sent to
            # them, and it is not inheritable by exec'd children): its close is the driver's death
            self._alive_pipe = self._ctx.Pipe(duplex=False)
            self._pool = ProcessPoolExecutor(
                self.workers, mp_context=self._ctx, initializer=init_worker, initargs=(self._alive_pipe[0],)
            )
        return self._pool

    def _close_alive_pipe(self) -> None:
        """Close the driver-alive pipe once its pool is shut down (a straggling worker then exits)."""
        pipe, self._alive_pipe = self._alive_pipe, None
        for conn in pipe or ():
            conn.close()

    def _kill_pool(self) -> None:
        """Cancel queued units and terminate the workers now (a running unit may take minutes)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list(getattr(pool, "_processes", {}).values())  # the executor has no public kill
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            if p.is_alive():
                p.terminate()
        for p in processes:
            p.join(timeout=5)
        self._close_alive_pipe()

    def map(self, fn, items, *, describe=str, retries=DEFAULT_RETRIES, progress=None) -> list:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        ledger = _Ledger(items, describe, retries, self.faults)
        results: list[Any] = [None] * len(items)
        pending = deque(range(len(items)))
        isolated: set[int] = set()  # units to run alone: they were running when the pool broke
        inflight: dict = {}  # Future -> item index

        def settle(fut, died: list[int]) -> None:
            i = inflight.pop(fut)
            exc = fut.exception()
            if exc is None:
                results[i] = fut.result()
                isolated.discard(i)
                if progress:
                    progress(i)
            elif isinstance(exc, BrokenProcessPool):
                died.append(i)
            elif isinstance(exc, KinofleetError):
                raise exc
            else:
                ledger.failed(i, _reason(exc))
                pending.appendleft(i)

        try:
            while pending or inflight:
                while pending and len(inflight) < self.workers:
                    i = pending[0]
                    if inflight and (i in isolated or not isolated.isdisjoint(inflight.values())):
                        break
                    pending.popleft()
                    inflight[self._get_pool().submit(run_unit, fn, items[i], ledger.start(i))] = i
                done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
                died: list[int] = []
                for fut in done:
                    settle(fut, died)
                if died:  # the pool is broken: every unit still in it fails the same way, soon
                    for fut in wait(list(inflight))[0]:
                        settle(fut, died)
                    self._kill_pool()
                    if len(died) == 1:
                        ledger.failed(died[0], "its worker process died")
                    isolated.update(died)
                    pending.extendleft(sorted(died, reverse=True))
        except BaseException:
            for fut in inflight:
                fut.cancel()
            self._kill_pool()
            raise
        return results

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
        self._close_alive_pipe()


# --- Ray --------------------------------------------------------------------------------------
class RayBackend:
    """Ray tasks of one CPU each; results gathered in item order by the driver.

    At most ``2 × workers`` tasks are submitted at a time (results are fetched and released as
    they finish, so the object store holds a few results, not the whole run).
    """

    name = "ray"

    def __init__(self, ray_module, workers: int, owns_connection: bool, faults: Sequence[Fault] = ()) -> None:
        self._ray = ray_module
        self.workers = workers
        self.faults = tuple(faults)
        self.owns_connection = owns_connection  # True: this backend called ray.init, and will call ray.shutdown
        self._remote = ray_module.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(_run_unit_pickled)

    def map(self, fn, items, *, describe=str, retries=DEFAULT_RETRIES, progress=None) -> list:
        ray = self._ray
        from ray.exceptions import RayError, RayTaskError

        ledger = _Ledger(items, describe, retries, self.faults)
        results: list[Any] = [None] * len(items)
        pending = deque(range(len(items)))
        inflight: dict = {}  # ObjectRef -> item index
        window = 2 * self.workers
        fn_ref = ray.put(fn)  # shipped once, not with every task
        try:
            while pending or inflight:
                while pending and len(inflight) < window:
                    i = pending.popleft()
                    inflight[self._remote.remote(fn_ref, items[i], ledger.start(i))] = i
                ready, _ = ray.wait(list(inflight), num_returns=1)
                for ref in ready:
                    i = inflight.pop(ref)
                    try:
                        results[i] = pickle.loads(ray.get(ref))
                    except RayTaskError as e:  # the unit raised
                        cause = e.cause if isinstance(getattr(e, "cause", None), BaseException) else e
                        if isinstance(cause, KinofleetError):
                            raise cause from None
                        ledger.failed(i, _reason(cause))
                        pending.appendleft(i)
                        continue
                    except RayError as e:  # the worker (or its node) died
                        ledger.failed(i, f"its worker process died ({type(e).__name__})")
                        pending.appendleft(i)
                        continue
                    if progress:
                        progress(i)
        except BaseException:
            _cancel_all(ray, list(inflight))
            raise
        return results

    def close(self) -> None:
        if self.owns_connection and self._ray.is_initialized():
            self._ray.shutdown()


def _cancel_all(ray, refs: list, rounds: int = 4, settle_s: float = 0.5) -> None:
    """Force-cancel ``refs``, then cancel again any that have not ended after ``settle_s``.

    Ray's cancel is best effort: a task being handed to a worker at the moment of the cancel can
    miss it and run to the end (measured: about 1 interrupt in 6 on a local 2-CPU instance). A
    cancelled task's reference becomes ready, so the ones still pending after a short wait are
    the ones that escaped; a few rounds bound the interrupt path to ``rounds × settle_s`` seconds.
    """
    for _ in range(rounds):
        for ref in refs:
            with suppress(Exception):  # the task may have finished meanwhile
                ray.cancel(ref, force=True)
        with suppress(Exception):
            _, refs = ray.wait(refs, num_returns=len(refs), timeout=settle_s)
        if not refs:
            return


def _connect_ray(workers: int | None, address: str | None):
    """Connect to (or start) Ray; returns (ray module, workers, whether we called ray.init).

    Called by :func:`open_backend` after :func:`check_backend`, which reports a missing Ray."""
    import ray

    address = address or os.environ.get("RAY_ADDRESS") or None
    owns = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
        try:
            if address:
                ray.init(address=address, **kw)
            else:
                ray.init(num_cpus=workers or default_workers(), include_dashboard=False, **kw)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = f"the Ray cluster at --address {address}" if address else "a local Ray instance"
            raise KinofleetError(f"cannot start or reach {where}: {_reason(e)}") from None
        owns = True
    cpus = int(ray.cluster_resources().get("CPU", 1))
    return ray, max(1, min(workers, cpus) if workers else cpus), owns


def check_backend(kind: str, *, workers: int | None = None, address: str | None = None) -> None:
    """Check backend arguments before any work starts (a long stage may precede the backend's use)."""
    if kind not in KINDS:
        raise KinofleetError(f"--backend: expected one of {', '.join(KINDS)}, got {kind!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise KinofleetError(f"--workers: expected a positive count, got {workers!r}")
    if address is not None and kind != "ray":
        raise KinofleetError(f"--address {address}: only meaningful with --backend ray")
    if kind == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise KinofleetError(RAY_MISSING) from None


def runs_in_workers(kind: str, workers: int | None) -> bool:
    """Whether :func:`open_backend` with these arguments runs its units in other processes (not in this one)."""
    return kind == "ray" or (default_workers() if workers is None else workers) > 1


@contextmanager
def open_backend(
    kind: str = "local",
    *,
    workers: int | None = None,
    address: str | None = None,
    preload: Sequence[str] = (),
    faults: Sequence[Fault] | None = None,
) -> Iterator[Backend]:
    """Open a backend for the ``with`` block and close it afterwards (issue 8).

    ``kind``: ``local`` or ``ray``. ``workers``: units at a time (default: this machine's cores;
    for Ray the CPUs of the local instance it starts, or a cap on a cluster's CPUs). ``address``:
    a Ray cluster (``auto``, ``HOST:PORT``, ``ray://HOST:10001``; default ``RAY_ADDRESS`` or a new
    local instance); an existing ``ray.init`` in this process is reused and left open.
    ``preload``: modules the local forkserver imports once (e.g. ``["kinofleet.sim.simulator"]``).
    ``faults``: the test hook (default: ``KINOFLEET_FAULTS``).
    """
    check_backend(kind, workers=workers, address=address)
    faults = faults_from_env() if faults is None else tuple(faults)
    backend: SerialBackend | ProcessPoolBackend | RayBackend
    if kind == "ray":
        ray, n, owns = _connect_ray(workers, address)
        backend = RayBackend(ray, n, owns, faults)
    else:
        n = default_workers() if workers is None else workers
        backend = SerialBackend(faults) if n == 1 else ProcessPoolBackend(n, preload, faults)
    try:
        yield backend
    finally:
        backend.close()


def map_on(
    backend: Backend | str | None,
    fn: Callable[[T], R],
    items: Sequence[T],
    *,
    workers: int | None = None,
    address: str | None = None,
    preload: Sequence[str] = (),
    describe: Callable[[T], str] = str,
    progress: Callable[[int], None] | None = None,
) -> list[R]:
    """``backend.map(fn, items)`` on an open backend, or on one opened for this call by name.

    ``backend``: an open :class:`Backend` (``workers`` and ``preload`` are then unused and
    ``address`` must be None: the backend already has them), or ``"local"`` / ``"ray"`` / None
    (local). A local pool gets at most ``len(items)`` workers; Ray gets ``workers`` as given
    (None: the cluster's CPUs).
    """
    if backend is None or isinstance(backend, str):
        kind = backend or "local"
        n = workers
        if kind == "local":
            n = min(default_workers() if workers is None else workers, max(1, len(items)))
        with open_backend(kind, workers=n, address=address, preload=preload) as opened:
            return opened.map(fn, items, describe=describe, progress=progress)
    if address is not None:
        raise KinofleetError(f"--address {address}: give it to open_backend, not with an open backend")
    return backend.map(fn, items, describe=describe, progress=progress)
