"""Embodiments (docs/protocol.md §11, docs/simulator.md "Embodiments"): models, driving, what differs."""

import itertools
import json
from dataclasses import replace

import mujoco
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from benchmarks.embodiment_response import drive, heading_change, launch, wheel_lateral_slip
from conftest import assert_user_error, drive_exploration_cleanly, small_baseline_budgets, small_kinofleet_budget
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.schema import COL, DT
from kinofleet.data.vehicle import (
    CONFIG_RANGES,
    EMBODIMENTS,
    NOMINAL_CONFIGURATION,
    VehicleSpec,
    fleet_specs,
    load_fleet_file,
    parse_vehicle_arg,
)
from kinofleet.errors import KinofleetError
from kinofleet.experiments.profiles import load_profile
from kinofleet.experiments.report import validate_results
from kinofleet.experiments.reproduce import reproduce
from kinofleet.sim.driver import ExplorationDriver
from kinofleet.sim.embodiments import DEFAULT_EMBODIMENT, build_model, initial_suspension
from kinofleet.sim.mjcf import build_model as build_from_xml
from kinofleet.sim.simulator import VehicleSimulator, trajectory_rng
from test_import_csv import circle_csv

runner = CliRunner()
BOX = list(itertools.product(*CONFIG_RANGES.values())) + [NOMINAL_CONFIGURATION]
NEW = ("rear_right_wheel_removed", "tracked", "heavy_payload")


# --- the command line and the fleet file (no MuJoCo) ---------------------------------------------
def test_vehicle_arg_forms():
    assert parse_vehicle_arg("a=1,0.75,1") == VehicleSpec("a", (1.0, 0.75, 1.0), "four_wheel")
    assert parse_vehicle_arg("b=tracked") == VehicleSpec("b", None, "tracked")
    assert parse_vehicle_arg("c=heavy_payload:2,0.8,1.2") == VehicleSpec("c", (2.0, 0.8, 1.2), "heavy_payload")
    assert parse_vehicle_arg("d=four_wheel:") == VehicleSpec("d", None, "four_wheel")
    for text, fragment in [
        ("e=hovercraft", "unknown embodiment 'hovercraft'"),
        ("e=tracked:1,2", "three numbers"),
        ("e=tracked:1,x,2", "three numbers"),
        ("e=nan,0.7,1", "alpha_m must be a finite positive number"),
    ]:
        with pytest.raises(KinofleetError, match=fragment):
            parse_vehicle_arg(text)


def test_fleet_file_embodiment_and_unknown_configuration(tmp_path):
    path = tmp_path / "fleet.yaml"
    vehicles = [
        {"name": "a", "embodiment": "tracked"},
        {"name": "b", "embodiment": "heavy_payload", "configuration": None},
        {"name": "c", "configuration": [1, 0.75, 1]},
    ]
    path.write_text(yaml.safe_dump({"vehicles": vehicles}))
    assert load_fleet_file(path) == [
        VehicleSpec("a", None, "tracked"),
        VehicleSpec("b", None, "heavy_payload"),
        VehicleSpec("c", (1.0, 0.75, 1.0), "four_wheel"),
    ]
    path.write_text(yaml.safe_dump({"vehicles": [{"name": "a"}]}))
    with pytest.raises(KinofleetError, match=r"vehicles\[0\] must have 'name' and 'configuration'"):
        load_fleet_file(path)
    path.write_text(yaml.safe_dump({"vehicles": [{"name": "a", "embodiment": "boat"}]}))
    with pytest.raises(KinofleetError, match="unknown embodiment 'boat'"):
        load_fleet_file(path)


def test_simulate_rejects_an_unknown_embodiment_in_one_line(tmp_path):
    r = runner.invoke(app, ["simulate", str(tmp_path / "f"), "--vehicle", "a=boat"])
    assert_user_error(r, "unknown embodiment 'boat'")
    assert not (tmp_path / "f").exists()


# --- the models ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_every_embodiment_keeps_the_names_the_simulator_reads():
    base = build_model(VehicleSpec.create("v", NOMINAL_CONFIGURATION))
    for e in EMBODIMENTS:
        m = build_model(VehicleSpec.create("v", NOMINAL_CONFIGURATION, e))
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "chassis") == 1
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "imu") >= 0
        for s in ("imu_velocimeter", "imu_gyro", "imu_accel"):
            assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, s) >= 0
        acts = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
        bodies = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)}
        if e == "rear_right_wheel_removed":
            assert acts == ["steer_fl", "steer_fr", "drive_fl", "drive_fr", "drive_rl"]
            assert not {"corner_rr", "wheel_rr"} & bodies and "susp_rr" not in _joint_names(m)
            skid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "skid_rr")
            assert m.geom_bodyid[skid] == 1 and m.geom_friction[skid, 0] == DEFAULT_EMBODIMENT.skid_friction
        elif e == "tracked":
            n = DEFAULT_EMBODIMENT.track_wheels
            assert acts == [f"drive_{s}{i}" for s in "lr" for i in range(n)]  # no steering servo
            assert m.neq == 2 * (n - 1)  # the belts
        else:
            assert acts == ["steer_fl", "steer_fr", "drive_fl", "drive_fr", "drive_rl", "drive_rr"]
    payload = build_model(VehicleSpec.create("v", NOMINAL_CONFIGURATION, "heavy_payload"))
    extra = mujoco.mj_getTotalmass(payload) - mujoco.mj_getTotalmass(base)
    assert extra == pytest.approx(DEFAULT_EMBODIMENT.payload_mass)
    # the centre of mass moves back and up
    com = [_com(m) for m in (base, payload)]
    assert com[1][0] < com[0][0] - 0.02 and com[1][2] > com[0][2]


def _joint_names(m):
    return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)}


def _com(m):
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return d.subtree_com[1] - d.xpos[1]


@pytest.mark.slow
@pytest.mark.parametrize("embodiment", NEW)
def test_configuration_enters_every_embodiment(embodiment):
    def model(c):
        return build_model(VehicleSpec.create("v", c, embodiment))

    base, heavy, slippery, stiff = model((1, 0.75, 1)), model((2, 0.75, 1)), model((1, 0.6, 1)), model((1, 0.75, 1.5))
    assert heavy.body_mass[1] == pytest.approx(2 * base.body_mass[1])  # the chassis, not the payload
    tires = [i for i in range(base.ngeom) if mujoco.mj_id2name(base, mujoco.mjtObj.mjOBJ_GEOM, i).startswith("tire_")]
    assert tires and all(slippery.geom_friction[i, 0] == pytest.approx(0.6) for i in tires)
    susp = [i for i in range(base.njnt) if mujoco.mj_id2name(base, mujoco.mjtObj.mjOBJ_JOINT, i).startswith("susp_")]
    assert susp and np.allclose(stiff.jnt_stiffness[susp], 1.5 * base.jnt_stiffness[susp])
    # tracked: 2n springs of 4/(2n) the stiffness carry the chassis at the nominal static compression
    corners = 3 if embodiment == "rear_right_wheel_removed" else 4
    assert base.jnt_stiffness[susp].sum() == pytest.approx(corners * 900.0)


@pytest.mark.slow
@pytest.mark.parametrize("embodiment", NEW)
@pytest.mark.parametrize("config", BOX, ids=str)
def test_every_embodiment_drives_20s_cleanly_across_the_box(embodiment, config):
    drive_exploration_cleanly(VehicleSimulator(VehicleSpec.create("v", config, embodiment)))


# --- what each embodiment changes ---------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("config", [NOMINAL_CONFIGURATION, (0.5, 0.6, 0.6), (4.0, 0.9, 1.8)], ids=str)
def test_wheel_removed_yaws_toward_the_missing_corner(config):
    """Straight ahead at 5 m/s: the four-wheel car keeps its heading, the wheel-removed one turns
    right (negative yaw, toward the rear-right corner that drags and has no drive)."""
    heading = {e: heading_change(e, config) for e in ("four_wheel", "rear_right_wheel_removed")}
    assert abs(heading["four_wheel"]) < 1e-6
    assert heading["rear_right_wheel_removed"] < -0.03


@pytest.mark.slow
def test_tracked_turns_by_skidding():
    """Full left at 2 m/s, both turning at over 1.5 rad/s: the steered car's tires roll about where
    they point (some slip along the axle); the tracked vehicle's wheels, which cannot point into the
    turn, slide sideways several times faster."""
    car, rows_car = drive("four_wheel", 1.0, 2.0, 4.0)
    tracked, rows_tracked = drive("tracked", 1.0, 2.0, 4.0)
    for rows in (rows_car, rows_tracked):
        assert rows[-20:, COL["wz"]].mean() > 1.5
    (slip_car, _), (slip_tracked, touched) = wheel_lateral_slip(car), wheel_lateral_slip(tracked)
    assert len(touched) == 2 * DEFAULT_EMBODIMENT.track_wheels
    assert slip_tracked.mean() > 0.1 and slip_tracked.mean() > 3 * slip_car.mean()
    # straight ahead, nobody slides
    tracked, _ = drive("tracked", 0.0, 2.0, 2.0)
    assert wheel_lateral_slip(tracked)[0].max() < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("config", [NOMINAL_CONFIGURATION, (0.5, 0.6, 0.6)], ids=str)
def test_heavy_payload_accelerates_slower_and_pitches_more_at_launch(config):
    """A 6 m/s step from rest, straight: speed after 1 s, and the largest pitch change in that second."""
    (speed_car, pitch_car), (speed, pitch) = launch("four_wheel", config), launch("heavy_payload", config)
    assert speed < 0.85 * speed_car
    assert pitch > 1.1 * pitch_car


@pytest.mark.slow
def test_payload_starts_at_its_static_compression():
    spec = VehicleSpec.create("v", NOMINAL_CONFIGURATION, "heavy_payload")
    nominal = initial_suspension(VehicleSpec.create("v", NOMINAL_CONFIGURATION))
    assert initial_suspension(spec) == pytest.approx(nominal + DEFAULT_EMBODIMENT.payload_mass * 9.81 / 4 / 900.0)


# --- simulate -> fleet.json -> knowledge base -> neighbours and adaptation, configuration unknown ----
@pytest.mark.slow
def test_unknown_configuration_embodiments_end_to_end(tmp_path):
    fleet, new, kb = tmp_path / "fleet", tmp_path / "new", tmp_path / "kb"
    common = ["--trajectories", "3", "--duration", "4", "--workers", "1"]
    vehicles = ["fw=four_wheel", "rr=rear_right_wheel_removed", "tr=tracked:1,0.75,1"]
    r = runner.invoke(app, ["simulate", str(fleet), *sum((["--vehicle", v] for v in vehicles), []), *common])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["simulate", str(new), "--vehicle", "hp=heavy_payload", *common])
    assert r.exit_code == 0, r.output
    meta = json.loads((fleet / "fleet.json").read_text())
    assert [(v["name"], v["embodiment"], v["configuration"]) for v in meta["vehicles"]] == [
        ("fw", "four_wheel", None),
        ("rr", "rear_right_wheel_removed", None),
        ("tr", "tracked", [1.0, 0.75, 1.0]),
    ]
    ds = FleetDataset.open(new)
    assert ds.vehicle("hp").spec == VehicleSpec("hp", None, "heavy_payload")
    r = runner.invoke(
        app, ["build-kb", str(fleet), "--out", str(kb), "--max-iters", "4", "--model-steps", "3", "--workers", "1"]
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["neighbors", str(kb), str(new), "--vehicle", "hp", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["mode"] == "unconditional"
    out = tmp_path / "car"
    r = runner.invoke(app, ["adapt", str(kb), str(new), "--out", str(out), "--steps", "5", "--batch", "16", "--force",
                            "--method", "paper"])  # fmt: skip
    assert r.exit_code == 0, r.output
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["identification"]["mode"] == "unconditional" and cfg["vehicle"]["embodiment"] == "heavy_payload"
    # a real log of a tracked vehicle, configuration unknown: imported with its embodiment, then identified
    log, _ = circle_csv(tmp_path / "log.csv", duration=25.0)
    r = runner.invoke(app, ["import", "csv", str(log), "--out", str(tmp_path / "imported"), "--vehicle", "trk",
                            "--embodiment", "tracked"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert FleetDataset.open(tmp_path / "imported").vehicle("trk").spec == VehicleSpec("trk", None, "tracked")
    r = runner.invoke(app, ["neighbors", str(kb), str(tmp_path / "imported"), "--trajectories", "1", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["mode"] == "unconditional"
    assert json.loads(r.stdout)["verdict"]["evidence"]["configuration"] is None  # unknown: not checked
    r = runner.invoke(app, ["import", "csv", str(log), "--out", str(tmp_path / "bad"), "--vehicle", "x",
                            "--embodiment", "hovercraft"])  # fmt: skip
    assert_user_error(r, "unknown embodiment 'hovercraft'")


@pytest.mark.slow
def test_four_wheel_through_mjspec_is_the_xml_model():
    """The nominal vehicle compiled through ``MjSpec`` drives exactly as the MJCF string compiled directly."""
    spec = VehicleSpec.create("v", (4.0, 0.6, 0.6))
    driver = ExplorationDriver.sample(trajectory_rng(0, "v", 0, 0))
    steer, speed = driver.commands(np.arange(140) * DT)
    sim = VehicleSimulator(spec)
    rows = sim.run(steer, speed, 40).rows
    sim.model = build_from_xml(spec)
    sim.data = mujoco.MjData(sim.model)
    assert np.array_equal(sim.run(steer, speed, 40).rows, rows)


# --- the physical profile (Table V), reduced ----------------------------------------------------
def test_physical_profile_is_the_protocols():
    p = load_profile("physical")
    assert p.tables == {"V": ("heavy-payload",)}
    assert p.fleet.trajectories * p.fleet.duration_s == 750.0  # per training embodiment
    assert p.new.adapt_trajectories * p.new.duration_s == 45.0
    assert p.new.scratch_trajectories * p.new.duration_s == 750.0  # From Scratch, as in the paper
    assert [(s.embodiment, s.configuration) for s in fleet_specs(p.fleet.vehicles)] == [
        ("four_wheel", None),
        ("rear_right_wheel_removed", None),
        ("tracked", None),
    ]
    assert [(s.embodiment, s.configuration) for s in fleet_specs(p.new.vehicles)] == [("heavy_payload", None)]


@pytest.mark.slow
def test_physical_profile_end_to_end_reduced(tmp_path, monkeypatch):
    small_kinofleet_budget(monkeypatch)  # kinofleet's pretraining, like every budget here, reduced
    small_baseline_budgets(monkeypatch)  # MAML's and AnyCar's (Table V's few-shot rows)
    p = load_profile("physical")
    small = replace(
        p,
        fleet=replace(p.fleet, trajectories=3, duration_s=8.0),
        new=replace(p.new, adapt_trajectories=2, scratch_trajectories=3, test_trajectories=2, duration_s=8.0),
        encoder_max_iters=10, model_steps=20, scratch_steps=20, adaptation_steps=10, adaptation_batch=32,
        stride=8, min_start=40,
    )  # fmt: skip
    run = reproduce(small, tmp_path / "run", workers=1)
    res = run.results
    assert validate_results(res) == []
    assert res["identification"]["heavy-payload"]["conditional"]["mode"] == "unconditional"
    methods = [r["method"] for r in res["tables"]["V"]]
    neighbours = [m for m in methods if m.startswith("neighbor-")]
    few = ["kinofleet-3", "anycar-3", "maml-3", "bicycle-3"]  # kinofleet and the few-shot baselines, then the paper's
    assert methods == [*few, "car", *neighbours, "scratch", "oracle"] and neighbours
    rows = {r["method"]: r for r in res["tables"]["V"]}
    oracle = res["cells"]["oracle@heavy-payload#s0"]
    assert oracle["params"]["trajectories"] == small.new.scratch_trajectories and rows["oracle"]["mse"] > 0
    assert {m.removeprefix("neighbor-") for m in neighbours} <= {"four-wheeled", "wheel-removed", "tracked"}
    assert all(r["paper_mse"] is not None for r in res["tables"]["V"] if r["method"] in ("car", "scratch"))
    claims = [c["claim"] for c in res["claims"] if c["table"] == "V"]
    assert "the mobility neighbours of heavy-payload are four-wheeled and wheel-removed" in claims
    assert (tmp_path / "run" / "figures" / "latent-heavy-payload.png").stat().st_size > 10_000
    assert "Table V" in run.results_md.read_text()
