"""Shared fixtures: small simulated fleets, built once per test session."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from kinofleet.dataset import FleetDataset, NewVehicle, add_vehicles
from kinofleet.simulator import simulate_fleet
from kinofleet.vehicle import VehicleSpec

SMALL_FLEET = (
    VehicleSpec.create("light", [0.8, 0.85, 1.0]),
    VehicleSpec.create("heavy", [3.5, 0.65, 1.5]),
)


def write_fleet(root: Path, specs, n_traj: int, *, seed: int = 0, duration: float = 10.0, workers: int = 1):
    results = simulate_fleet(specs, n_traj, seed=seed, duration=duration, workers=workers)
    source = {"kind": "simulated", "seed": seed}
    return add_vehicles(
        root,
        [
            NewVehicle(r.spec, r.rows, (r.steps_per_trajectory,) * r.n_trajectories, source, r.discarded)
            for r in results
        ],
    )


@pytest.fixture(scope="session")
def small_fleet_dir(tmp_path_factory) -> Path:
    """A two-vehicle dataset, 3 trajectories of 10 s each (read-only: copy it before changing it)."""
    root = tmp_path_factory.mktemp("fleet") / "fleet"
    write_fleet(root, SMALL_FLEET, 3)
    return root


@pytest.fixture
def fleet_copy(small_fleet_dir, tmp_path) -> Path:
    dst = tmp_path / "fleet"
    shutil.copytree(small_fleet_dir, dst)
    return dst


@pytest.fixture(scope="session")
def small_fleet(small_fleet_dir) -> FleetDataset:
    return FleetDataset.open(small_fleet_dir)


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` with its bytes (to assert a folder was left unchanged)."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --- kinodynamics models and adaptation (issue 4) ----------------------------------------------
ADAPT_NEIGHBOURS = (
    VehicleSpec.create("nb_light", [1.0, 0.75, 1.0]),
    VehicleSpec.create("nb_heavy", [3.0, 0.75, 1.0]),
)
ADAPT_NEW = VehicleSpec.create("mid", [2.0, 0.75, 1.0])


@pytest.fixture(scope="session")
def adapt_dirs(tmp_path_factory) -> dict[str, Path]:
    """A two-vehicle fleet (8 x 20 s each), a new vehicle between them: 3 adaptation trajectories
    (seed 1) and 4 test trajectories (seed 2) in separate datasets (read-only)."""
    root = tmp_path_factory.mktemp("adapt")
    write_fleet(root / "fleet", ADAPT_NEIGHBOURS, 8, seed=0, duration=20.0)
    write_fleet(root / "new", (ADAPT_NEW,), 3, seed=1, duration=20.0)
    write_fleet(root / "test", (ADAPT_NEW,), 4, seed=2, duration=20.0)
    return {"fleet": root / "fleet", "new": root / "new", "test": root / "test"}


def assert_user_error(result, fragment: str) -> None:
    """A CLI result that failed as bad input must: exit code 2, one ``error:`` line, no traceback."""
    assert result.exit_code == 2, result.output
    err = result.stderr
    assert "Traceback" not in result.output and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert fragment in err, err
