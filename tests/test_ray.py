"""The Ray backend (issue 8) on a real local Ray cluster, started once for this file.

`simulate --backend ray` writes the same tables as the local backend; a worker killed on its
first attempt is retried and the dataset is complete; a unit that always fails ends the run with
its name and writes nothing; an interrupt cancels outstanding tasks and leaves a connection that
the backend did not open alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from kinofleet.backends import FAULTS_ENV, BackendError, Fault, RayBackend, open_backend
from kinofleet.cli import app
from kinofleet.errors import KinofleetError

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow

VEHICLES = ["--vehicle", "a=1,0.75,1", "--vehicle", "b=2.5,0.65,1.4"]
SIM = [*VEHICLES, "--trajectories", "4", "--duration", "1.5", "--seed", "5"]


@pytest.fixture(scope="module")
def ray_cluster():
    """A 2-CPU local Ray instance with a small object store, shared by the tests of this file."""
    if ray.is_initialized():
        ray.shutdown()
    tests = str(Path(__file__).parent)  # workers unpickle this file's unit functions by module name
    ray.init(
        num_cpus=2, include_dashboard=False, object_store_memory=80 * 2**20, log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")]))}},
    )  # fmt: skip
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_fleet(tmp_path_factory) -> Path:
    """The reference dataset, written by the local backend (process pool of 2)."""
    out = tmp_path_factory.mktemp("local") / "fleet"
    r = CliRunner().invoke(app, ["simulate", str(out), *SIM, "--workers", "2"])
    assert r.exit_code == 0, r.output
    return out


def assert_same_dataset(a: Path, b: Path) -> None:
    meta_a, meta_b = (json.loads((p / "fleet.json").read_text()) for p in (a, b))
    assert meta_a == meta_b  # counts, sha256 of every file, metric scales
    for v in meta_a["vehicles"]:
        ta, tb = pq.read_table(a / v["file"]), pq.read_table(b / v["file"])
        assert ta.num_rows == 4 * 30 and ta.equals(tb)


# --- units of work ------------------------------------------------------------------------------
def cube(x: int) -> int:
    return x**3


def user_error(item: tuple[str, int]) -> int:
    with open(item[0], "a") as f:
        f.write(f"{item[1]}\n")
    raise KinofleetError(f"cell {item[1]}: bad input")


def slow_mark(item: tuple[str, int]) -> int:
    # long against Ray's cancel latency (a 0.5 s task could finish before a force-cancel landed: flaky)
    time.sleep(2.0)
    Path(item[0], f"done-{item[1]}").touch()
    return item[1]


# --- simulate --backend ray ---------------------------------------------------------------------
def test_simulate_ray_writes_the_same_dataset_as_local(ray_cluster, local_fleet, tmp_path):
    out = tmp_path / "fleet"
    r = CliRunner().invoke(app, ["simulate", str(out), *SIM, "--backend", "ray"])
    assert r.exit_code == 0, r.output
    assert "simulating (ray, 2 workers)" in r.stderr
    assert_same_dataset(local_fleet, out)
    assert ray.is_initialized()  # the test's cluster: not ours to shut down


def test_killed_task_is_retried_and_dataset_complete(ray_cluster, local_fleet, tmp_path, monkeypatch):
    faults = [{"unit": "vehicle b, trajectory 2", "mode": "exit", "runs": 1}]
    monkeypatch.setenv(FAULTS_ENV, json.dumps(faults))
    out = tmp_path / "fleet"
    r = CliRunner().invoke(app, ["simulate", str(out), *SIM, "--backend", "ray"])
    assert r.exit_code == 0, r.output
    assert_same_dataset(local_fleet, out)


def test_always_failing_task_is_named_and_nothing_written(ray_cluster, tmp_path, monkeypatch):
    faults = [{"unit": "vehicle a, trajectory 3", "mode": "exit", "runs": 99}]
    monkeypatch.setenv(FAULTS_ENV, json.dumps(faults))
    out = tmp_path / "fleet"
    r = CliRunner().invoke(app, ["simulate", str(out), *SIM, "--backend", "ray"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.stderr.strip().splitlines()[-1] == (
        "error: vehicle a, trajectory 3 failed after 3 attempts: its worker process died (WorkerCrashedError)"
    )
    assert not out.exists()


def test_simulate_fleet_opens_the_named_backend(ray_cluster):
    from kinofleet.data.vehicle import VehicleSpec
    from kinofleet.sim.simulator import simulate_fleet

    specs = [VehicleSpec.create("a", [1, 0.75, 1])]
    ref = simulate_fleet(specs, 3, seed=2, duration=1.0, workers=1)[0]
    got = simulate_fleet(specs, 3, seed=2, duration=1.0, backend="ray")[0]  # reuses the module's cluster
    assert (ref.rows == got.rows).all() and ray.is_initialized()


def test_fleet_models_on_ray_equal_local(ray_cluster, local_fleet, tmp_path):
    """The knowledge base's per-vehicle models (build-kb, reproduce's kb stage) as Ray tasks."""
    import numpy as np
    from safetensors.numpy import load_file

    from kinofleet.data.dataset import FleetDataset
    from kinofleet.data.files import WEIGHTS_FILE
    from kinofleet.fleet.vehicle_models import TrainConfig, train_fleet_models

    fleet, cfg = FleetDataset.open(local_fleet), TrainConfig(steps=12, batch_size=8, eval_every=6)
    local = train_fleet_models(fleet, tmp_path / "local", seed=2, workers=2, config=cfg)
    on_ray = train_fleet_models(fleet, tmp_path / "ray", seed=2, config=cfg, backend="ray")
    assert list(local) == list(on_ray) == ["a", "b"]
    for name in local:
        w_local, w_ray = (load_file(str(tmp_path / d / name / WEIGHTS_FILE)) for d in ("local", "ray"))
        assert w_local.keys() == w_ray.keys() and all(np.array_equal(w_local[k], w_ray[k]) for k in w_local)
        assert local[name]["training"]["steps_run"] == on_ray[name]["training"]["steps_run"]


# --- the backend API on Ray ---------------------------------------------------------------------
def test_map_order_progress_and_raised_exceptions(ray_cluster, tmp_path):
    with open_backend("ray") as b:
        assert isinstance(b, RayBackend) and b.workers == 2 and not b.owns_connection
        seen = []
        assert b.map(cube, list(range(9)), progress=seen.append) == [x**3 for x in range(9)]
        assert sorted(seen) == list(range(9))
    cell = lambda x: f"cell {x}"  # noqa: E731
    with open_backend("ray", faults=[Fault("cell 2", "raise", runs=3)]) as b, pytest.raises(BackendError) as e:
        b.map(cube, [1, 2, 3], describe=cell)
    assert str(e.value) == "cell 2 failed after 3 attempts: InjectedFault: injected fault (fault injection hook)"
    with open_backend("ray", faults=[Fault("cell 2", "raise", runs=2)]) as b:
        assert b.map(cube, [1, 2, 3], describe=cell) == [1, 8, 27]  # the third attempt succeeds
        log = tmp_path / "calls.txt"
        with pytest.raises(KinofleetError) as e:
            b.map(user_error, [(str(log), 4)])
    assert type(e.value) is KinofleetError and str(e.value) == "cell 4: bad input"
    assert log.read_text() == "4\n"  # bad input is not retried
    assert ray.is_initialized()


def test_interrupt_cancels_outstanding_tasks(ray_cluster, tmp_path):
    items = [(str(tmp_path), i) for i in range(12)]

    def interrupt(_i):
        raise KeyboardInterrupt

    with open_backend("ray") as b:
        with pytest.raises(KeyboardInterrupt):
            b.map(slow_mark, items, progress=interrupt)
        time.sleep(3.0)  # a task left running would finish in this time
        assert len(list(tmp_path.glob("done-*"))) <= 2
        assert b.map(cube, [3]) == [27]  # the connection still works


def test_backend_that_starts_ray_shuts_it_down():
    """In a fresh process (the module's cluster is this process's): open, run, close, ray is down."""
    code = (
        "import ray\n"
        "from kinofleet.backends import open_backend\n"
        "with open_backend('ray', workers=1) as b:\n"
        "    assert b.owns_connection and b.workers == 1 and b.map(abs, [-2]) == [2]\n"
        "    assert ray.cluster_resources()['CPU'] == 1  # its own instance, not the module's\n"
        "assert not ray.is_initialized()\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_reproduce_cells_on_ray_give_the_local_numbers(ray_cluster, tmp_path):
    """Experiment cells (method x vehicle x seed) as Ray tasks: the same tables as the local pool."""
    from kinofleet.experiments.profiles import load_profile
    from kinofleet.experiments.reproduce import reproduce
    from test_reproduce import _numbers, _tiny_profile

    profile = load_profile(_tiny_profile(tmp_path))
    local = reproduce(profile, tmp_path / "local", workers=2, tables=["I"])
    on_ray = reproduce(profile, tmp_path / "ray", backend="ray", workers=2, tables=["I"])
    assert _numbers(on_ray.results) == _numbers(local.results)
    assert ray.is_initialized()  # the cluster the test started is left running
