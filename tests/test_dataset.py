"""The fleet dataset format (docs/protocol.md §3): round trip, determinism, validation, atomic writes."""

import hashlib
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import SMALL_FLEET, snapshot, synthetic_vehicle, write_fleet
from kinofleet.data.dataset import FORMAT_VERSION, FleetDataset, NewVehicle, add_vehicles
from kinofleet.data.schema import COLUMNS, FLOAT_COLUMNS
from kinofleet.data.transitions import TARGET_NAMES
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError


def test_round_trip_rows_and_metadata(tmp_path):
    spec = VehicleSpec.create("rt", [1.2, 0.8, 1.1])
    res = synthetic_vehicle(spec, 2, seed=1, duration=2.0)
    ds = add_vehicles(tmp_path / "f", [NewVehicle(spec, res.rows, (40, 40), {"kind": "simulated"}, {"rollover": 1})])
    assert ds.names == ["rt"]
    entry = ds.vehicle("rt")
    assert entry.spec == spec and entry.trajectories == 2 and entry.discarded == 1
    trajs = ds.trajectories("rt")
    assert [len(t) for t in trajs] == [40, 40]
    assert np.array_equal(np.concatenate(trajs), res.rows)  # float64 bit-exact
    table = pq.read_table(tmp_path / "f" / entry.file)
    assert table.column_names == list(COLUMNS)
    assert table.schema.field("traj").type == pa.int32() and table.schema.field("x").type == pa.float64()
    meta = json.loads((tmp_path / "f" / "fleet.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION and meta["rate_hz"] == 20.0
    assert set(meta["metric_scales"]) == set(TARGET_NAMES)
    assert not list((tmp_path / "f").rglob("*.tmp"))  # no temporary files left behind


@pytest.mark.slow
def test_same_seed_identical_tables_any_worker_count(tmp_path):
    specs = SMALL_FLEET
    a = write_fleet(tmp_path / "a", specs, 4, seed=7, duration=3.0, workers=1)
    b = write_fleet(tmp_path / "b", specs, 4, seed=7, duration=3.0, workers=2)
    c = write_fleet(tmp_path / "c", specs[::-1], 4, seed=7, duration=3.0, workers=2)  # order does not matter
    for name in a.names:
        assert a.table(name).equals(b.table(name))
        assert a.table(name).equals(c.table(name))


def test_append_and_name_clash(fleet_copy):
    before = FleetDataset.open(fleet_copy)
    res = synthetic_vehicle(VehicleSpec.create("extra", [2.0, 0.7, 1.0]), 1, seed=0, duration=2.0)
    after = add_vehicles(fleet_copy, [NewVehicle(res.spec, res.rows, (40,), {"kind": "simulated"})])
    assert after.names == before.names + ["extra"]
    for name in before.names:
        assert after.table(name).equals(before.table(name))
    snap = snapshot(fleet_copy)
    with pytest.raises(KinofleetError, match="already in the dataset"):
        add_vehicles(fleet_copy, [NewVehicle(res.spec, res.rows, (40,), {"kind": "simulated"})])
    assert snapshot(fleet_copy) == snap


def test_metric_scales_cover_the_whole_fleet(small_fleet):
    scales = small_fleet.metric_scales
    y = np.concatenate([t.targets for n in small_fleet.names for t in small_fleet.transitions(n)])
    assert np.allclose(scales, np.maximum(y.std(0), 1e-3))


def _rehash(meta, pq_path, meta_path) -> None:
    """Record a rewritten Parquet file's size and sha256 in fleet.json (a deliberate edit)."""
    meta["vehicles"][0]["size"] = pq_path.stat().st_size
    meta["vehicles"][0]["sha256"] = hashlib.sha256(pq_path.read_bytes()).hexdigest()
    meta_path.write_text(json.dumps(meta))


def _break(root, how):
    meta_path = root / "fleet.json"
    meta = json.loads(meta_path.read_text())
    pq_path = root / meta["vehicles"][0]["file"]
    if how == "missing parquet":
        pq_path.unlink()
    elif how == "truncated parquet":
        data = pq_path.read_bytes()
        pq_path.write_bytes(data[: len(data) // 2])
    elif how.startswith("corrupt parquet"):
        data = bytearray(pq_path.read_bytes())
        data[-12:-8] = b"\xff\xff\xff\x7f"  # footer length
        pq_path.write_bytes(bytes(data))
        if how.endswith("hash rewritten"):  # fleet.json made to match: the Parquet reader's error
            _rehash(meta, pq_path, meta_path)
    elif how == "changed bytes same size":
        data = bytearray(pq_path.read_bytes())
        data[len(data) // 2 : len(data) // 2 + 10] = bytes(10)  # inside a column chunk: still readable
        pq_path.write_bytes(bytes(data))
    elif how == "other version":
        meta["format_version"] = 99
        meta_path.write_text(json.dumps(meta))
    elif how == "missing columns":
        table = pq.read_table(pq_path).drop_columns(["yaw", "speed_cmd"])
        pq.write_table(table, pq_path)
        _rehash(meta, pq_path, meta_path)
    elif how == "nan pose":
        table = pq.read_table(pq_path)
        x = table.column("x").to_numpy().copy()
        x[5] = np.nan
        table = table.set_column(table.column_names.index("x"), "x", pa.array(x))
        pq.write_table(table, pq_path)
        _rehash(meta, pq_path, meta_path)
    elif how == "bad json":
        meta_path.write_text("{not json")
    elif how == "bad configuration":
        meta["vehicles"][0]["configuration"] = [1.0, "x"]
        meta_path.write_text(json.dumps(meta))
    return meta["vehicles"][0]["name"]


@pytest.mark.parametrize(
    "how, fragment",
    [
        ("missing parquet", "missing Parquet file"),
        ("truncated parquet", "truncated"),
        ("corrupt parquet same size", "sha256 differs from the one fleet.json records for vehicle 'light'"),
        ("changed bytes same size", "the file was changed or is corrupt"),
        ("corrupt parquet, hash rewritten", "not a readable Parquet file"),
        ("other version", "format_version 99 is not supported"),
        ("missing columns", "missing column(s) yaw, speed_cmd"),
        ("nan pose", "column 'x' holds NaN"),
        ("bad json", "not valid JSON"),
        ("bad configuration", "expected three numbers"),
    ],
)
def test_broken_datasets_give_one_line_errors(fleet_copy, how, fragment):
    name = _break(fleet_copy, how)
    with pytest.raises(KinofleetError) as e:
        FleetDataset.open(fleet_copy).table(name)
    msg = str(e.value)
    assert fragment in msg, msg
    assert "\n" not in msg
    assert str(fleet_copy) in msg  # names the file


def test_velocities_may_be_nan_for_imported_logs(tmp_path):
    spec = VehicleSpec.create("imported", None)
    res = synthetic_vehicle(VehicleSpec.create("imported", [1, 0.75, 1]), 1, seed=0, duration=2.0)
    rows = res.rows.copy()
    rows[:, FLOAT_COLUMNS.index("vx") : FLOAT_COLUMNS.index("wz") + 1] = np.nan
    ds = add_vehicles(tmp_path / "f", [NewVehicle(spec, rows, (40,), {"kind": "csv"})])
    assert ds.vehicle("imported").spec.configuration is None
    assert np.isnan(ds.trajectories("imported")[0][:, FLOAT_COLUMNS.index("vx")]).all()
    assert ds.summary("imported")["speed_mps"] is not None  # from finite differences


def test_failed_write_leaves_no_trace(tmp_path, monkeypatch):
    import kinofleet.data.dataset as dataset

    res = [synthetic_vehicle(s, 1, seed=0, duration=2.0) for s in SMALL_FLEET]
    vehicles = [NewVehicle(r.spec, r.rows, (40,), {"kind": "simulated"}) for r in res]

    def boom(path, obj):
        raise OSError("disk full")

    monkeypatch.setattr(dataset, "atomic_write_json", boom)
    with pytest.raises(OSError):
        add_vehicles(tmp_path / "new", vehicles)
    assert not (tmp_path / "new").exists()
