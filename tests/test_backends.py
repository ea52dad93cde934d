"""Execution backends (issue 8): the local backend's order, retries, failure naming and clean interrupt."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from kinofleet.backends import (
    FAULTS_ENV,
    RAY_MISSING,
    BackendError,
    Fault,
    ProcessPoolBackend,
    SerialBackend,
    faults_from_env,
    map_on,
    open_backend,
)
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.sim.simulator import TrajectoryChunk, simulate_fleet


def _cli(args: list[str]):
    """The CLI on ``args``; imported here, not at the top: pool workers import this module to find
    their unit functions, and the CLI pulls in torch and every command (seconds of start-up)."""
    from kinofleet.cli import app

    return CliRunner().invoke(app, args)


SPECS = (VehicleSpec.create("v1", [1.0, 0.75, 1.0]), VehicleSpec.create("v2", [2.5, 0.65, 1.4]))


# --- units of work (top level, so worker processes can unpickle them) ---------------------------
def square(x: int) -> int:
    return x * x


def slow_square(x: int) -> int:
    time.sleep(0.02 * (5 - x % 5))  # later items finish first: the order must come from the items
    return x * x


def log_call(item: tuple[str, int]) -> int:
    """Append one line per call to ``item[0]`` (counts attempts across processes), return the value."""
    path, x = item
    with open(path, "a") as f:
        f.write(f"{x}\n")
    return x


def user_error(item: tuple[str, int]) -> int:
    log_call(item)
    raise KinofleetError(f"item {item[1]}: bad input")


def fails_first_time(item: tuple[str, int]) -> int:
    """A genuine exception (not the fault hook) on the first call for each item, then success."""
    marker = Path(item[0]) / f"ran-{item[1]}"
    if not marker.exists():
        marker.touch()
        raise OSError("transient failure")
    return item[1]


def sleep_and_mark(item: tuple[str, int]) -> int:
    time.sleep(0.3)
    Path(item[0], f"done-{item[1]}").touch()
    return item[1]


def name(x) -> str:
    return f"item {x}"


@pytest.fixture(params=[1, 2], ids=["serial", "pool"])
def local(request):
    with open_backend("local", workers=request.param) as backend:
        yield backend


# --- order and progress -------------------------------------------------------------------------
def test_open_backend_kinds():
    with open_backend("local", workers=1) as b:
        assert isinstance(b, SerialBackend) and (b.name, b.workers) == ("local", 1)
    with open_backend("local", workers=2) as b:
        assert isinstance(b, ProcessPoolBackend) and (b.name, b.workers) == ("local", 2)


@pytest.mark.slow
def test_results_in_item_order_and_progress_once_per_item(local):
    seen = []
    out = local.map(slow_square, list(range(10)), describe=name, progress=seen.append)
    assert out == [x * x for x in range(10)]
    assert sorted(seen) == list(range(10))
    assert local.map(square, []) == []


@pytest.mark.slow
def test_pool_runs_units_in_worker_processes_with_one_torch_thread():
    with open_backend("local", workers=2) as b:
        pids = b.map(_pid, list(range(6)))
        threads = b.map(_torch_threads, [0, 1])
    assert os.getpid() not in pids and len(set(pids)) <= 2
    assert threads == [1, 1]


def _pid(_):
    return os.getpid()


def _torch_threads(_):
    import torch

    return torch.get_num_threads()


def imported(names: list[str]) -> list[str]:
    """Which of ``names`` this (worker) process has imported, without importing them."""
    return [n for n in names if n in sys.modules]


def test_preload_forkserver_reaches_pools_started_after_it():
    """The forkserver starts once, with the first pool's preload: preload_forkserver's modules go into
    every pool's list, so a training pool after a simulating one still forks with torch imported."""
    import subprocess

    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from kinofleet.backends import ProcessPoolBackend, preload_forkserver\n"
        "from test_backends import imported\n"
        "preload_forkserver(['tabnanny'])\n"
        "b = ProcessPoolBackend(2, preload=['pyclbr'])\n"
        "try:\n"
        "    print(b.map(imported, [['tabnanny', 'pyclbr', 'mailcap']])[0])\n"
        "finally:\n"
        "    b.close()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['tabnanny', 'pyclbr']"  # both preloads; a module nobody named is absent


# --- retries and failure messages ---------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2], ids=["serial", "pool"])
def test_unit_that_raises_is_retried_then_named(workers):
    items = list(range(5))
    with open_backend("local", workers=workers, faults=[Fault("item 3", "raise", runs=2)]) as b:
        assert b.map(square, items, describe=name) == [x * x for x in items]  # the third attempt succeeds
    with open_backend("local", workers=workers, faults=[Fault("item 3", "raise", runs=3)]) as b:
        with pytest.raises(BackendError) as e:
            b.map(square, items, describe=name)
        assert str(e.value) == "item 3 failed after 3 attempts: InjectedFault: injected fault (fault injection hook)"
        with pytest.raises(BackendError, match=r"^item 3 failed after 1 attempt: "):
            b.map(square, items, describe=name, retries=0)


@pytest.mark.slow
def test_genuine_exception_is_retried(local, tmp_path):
    items = [(str(tmp_path), i) for i in range(4)]
    assert local.map(fails_first_time, items, describe=lambda it: f"item {it[1]}") == [0, 1, 2, 3]


@pytest.mark.slow
def test_user_error_is_raised_unchanged_without_retries(local, tmp_path):
    log = tmp_path / "calls.txt"
    with pytest.raises(KinofleetError) as e:
        local.map(user_error, [(str(log), 7)], describe=lambda it: f"item {it[1]}")
    assert type(e.value) is KinofleetError and str(e.value) == "item 7: bad input"
    assert log.read_text() == "7\n"  # one attempt only: bad input does not get better


@pytest.mark.slow
def test_killed_worker_is_retried_and_results_complete():
    with open_backend("local", workers=2, faults=[Fault("item 3", "exit", runs=1)]) as b:
        assert b.map(slow_square, list(range(8)), describe=name) == [x * x for x in range(8)]
        # the pool was rebuilt after the break and still serves later maps
        assert b.map(square, [2, 3]) == [4, 9]


@pytest.mark.slow
def test_always_dying_unit_is_named_and_innocent_neighbours_are_not_blamed():
    """A broken pool takes every running unit with it; only the unit that dies alone is charged."""
    for bad in (0, 3):  # first unit (starts beside unit 1) and a middle one
        faults = [Fault(f"item {bad}", "exit", runs=99)]
        with open_backend("local", workers=2, faults=faults) as b, pytest.raises(BackendError) as e:
            b.map(slow_square, list(range(6)), describe=name)
        assert str(e.value) == f"item {bad} failed after 3 attempts: its worker process died"


def test_serial_backend_refuses_exit_faults():
    with open_backend("local", workers=1, faults=[Fault("item 1", "exit")]) as b:
        with pytest.raises(KinofleetError, match="needs worker processes"):
            b.map(square, [0, 1], describe=name)
        assert b.map(square, [5]) == [25]  # a fault on a unit not in this map is ignored


@pytest.mark.slow
def test_interrupt_cancels_outstanding_units_and_kills_the_pool(tmp_path):
    items = [(str(tmp_path), i) for i in range(10)]

    def interrupt(_i):
        raise KeyboardInterrupt

    with open_backend("local", workers=2) as b:
        # (no wall-clock bound: the pool's start-up under a loaded CI machine took 2.1 s once; the
        # count of finished units below is what shows the cancellation)
        with pytest.raises(KeyboardInterrupt):
            b.map(sleep_and_mark, items, progress=interrupt)
        assert b._pool is None  # workers terminated, not left running
        time.sleep(0.7)  # a unit still running somewhere would finish in this time
        assert len(list(tmp_path.glob("done-*"))) <= 3  # 10 units, 2 workers: only the first ones ran
        assert b.map(square, [4]) == [16]


# --- input checks -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"kind": "dask"}, "--backend: expected one of local, ray, got 'dask'"),
        ({"workers": 0}, "--workers: expected a positive count, got 0"),
        ({"address": "auto"}, "--address auto: only meaningful with --backend ray"),
    ],
)
def test_open_backend_rejects_bad_arguments(kwargs, fragment):
    with pytest.raises(KinofleetError, match=fragment), open_backend(**kwargs):
        pass


def test_map_on_opens_a_backend_by_name_or_uses_an_open_one():
    seen = []
    assert map_on("local", square, [1, 2, 3], workers=2, progress=seen.append) == [1, 4, 9]
    assert sorted(seen) == [0, 1, 2]
    assert map_on(None, square, [], workers=2) == []  # no items: nothing to start
    with open_backend("local", workers=1) as b:
        assert map_on(b, square, [5]) == [25]
        with pytest.raises(KinofleetError, match="--address auto: give it to open_backend"):
            map_on(b, square, [5], address="auto")
    with pytest.raises(KinofleetError, match="--backend: expected one of local, ray, got 'dask'"):
        map_on("dask", square, [5])


def test_negative_retries_rejected():
    with open_backend("local", workers=1) as b, pytest.raises(KinofleetError, match="retries: expected a non-negative"):
        b.map(square, [1], retries=-1)


def test_faults_from_env_parses_and_validates(monkeypatch):
    text = '[{"unit": "vehicle v1, trajectory 2", "mode": "exit", "runs": 1}, {"unit": "cell a", "mode": "raise"}]'
    assert faults_from_env(text) == (Fault("vehicle v1, trajectory 2", "exit", 1), Fault("cell a", "raise", 1))
    monkeypatch.setenv(FAULTS_ENV, '[{"unit": "u", "runs": 5}]')
    assert faults_from_env() == (Fault("u", "exit", 5),)
    with open_backend("local", workers=1) as b:
        assert b.faults == (Fault("u", "exit", 5),)
    monkeypatch.delenv(FAULTS_ENV)
    assert faults_from_env() == ()
    for bad, fragment in [
        ("{", "not valid JSON"),
        ('{"unit": "u"}', "expected a JSON list"),
        ('[{"unit": "u", "mode": "boom"}]', "mode must be one of exit, raise"),
        ('[{"unit": "u", "runs": -1}]', "runs must be a non-negative integer"),
        ('[{"unit": "u", "when": 1}]', "unknown field(s) when"),
    ]:
        with pytest.raises(KinofleetError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
            faults_from_env(bad)


def test_ray_backend_without_ray_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(KinofleetError) as e, open_backend("ray"):
        pass
    assert str(e.value) == RAY_MISSING and "pip install ray==2.60.0" in RAY_MISSING
    r = _cli(["simulate", str(tmp_path / "f"), "--vehicle", "a=1,0.75,1", "--backend", "ray"])
    assert r.exit_code == 2 and r.stderr.strip() == f"error: {RAY_MISSING}"
    assert not (tmp_path / "f").exists()
    # build-kb and reproduce say so before their first (long) stage, not when they reach the backend
    r = _cli(["build-kb", str(tmp_path / "fleet"), "--out", str(tmp_path / "kb"), "--backend", "ray"])
    assert r.exit_code == 2 and r.stderr.strip() == f"error: {RAY_MISSING}"
    r = _cli(["reproduce", "--profile", "quick", "--out", str(tmp_path / "r"), "--backend", "ray"])
    assert r.exit_code == 2 and r.stderr.strip() == f"error: {RAY_MISSING}"
    assert not (tmp_path / "kb").exists() and not (tmp_path / "r").exists()


# --- the simulator through the backend ----------------------------------------------------------
def test_chunk_descriptions():
    spec = SPECS[0]
    assert TrajectoryChunk(spec, (8, 9, 10, 11, 12, 13, 14, 15), 0, 20.0).describe() == "vehicle v1, trajectories 8-15"
    assert TrajectoryChunk(spec, (3,), 0, 20.0).describe() == "vehicle v1, trajectory 3"


@pytest.mark.slow
def test_simulation_identical_across_workers_chunks_and_a_killed_worker():
    ref = simulate_fleet(SPECS, 4, seed=3, duration=1.5, workers=1)
    faults = [Fault("vehicle v2, trajectories 2-3", "exit", 1), Fault("vehicle v1, trajectories 0-1", "raise", 2)]
    with open_backend("local", workers=2, faults=faults) as b:
        got = simulate_fleet(SPECS, 4, seed=3, duration=1.5, backend=b, chunk_size=2)
    by_name = simulate_fleet(SPECS, 4, seed=3, duration=1.5, workers=2, backend="local")  # opened for the call
    for r, g, h in zip(ref, got, by_name):
        assert r.spec == g.spec == h.spec and r.n_trajectories == g.n_trajectories == 4
        np.testing.assert_array_equal(r.rows, g.rows)
        np.testing.assert_array_equal(r.rows, h.rows)


@pytest.mark.slow
def test_cli_simulate_failing_chunk_names_it_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(FAULTS_ENV, json.dumps([{"unit": "vehicle b, trajectory 1", "mode": "exit", "runs": 99}]))
    out = tmp_path / "fleet"
    args = ["simulate", str(out), "--vehicle", "a=1,0.75,1", "--vehicle", "b=2,0.7,1.2", "--trajectories", "3"]
    r = _cli([*args, "--duration", "1", "--workers", "2"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    last = r.stderr.strip().splitlines()[-1]
    assert last == "error: vehicle b, trajectory 1 failed after 3 attempts: its worker process died", r.stderr
    assert not out.exists()  # no partial dataset


# --- the benchmark suite's runner (issue 8, part 3) ---------------------------------------------
def test_benchmark_runner_discovers_every_bench_module_and_checks_targets():
    from benchmarks.__main__ import check_target, discover

    assert {"sim", "ray", "encoder", "import", "adapt", "inference"} <= set(discover())
    assert check_target(17.0, "< 20") is True and check_target(20.0, "< 20") is False
    assert check_target(1.2, "<= 1.2") is True and check_target(1.7, ">= 1.7") is True
    assert check_target(0.9, "> 1") is False and check_target(5.0, None) is None
    with pytest.raises(ValueError, match="expected '<op> <number>'"):
        check_target(1.0, "about 3")
