"""ROS bag import and export: every format and message type, round trips, and bad input (exit code 2).

Bags are written in the tests with ``rosbags`` (ROS 1 .bag, ROS 2 sqlite3, ROS 2 MCAP). Tolerances
of the round trip simulate -> export at 100 Hz -> import at 20 Hz (the 20 Hz steps are 100 Hz
samples, so the import samples them exactly; only rounding and the float32 of ackermann_msgs
remain):

- clean: states and targets within 1e-9, velocities within 1e-9, actions within 2e-6
  (AckermannDrive carries float32: ~1e-7 relative);
- pose noise of 1 mm per position axis and 1 mrad per angle (Gaussian, seeded), which passes
  through the import unchanged: the RMS error of each target and state stays within 1.25 times
  its expected value (position targets ~sqrt(2) mm, angle targets 1-1.4 mrad, v and yaw rate
  ~0.028 m/s and rad/s), and the largest within 6 times.
"""

import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import assert_user_error, snapshot
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.exporters import export_vehicle_bag, trajectory_streams, write_bag
from kinofleet.data.frames import quat_to_rpy, rpy_to_quat
from kinofleet.data.importers.bag import COMMAND_TYPES, POSE_TYPES, BagImportOptions, import_bag, typestore
from kinofleet.data.importers.common import sha256_file
from kinofleet.data.importers.extract import FieldReader, numeric_fields
from kinofleet.data.importers.resample import NS, PoseStream
from kinofleet.data.schema import COL
from kinofleet.data.transitions import trajectory_transitions
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError

FORMATS = ("ros1", "ros2", "mcap")
MS = 1_000_000
T0 = 1_700_000_000 * NS
runner = CliRunner()


# --- writing test bags with rosbags -------------------------------------------------------------
def bag_path(tmp_path, name: str, fmt: str):
    return tmp_path / (f"{name}.bag" if fmt == "ros1" else name)


def _header(ts, ros1: bool, ns: int, frame: str):
    stamp = ts.types["builtin_interfaces/msg/Time"](sec=ns // NS, nanosec=ns % NS)
    header = ts.types["std_msgs/msg/Header"]
    return header(seq=0, stamp=stamp, frame_id=frame) if ros1 else header(stamp=stamp, frame_id=frame)


def pose_msg(ts, ros1, msgtype, ns, p, q, v_body=(0.0, 0.0, 0.0), w_body=(0.0, 0.0, 0.0), frame="odom"):
    """One pose message of ``msgtype``; ``q`` is (w, x, y, z), the twist (Odometry) in the body frame."""
    T = ts.types
    vec, quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    orientation = quat(x=q[1], y=q[2], z=q[3], w=q[0])
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*p), orientation=orientation)
    h = _header(ts, ros1, ns, frame)
    cov = np.zeros(36)
    if msgtype == "nav_msgs/msg/Odometry":
        twist = T["geometry_msgs/msg/Twist"](linear=vec(*v_body), angular=vec(*w_body))
        return T[msgtype](
            header=h,
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return T[msgtype](header=h, pose=pose)
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return T[msgtype](header=h, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov))
    assert msgtype == "geometry_msgs/msg/TransformStamped"
    tf = T["geometry_msgs/msg/Transform"](translation=vec(*p), rotation=orientation)
    return T[msgtype](header=h, child_frame_id="base_link", transform=tf)


def cmd_msg(ts, ros1, msgtype, ns, steer, speed, frame="base"):
    """One command message: ``steer`` is the steering angle (Ackermann) or the yaw rate (Twist)."""
    T = ts.types
    if msgtype.startswith("ackermann_msgs"):
        drive = T["ackermann_msgs/msg/AckermannDrive"](
            steering_angle=steer, steering_angle_velocity=0.0, speed=speed, acceleration=0.0, jerk=0.0
        )
        return (
            drive
            if msgtype.endswith("AckermannDrive")
            else T[msgtype](header=_header(ts, ros1, ns, frame), drive=drive)
        )
    vec = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](linear=vec(speed, 0.0, 0.0), angular=vec(0.0, 0.0, steer))
    return twist if msgtype.endswith("Twist") else T[msgtype](header=_header(ts, ros1, ns, frame), twist=twist)


def write_test_bag(path, fmt: str, topics: dict) -> None:
    """``topics``: {topic: (msgtype, [(bag_time_ns, message), ...])}, written in bag-time order."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ros1 = fmt == "ros1"
    ts = typestore(ros1)
    if ros1:
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer:
        conns = {topic: writer.add_connection(topic, mt, typestore=ts) for topic, (mt, _) in topics.items()}
        items = [(ns, topic, msg) for topic, (_, msgs) in topics.items() for ns, msg in msgs]
        for ns, topic, msg in sorted(items, key=lambda x: (x[0], x[1])):
            writer.write(conns[topic], ns, serialize(msg, topics[topic][0]))


# Analytic motion: a circle of radius 5 m at 2 m/s (yaw rate 0.4 rad/s), poses and commands at 50 Hz.
R, W, V = 5.0, 0.4, 2.0


def circle(t):
    """Poses (N, 3), quaternions (N, 4) and world velocity (N, 3) at times ``t`` (s)."""
    yaw = W * t
    pos = np.stack([R * np.sin(yaw), R * (1 - np.cos(yaw)), np.full_like(t, 0.1)], axis=1)
    quat = rpy_to_quat(np.stack([0 * t, 0 * t, yaw], axis=1))
    vel = np.stack([V * np.cos(yaw), V * np.sin(yaw), 0 * t], axis=1)
    return pos, quat, vel


def steer_value(t):
    return 0.2 * np.sin(t)


def speed_value(t):
    return 2.0 + 0.1 * t


def circle_bag(
    path,
    fmt,
    pose_type="nav_msgs/msg/Odometry",
    cmd_type="ackermann_msgs/msg/AckermannDriveStamped",
    duration=3.0,
    latency_ns=7 * MS,
    t0=T0,
    pose_topic="/pose",
    cmd_topic="/cmd",
):
    """A bag of the circle; bag time is the header stamp plus ``latency_ns``. Returns the sample times (ns)."""
    ros1 = fmt == "ros1"
    ts = typestore(ros1)
    t_ns = t0 + np.arange(0, round(duration * 1000) + 1, 20) * MS
    t = (t_ns - t0) / NS
    pos, quat, _ = circle(t)
    poses = [
        (int(ns) + latency_ns, pose_msg(ts, ros1, pose_type, int(ns), pos[i], quat[i], (V, 0.0, 0.0), (0.0, 0.0, W)))
        for i, ns in enumerate(t_ns)
    ]
    cmds = [
        (int(ns) + latency_ns, cmd_msg(ts, ros1, cmd_type, int(ns), float(steer_value(t[i])), float(speed_value(t[i]))))
        for i, ns in enumerate(t_ns)
    ]
    write_test_bag(path, fmt, {pose_topic: (pose_type, poses), cmd_topic: (cmd_type, cmds)})
    return t_ns


def _opts(**kw):
    return BagImportOptions(pose_topic=kw.pop("pose_topic", "/pose"), cmd_topic=kw.pop("cmd_topic", "/cmd"), **kw)


SPEC = VehicleSpec.create("imported", None)


# --- every supported type in every format ---------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("pose_type", sorted(POSE_TYPES))
def test_pose_types(tmp_path, fmt, pose_type):
    path = bag_path(tmp_path, "b", fmt)
    t_ns = circle_bag(path, fmt, pose_type=pose_type)
    res = import_bag([path], SPEC, _opts())
    v = res.vehicle
    assert v.steps_per_traj == (61,)  # 3 s at 20 Hz
    assert v.source["time_source"]["pose"] == "header" and v.source["trajectory_start_ns"] == [int(t_ns[0])]
    g = np.arange(61) * 0.05
    pos, quat, vel = circle(g)
    rows = v.rows
    np.testing.assert_allclose(rows[:, 1:4], pos, atol=1e-4)  # chord error of 50 Hz linear interpolation
    np.testing.assert_allclose(rows[:, COL["yaw"]], W * g, atol=1e-9)  # slerp about one axis is exact
    np.testing.assert_allclose(rows[:, COL["roll"] : COL["pitch"] + 1], 0.0, atol=1e-12)
    if pose_type == "nav_msgs/msg/Odometry":
        np.testing.assert_allclose(rows[:, 7:10], vel, atol=1e-4)  # body twist rotated to the world
        np.testing.assert_allclose(rows[:, COL["wz"]], W, atol=1e-12)
        assert v.source["velocities"] == "odometry twist"
    else:
        assert np.isnan(rows[:, 7:13]).all() and v.source["velocities"] == "none"
    assert v.source["pose_type"] == pose_type.replace("/msg/", "/")
    files = [Path(f["path"]) for f in v.source["files"]]
    assert files == ([path] if path.is_file() else sorted(path.iterdir()))
    assert all(f["sha256"] == sha256_file(Path(f["path"])) for f in v.source["files"])


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("cmd_type", sorted(COMMAND_TYPES))
def test_command_types(tmp_path, fmt, cmd_type):
    path = bag_path(tmp_path, "b", fmt)
    t_ns = circle_bag(path, fmt, pose_type="geometry_msgs/msg/PoseStamped", cmd_type=cmd_type)
    v = import_bag([path], SPEC, _opts()).vehicle
    stamped = COMMAND_TYPES[cmd_type].stamp is not None
    assert v.source["time_source"]["cmd"] == ("header" if stamped else "bag")
    # Headerless commands are timed by the bag (stamp + 7 ms): the first 20 Hz step has no command
    # yet, so the trajectory starts one step later.
    ct = t_ns + (0 if stamped else 7 * MS)
    start = v.source["trajectory_start_ns"][0]
    assert start == t_ns[0] + (0 if stamped else 50 * MS)
    # Zero-order hold: the latest command at or before each 20 Hz step.
    idx = np.searchsorted(ct, start + np.arange(len(v.rows)) * 50 * MS, side="right") - 1
    tc = (t_ns[idx] - t_ns[0]) / NS
    steer, speed = steer_value(tc), speed_value(tc)
    # Ackermann: angle / max_steer; Twist: yaw rate -> kinematic-bicycle steering angle.
    want_steer = steer / 0.45 if cmd_type.startswith("ackermann") else np.arctan(0.34 * steer / speed) / 0.45
    np.testing.assert_allclose(v.rows[:, COL["steer_cmd"]], want_steer, atol=2e-6)  # float32 in Ackermann
    np.testing.assert_allclose(v.rows[:, COL["speed_cmd"]], speed, atol=2e-6)


@pytest.mark.parametrize("ros1", [True, False])
def test_field_reader_matches_rosbags_deserialisation(ros1):
    """The fast offset path and the rosbags fallback give what rosbags gives, layouts changing mid-stream."""
    ts = typestore(ros1)
    rng = np.random.default_rng(7)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    for msgtype in sorted(POSE_TYPES) + sorted(COMMAND_TYPES):
        raws = []
        for i in range(40):
            frame = "odom" if i < 25 else "a_much_longer_frame_name"  # the last 15 change the layout
            q = rng.normal(size=4)
            if msgtype in POSE_TYPES:
                msg = pose_msg(
                    ts,
                    ros1,
                    msgtype,
                    T0 + i * 10 * MS,
                    rng.normal(size=3),
                    q,
                    rng.normal(size=3),
                    rng.normal(size=3),
                    frame=frame,
                )
            else:
                msg = cmd_msg(ts, ros1, msgtype, T0 + i * 10 * MS, float(rng.normal()), float(rng.normal()), frame)
            raws.append(bytes(serialize(msg, msgtype)))
        if not ros1:  # a big-endian CDR message takes the fallback too
            raws.append(bytes(ts.serialize_cdr(ts.deserialize_cdr(raws[0], msgtype), msgtype, little_endian=False)))
        paths = numeric_fields(ts, msgtype)
        reader = FieldReader(ts, msgtype, paths, cdr=not ros1)
        for raw in raws:
            reader.add(raw)
        got = reader.result()
        for i, raw in enumerate(raws):
            msg = ts.deserialize_ros1(raw, msgtype) if ros1 else ts.deserialize_cdr(raw, msgtype)
            for p in paths:
                obj = msg
                for part in p.split("."):
                    obj = getattr(obj, part)
                assert got[p][i] == obj, (msgtype, p, i)
        stamped = "header" in {f for f, _ in ts.fielddefs[msgtype][1]}
        assert reader.slow_count == ((15 if stamped else 0) + (0 if ros1 else 1)), msgtype


def test_header_time_default_bag_time_option_and_zero_stamps(tmp_path):
    path = bag_path(tmp_path, "b", "mcap")
    t_ns = circle_bag(path, "mcap", latency_ns=30 * MS)
    v = import_bag([path], SPEC, _opts()).vehicle
    assert v.source["trajectory_start_ns"] == [int(t_ns[0])]
    v = import_bag([path], SPEC, _opts(time_source="bag")).vehicle
    assert v.source["trajectory_start_ns"] == [int(t_ns[0] + 30 * MS)]
    assert v.source["time_source"] == {"pose": "bag", "cmd": "bag"}
    zero = bag_path(tmp_path, "zero", "mcap")
    _bad_circle(zero, "mcap", lambda i, ns, p, q: (0, p, q))  # a driver that never fills the stamp
    v = import_bag([zero], SPEC, _opts()).vehicle
    assert v.source["time_source"] == {"pose": "bag (header stamps all zero)", "cmd": "header"}
    assert v.steps_per_traj == (61,)


def test_steer_and_speed_field_overrides(tmp_path):
    path = bag_path(tmp_path, "b", "ros1")
    circle_bag(path, "ros1", cmd_type="geometry_msgs/msg/Twist")
    # A driver that sends the normalised steering value in angular.z, not a yaw rate.
    v = import_bag([path], SPEC, _opts(steer_field="angular.z", steer_unit="normalized")).vehicle
    assert v.source["steer_unit"] == "normalized" and v.source["steer_field"] == "angular.z"
    assert np.abs(v.rows[:, COL["steer_cmd"]]).max() <= 0.2 + 1e-9
    with pytest.raises(KinofleetError, match="not a numeric field of geometry_msgs/Twist.*angular.z"):
        import_bag([path], SPEC, _opts(steer_field="angular.w"))


def test_split_ros1_bags_are_concatenated_and_overlap_is_refused(tmp_path):
    a, b = tmp_path / "a.bag", tmp_path / "b.bag"
    circle_bag(a, "ros1", duration=2.0)
    circle_bag(b, "ros1", duration=2.0, t0=T0 + 2020 * MS)  # continues 20 ms later
    v = import_bag([b, a], SPEC, _opts()).vehicle  # any order: sorted by time
    assert v.steps_per_traj == (81,) and len(v.source["files"]) == 2
    c = tmp_path / "c.bag"
    circle_bag(c, "ros1", duration=2.0, t0=T0 + 1000 * MS)
    with pytest.raises(KinofleetError, match="must not overlap"):
        import_bag([a, c], SPEC, _opts())


# --- round trips ----------------------------------------------------------------------------------
def _compare(orig_trajs, vehicle):
    """Largest and RMS errors of states, actions and targets, per dimension, over all trajectories."""
    off = np.cumsum([0, *vehicle.steps_per_traj])
    assert len(vehicle.steps_per_traj) == len(orig_trajs)
    errs = {"states": [], "actions": [], "targets": [], "velocity": []}
    for k, (a, b) in enumerate(zip(off[:-1], off[1:])):
        A, B = trajectory_transitions(orig_trajs[k]), trajectory_transitions(vehicle.rows[a:b])
        errs["states"].append(A.states - B.states)
        errs["actions"].append(A.actions - B.actions)
        errs["targets"].append(A.targets - B.targets)
        errs["velocity"].append(orig_trajs[k][:, 7:13] - vehicle.rows[a:b, 7:13])
    e = {k: np.concatenate(v) for k, v in errs.items()}
    return {k: np.abs(v).max(0) for k, v in e.items()}, {k: np.sqrt((v**2).mean(0)) for k, v in e.items()}


@pytest.mark.slow
@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_simulated_export_import(small_fleet_dir, tmp_path, fmt):
    out = bag_path(tmp_path, "light", fmt)
    summary = export_vehicle_bag(small_fleet_dir, "light", out, fmt, 100.0)
    orig = FleetDataset.open(small_fleet_dir).trajectories("light")
    assert summary.messages == 2 * sum(5 * (len(r) - 1) + 1 for r in orig)
    res = import_bag([out], SPEC, BagImportOptions(pose_topic="/odom", cmd_topic="/ackermann_cmd"))
    worst, _ = _compare(orig, res.vehicle)
    assert worst["states"].max() < 1e-9 and worst["targets"].max() < 1e-9, worst
    assert worst["velocity"].max() < 1e-9, worst
    assert worst["actions"].max() < 2e-6, worst  # float32 steering angle and speed


@pytest.mark.slow
@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_with_pose_noise(small_fleet_dir, tmp_path, fmt):
    sp, sa = 1e-3, 1e-3  # m, rad
    orig = FleetDataset.open(small_fleet_dir).trajectories("light")
    rng = np.random.default_rng(11)
    noisy = []
    for pose, cmd in trajectory_streams(orig, 100.0):
        rpy = quat_to_rpy(pose.quat) + rng.normal(0, sa, (len(pose), 3))
        position = pose.position + rng.normal(0, sp, (len(pose), 3))
        noisy.append((PoseStream(pose.t_ns, position, rpy_to_quat(rpy), pose.velocity), cmd))
    out = bag_path(tmp_path, "noisy", fmt)
    write_bag(out, fmt, noisy)
    res = import_bag([out], SPEC, BagImportOptions(pose_topic="/odom", cmd_topic="/ackermann_cmd"))
    worst, rms = _compare(orig, res.vehicle)
    # Expected RMS: targets dx, dy, dz ~ sqrt(2) sp; roll, pitch sa; dyaw sqrt(2) sa;
    # states roll, pitch sa; yaw rate sqrt(2) sa / dt; v ~ sqrt(2) sp / dt.
    r2 = np.sqrt(2)
    want_t = np.array([r2 * sp, r2 * sp, r2 * sp, sa, sa, r2 * sa])
    want_s = np.array([sa, sa, r2 * sa / 0.05, r2 * sp / 0.05])
    assert (rms["targets"] < 1.25 * want_t).all(), (rms["targets"], want_t)
    assert (rms["states"] < 1.25 * want_s).all(), (rms["states"], want_s)
    assert (worst["targets"] < 6 * want_t).all() and (worst["states"] < 6 * want_s).all(), worst
    assert worst["actions"].max() < 2e-6  # commands carry no noise


def test_export_of_an_imported_vehicle_without_velocities(tmp_path):
    """NaN velocities go out as an all-zero twist and come back as unknown; any export rate works."""
    from kinofleet.data.dataset import add_vehicles

    src = bag_path(tmp_path, "src", "mcap")
    circle_bag(src, "mcap", pose_type="geometry_msgs/msg/PoseStamped", duration=4.0)
    add_vehicles(tmp_path / "fleet", [import_bag([src], SPEC, _opts()).vehicle])
    orig = FleetDataset.open(tmp_path / "fleet").trajectories("imported")
    for rate, tol in ((100.0, 1e-9), (37.0, 1e-3)):  # 37 Hz: the 20 Hz steps fall between samples
        out = tmp_path / f"again_{rate:g}"
        export_vehicle_bag(tmp_path / "fleet", "imported", out, "mcap", rate)
        v = import_bag([out], SPEC, BagImportOptions(pose_topic="/odom", cmd_topic="/ackermann_cmd")).vehicle
        assert v.source["velocities"] == "none" and np.isnan(v.rows[:, 7:13]).all()
        n = min(len(v.rows), len(orig[0]))
        assert n >= len(orig[0]) - 1
        np.testing.assert_allclose(v.rows[:n, 1:7], orig[0][:n, 1:7], atol=tol)


# --- CLI: happy path ------------------------------------------------------------------------------
@pytest.mark.slow
def test_cli_export_then_import_appends_with_hashes(fleet_copy, tmp_path):
    out = tmp_path / "heavy.bag"
    r = runner.invoke(app, ["export", "bag", str(fleet_copy), "--vehicle", "heavy", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.is_file() and "ros1" in r.stdout
    r = runner.invoke(app, ["export", "bag", str(fleet_copy), "--vehicle", "heavy", "--out", str(out)])
    assert r.exit_code == 2 and "exists already" in r.stderr
    export = ["export", "bag", str(fleet_copy), "--vehicle", "heavy", "--out"]
    for extra, fragment in [
        (["--pose-topic", "/bad topic"], "--pose-topic '/bad topic': not a valid ROS topic name"),
        (["--cmd-topic", "/1cmd"], "--cmd-topic '/1cmd': not a valid ROS topic name"),
        (["--pose-topic", "/odom", "--cmd-topic", "/odom"], "--pose-topic and --cmd-topic are both '/odom'"),
    ]:
        assert_user_error(runner.invoke(app, [*export, str(tmp_path / "x.bag"), *extra]), fragment)
    r = runner.invoke(app, [*export, str(tmp_path / "x"), "--format", "ros1"])
    assert_user_error(r, "a ROS 1 bag is a file named *.bag")
    assert not (tmp_path / "x.bag").exists() and not (tmp_path / "x").exists()
    topics = ["--pose-topic", "/odom", "--cmd-topic", "/ackermann_cmd"]
    args = ["import", "bag", str(out), "--out", str(fleet_copy), "--vehicle", "heavy2", "--config", "3.5,0.65,1.5"]
    r = runner.invoke(app, args + topics)
    assert r.exit_code == 0, r.output
    ds = FleetDataset.open(fleet_copy)
    assert ds.names == ["light", "heavy", "heavy2"]
    entry = ds.vehicle("heavy2")
    assert entry.spec.configuration == (3.5, 0.65, 1.5) and entry.trajectories == 3
    assert entry.source["files"] == [{"path": out.as_posix(), "size": out.stat().st_size, "sha256": sha256_file(out)}]
    a = [t.targets for t in ds.transitions("heavy")]
    b = [t.targets for t in ds.transitions("heavy2")]
    np.testing.assert_allclose(np.concatenate(a), np.concatenate(b), atol=1e-9)


# --- CLI: bad input -------------------------------------------------------------------------------
def _assert_user_error(result, *fragments):
    assert result.exit_code == 2, result.output
    err = result.stderr
    assert "Traceback" not in result.output
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    for f in fragments:
        assert f in err, err


def _import(bag, out, *extra):
    args = [
        "import",
        "bag",
        *[str(b) for b in (bag if isinstance(bag, list) else [bag])],
        "--out",
        str(out),
        "--vehicle",
        "new",
        "--pose-topic",
        "/pose",
        "--cmd-topic",
        "/cmd",
        *extra,
    ]
    return runner.invoke(app, args)


@pytest.fixture
def fleet(small_fleet_dir, tmp_path):
    """A copy of the small fleet and its snapshot, checked byte for byte after the test."""
    dst = tmp_path / "fleet"
    shutil.copytree(small_fleet_dir, dst)
    before = snapshot(dst)
    yield dst
    assert snapshot(dst) == before


def _bad_circle(path, fmt, edit):
    """The circle bag with ``edit(i, t_ns, pos, quat) -> (stamp_ns, pos, quat)`` applied to each pose."""
    ros1 = fmt == "ros1"
    ts = typestore(ros1)
    t_ns = T0 + np.arange(0, 3001, 20) * MS
    pos, quat, _ = circle((t_ns - T0) / NS)
    poses, cmds = [], []
    for i, ns in enumerate(t_ns.tolist()):
        stamp, p, q = edit(i, ns, pos[i], quat[i])
        poses.append((ns, pose_msg(ts, ros1, "geometry_msgs/msg/PoseStamped", stamp, p, q)))
        cmds.append((ns, cmd_msg(ts, ros1, "ackermann_msgs/msg/AckermannDriveStamped", ns, 0.1, 2.0)))
    write_test_bag(
        path,
        fmt,
        {"/pose": ("geometry_msgs/msg/PoseStamped", poses), "/cmd": ("ackermann_msgs/msg/AckermannDriveStamped", cmds)},
    )


def test_cli_missing_topic_lists_topics_with_types(fleet, tmp_path):
    path = bag_path(tmp_path, "b", "mcap")
    circle_bag(path, "mcap")
    r = _import(path, fleet, "--pose-topic", "/odom")
    _assert_user_error(
        r, str(path), "no topic '/odom'", "/pose (nav_msgs/Odometry)", "/cmd (ackermann_msgs/AckermannDriveStamped)"
    )


@pytest.mark.parametrize("fmt", FORMATS)
def test_cli_unsupported_message_type(fleet, tmp_path, fmt):
    ros1 = fmt == "ros1"
    ts = typestore(ros1)
    path = bag_path(tmp_path, "imu", fmt)
    imu = ts.types["sensor_msgs/msg/Imu"]
    vec, quat = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]

    def imu_msg(ns):
        return imu(
            header=_header(ts, ros1, ns, "imu"),
            orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9),
            angular_velocity=vec(0.0, 0.0, 0.0),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=vec(0.0, 0.0, 9.8),
            linear_acceleration_covariance=np.zeros(9),
        )

    msgs = [(T0 + i * 10 * MS, imu_msg(T0 + i * 10 * MS)) for i in range(10)]
    cmds = [(T0 + i * 10 * MS, cmd_msg(ts, ros1, "geometry_msgs/msg/Twist", 0, 0.0, 1.0)) for i in range(10)]
    write_test_bag(path, fmt, {"/imu": ("sensor_msgs/msg/Imu", msgs), "/cmd": ("geometry_msgs/msg/Twist", cmds)})
    r = _import(path, fleet, "--pose-topic", "/imu")
    _assert_user_error(r, str(path), "'/imu' has type sensor_msgs/Imu", "supported: nav_msgs/Odometry")
    r = _import(path, fleet, "--pose-topic", "/cmd", "--cmd-topic", "/imu")
    _assert_user_error(r, "'/cmd' has type geometry_msgs/Twist")


@pytest.mark.parametrize("fmt", FORMATS)
def test_cli_timestamps_going_backwards(fleet, tmp_path, fmt):
    path = bag_path(tmp_path, "back", fmt)
    _bad_circle(path, fmt, lambda i, ns, p, q: (ns - (500 * MS if i == 80 else 0), p, q))
    r = _import(path, fleet)
    _assert_user_error(r, str(path), "topic '/pose'", "timestamps go backwards at message 80", "--time-source bag")
    assert _import(path, tmp_path / "ok", "--time-source", "bag").exit_code == 0  # bag time is fine


@pytest.mark.parametrize("fmt", FORMATS)
def test_cli_nan_poses(fleet, tmp_path, fmt):
    path = bag_path(tmp_path, "nan", fmt)
    _bad_circle(path, fmt, lambda i, ns, p, q: (ns, p * np.nan if i == 42 else p, q))
    _assert_user_error(_import(path, fleet), str(path), "topic '/pose'", "message 42", "NaN or infinite pose")
    path = bag_path(tmp_path, "zeroq", fmt)
    _bad_circle(path, fmt, lambda i, ns, p, q: (ns, p, q * 0 if i == 3 else q))
    _assert_user_error(_import(path, fleet), "message 3", "zero orientation quaternion")


@pytest.mark.parametrize("fmt", FORMATS)
def test_cli_log_shorter_than_one_window(fleet, tmp_path, fmt):
    path = bag_path(tmp_path, "short", fmt)
    circle_bag(path, fmt, duration=0.8)  # 17 steps at 20 Hz; a window needs 18
    _assert_user_error(_import(path, fleet), str(path), "no stretch of at least 0.85 s", "the longest is 0.80 s")
    assert not (tmp_path / "new_fleet").exists()
    _assert_user_error(_import(path, tmp_path / "new_fleet"), "no stretch")
    assert not (tmp_path / "new_fleet").exists()  # nothing created


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_cli_truncated_bag(fleet, tmp_path, fmt, keep):
    path = bag_path(tmp_path, "full", fmt)
    circle_bag(path, fmt, duration=5.0)
    cut = bag_path(tmp_path, "cut", fmt)
    if path.is_dir():
        shutil.copytree(path, cut)
        target = next(p for p in cut.iterdir() if p.suffix in (".mcap", ".db3"))
    else:
        shutil.copy(path, cut)
        target = cut
    with open(target, "r+b") as f:
        f.truncate(int(target.stat().st_size * keep))
    _assert_user_error(_import(cut, fleet), str(cut), "not a readable bag", "truncated")


def test_cli_other_bad_input(fleet, tmp_path):
    path = bag_path(tmp_path, "b", "ros2")
    circle_bag(path, "ros2")
    _assert_user_error(_import(tmp_path / "missing.bag", fleet), "missing.bag: no such file")
    _assert_user_error(_import(tmp_path / "notabag.txt", fleet), "no such file")
    (tmp_path / "notabag.txt").write_text("hello")
    _assert_user_error(_import(tmp_path / "notabag.txt", fleet), "not a bag")
    _assert_user_error(_import(path, fleet, "--steer-field", "drive.nope"), "drive.nope", "numeric fields:")
    _assert_user_error(_import(path, fleet, "--rate", "30"), "--rate 30", "20 Hz")
    _assert_user_error(_import(path, fleet, "--steer-unit", "degrees"), "--steer-unit 'degrees'")
    _assert_user_error(_import(path, fleet, "--max-steer", "0"), "--max-steer")
    _assert_user_error(_import(path, fleet, "--trajectory-length", "0.5"), "--trajectory-length")
    _assert_user_error(_import(path, fleet, "--config", "1,2"), "--config")
    _assert_user_error(_import(path, fleet, "--vehicle", "light"), "already in the dataset")
    r = runner.invoke(app, ["export", "bag", str(fleet), "--vehicle", "nope", "--out", str(tmp_path / "x")])
    _assert_user_error(r, "no vehicle named 'nope'")
    r = runner.invoke(
        app, ["export", "bag", str(fleet), "--vehicle", "light", "--out", str(tmp_path / "x.bag"), "--format", "mcap"]
    )
    _assert_user_error(r, "must not end in .bag")
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.bag").exists()
