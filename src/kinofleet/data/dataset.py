"""Fleet dataset: a folder of ``fleet.json`` plus one Parquet file per vehicle (docs/protocol.md §3).

Layout::

    FLEET_DIR/
      fleet.json              format, version, rate, vehicles (name, embodiment, configuration or
                              null, source, trajectory count, discarded count, file, size, sha256),
                              and the fleet-wide metric scales of docs/protocol.md §8
      vehicles/NAME.parquet   long format, one row per logged step: traj, step, t, x, y, z, roll,
                              pitch, yaw, vx, vy, vz, wx, wy, wz, steer_cmd, speed_cmd

Every write goes to a temporary file in the same folder and is renamed into place, Parquet files
first and ``fleet.json`` last, so a dataset is never half-written: a reader sees the old fleet or
the new one. The reader validates everything it touches and raises :class:`KinofleetError` with a
one-line message naming the file and field.

    >>> ds = FleetDataset.open("fleet")                      # doctest: +SKIP
    >>> ds.names                                             # doctest: +SKIP
    ['train1', 'train2']
    >>> trajs = ds.transitions("train1")                     # list of Transitions, one per trajectory
"""

from __future__ import annotations

import hashlib
import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinofleet._version import __version__
from kinofleet.data.files import atomic_write_bytes, atomic_write_json, read_versioned_json
from kinofleet.data.schema import COLUMNS, FLOAT_COLUMNS, INDEX_COLUMNS, NAN_ALLOWED, RATE_HZ
from kinofleet.data.transitions import (
    TARGET_NAMES,
    Transitions,
    metric_scales,
    read_metric_scales,
    trajectory_transitions,
)
from kinofleet.data.vehicle import EMBODIMENTS, VehicleSpec, validate_configuration, validate_name
from kinofleet.errors import KinofleetError

FORMAT = "kinofleet-fleet"
FORMAT_VERSION = 1
META_FILE = "fleet.json"
VEHICLE_DIR = "vehicles"


# --- tables -------------------------------------------------------------------------------------
def rows_to_table(rows: np.ndarray, steps_per_traj: Sequence[int]):
    """(sum T_i, 15) float rows of consecutive trajectories -> a pyarrow Table in dataset schema."""
    import pyarrow as pa

    traj = np.concatenate([np.full(n, i, dtype=np.int32) for i, n in enumerate(steps_per_traj)])
    step = np.concatenate([np.arange(n, dtype=np.int32) for n in steps_per_traj])
    arrays = [pa.array(traj), pa.array(step)] + [
        pa.array(np.ascontiguousarray(rows[:, i], dtype=np.float64)) for i in range(len(FLOAT_COLUMNS))
    ]
    return pa.Table.from_arrays(arrays, names=list(COLUMNS))


def table_schema():
    import pyarrow as pa

    return pa.schema(
        [pa.field(c, pa.int32()) for c in INDEX_COLUMNS] + [pa.field(c, pa.float64()) for c in FLOAT_COLUMNS]
    )


def _parquet_bytes(table) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd", row_group_size=1 << 20)
    return sink.getvalue().to_pybytes()


@dataclass(frozen=True)
class VehicleEntry:
    """One vehicle's entry in ``fleet.json``."""

    spec: VehicleSpec
    trajectories: int
    file: str
    source: dict
    discarded: int = 0
    discarded_reasons: dict | None = None
    size: int | None = None
    sha256: str | None = None

    @property
    def name(self) -> str:
        return self.spec.name

    def to_json(self) -> dict:
        return {
            **self.spec.to_json(),
            "source": self.source,
            "trajectories": self.trajectories,
            "discarded": self.discarded,
            "discarded_reasons": self.discarded_reasons or {},
            "file": self.file,
            "size": self.size,
            "sha256": self.sha256,
        }


@dataclass(frozen=True)
class NewVehicle:
    """A vehicle to add to a dataset: its VehicleSpec, its rows and where they came from."""

    spec: VehicleSpec
    rows: np.ndarray  # (sum T_i, 15) FLOAT_COLUMNS
    steps_per_traj: tuple[int, ...]
    source: dict
    discarded: dict[str, int] | None = None


class FleetDataset:
    """A validated fleet dataset folder (read side); :func:`add_vehicles` is the write side."""

    def __init__(self, root: Path, meta: dict, vehicles: list[VehicleEntry]) -> None:
        self.root = root
        self.meta = meta
        self.vehicles = vehicles
        self._by_name = {v.name: v for v in vehicles}

    # -- opening and validation --
    @classmethod
    def open(cls, root: str | Path) -> FleetDataset:
        root = Path(root)
        meta_path = root / META_FILE
        if not root.is_dir():
            why = "it is a file" if root.exists() else "it does not exist"
            raise KinofleetError(f"{root}: not a fleet dataset folder ({why})")
        if not meta_path.is_file():
            raise KinofleetError(f"{meta_path}: missing; a fleet dataset folder holds {META_FILE}")
        meta = read_versioned_json(meta_path, FORMAT, FORMAT_VERSION)
        rate = meta.get("rate_hz")
        if not isinstance(rate, (int, float)) or not math.isclose(float(rate), RATE_HZ):
            raise KinofleetError(f"{meta_path}: field 'rate_hz' must be {RATE_HZ:g}, got {rate!r}")
        raw = meta.get("vehicles")
        if not isinstance(raw, list):
            raise KinofleetError(f"{meta_path}: field 'vehicles' must be a list")
        vehicles = [_parse_entry(meta_path, i, v) for i, v in enumerate(raw)]
        names = [v.name for v in vehicles]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise KinofleetError(f"{meta_path}: duplicate vehicle name(s) {', '.join(dup)}")
        return cls(root, meta, vehicles)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.vehicles]

    def vehicle(self, name: str) -> VehicleEntry:
        try:
            return self._by_name[name]
        except KeyError:
            raise KinofleetError(
                f"{self.root / META_FILE}: no vehicle named {name!r}; it holds {', '.join(self.names) or 'none'}"
            ) from None

    def resolve_vehicle(self, name: str | None) -> VehicleEntry:
        """The vehicle called ``name``, or the only vehicle of the dataset when ``name`` is None."""
        if name is not None:
            return self.vehicle(name)
        if len(self.vehicles) != 1:
            raise KinofleetError(
                f"{self.root / META_FILE}: holds {len(self.vehicles)} vehicles ({', '.join(self.names)}); "
                "pass --vehicle NAME"
            )
        return self.vehicles[0]

    def first_transitions(self, name: str, n: int, extended: bool = False) -> list[Transitions]:
        """The transitions of the first ``n`` trajectories of ``name`` (the new vehicle's few trajectories)."""
        entry = self.vehicle(name)
        if n < 1:
            raise KinofleetError(f"--trajectories: expected a positive count, got {n}")
        if n > entry.trajectories:
            raise KinofleetError(
                f"{self.root / entry.file}: vehicle {name!r} has {entry.trajectories} trajectories, {n} asked for"
            )
        return self.transitions(name, list(range(n)), extended)

    @property
    def metric_scales(self) -> np.ndarray:
        """Fleet-wide scales of the six target dimensions (docs/protocol.md §8)."""
        return read_metric_scales(self.meta.get("metric_scales"), str(self.root / META_FILE))

    # -- reading --
    def table(self, name: str):
        """The validated pyarrow Table of one vehicle."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        entry = self.vehicle(name)
        path = self.root / entry.file
        if not path.is_file():
            raise KinofleetError(f"{path}: missing Parquet file of vehicle {name!r}")
        if entry.size is not None and path.stat().st_size != entry.size:
            raise KinofleetError(
                f"{path}: {path.stat().st_size} bytes where fleet.json records {entry.size}; "
                "the file is truncated or was replaced"
            )
        data = path.read_bytes()
        if entry.sha256 is not None and hashlib.sha256(data).hexdigest() != entry.sha256:
            raise KinofleetError(
                f"{path}: sha256 differs from the one fleet.json records for vehicle {name!r}; "
                "the file was changed or is corrupt"
            )
        try:
            table = pq.read_table(pa.BufferReader(data))
        except (pa.ArrowException, OSError) as e:
            raise KinofleetError(f"{path}: not a readable Parquet file ({str(e).splitlines()[0]})") from None
        missing = [c for c in COLUMNS if c not in table.column_names]
        if missing:
            raise KinofleetError(f"{path}: missing column(s) {', '.join(missing)}; expected {', '.join(COLUMNS)}")
        schema = table_schema()
        table = table.select(list(COLUMNS))
        for f in schema:
            got = table.schema.field(f.name).type
            if got != f.type:
                if (
                    pa.types.is_integer(got)
                    and pa.types.is_integer(f.type)
                    or (pa.types.is_floating(got) and pa.types.is_floating(f.type))
                ):
                    continue
                raise KinofleetError(f"{path}: column {f.name!r} has type {got}, expected {f.type}")
        table = table.cast(schema)
        _validate_rows(path, table, entry.trajectories)
        return table

    def trajectories(self, name: str, indices: Sequence[int] | None = None) -> list[np.ndarray]:
        """One (T_i, 15) float array (FLOAT_COLUMNS) per trajectory, in trajectory order."""
        table = self.table(name)
        traj = table.column("traj").to_numpy()
        rows = np.stack([table.column(c).to_numpy() for c in FLOAT_COLUMNS], axis=1)
        bounds = np.flatnonzero(np.diff(traj)) + 1
        trajs = np.split(rows, bounds)
        if indices is None:
            return trajs
        n = len(trajs)
        bad = [i for i in indices if not 0 <= i < n]
        if bad:
            raise KinofleetError(
                f"{self.root / self.vehicle(name).file}: vehicle {name!r} has {n} trajectories, asked for index {bad[0]}"
            )
        return [trajs[i] for i in indices]

    def transitions(self, name: str, indices: Sequence[int] | None = None, extended: bool = False) -> list[Transitions]:
        """The transitions of each trajectory of ``name`` (docs/protocol.md §3)."""
        return [trajectory_transitions(r, extended) for r in self.trajectories(name, indices)]

    def summary(self, name: str) -> dict:
        """What ``kinofleet inspect`` shows for one vehicle: counts, duration and motion ranges.

        Speed and yaw rate are the transition-state finite differences (docs/protocol.md §3), so they exist
        for imported logs without velocities too.
        """
        entry = self.vehicle(name)
        trajs = self.trajectories(name)
        trans = [trajectory_transitions(r) for r in trajs if len(r) >= 3]
        states = np.concatenate([t.states for t in trans]) if trans else np.zeros((0, 4))

        def rng(x: np.ndarray, scale: float = 1.0) -> list[float] | None:
            return [float(x.min() * scale), float(x.max() * scale)] if len(x) else None

        steps = [len(r) for r in trajs]
        return {
            "name": name,
            "embodiment": entry.spec.embodiment,
            "configuration": None if entry.spec.configuration is None else list(entry.spec.configuration),
            "trajectories": entry.trajectories,
            "steps": int(sum(steps)),
            "duration_s": float(sum(steps) / RATE_HZ),
            "trajectory_duration_s": rng(np.asarray(steps, dtype=float), 1 / RATE_HZ),
            "speed_mps": rng(states[:, 3]),
            "yaw_rate_rps": rng(states[:, 2]),
            "roll_deg": rng(states[:, 0], 180 / math.pi),
            "pitch_deg": rng(states[:, 1], 180 / math.pi),
            "discarded": entry.discarded,
            "discarded_reasons": entry.discarded_reasons or {},
            "source": entry.source,
        }


def _parse_entry(meta_path: Path, i: int, v) -> VehicleEntry:
    where = f"{meta_path}: vehicles[{i}]"
    if not isinstance(v, dict):
        raise KinofleetError(f"{where} must be an object")
    for key in ("name", "embodiment", "configuration", "trajectories", "file", "source"):
        if key not in v:
            raise KinofleetError(f"{where}: missing field {key!r}")
    try:
        name = validate_name(v["name"], f"{where}.name")
    except KinofleetError as e:
        raise KinofleetError(str(e)) from None
    if v["embodiment"] not in EMBODIMENTS:
        raise KinofleetError(f"{where}.embodiment: {v['embodiment']!r} is not one of {', '.join(EMBODIMENTS)}")
    config = validate_configuration(v["configuration"], f"{where}.configuration")
    n = v["trajectories"]
    if not isinstance(n, int) or n < 1:
        raise KinofleetError(f"{where}.trajectories: expected a positive integer, got {n!r}")
    file = v["file"]
    if not isinstance(file, str) or Path(file).is_absolute() or ".." in Path(file).parts:
        raise KinofleetError(f"{where}.file: expected a relative path inside the dataset, got {file!r}")
    size, sha = v.get("size"), v.get("sha256")
    if size is not None and (not isinstance(size, int) or isinstance(size, bool) or size < 0):
        raise KinofleetError(f"{where}.size: expected the file's size in bytes (an integer), got {size!r}")
    if sha is not None and not (isinstance(sha, str) and len(sha) == 64):
        raise KinofleetError(f"{where}.sha256: expected 64 hex digits, got {sha!r}")
    return VehicleEntry(
        spec=VehicleSpec(name, config, v["embodiment"]),
        trajectories=n,
        file=file,
        source=v["source"] if isinstance(v["source"], dict) else {"description": str(v["source"])},
        discarded=int(v.get("discarded") or 0),
        discarded_reasons=v.get("discarded_reasons") or {},
        size=size,
        sha256=sha,
    )


def _validate_rows(path: Path, table, n_traj: int) -> None:
    import pyarrow.compute as pc

    traj = table.column("traj").to_numpy()
    step = table.column("step").to_numpy()
    if len(traj) == 0:
        raise KinofleetError(f"{path}: no rows")
    if (np.diff(traj) < 0).any():
        raise KinofleetError(f"{path}: column 'traj' must be non-decreasing (rows grouped by trajectory)")
    bounds = np.flatnonzero(np.diff(traj)) + 1
    starts = np.concatenate([[0], bounds])
    expected = np.arange(len(step)) - np.repeat(starts, np.diff(np.concatenate([starts, [len(step)]])))
    if not np.array_equal(step, expected):
        raise KinofleetError(f"{path}: column 'step' must count 0, 1, 2, ... within each trajectory")
    if len(starts) != n_traj:
        raise KinofleetError(f"{path}: {len(starts)} trajectories where fleet.json records {n_traj}")
    for c in FLOAT_COLUMNS:
        if c in NAN_ALLOWED:
            continue
        col = table.column(c)
        if col.null_count or not pc.all(pc.is_finite(col)).as_py():
            raise KinofleetError(f"{path}: column {c!r} holds NaN, infinite or null values")


# --- writing ------------------------------------------------------------------------------------
def _empty_meta() -> dict:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kinofleet_version": __version__,
        "rate_hz": RATE_HZ,
        "vehicles": [],
        "metric_scales": None,
    }


def check_new_names(root: str | Path, names: Sequence[str]) -> None:
    """Raise before any work if ``names`` clash with each other or with the dataset at ``root``."""
    root = Path(root)
    dup = sorted({n for n in names if list(names).count(n) > 1})
    if dup:
        raise KinofleetError(f"duplicate vehicle name(s) {', '.join(dup)}")
    if (root / META_FILE).exists():
        existing = set(FleetDataset.open(root).names)
        clash = sorted(set(names) & existing)
        if clash:
            raise KinofleetError(
                f"{root / META_FILE}: vehicle name(s) {', '.join(clash)} already in the dataset; choose other names"
            )
    elif root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise KinofleetError(f"{root}: exists and is not a fleet dataset; give a new or empty folder")


def add_vehicles(root: str | Path, vehicles: Sequence[NewVehicle]) -> FleetDataset:
    """Create the dataset at ``root`` or append ``vehicles`` to it, atomically; returns it reopened.

    Metric scales are recomputed over the whole fleet after the append.
    """
    root = Path(root)
    check_new_names(root, [v.spec.name for v in vehicles])
    if (root / META_FILE).exists():
        ds = FleetDataset.open(root)
        meta = ds.meta
        old_trans = [t for name in ds.names for t in ds.transitions(name)]
    else:
        meta, old_trans = _empty_meta(), []
    entries = list(meta["vehicles"])
    new_trans = []
    created_root = not root.exists()
    written: list[Path] = []
    try:
        for v in vehicles:
            file = f"{VEHICLE_DIR}/{v.spec.name}.parquet"
            data = _parquet_bytes(rows_to_table(v.rows, v.steps_per_traj))
            atomic_write_bytes(root / file, data)
            written.append(root / file)
            entries.append(_entry_json(v, file, data))
            offsets = np.cumsum([0, *v.steps_per_traj])
            new_trans += [trajectory_transitions(v.rows[a:b]) for a, b in zip(offsets[:-1], offsets[1:])]
        scales = metric_scales(old_trans + new_trans)
        meta = {**meta, "kinofleet_version": __version__, "vehicles": entries,
                "metric_scales": dict(zip(TARGET_NAMES, (float(s) for s in scales)))}  # fmt: skip
        atomic_write_json(root / META_FILE, meta)
    except BaseException:
        # Leave the folder as it was: the old fleet.json never listed these files.
        for path in written:
            path.unlink(missing_ok=True)
        if created_root:
            shutil.rmtree(root, ignore_errors=True)
        raise
    return FleetDataset.open(root)


def _entry_json(v: NewVehicle, file: str, data: bytes) -> dict:
    discarded = dict(v.discarded or {})
    return VehicleEntry(
        spec=v.spec,
        trajectories=len(v.steps_per_traj),
        file=file,
        source=v.source,
        discarded=sum(discarded.values()),
        discarded_reasons=discarded,
        size=len(data),
        sha256=hashlib.sha256(data).hexdigest(),
    ).to_json()


def simulation_source(seed: int, duration: float) -> dict:
    """The ``source`` record of simulated vehicles (fleet.json)."""
    import mujoco

    return {
        "kind": "simulated",
        "simulator": f"mujoco {mujoco.__version__}",
        "driver": "sinusoidal exploration (paper §V-A)",
        "seed": seed,
        "duration_s": duration,
        "kinofleet_version": __version__,
    }


def simulated_vehicles(results, *, seed: int, duration: float) -> list[NewVehicle]:
    """:class:`NewVehicle` records of :func:`kinofleet.sim.simulator.simulate_fleet` results, ready for :func:`add_vehicles`."""
    source = simulation_source(seed, duration)
    return [
        NewVehicle(r.spec, r.rows, (r.steps_per_trajectory,) * r.n_trajectories, source, r.discarded) for r in results
    ]
