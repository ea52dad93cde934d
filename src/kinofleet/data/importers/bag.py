"""Import ROS 1 ``.bag``, ROS 2 sqlite3 and MCAP bags into a fleet dataset (docs/protocol.md §3, docs/import.md).

Reads one pose topic and one command topic with ``rosbags`` (no ROS install), checks them, puts
them on the 20 Hz grid (:mod:`kinofleet.data.importers.resample`) and returns the vehicle to append
with :func:`kinofleet.data.dataset.add_vehicles`.

Supported pose types (position, orientation; Odometry also gives velocities, its twist being in
the child (body) frame as ROS specifies): ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped``,
``geometry_msgs/PoseWithCovarianceStamped``, ``geometry_msgs/TransformStamped``. Supported
command types, with the default steering and speed fields and steering unit (see
:mod:`kinofleet.data.importers.commands`): ``ackermann_msgs/AckermannDriveStamped`` and
``ackermann_msgs/AckermannDrive`` (``steering_angle`` in rad, ``speed``), ``geometry_msgs/Twist``
and ``geometry_msgs/TwistStamped`` (``angular.z`` as yaw rate, ``linear.x``). Timestamps come
from message headers where the type has one (``time_source="header"``), else from the bag's
record time.

    >>> from kinofleet.data.vehicle import VehicleSpec
    >>> opts = BagImportOptions(pose_topic="/odom", cmd_topic="/ackermann_cmd")   # doctest: +SKIP
    >>> result = import_bag(["run1.bag"], VehicleSpec.create("rover", None), opts)  # doctest: +SKIP
    >>> add_vehicles("fleet", [result.vehicle])                                    # doctest: +SKIP
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinofleet._version import __version__
from kinofleet.data.importers.commands import SteerOptions, steer_command
from kinofleet.data.importers.common import (
    ImportResult,
    check_long_enough,
    check_resample_options,
    file_records,
    new_vehicle,
    resample_summary,
)
from kinofleet.data.importers.extract import FieldReader, field_type, numeric_fields
from kinofleet.data.importers.resample import (
    NS,
    CommandStream,
    PoseStream,
    ResampleOptions,
    concat_pose_streams,
    normalize_quats,
    quat_rotate,
    resample,
)
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError

# --- message types ------------------------------------------------------------------------------
# ackermann_msgs is not in rosbags' stores; its definitions (ackermann_msgs 1.0 / 2.0, identical).
ACKERMANN_DRIVE_MSG = """\
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
"""
ACKERMANN_DRIVE_STAMPED_MSG = """\
std_msgs/Header header
ackermann_msgs/AckermannDrive drive
"""


@functools.cache
def typestore(ros1: bool):
    """The ROS 1 Noetic or ROS 2 Humble typestore of ``rosbags`` with ``ackermann_msgs`` added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = {}
    types.update(get_types_from_msg(ACKERMANN_DRIVE_MSG, "ackermann_msgs/msg/AckermannDrive"))
    types.update(get_types_from_msg(ACKERMANN_DRIVE_STAMPED_MSG, "ackermann_msgs/msg/AckermannDriveStamped"))
    store.register(types)
    return store


@dataclass(frozen=True)
class PoseType:
    """Where a pose message keeps its stamp, position, orientation and (body-frame) twist."""

    stamp: str | None
    position: str
    orientation: str
    linear: str | None = None
    angular: str | None = None


@dataclass(frozen=True)
class CommandType:
    """Where a command message keeps its stamp, steering and speed, and the steering's unit."""

    stamp: str | None
    steer: str
    speed: str
    steer_unit: str


POSE_TYPES: dict[str, PoseType] = {
    "nav_msgs/msg/Odometry": PoseType(
        "header.stamp", "pose.pose.position", "pose.pose.orientation", "twist.twist.linear", "twist.twist.angular"
    ),
    "geometry_msgs/msg/PoseStamped": PoseType("header.stamp", "pose.position", "pose.orientation"),
    "geometry_msgs/msg/PoseWithCovarianceStamped": PoseType(
        "header.stamp", "pose.pose.position", "pose.pose.orientation"
    ),
    "geometry_msgs/msg/TransformStamped": PoseType("header.stamp", "transform.translation", "transform.rotation"),
}
COMMAND_TYPES: dict[str, CommandType] = {
    "ackermann_msgs/msg/AckermannDriveStamped": CommandType(
        "header.stamp", "drive.steering_angle", "drive.speed", "angle"
    ),
    "ackermann_msgs/msg/AckermannDrive": CommandType(None, "steering_angle", "speed", "angle"),
    "geometry_msgs/msg/Twist": CommandType(None, "angular.z", "linear.x", "yaw-rate"),
    "geometry_msgs/msg/TwistStamped": CommandType("header.stamp", "twist.angular.z", "twist.linear.x", "yaw-rate"),
}
TIME_SOURCES: tuple[str, ...] = ("header", "bag")


def ros1_name(msgtype: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs/Odometry`` (how users write types)."""
    return msgtype.replace("/msg/", "/")


# --- options and results ------------------------------------------------------------------------
@dataclass(frozen=True)
class BagImportOptions:
    """What to read from the bags and how (``kinofleet import bag`` options)."""

    pose_topic: str
    cmd_topic: str
    steer_field: str | None = None  # dotted field of the command message; None: the type's default
    speed_field: str | None = None
    steer_unit: str | None = None  # angle | normalized | yaw-rate; None: the type's default
    max_steer: float = 0.45  # rad at steer_cmd = 1
    wheelbase: float = 0.34  # m, for yaw-rate steering
    time_source: str = "header"  # header stamps where the type has them, else bag time; or "bag"
    resample: ResampleOptions = field(default_factory=ResampleOptions)


@dataclass(frozen=True)
class BagLog:
    """What one bag file gave: its streams (steering still in the log's unit) and a description."""

    path: Path
    format: str  # ros1 | ros2-sqlite3 | ros2-mcap
    pose: PoseStream
    cmd_t_ns: np.ndarray  # (C,) int64
    cmd_steer: np.ndarray  # (C,) raw steering values
    cmd_speed: np.ndarray  # (C,) m/s
    pose_type: str
    cmd_type: str
    time_source: dict[str, str]


# --- files --------------------------------------------------------------------------------------
def bag_format(path: Path) -> str:
    """``ros1``, ``ros2-sqlite3`` or ``ros2-mcap`` from the path (a .bag file, a ROS 2 folder or storage file)."""
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise KinofleetError(
                f"{path}: a folder but not a ROS 2 bag (no metadata.yaml); expected a ROS 1 .bag file, "
                "a ROS 2 bag folder or a .mcap/.db3 file"
            )
        suffixes = {p.suffix for p in path.iterdir()}
        return "ros2-mcap" if ".mcap" in suffixes else "ros2-sqlite3"
    if not path.exists():
        raise KinofleetError(f"{path}: no such file or folder")
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix == ".mcap":
        return "ros2-mcap"
    if path.suffix == ".db3":
        return "ros2-sqlite3"
    raise KinofleetError(
        f"{path}: not a bag; expected a ROS 1 .bag file, a ROS 2 bag folder (with metadata.yaml) or a .mcap/.db3 file"
    )


# --- reading ------------------------------------------------------------------------------------
_RECOVER = {"ros1": "rosbag reindex", "ros2-mcap": "mcap recover", "ros2-sqlite3": "sqlite3 .recover"}


def _bad_bag(path: Path, fmt: str, err: BaseException) -> KinofleetError:
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return KinofleetError(
        f"{path}: not a readable bag, it may be truncated or corrupt ({text}); "
        f"expected a complete ROS 1 .bag, ROS 2 sqlite3 or MCAP bag ({_RECOVER[fmt]} may repair it)"
    )


def _bag_errors() -> tuple[type[BaseException], ...]:
    """Exceptions ``rosbags`` and its storage libraries raise for damaged files."""
    import sqlite3
    import struct

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError

    errors: list[type[BaseException]] = [
        AnyReaderError,
        ReaderError1,
        ReaderError2,
        SerdeError,
        sqlite3.Error,
        struct.error,
        EOFError,
    ]
    try:
        import apsw

        errors.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags depends on apsw
        pass
    try:  # the zstd module rosbags decompresses with
        from compression import zstd  # Python >= 3.14
    except ImportError:
        from backports import zstd
    errors.append(zstd.ZstdError)
    return tuple(errors)


def _topic_list(topics: dict) -> str:
    if not topics:
        return "the bag has no topics"
    return "topics in the bag: " + ", ".join(
        f"{name} ({ros1_name(info.msgtype) if info.msgtype else 'mixed types'})"
        for name, info in sorted(topics.items())
    )


def _topic_type(path: Path, topics: dict, topic: str, role: str, supported: dict) -> str:
    if topic not in topics:
        raise KinofleetError(f"{path}: no topic {topic!r} (--{role}-topic); {_topic_list(topics)}")
    msgtype = topics[topic].msgtype
    if msgtype is None:
        types = sorted({ros1_name(c.msgtype) for c in topics[topic].connections})
        raise KinofleetError(f"{path}: topic {topic!r} carries several types ({', '.join(types)}); expected one")
    if msgtype not in supported:
        raise KinofleetError(
            f"{path}: topic {topic!r} has type {ros1_name(msgtype)}, which --{role}-topic does not support; "
            f"supported: {', '.join(ros1_name(t) for t in supported)}"
        )
    if topics[topic].msgcount == 0:
        raise KinofleetError(f"{path}: topic {topic!r} holds no messages")
    return msgtype


def _check_field(path: Path, store, msgtype: str, topic: str, fieldname: str, option: str) -> None:
    if field_type(store, msgtype, fieldname) is None:
        raise KinofleetError(
            f"{path}: {option} {fieldname!r} is not a numeric field of {ros1_name(msgtype)} (topic {topic!r}); "
            f"numeric fields: {', '.join(numeric_fields(store, msgtype))}"
        )


def _stamp_paths(prefix: str | None) -> list[str]:
    return [] if prefix is None else [f"{prefix}.sec", f"{prefix}.nanosec"]


def _vec(prefix: str | None, names: str = "xyz") -> list[str]:
    return [] if prefix is None else [f"{prefix}.{c}" for c in names]


def _times(
    path: Path, topic: str, stamp_prefix: str | None, values: dict, bag_t: np.ndarray, time_source: str
) -> tuple[np.ndarray, str]:
    """Message times (ns) of one topic and where they came from; raises when they go backwards."""
    source = "bag"
    t = bag_t
    if time_source == "header" and stamp_prefix is not None:
        sec = values[f"{stamp_prefix}.sec"].astype(np.int64)
        nsec = values[f"{stamp_prefix}.nanosec"].astype(np.int64)
        stamps = sec * NS + nsec
        if np.any(stamps != 0):
            t, source = stamps, "header"
        else:
            source = "bag (header stamps all zero)"
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        i = int(back[0]) + 1
        hint = "; try --time-source bag" if source == "header" else ""
        raise KinofleetError(
            f"{path}: topic {topic!r}: {source.split()[0]} timestamps go backwards at message {i} "
            f"({t[i - 1] / NS:.6f} s -> {t[i] / NS:.6f} s); expected non-decreasing times{hint}"
        )
    return t, source


def read_bag(path: str | Path, options: BagImportOptions) -> BagLog:
    """Read and check the pose and command topics of one bag (file or ROS 2 folder)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    fmt = bag_format(path)
    errors = _bag_errors()
    if options.time_source not in TIME_SOURCES:
        raise KinofleetError(f"--time-source {options.time_source!r}: expected one of {', '.join(TIME_SOURCES)}")
    try:
        with AnyReader([path], default_typestore=typestore(ros1=False)) as reader:
            topics = reader.topics
            pose_type = _topic_type(path, topics, options.pose_topic, "pose", POSE_TYPES)
            cmd_type = _topic_type(path, topics, options.cmd_topic, "cmd", COMMAND_TYPES)
            store = reader.typestore
            pt, ct = POSE_TYPES[pose_type], COMMAND_TYPES[cmd_type]
            steer_field = options.steer_field or ct.steer
            speed_field = options.speed_field or ct.speed
            _check_field(path, store, cmd_type, options.cmd_topic, steer_field, "--steer-field")
            _check_field(path, store, cmd_type, options.cmd_topic, speed_field, "--speed-field")
            pose_paths = _stamp_paths(pt.stamp) + _vec(pt.position) + _vec(pt.orientation, "xyzw")
            pose_paths += _vec(pt.linear) + _vec(pt.angular)
            cmd_paths = _stamp_paths(ct.stamp) + [steer_field, speed_field]
            pose_reader = FieldReader(store, pose_type, pose_paths, cdr=reader.is2)
            cmd_reader = FieldReader(store, cmd_type, list(dict.fromkeys(cmd_paths)), cdr=reader.is2)
            pose_bt: list[int] = []
            cmd_bt: list[int] = []
            conns = topics[options.pose_topic].connections + topics[options.cmd_topic].connections
            pose_topic = options.pose_topic
            pose_add, cmd_add = pose_reader.add, cmd_reader.add
            for conn, t, raw in reader.messages(connections=conns):
                if conn.topic == pose_topic:
                    pose_add(raw)
                    pose_bt.append(t)
                else:
                    cmd_add(raw)
                    cmd_bt.append(t)
    except KinofleetError:
        raise
    except errors as e:
        raise _bad_bag(path, fmt, e) from None
    pv, cv = pose_reader.result(), cmd_reader.result()
    if len(pose_bt) == 0 or len(cmd_bt) == 0:
        raise _bad_bag(path, fmt, EOFError("a topic's messages are missing"))
    pose_t, pose_src = _times(
        path, options.pose_topic, pt.stamp, pv, np.asarray(pose_bt, np.int64), options.time_source
    )
    cmd_t, cmd_src = _times(path, options.cmd_topic, ct.stamp, cv, np.asarray(cmd_bt, np.int64), options.time_source)

    position = np.stack([pv[p] for p in _vec(pt.position)], axis=1).astype(np.float64)  # (P, 3)
    xyzw = np.stack([pv[p] for p in _vec(pt.orientation, "xyzw")], axis=1).astype(np.float64)
    quat = xyzw[:, [3, 0, 1, 2]]  # (P, 4) w, x, y, z
    bad = ~np.isfinite(position).all(axis=1) | ~np.isfinite(quat).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise KinofleetError(
            f"{path}: topic {options.pose_topic!r}: message {i} (t = {pose_t[i] / NS:.6f} s) has a NaN or infinite "
            f"pose ({int(bad.sum())} such messages); expected finite position and orientation"
        )
    norm = np.linalg.norm(quat, axis=1)
    if (norm < 1e-6).any():
        i = int(np.flatnonzero(norm < 1e-6)[0])
        raise KinofleetError(
            f"{path}: topic {options.pose_topic!r}: message {i} (t = {pose_t[i] / NS:.6f} s) has a zero orientation "
            "quaternion; expected a unit quaternion"
        )
    quat = normalize_quats(quat)
    velocity = None
    if pt.linear is not None:
        lin = np.stack([pv[p] for p in _vec(pt.linear)], axis=1).astype(np.float64)  # body frame (child_frame_id)
        ang = np.stack([pv[p] for p in _vec(pt.angular)], axis=1).astype(np.float64)
        if np.any(lin != 0) or np.any(ang != 0):  # an all-zero twist means "not filled in"
            velocity = np.concatenate([quat_rotate(quat, lin), ang], axis=1)  # (P, 6) world linear, body angular
    steer = cv[steer_field].astype(np.float64)
    speed = cv[speed_field].astype(np.float64)
    bad = ~(np.isfinite(steer) & np.isfinite(speed))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise KinofleetError(
            f"{path}: topic {options.cmd_topic!r}: message {i} (t = {cmd_t[i] / NS:.6f} s) has a NaN or infinite "
            f"command ({steer_field}, {speed_field}); expected finite numbers"
        )
    return BagLog(
        path=path,
        format=fmt,
        pose=PoseStream(pose_t, position, quat, velocity),
        cmd_t_ns=cmd_t,
        cmd_steer=steer,
        cmd_speed=speed,
        pose_type=pose_type,
        cmd_type=cmd_type,
        time_source={"pose": pose_src, "cmd": cmd_src},
    )


def import_bag(paths: Sequence[str | Path], spec: VehicleSpec, options: BagImportOptions) -> ImportResult:
    """Read bags (one recording, possibly split over several files), resample and build the vehicle.

    Files are put in time order by their first pose and must not overlap in time.
    """
    if not paths:
        raise KinofleetError("no bag given; expected one or more ROS 1 .bag files or ROS 2 bag folders")
    check_resample_options(options.resample)
    SteerOptions(options.steer_unit or "angle", options.max_steer, options.wheelbase)
    logs = [read_bag(p, options) for p in paths]
    for key, what in (("pose_type", "pose"), ("cmd_type", "command")):
        kinds = {getattr(lg, key) for lg in logs}
        if len(kinds) > 1:
            raise KinofleetError(
                f"{', '.join(str(lg.path) for lg in logs)}: the {what} topic has different types across the bags "
                f"({', '.join(sorted(ros1_name(k) for k in kinds))}); import them separately"
            )
    logs.sort(key=lambda lg: int(lg.pose.t_ns[0]))
    for a, b in zip(logs[:-1], logs[1:]):
        if b.pose.t_ns[0] < a.pose.t_ns[-1]:
            raise KinofleetError(
                f"{b.path}: its poses start at {b.pose.t_ns[0] / NS:.6f} s, before {a.path} ends "
                f"({a.pose.t_ns[-1] / NS:.6f} s); bags of one vehicle must not overlap in time"
            )
    ct = COMMAND_TYPES[logs[0].cmd_type]
    steer_opts = SteerOptions(options.steer_unit or ct.steer_unit, options.max_steer, options.wheelbase)
    pose = concat_pose_streams([lg.pose for lg in logs])
    cmd_t = np.concatenate([lg.cmd_t_ns for lg in logs])
    order = np.argsort(cmd_t, kind="stable")  # bag order; each file is non-decreasing already
    speed = np.concatenate([lg.cmd_speed for lg in logs])[order]
    steer_cmd, clipped = steer_command(np.concatenate([lg.cmd_steer for lg in logs])[order], speed, steer_opts)
    cmd = CommandStream(cmd_t[order], np.stack([steer_cmd, speed], axis=1))
    res = resample(pose, cmd, options.resample)
    label = ", ".join(str(lg.path) for lg in logs)
    check_long_enough(label, f"topics {options.pose_topic!r} and {options.cmd_topic!r}", res, options.resample)
    ro = options.resample
    source = {
        "kind": "ros-bag",
        "formats": sorted({lg.format for lg in logs}),
        "files": [r for lg in logs for r in file_records(lg.path)],
        "pose_topic": options.pose_topic,
        "pose_type": ros1_name(logs[0].pose_type),
        "cmd_topic": options.cmd_topic,
        "cmd_type": ros1_name(logs[0].cmd_type),
        "steer_field": options.steer_field or ct.steer,
        "speed_field": options.speed_field or ct.speed,
        "steer_unit": steer_opts.unit,
        "max_steer_rad": steer_opts.max_steer,
        **({"wheelbase_m": steer_opts.wheelbase} if steer_opts.unit == "yaw-rate" else {}),
        "steer_clipped": clipped,
        "time_source": logs[0].time_source,
        "velocities": "odometry twist" if pose.velocity is not None else "none",
        "messages": {"pose": int(len(pose)), "cmd": int(len(cmd))},
        **resample_summary(res, ro, int(pose.t_ns[-1] - pose.t_ns[0])),
        "kinofleet_version": __version__,
    }
    return ImportResult(new_vehicle(spec, res, source), res, len(pose) + len(cmd))
