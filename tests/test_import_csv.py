"""CSV import (kinofleet.data.importers.csvlog): default and renamed columns, orientation forms, merged
(sparse) CSVs, properties of the reader on odd but valid files, and bad input (exit code 2)."""

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from conftest import snapshot
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.frames import rpy_to_quat, wrap_angle
from kinofleet.data.importers.commands import SteerOptions
from kinofleet.data.importers.csvlog import CsvImportOptions, import_csv, parse_columns
from kinofleet.data.schema import COL, FLOAT_COLUMNS, NAN_ALLOWED
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError

SPEC = VehicleSpec.create("csv", None)
R, W = 5.0, 0.4  # circle of 5 m at 0.4 rad/s (2 m/s)
runner = CliRunner()


def circle(t):
    yaw = W * t
    return np.stack([R * np.sin(yaw), R * (1 - np.cos(yaw)), np.full_like(t, 0.1)], axis=1), wrap_angle(yaw)


def write_csv(path: Path, header, rows, fmt="{!r}", newline="\n") -> Path:
    with open(path, "w", newline="") as f:
        f.write(",".join(header) + newline)
        for r in rows:
            f.write(
                ",".join("" if v is None else (v if isinstance(v, str) else fmt.format(float(v))) for v in r) + newline
            )
    return path


def circle_csv(path, duration=5.0, rate=100.0, quaternion=False, names=None, t_scale=1.0, deg=False):
    t = np.arange(0, duration + 1e-9, 1 / rate)
    pos, yaw = circle(t)
    n = names or {}
    if quaternion:
        q = rpy_to_quat(np.stack([0 * t, 0 * t, yaw], axis=1))
        orient, cols = q, ["qw", "qx", "qy", "qz"]
    else:
        orient = np.stack([0 * t, 0 * t, np.degrees(yaw) if deg else yaw], axis=1)
        cols = ["roll", "pitch", "yaw"]
    header = [n.get(c, c) for c in ["t", "x", "y", "z", *cols, "steer_cmd", "speed_cmd"]]
    rows = [[float(t[i] * t_scale), *pos[i], *orient[i], 0.3, 2.0] for i in range(len(t))]
    return write_csv(path, header, rows), t


def test_default_columns_with_euler_angles(tmp_path):
    path, _ = circle_csv(tmp_path / "a.csv", duration=30.0)
    res = import_csv([path], SPEC, CsvImportOptions())
    v = res.vehicle
    assert v.steps_per_traj == (400, 201)  # 30 s: one 20 s trajectory and a 10 s remainder
    g = np.arange(601) * 0.05
    pos, yaw = circle(g)
    rows = v.rows
    np.testing.assert_allclose(rows[:, 1:4], pos, atol=1e-4)
    np.testing.assert_allclose(wrap_angle(rows[:, COL["yaw"]] - yaw), 0, atol=1e-9)
    np.testing.assert_allclose(rows[:, COL["steer_cmd"]], 0.3)  # normalised by default
    assert np.isnan(rows[:, 7:13]).all()
    src = v.source
    assert src["kind"] == "csv" and src["orientation"] == ["euler"] and src["files"][0]["path"] == path.as_posix()


def test_quaternions_renamed_columns_time_units_and_velocities(tmp_path):
    names = {"t": "stamp_ms", "x": "px", "qw": "ow", "speed_cmd": "v_cmd"}
    path, t = circle_csv(tmp_path / "q.csv", quaternion=True, names=names, t_scale=1000.0)
    opts = CsvImportOptions(columns=parse_columns("t=stamp_ms, x=px,qw=ow,speed_cmd=v_cmd"), time_unit="ms")
    v = import_csv([path], SPEC, opts).vehicle
    pos, yaw = circle(np.arange(101) * 0.05)
    np.testing.assert_allclose(v.rows[:, 1:4], pos, atol=1e-4)
    np.testing.assert_allclose(wrap_angle(v.rows[:, COL["yaw"]] - yaw), 0, atol=1e-9)
    assert v.source["columns"]["t"] == "stamp_ms" and v.source["orientation"] == ["quaternion"]
    # Degrees, an angle steering unit, and velocity columns.
    path, _ = circle_csv(tmp_path / "d.csv", deg=True)
    text = path.read_text().splitlines()
    text = [text[0] + ",vx,vy,vz,wx,wy,wz"] + [ln + ",1,2,3,4,5,6" for ln in text[1:]]
    path.write_text("\n".join(text) + "\n")
    opts = CsvImportOptions(angle_unit="deg", steer=SteerOptions("angle", max_steer=0.6))
    v = import_csv([path], SPEC, opts).vehicle
    np.testing.assert_allclose(wrap_angle(v.rows[:, COL["yaw"]] - yaw), 0, atol=1e-9)
    np.testing.assert_allclose(v.rows[:, COL["steer_cmd"]], 0.5)
    np.testing.assert_allclose(v.rows[:, 7:13], np.tile([1, 2, 3, 4, 5, 6], (101, 1)))


def test_merged_csv_with_poses_and_commands_on_different_rows(tmp_path):
    """PlotJuggler-style: poses at 100 Hz, commands at 25 Hz on their own rows, empty cells elsewhere."""
    t_pose = np.arange(0, 3.0 + 1e-9, 0.01)
    t_cmd = np.arange(0.004, 3.0, 0.04)
    pos, yaw = circle(t_pose)
    rows = [[t, *pos[i], 0.0, 0.0, yaw[i], None, None] for i, t in enumerate(t_pose)]
    rows += [[t, None, None, None, None, None, None, float(np.sin(t)), 2.0 + t] for t in t_cmd]
    rows.sort(key=lambda r: r[0])
    header = ["t", "x", "y", "z", "roll", "pitch", "yaw", "steer_cmd", "speed_cmd"]
    v = import_csv([write_csv(tmp_path / "m.csv", header, rows)], SPEC, CsvImportOptions()).vehicle
    g = np.arange(len(v.rows)) * 0.05 + 0.05  # the 0 s step has no command yet
    held = t_cmd[np.searchsorted(t_cmd, g + 1e-12, side="right") - 1]
    np.testing.assert_allclose(v.rows[:, COL["steer_cmd"]], np.sin(held))
    np.testing.assert_allclose(v.rows[:, 1:4], circle(g)[0], atol=1e-4)
    assert v.source["messages"] == {"pose": len(t_pose), "cmd": len(t_cmd)}


def test_several_files_are_separate_logs(tmp_path):
    a, _ = circle_csv(tmp_path / "a.csv", duration=2.0)
    b, _ = circle_csv(tmp_path / "b.csv", duration=3.0)  # also starts at t = 0
    v = import_csv([a, b], SPEC, CsvImportOptions()).vehicle
    assert v.steps_per_traj == (41, 61) and len(v.source["files"]) == 2


# --- properties of the reader ---------------------------------------------------------------------
@st.composite
def odd_csvs(draw):
    """A valid CSV log in an odd but legal form, and the options to read it."""
    n = draw(st.integers(25, 300))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    dt = rng.uniform(0.001, 0.04, n - 1)  # irregular 1-40 ms
    t0 = draw(st.sampled_from([0.0, 12.5, 1.7e9]))
    t = t0 + np.concatenate([[0], np.cumsum(dt)])
    pos = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0) * draw(st.sampled_from([1e-3, 1.0, 1e3]))
    quaternion = draw(st.booleans())
    if quaternion:
        orient = rng.normal(size=(n, 4)) * draw(st.sampled_from([1e-3, 1.0, 50.0]))  # unnormalised
        ocols = ["qw", "qx", "qy", "qz"]
    else:
        orient = rng.uniform(-np.pi, np.pi, (n, 3))
        ocols = ["roll", "pitch", "yaw"]
    cmds = np.stack([rng.uniform(-1, 1, n), rng.uniform(-2, 12, n)], axis=1)
    cols = {"t": t, **dict(zip(["x", "y", "z"], pos.T)), **dict(zip(ocols, orient.T))}
    cols |= {"steer_cmd": cmds[:, 0], "speed_cmd": cmds[:, 1]}
    if draw(st.booleans()):
        cols |= {"note": np.array(["a b", "x", "", "é"] * n)[:n]}  # an unrelated text column, with blanks
    if draw(st.booleans()):
        cols |= {"extra_num": rng.normal(size=n)}
    names = list(cols)
    order = draw(st.permutations(names))
    rename = {c: f"  {c.upper()}_col " for c in order if draw(st.booleans()) and c in cols and c != "note"}
    fmt = draw(st.sampled_from(["{!r}", "{:.17g}", "{:.16e}"]))  # round-trip precision, as CSV writers use
    newline = draw(st.sampled_from(["\n", "\r\n"]))
    header = [rename.get(c, c) for c in order]
    rows = [[cols[c][i] if c == "note" else float(cols[c][i]) for c in order] for i in range(n)]
    rows = [[(v or None) if isinstance(v, str) else v for v in r] for r in rows]
    columns = {c: name.strip() for c, name in rename.items()}
    return header, rows, fmt, newline, CsvImportOptions(columns=columns, resample=_ro(draw)), t


def _ro(draw):
    from kinofleet.data.importers.resample import ResampleOptions

    return ResampleOptions(
        max_gap_s=draw(st.sampled_from([0.05, 0.2])), trajectory_length_s=draw(st.sampled_from([1, 20]))
    )


@settings(max_examples=50, deadline=None)
@given(odd_csvs())
def test_csv_reader_properties(case):
    header, rows, fmt, newline, opts, t = case
    with tempfile.TemporaryDirectory() as d:
        path = write_csv(Path(d) / "odd.csv", header, rows, fmt, newline)
        span = t[-1] - t[0]
        try:
            res = import_csv([path], SPEC, opts)
        except KinofleetError as e:
            # Only a log too short for one window may be refused (all rows are valid).
            assert "no stretch of at least" in str(e)
            assert span < 0.85 + 1e-6
            return
    rows_out = res.vehicle.rows
    keep = [i for i, c in enumerate(FLOAT_COLUMNS) if c not in NAN_ALLOWED]
    assert np.isfinite(rows_out[:, keep]).all()
    off = np.cumsum([0, *res.vehicle.steps_per_traj])
    for a, b in zip(off[:-1], off[1:]):
        assert (np.diff(rows_out[a:b, 0]) > 0).all() and rows_out[a, 0] == 0.0
        assert b - a >= 18
    starts = res.vehicle.source["trajectory_start_ns"]
    assert starts == sorted(starts)
    assert (np.abs(rows_out[:, 4:7]) <= np.pi + 1e-12).all()


# --- CLI ------------------------------------------------------------------------------------------
def _assert_user_error(result, *fragments):
    assert result.exit_code == 2, result.output
    err = result.stderr
    assert "Traceback" not in result.output
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    for f in fragments:
        assert f in err, err


def _import(files, out, *extra):
    files = files if isinstance(files, list) else [files]
    return runner.invoke(app, ["import", "csv", *map(str, files), "--out", str(out), "--vehicle", "new", *extra])


@pytest.fixture
def fleet(small_fleet_dir, tmp_path):
    """A copy of the small fleet, checked byte for byte after the test."""
    dst = tmp_path / "fleet"
    shutil.copytree(small_fleet_dir, dst)
    before = snapshot(dst)
    yield dst
    assert snapshot(dst) == before


@pytest.mark.slow
def test_cli_import_csv_appends(fleet_copy, tmp_path):
    path, _ = circle_csv(tmp_path / "a.csv", duration=25.0)
    r = _import(path, fleet_copy, "--config", "2,0.8,1.2")
    assert r.exit_code == 0, r.output
    ds = FleetDataset.open(fleet_copy)
    assert ds.names[-1] == "new" and ds.vehicle("new").trajectories == 2
    assert ds.vehicle("new").spec.configuration == (2.0, 0.8, 1.2)


def test_cli_csv_missing_column(fleet, tmp_path):
    path, _ = circle_csv(tmp_path / "a.csv")
    text = path.read_text().replace("speed_cmd", "velocity", 1)
    path.write_text(text)
    _assert_user_error(_import(path, fleet), str(path), "missing column(s) 'speed_cmd'", "the file has: t, x, y")
    r = _import(path, fleet, "--columns", "speed_cmd=velocity,yaw=heading")
    _assert_user_error(r, "missing column(s) 'heading'", "orientation needs qw, qx, qy, qz or roll, pitch, heading")
    assert _import(path, tmp_path / "ok", "--columns", "speed_cmd=velocity").exit_code == 0


def test_cli_csv_bad_values(fleet, tmp_path):
    header = ["t", "x", "y", "z", "roll", "pitch", "yaw", "steer_cmd", "speed_cmd"]
    good = [[i * 0.01, i * 0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 2.0] for i in range(300)]

    def case(name, edit):
        rows = [list(r) for r in good]
        edit(rows)
        return write_csv(tmp_path / f"{name}.csv", header, rows)

    def set_(i, j, v):
        return lambda rows: rows[i].__setitem__(j, v)

    _assert_user_error(
        _import(case("nan", set_(50, 1, float("nan"))), fleet), "nan.csv", "line 52", "NaN or infinite pose"
    )
    _assert_user_error(
        _import(case("back", set_(100, 0, 0.5)), fleet), "back.csv", "column 't'", "goes backwards at line 102"
    )
    _assert_user_error(_import(case("text", set_(7, 2, "abc")), fleet), "text.csv", "column 'y'", "line 9", "'abc'")
    _assert_user_error(_import(case("part", set_(9, 3, None)), fleet), "part.csv", "line 11", "empty pose column(s) z")
    _assert_user_error(_import(case("nancmd", set_(9, 8, float("inf"))), fleet), "line 11", "NaN or infinite command")
    short = write_csv(tmp_path / "short.csv", header, good[:80])  # 0.79 s
    _assert_user_error(_import(short, fleet), "short.csv", "no stretch of at least 0.85 s")
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("t,x\n1,2,3\n")
    _assert_user_error(_import(ragged, fleet), "ragged.csv", "not a readable CSV file")
    _assert_user_error(_import(tmp_path / "none.csv", fleet), "none.csv: no such CSV file")
    header_only = write_csv(tmp_path / "header.csv", header, [])
    _assert_user_error(_import(header_only, fleet), "header.csv: a header row and no data rows")
    (tmp_path / "adir.csv").mkdir()
    _assert_user_error(_import(tmp_path / "adir.csv", fleet), "adir.csv: is a folder; expected a CSV file")
    ok = case("ok", lambda rows: None)
    _assert_user_error(_import(ok, fleet, "--columns", "t"), "--columns: 't' is not FIELD=COLUMN")
    _assert_user_error(_import(ok, fleet, "--columns", "time=t"), "--columns: unknown field 'time'")
    _assert_user_error(_import(ok, fleet, "--time-unit", "h"), "--time-unit 'h'")
    _assert_user_error(_import(ok, fleet, "--vehicle", "heavy"), "already in the dataset")
    vel = tmp_path / "vel.csv"
    vel.write_text(ok.read_text().replace("speed_cmd\n", "speed_cmd,vx\n", 1).replace("2.0\n", "2.0,1\n"))
    _assert_user_error(_import(vel, fleet), "velocity columns come all six or none", "found only vx")
