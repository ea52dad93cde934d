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
