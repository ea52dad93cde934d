"""`kinofleet simulate` and `kinofleet inspect`: behaviour, summaries and bad input (exit code 2)."""

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from conftest import assert_user_error, snapshot
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset

runner = CliRunner()


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.mark.slow
def test_simulate_inspect_and_append(tmp_path):
    out = tmp_path / "fleet"
    r = _run("simulate", out, "--vehicle", "a=1.0,0.75,1.0", "--trajectories", 2, "--duration", 3, "--workers", 1)
    assert r.exit_code == 0, r.output
    assert "vehicle(s)" in r.stdout and "a" in r.stdout
    r = _run("simulate", out, "--vehicle", "b=3.0,0.7,1.4", "--trajectories", 2, "--duration", 3, "--workers", 1)
    assert r.exit_code == 0, r.output
    ds = FleetDataset.open(out)
    assert ds.names == ["a", "b"] and ds.vehicle("b").trajectories == 2
    r = _run("inspect", out, "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert [v["name"] for v in info["vehicles"]] == ["a", "b"]
    a = info["vehicles"][0]
    assert a["trajectories"] == 2 and a["duration_s"] == pytest.approx(6.0)
    assert a["speed_mps"][1] > a["speed_mps"][0] > 0 and a["discarded"] == 0
    for key in ("yaw_rate_rps", "roll_deg", "pitch_deg"):
        assert len(a[key]) == 2
    r = _run("inspect", out)
    assert r.exit_code == 0 and "b" in r.stdout


@pytest.mark.slow
def test_simulate_named_and_yaml_fleets(tmp_path):
    fleet_file = tmp_path / "fleet.yaml"
    fleet_file.write_text("vehicles:\n  - name: y1\n    configuration: [1.5, 0.8, 1.2]\n")
    out = tmp_path / "f"
    r = _run("simulate", out, "--fleet", fleet_file, "--fleet", "paper-new", "--trajectories", 1, "--duration", 1)
    assert r.exit_code == 0, r.output
    ds = FleetDataset.open(out)
    assert ds.names == ["y1", "new1", "new2", "new3"]
    assert ds.vehicle("new2").spec.configuration == (0.6, 0.7, 0.8)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--vehicle", "a=nan,0.7,1"], "alpha_m must be a finite positive number"),
        (["--vehicle", "a=1,0.7,-1"], "alpha_s must be a finite positive number"),
        (["--vehicle", "a=1,0.7"], "three numbers"),
        (["--vehicle", "a:1,0.7,1"], "NAME=ALPHA_M,MU_F,ALPHA_S"),
        (["--vehicle", "a=1,0.7,1", "--vehicle", "a=2,0.7,1"], "duplicate vehicle name"),
        (["--fleet", "paper-old"], "paper-train or paper-new"),
        (["--vehicle", "a=1,0.7,1", "--trajectories", "0"], "--trajectories"),
        ([], "no vehicles"),
    ],
)
def test_simulate_bad_input_writes_nothing(tmp_path, args, fragment):
    out = tmp_path / "fleet"
    assert_user_error(_run("simulate", out, *args, "--duration", 1), fragment)
    assert not out.exists()


def test_simulate_name_clash_leaves_dataset_unchanged(fleet_copy):
    before = snapshot(fleet_copy)
    assert_user_error(_run("simulate", fleet_copy, "--vehicle", "light=1,0.7,1", "--duration", 1), "already in")
    assert snapshot(fleet_copy) == before


def test_bad_fleet_yaml(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("vehicles:\n  - name: q\n    configuration: [1, 0.7, 1, 4]\n")
    assert_user_error(_run("simulate", tmp_path / "o", "--fleet", bad), "bad.yaml: vehicles[0]")
    assert not (tmp_path / "o").exists()


def test_inspect_broken_dataset(fleet_copy):
    (fleet_copy / "vehicles" / "heavy.parquet").write_bytes(b"PAR1 garbage")
    assert_user_error(_run("inspect", fleet_copy), "heavy.parquet")
    assert_user_error(_run("inspect", fleet_copy / "nope"), "does not exist")


def test_console_entry_point_exit_code(tmp_path):
    """The installed entry point itself: exit code 2 and one line on stderr, no traceback."""
    p = subprocess.run(
        [sys.executable, "-m", "kinofleet.cli", "inspect", str(tmp_path)], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2
    assert p.stderr.strip().startswith("error:") and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


@pytest.mark.slow  # `simulate` checks only fleet.json before simulating: MuJoCo runs before the error
@pytest.mark.parametrize(
    "how, fragment",
    [
        ("missing parquet", "missing Parquet file"),
        ("truncated parquet", "truncated"),
        ("other version", "format_version 99 is not supported"),
        ("missing columns", "missing column(s)"),
        ("nan pose", "holds NaN"),
    ],
)
def test_broken_dataset_cli_errors_and_no_write(fleet_copy, how, fragment):
    from test_dataset import _break

    _break(fleet_copy, how)
    before = snapshot(fleet_copy)
    assert_user_error(_run("inspect", fleet_copy), fragment)
    # appending to a broken dataset fails before anything is simulated or written
    r = _run("simulate", fleet_copy, "--vehicle", "extra=1,0.7,1", "--trajectories", 1, "--duration", 1)
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert snapshot(fleet_copy) == before
