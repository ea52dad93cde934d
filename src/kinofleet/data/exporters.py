"""Export a fleet dataset's vehicle as a ROS bag (``kinofleet export bag``, docs/import.md).

Writes each trajectory as ``nav_msgs/Odometry`` poses and ``ackermann_msgs/AckermannDriveStamped``
commands at ``rate_hz`` (default 100 Hz, a mocap-like rate), so users can try the import path and
tests have real bags. The 20 Hz rows are upsampled the way the importer resamples
(:mod:`kinofleet.data.importers.resample`): positions and velocities linearly, orientation by slerp,
commands held. Odometry's twist is written in the body (child) frame as ROS specifies: linear
velocity ``Rᵀ v_world``, angular velocity as logged (body frame). Unknown (NaN) velocities are
written as an all-zero twist, which the importer reads back as "no velocities". Steering goes
out as an angle, ``steer_cmd * max_steer``.

Trajectory k starts at ``EXPORT_START_NS + Σ_{j<k} (duration_j + gap_s)``, so the bag is
reproducible byte for byte and the trajectories are separated by gaps the importer splits at.
Header stamps and bag record times are equal.

    >>> summary = export_vehicle_bag("fleet", "heavy", "heavy_bag", fmt="mcap")   # doctest: +SKIP
    >>> summary.messages                                                         # doctest: +SKIP
    20002
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import temp_dir_for
from kinofleet.data.frames import rpy_to_quat
from kinofleet.data.importers.bag import typestore
from kinofleet.data.importers.resample import NS, CommandStream, PoseStream, quat_rotate, sample_poses
from kinofleet.data.schema import DT
from kinofleet.errors import KinofleetError

EXPORT_FORMATS: tuple[str, ...] = ("ros1", "ros2", "mcap")  # ROS 1 .bag, ROS 2 sqlite3, ROS 2 MCAP
DEFAULT_POSE_TOPIC = "/odom"
DEFAULT_CMD_TOPIC = "/ackermann_cmd"
EXPORT_START_NS = 1_700_000_000 * NS  # 2023-11-14T22:13:20Z, a fixed and plausible wall-clock start
TRAJECTORY_GAP_S = 10.0  # silence between trajectories, far above any sensible --max-gap
ROS2_BAG_VERSION = 9  # rosbag2 metadata version (Jazzy); rosbags writes 8 or 9
ODOM_FRAME, BASE_FRAME = "odom", "base_link"


@dataclass(frozen=True)
class ExportSummary:
    path: Path
    format: str
    trajectories: int
    messages: int
    duration_s: float  # driving time, gaps excluded


def upsample_trajectory(rows: np.ndarray, rate_hz: float, start_ns: int) -> tuple[PoseStream, CommandStream]:
    """(T, 15) rows at the dataset rate -> pose and command streams at ``rate_hz`` from ``start_ns``.

    Samples every ``round(1e9 / rate_hz)`` ns from the first row to the last; commands are held.
    """
    T = len(rows)
    src_dt = round(DT * NS)
    src_t = np.arange(T, dtype=np.int64) * src_dt  # (T,)
    step = round(NS / rate_hz)
    t = np.arange(0, src_t[-1] + 1, step, dtype=np.int64)  # (M,)
    src = PoseStream(src_t, rows[:, 1:4], rpy_to_quat(rows[:, 4:7]), rows[:, 7:13])
    position, quat, velocity = sample_poses(src, t)
    held = np.searchsorted(src_t, t, side="right") - 1  # (M,)
    return PoseStream(start_ns + t, position, quat, velocity), CommandStream(start_ns + t, rows[held, 13:15])


def trajectory_streams(
    trajectories: Sequence[np.ndarray],
    rate_hz: float = 100.0,
    start_ns: int = EXPORT_START_NS,
    gap_s: float = TRAJECTORY_GAP_S,
) -> list[tuple[PoseStream, CommandStream]]:
    """Each (T_i, 15) trajectory upsampled to ``rate_hz``, one after the other with ``gap_s`` between."""
    out, t0 = [], start_ns
    for rows in trajectories:
        out.append(upsample_trajectory(rows, rate_hz, t0))
        t0 += (len(rows) - 1) * round(DT * NS) + round(gap_s * NS)
    return out


_TOPIC = re.compile(r"/?[A-Za-z_~][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")


def check_topic_name(topic: str, option: str) -> None:
    """A ROS graph name: slash-separated tokens of letters, digits and underscores, not starting with a digit."""
    if not isinstance(topic, str) or not _TOPIC.fullmatch(topic):
        raise KinofleetError(
            f"{option} {topic!r}: not a valid ROS topic name (tokens of letters, digits and _ separated by /, "
            "each starting with a letter or _), e.g. /odom"
        )


def write_bag(
    path: str | Path,
    fmt: str,
    streams: Sequence[tuple[PoseStream, CommandStream]],
    *,
    pose_topic: str = DEFAULT_POSE_TOPIC,
    cmd_topic: str = DEFAULT_CMD_TOPIC,
    max_steer: float = 0.45,
    metadata: dict[str, str] | None = None,
) -> int:
    """Write pose/command streams as Odometry + AckermannDriveStamped to a new bag at ``path``.

    ``fmt`` is ``ros1`` (a ``.bag`` file), ``ros2`` (a sqlite3 bag folder) or ``mcap`` (an MCAP bag
    folder). The bag is written under a temporary name beside ``path`` and renamed into place, so
    ``path`` never holds a partial bag. Returns the number of messages written.
    """
    path = Path(path)
    if fmt not in EXPORT_FORMATS:
        raise KinofleetError(f"--format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
    for option, topic in (("--pose-topic", pose_topic), ("--cmd-topic", cmd_topic)):
        check_topic_name(topic, option)
    if pose_topic == cmd_topic:
        raise KinofleetError(
            f"--pose-topic and --cmd-topic are both {pose_topic!r}; the two streams need their own topics"
        )
    if fmt == "ros1" and path.suffix != ".bag":
        raise KinofleetError(f"{path}: a ROS 1 bag is a file named *.bag (importers and ROS tools expect it)")
    if path.exists() or path.is_symlink():
        raise KinofleetError(f"{path}: exists already; give a new path for the bag")
    path.parent.mkdir(parents=True, exist_ok=True)
    ros1 = fmt == "ros1"
    ts = typestore(ros1=ros1)
    tmpdir = temp_dir_for(path)
    tmp = tmpdir / path.name
    try:
        if ros1:
            from rosbags.rosbag1 import Writer as Writer1

            writer = Writer1(tmp)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            writer = Writer2(tmp, version=ROS2_BAG_VERSION, storage_plugin=plugin)
            for key, value in (metadata or {}).items():
                writer.set_custom_data(key, value)
        with writer:
            n = _write_messages(writer, ts, ros1, streams, pose_topic, cmd_topic, max_steer)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    return n


def _write_messages(writer, ts, ros1: bool, streams, pose_topic: str, cmd_topic: str, max_steer: float) -> int:
    odom_t, cmd_t = "nav_msgs/msg/Odometry", "ackermann_msgs/msg/AckermannDriveStamped"
    pose_conn = writer.add_connection(pose_topic, odom_t, typestore=ts)
    cmd_conn = writer.add_connection(cmd_topic, cmd_t, typestore=ts)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Odometry, Pose = T["nav_msgs/msg/Odometry"], T["geometry_msgs/msg/Pose"]
    Point, Quaternion = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    PoseCov, TwistCov = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/TwistWithCovariance"]
    Twist, Vector3 = T["geometry_msgs/msg/Twist"], T["geometry_msgs/msg/Vector3"]
    Drive, DriveStamped = T["ackermann_msgs/msg/AckermannDrive"], T["ackermann_msgs/msg/AckermannDriveStamped"]
    cov = np.zeros(36)

    def header(seq: int, ns: int, frame: str):
        stamp = Time(sec=ns // NS, nanosec=ns % NS)
        return Header(seq=seq, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)

    n = 0
    for pose, cmd in streams:
        vel = np.nan_to_num(pose.velocity, nan=0.0) if pose.velocity is not None else np.zeros((len(pose), 6))
        lin_body = quat_rotate(pose.quat, vel[:, :3], inverse=True)  # (M, 3) ROS twist is in the child frame
        # Plain Python floats and ints: the per-message loop below is the export's cost.
        t_ns, p, q = pose.t_ns.tolist(), pose.position.tolist(), pose.quat.tolist()
        lin, ang = lin_body.tolist(), vel[:, 3:].tolist()
        c_ns, steer, speed = cmd.t_ns.tolist(), (cmd.values[:, 0] * max_steer).tolist(), cmd.values[:, 1].tolist()
        for i, ns in enumerate(t_ns):
            w, x, y, z = q[i]
            msg = Odometry(
                header=header(n, ns, ODOM_FRAME),
                child_frame_id=BASE_FRAME,
                pose=PoseCov(
                    pose=Pose(position=Point(*p[i]), orientation=Quaternion(x=x, y=y, z=z, w=w)), covariance=cov
                ),
                twist=TwistCov(twist=Twist(linear=Vector3(*lin[i]), angular=Vector3(*ang[i])), covariance=cov),
            )
            writer.write(pose_conn, ns, serialize(msg, odom_t))
            drive = Drive(
                steering_angle=steer[i], steering_angle_velocity=0.0, speed=speed[i], acceleration=0.0, jerk=0.0
            )
            writer.write(
                cmd_conn, c_ns[i], serialize(DriveStamped(header=header(n, c_ns[i], BASE_FRAME), drive=drive), cmd_t)
            )
            n += 2
    return n


def export_vehicle_bag(
    dataset: str | Path,
    vehicle: str,
    out: str | Path,
    fmt: str | None = None,
    rate_hz: float = 100.0,
    *,
    pose_topic: str = DEFAULT_POSE_TOPIC,
    cmd_topic: str = DEFAULT_CMD_TOPIC,
    max_steer: float = 0.45,
) -> ExportSummary:
    """Write every trajectory of ``vehicle`` in the fleet dataset at ``dataset`` as a bag at ``out``.

    ``fmt`` None picks ``ros1`` for a path ending in ``.bag`` and ``mcap`` otherwise.
    """
    import json

    out = Path(out)
    if fmt is None:
        fmt = "ros1" if out.suffix == ".bag" else "mcap"
    if fmt not in EXPORT_FORMATS:
        raise KinofleetError(f"--format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
    if fmt != "ros1" and out.suffix == ".bag":
        raise KinofleetError(f"{out}: a ROS 2 bag is a folder and must not end in .bag (readers take it for ROS 1)")
    if not (np.isfinite(rate_hz) and 0 < rate_hz <= 10_000):
        raise KinofleetError(f"--rate {rate_hz!r}: expected a rate in Hz between 0 and 10000")
    if not (np.isfinite(max_steer) and max_steer > 0):
        raise KinofleetError(f"--max-steer {max_steer!r}: expected a positive angle in radians")
    if out.exists() or out.is_symlink():
        raise KinofleetError(f"{out}: exists already; give a new path for the bag")
    ds = FleetDataset.open(dataset)
    entry = ds.vehicle(vehicle)
    trajs = ds.trajectories(vehicle)
    streams = trajectory_streams(trajs, rate_hz)
    meta = {"kinofleet": json.dumps({"dataset": str(dataset), **entry.spec.to_json(), "max_steer_rad": max_steer})}
    n = write_bag(out, fmt, streams, pose_topic=pose_topic, cmd_topic=cmd_topic, max_steer=max_steer, metadata=meta)
    return ExportSummary(out, fmt, len(trajs), n, float(sum(len(r) - 1 for r in trajs) * DT))
