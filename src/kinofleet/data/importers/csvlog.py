"""Import CSV logs into a fleet dataset (docs/protocol.md §3, docs/import.md).

One CSV file is one log: a header row, then one row per sample. The default column set
(rename any of them with ``columns={"t": "time", ...}``, ``--columns t=time,...`` on the CLI):

- ``t``: time, in ``time_unit`` (s, ms, us or ns), non-decreasing;
- ``x``, ``y``, ``z``: world position in metres;
- orientation, either ``qw``, ``qx``, ``qy``, ``qz`` (a quaternion, normalised on reading) or
  ``roll``, ``pitch``, ``yaw`` (intrinsic Z-Y'-X'', as :mod:`kinofleet.data.frames`, in ``angle_unit``);
  the quaternion is used when all four of its columns are present;
- ``steer_cmd``, ``speed_cmd``: steering (unit per :mod:`kinofleet.data.importers.commands`, by default
  already normalised to [-1, 1]) and speed command in m/s;
- optional ``vx``, ``vy``, ``vz`` (world-frame linear velocity, m/s) and ``wx``, ``wy``, ``wz``
  (body angular velocity, rad/s): all six or none.

Other columns are ignored. An empty cell means "no sample here", so a CSV merged from several
topics (poses on some rows, commands on others, as PlotJuggler writes them) imports directly:
a row gives a pose when all its pose cells are filled and a command when both command cells are;
a partly filled group, or a ``nan`` in a pose, is an error.

    >>> from kinofleet.data.vehicle import VehicleSpec
    >>> result = import_csv(["run.csv"], VehicleSpec.create("rover", None), CsvImportOptions())  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinofleet._version import __version__
from kinofleet.data.frames import rpy_to_quat
from kinofleet.data.importers.commands import SteerOptions, steer_command
from kinofleet.data.importers.common import (
    ImportResult,
    check_long_enough,
    check_resample_options,
    file_records,
    new_vehicle,
    resample_summary,
)
from kinofleet.data.importers.resample import (
    NS,
    CommandStream,
    PoseStream,
    Resampled,
    ResampleOptions,
    normalize_quats,
    resample,
)
from kinofleet.data.schema import FLOAT_COLUMNS
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError

POSITION = ("x", "y", "z")
QUATERNION = ("qw", "qx", "qy", "qz")
EULER = ("roll", "pitch", "yaw")
COMMANDS = ("steer_cmd", "speed_cmd")
VELOCITIES = ("vx", "vy", "vz", "wx", "wy", "wz")
CSV_FIELDS: tuple[str, ...] = ("t",) + POSITION + QUATERNION + EULER + COMMANDS + VELOCITIES
TIME_UNITS: dict[str, int] = {"s": NS, "ms": 1_000_000, "us": 1_000, "ns": 1}
ANGLE_UNITS: tuple[str, ...] = ("rad", "deg")


@dataclass(frozen=True)
class CsvImportOptions:
    """How CSV files are read (``kinofleet import csv`` options)."""

    columns: Mapping[str, str] = field(default_factory=dict)  # field -> CSV header, overriding the default
    time_unit: str = "s"
    angle_unit: str = "rad"  # of roll, pitch, yaw columns (quaternions are unitless)
    steer: SteerOptions = field(default_factory=lambda: SteerOptions(unit="normalized"))
    resample: ResampleOptions = field(default_factory=ResampleOptions)


def parse_columns(text: str | None) -> dict[str, str]:
    """``"t=time,x=pos_x"`` -> ``{"t": "time", "x": "pos_x"}``, checked against :data:`CSV_FIELDS`."""
    out: dict[str, str] = {}
    for item in (text or "").split(","):
        if not item.strip():
            continue
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not value:
            raise KinofleetError(f"--columns: {item.strip()!r} is not FIELD=COLUMN; expected e.g. t=time,x=pos_x")
        if key not in CSV_FIELDS:
            raise KinofleetError(f"--columns: unknown field {key!r}; fields: {', '.join(CSV_FIELDS)}")
        out[key] = value
    return out


@dataclass(frozen=True)
class CsvLog:
    """One CSV file read into streams (steering still in the file's unit)."""

    path: Path
    pose: PoseStream
    cmd_t_ns: np.ndarray  # (C,) int64
    cmd_steer: np.ndarray  # (C,)
    cmd_speed: np.ndarray  # (C,)
    orientation: str  # quaternion | euler
    columns: dict[str, str]  # field -> CSV column actually used


def _read_table(path: Path):
    import pyarrow as pa
    import pyarrow.csv as pcsv

    if path.is_dir():
        raise KinofleetError(f"{path}: is a folder; expected a CSV file")
    if not path.is_file():
        raise KinofleetError(f"{path}: no such CSV file")
    try:
        # Only an empty cell is missing; "nan" stays a (bad) number, so a NaN pose is caught below.
        table = pcsv.read_csv(path, convert_options=pcsv.ConvertOptions(null_values=[""], strings_can_be_null=True))
    except (pa.ArrowInvalid, OSError, UnicodeDecodeError) as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise KinofleetError(
            f"{path}: not a readable CSV file ({text}); expected a header row and numeric columns"
        ) from None
    if table.num_rows == 0:
        raise KinofleetError(f"{path}: a header row and no data rows; expected one row per sample below the header")
    return table


def _column(path: Path, table, name: str, field_name: str) -> tuple[np.ndarray, np.ndarray]:
    """(values float64 or int64, missing mask) of one CSV column, or an error naming it."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = table.column(name)
    typ = col.type
    missing = col.is_null().to_numpy(zero_copy_only=False)
    if pa.types.is_null(typ):
        return np.full(len(col), np.nan), missing
    if pa.types.is_integer(typ) or pa.types.is_boolean(typ):
        return pc.fill_null(col, 0).to_numpy().astype(np.int64), missing
    if pa.types.is_floating(typ):
        return pc.fill_null(col, 0.0).to_numpy().astype(np.float64), missing
    values = col.to_pylist()
    for i, v in enumerate(values):
        if v is None:
            continue
        try:
            float(v)
        except (TypeError, ValueError):
            raise KinofleetError(
                f"{path}: column {name!r} ({field_name}) line {i + 2}: {v!r} is not a number; expected numeric values"
            ) from None
    return np.array([np.nan if v is None else float(v) for v in values]), missing


def _group(path: Path, table, names: dict[str, str], fields: Sequence[str], what: str):
    """(N, k) float values of a column group, and the rows where the whole group is filled."""
    vals, miss = zip(*(_column(path, table, names[f], f) for f in fields))
    values = np.stack([np.asarray(v, dtype=np.float64) for v in vals], axis=1)  # (N, k)
    missing = np.stack(miss, axis=1)
    partial = missing.any(axis=1) & ~missing.all(axis=1)
    if partial.any():
        i = int(np.flatnonzero(partial)[0])
        empty = [names[f] for f, m in zip(fields, missing[i]) if m]
        raise KinofleetError(
            f"{path}: line {i + 2} has empty {what} column(s) {', '.join(empty)} beside filled ones; "
            f"expected all of {', '.join(names[f] for f in fields)} or none"
        )
    return values, ~missing.any(axis=1)


def read_csv(path: str | Path, options: CsvImportOptions) -> CsvLog:
    """Read and check one CSV log."""
    path = Path(path)
    if options.time_unit not in TIME_UNITS:
        raise KinofleetError(f"--time-unit {options.time_unit!r}: expected one of {', '.join(TIME_UNITS)}")
    if options.angle_unit not in ANGLE_UNITS:
        raise KinofleetError(f"--angle-unit {options.angle_unit!r}: expected one of {', '.join(ANGLE_UNITS)}")
    table = _read_table(path)
    table = table.rename_columns([c.strip() for c in table.column_names])
    present = table.column_names
    dup = sorted({c for c in present if present.count(c) > 1})
    if dup:
        raise KinofleetError(f"{path}: duplicate column name(s) {', '.join(dup)}")
    names = {f: options.columns.get(f, f) for f in CSV_FIELDS}
    have = set(present)
    orientation = "quaternion" if all(names[f] in have for f in QUATERNION) else "euler"
    required = ("t",) + POSITION + (QUATERNION if orientation == "quaternion" else EULER) + COMMANDS
    missing = [f for f in required if names[f] not in have]
    if missing:
        cols = ", ".join(repr(names[f]) for f in missing)
        orient = ""
        if set(missing) & set(EULER):
            orient = (
                f"; orientation needs {', '.join(names[f] for f in QUATERNION)} or {', '.join(names[f] for f in EULER)}"
            )
        raise KinofleetError(
            f"{path}: missing column(s) {cols}{orient}; map columns with --columns FIELD=NAME; "
            f"the file has: {', '.join(present) or 'no columns'}"
        )
    vel_have = [f for f in VELOCITIES if names[f] in have]
    if vel_have and len(vel_have) != len(VELOCITIES):
        raise KinofleetError(
            f"{path}: velocity columns come all six or none ({', '.join(names[f] for f in VELOCITIES)}); "
            f"found only {', '.join(names[f] for f in vel_have)}"
        )

    t_raw, t_missing = _column(path, table, names["t"], "t")
    pose_fields = POSITION + (QUATERNION if orientation == "quaternion" else EULER)
    pose_vals, pose_rows = _group(path, table, names, pose_fields, "pose")
    cmd_vals, cmd_rows = _group(path, table, names, COMMANDS, "command")
    used = pose_rows | cmd_rows
    bad_t = used & t_missing
    if bad_t.any():
        raise KinofleetError(f"{path}: column {names['t']!r} (t) is empty on line {int(np.flatnonzero(bad_t)[0]) + 2}")
    scale = TIME_UNITS[options.time_unit]
    if t_raw.dtype.kind == "i":
        t_ns = t_raw * scale
    else:
        if not np.isfinite(t_raw[used]).all():
            i = int(np.flatnonzero(used & ~np.isfinite(t_raw))[0])
            raise KinofleetError(f"{path}: column {names['t']!r} (t) line {i + 2} is not a finite time")
        t_ns = np.round(np.where(used, t_raw, 0.0) * scale).astype(np.int64)
    for rows, what in ((pose_rows, "pose"), (cmd_rows, "command")):
        tt = t_ns[rows]
        back = np.flatnonzero(np.diff(tt) < 0)
        if len(back):
            i = int(np.flatnonzero(rows)[back[0] + 1])
            raise KinofleetError(
                f"{path}: column {names['t']!r} (t) goes backwards at line {i + 2} ({what} rows); "
                "expected non-decreasing times"
            )
    vals = pose_vals[pose_rows]
    bad = ~np.isfinite(vals).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(pose_rows)[np.flatnonzero(bad)[0]])
        raise KinofleetError(
            f"{path}: line {i + 2} has a NaN or infinite pose ({', '.join(names[f] for f in pose_fields)}); "
            "expected finite numbers"
        )
    position = vals[:, :3]
    if orientation == "quaternion":
        quat = vals[:, 3:7]
        norm = np.linalg.norm(quat, axis=1)
        if (norm < 1e-6).any():
            i = int(np.flatnonzero(pose_rows)[np.flatnonzero(norm < 1e-6)[0]])
            raise KinofleetError(f"{path}: line {i + 2} has a zero orientation quaternion; expected a unit quaternion")
        quat = normalize_quats(quat)
    else:
        rpy = vals[:, 3:6] * (np.pi / 180.0 if options.angle_unit == "deg" else 1.0)
        quat = rpy_to_quat(rpy)
    velocity = None
    if vel_have:
        cols = [_column(path, table, names[f], f) for f in VELOCITIES]
        velocity = np.stack([np.asarray(v, np.float64) for v, _ in cols], axis=1)  # (N, 6)
        velocity[np.stack([m for _, m in cols], axis=1)] = np.nan  # an empty cell: unknown velocity
        velocity = velocity[pose_rows]  # (P, 6)
    cmds = cmd_vals[cmd_rows]
    bad = ~np.isfinite(cmds).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(cmd_rows)[np.flatnonzero(bad)[0]])
        raise KinofleetError(
            f"{path}: line {i + 2} has a NaN or infinite command ({names['steer_cmd']}, {names['speed_cmd']}); "
            "expected finite numbers"
        )
    return CsvLog(
        path=path,
        pose=PoseStream(t_ns[pose_rows], position, quat, velocity),
        cmd_t_ns=t_ns[cmd_rows],
        cmd_steer=cmds[:, 0],
        cmd_speed=cmds[:, 1],
        orientation=orientation,
        columns={f: names[f] for f in required + (VELOCITIES if vel_have else ())},
    )


def import_csv(paths: Sequence[str | Path], spec: VehicleSpec, options: CsvImportOptions) -> ImportResult:
    """Read CSV logs (each file its own log), resample each, and build the vehicle from all of them."""
    if not paths:
        raise KinofleetError("no CSV file given")
    check_resample_options(options.resample)
    rows, steps, starts = [], [], []
    stretches = discarded = discarded_steps = grid_steps = 0
    clipped = 0
    logs, span = [], 0
    for p in paths:
        log = read_csv(p, options)
        steer, n_clip = steer_command(log.cmd_steer, log.cmd_speed, options.steer)
        clipped += n_clip
        res = resample(
            log.pose, CommandStream(log.cmd_t_ns, np.stack([steer, log.cmd_speed], axis=1)), options.resample
        )
        check_long_enough(str(log.path), "its pose and command rows", res, options.resample)
        rows.append(res.rows)
        steps += res.steps_per_traj
        starts += res.start_ns
        stretches += res.stretches
        discarded += res.discarded
        discarded_steps += res.discarded_steps
        grid_steps += res.grid_steps
        logs.append(log)
        span += int(log.pose.t_ns[-1] - log.pose.t_ns[0])
    total = Resampled(
        rows=np.concatenate(rows) if rows else np.zeros((0, len(FLOAT_COLUMNS))),
        steps_per_traj=tuple(steps),
        start_ns=tuple(starts),
        stretches=stretches,
        discarded=discarded,
        discarded_steps=discarded_steps,
        longest_stretch_steps=0,
        grid_steps=grid_steps,
    )
    source = {
        "kind": "csv",
        "files": [r for lg in logs for r in file_records(lg.path)],
        "columns": {k: v for lg in logs for k, v in lg.columns.items()},
        "orientation": sorted({lg.orientation for lg in logs}),
        "time_unit": options.time_unit,
        "angle_unit": options.angle_unit,
        "steer_unit": options.steer.unit,
        "max_steer_rad": options.steer.max_steer,
        **({"wheelbase_m": options.steer.wheelbase} if options.steer.unit == "yaw-rate" else {}),
        "steer_clipped": clipped,
        "velocities": "csv columns" if all(lg.pose.velocity is not None for lg in logs) else "none",
        "messages": {"pose": sum(len(lg.pose) for lg in logs), "cmd": sum(len(lg.cmd_t_ns) for lg in logs)},
        **resample_summary(total, options.resample, span),
        "kinofleet_version": __version__,
    }
    n = source["messages"]["pose"] + source["messages"]["cmd"]
    return ImportResult(new_vehicle(spec, total, source), total, n)
