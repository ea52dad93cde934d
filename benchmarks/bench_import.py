"""Benchmark: messages per second imported from an MCAP bag (issue 7).

Target: one hour of 100 Hz odometry plus 100 Hz commands (720 000 messages) imports in under
30 s. The script synthesises an hour of kinematic-bicycle driving at 20 Hz (exploration-driver
commands, docs/protocol.md §2), writes it with the exporter at ``--rate`` as Odometry + AckermannDriveStamped,
and then times, on the same file and in the same run:

- ``raw``: rosbags' message iteration alone (``AnyReader.messages``, bytes only);
- ``baseline``: iteration plus ``AnyReader.deserialize`` of every message (what a straightforward
  importer costs before it has looked at a single field);
- ``import``: :func:`kinofleet.data.importers.bag.import_bag` end to end (hashing the files, reading
  both topics, checks, resampling, cutting) plus the append to a fresh fleet dataset.

The ratio printed is import messages/s over baseline messages/s (> 1: faster than deserialising).

    .venv/bin/python benchmarks/bench_import.py                  # 1 h, MCAP, 100 Hz
    .venv/bin/python benchmarks/bench_import.py --hours 0.1 --format ros1
    .venv/bin/python benchmarks/bench_import.py --quick              # 0.1 h
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from kinofleet.data.dataset import add_vehicles
from kinofleet.data.exporters import trajectory_streams, write_bag
from kinofleet.data.importers.bag import BagImportOptions, import_bag, typestore
from kinofleet.data.schema import DT, FLOAT_COLUMNS
from kinofleet.data.vehicle import VehicleSpec

WHEELBASE, MAX_STEER = 0.34, 0.45  # docs/protocol.md §2


def synth_rows(hours: float, seed: int) -> np.ndarray:
    """(N, 15) rows of kinematic-bicycle driving at 20 Hz under exploration-driver commands."""
    rng = np.random.default_rng(seed)
    n = round(hours * 3600 / DT) + 1
    t = np.arange(n) * DT
    f_s, f_v = rng.uniform(0.1, 0.5), rng.uniform(0.1, 2.5)
    steer = np.sin(2 * np.pi * f_s * t + rng.uniform(0, 2 * np.pi))  # (N,) normalised
    speed = 6.5 + 3.0 * np.sin(2 * np.pi * f_v * t)  # (N,) m/s, 3.5 .. 9.5
    yaw_rate = speed * np.tan(steer * MAX_STEER) / WHEELBASE
    yaw = np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * DT)])
    vx, vy = speed * np.cos(yaw), speed * np.sin(yaw)
    rows = np.zeros((n, len(FLOAT_COLUMNS)))
    rows[:, 0] = t
    rows[:, 1] = np.concatenate([[0.0], np.cumsum(vx[:-1] * DT)])
    rows[:, 2] = np.concatenate([[0.0], np.cumsum(vy[:-1] * DT)])
    rows[:, 3] = 0.11 + 0.005 * np.sin(2 * np.pi * 0.7 * t)
    rows[:, 4] = 0.03 * np.sin(2 * np.pi * 0.3 * t)  # roll
    rows[:, 5] = 0.02 * np.sin(2 * np.pi * 0.9 * t)  # pitch
    rows[:, 6] = np.pi - np.mod(np.pi - yaw, 2 * np.pi)
    rows[:, 7], rows[:, 8] = vx, vy
    rows[:, 12] = yaw_rate
    rows[:, 13], rows[:, 14] = steer, speed
    return rows


def bench_raw(bag: Path, deserialize: bool) -> tuple[int, float]:
    from rosbags.highlevel import AnyReader

    t0 = time.perf_counter()
    n = 0
    with AnyReader([bag], default_typestore=typestore(ros1=False)) as reader:
        if deserialize:
            des = reader.deserialize
            for conn, _, raw in reader.messages():
                des(raw, conn.msgtype)
                n += 1
        else:
            for _ in reader.messages():
                n += 1
    return n, time.perf_counter() - t0


def run(
    quick: bool = False,
    hours: float | None = None,
    rate: float = 100.0,
    fmt: str = "mcap",
    seed: int = 0,
    keep: Path | None = None,
) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    hours = hours or (0.1 if quick else 1.0)
    work = Path(tempfile.mkdtemp(prefix="bench_import_"))
    try:
        name = f"hour_{hours:g}h_{rate:g}hz_{fmt}" + (".bag" if fmt == "ros1" else "")
        bag = (keep or work) / name
        export_s = float("nan")
        if not bag.exists():
            rows = synth_rows(hours, seed)
            t0 = time.perf_counter()
            write_bag(bag, fmt, trajectory_streams([rows], rate), max_steer=MAX_STEER)
            export_s = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in bag.rglob("*")) if bag.is_dir() else bag.stat().st_size

        n_raw, raw_s = bench_raw(bag, deserialize=False)
        n_base, base_s = bench_raw(bag, deserialize=True)
        t0 = time.perf_counter()
        result = import_bag(
            [bag], VehicleSpec.create("bench", None), BagImportOptions(pose_topic="/odom", cmd_topic="/ackermann_cmd")
        )
        read_s = time.perf_counter() - t0
        add_vehicles(work / "fleet", [result.vehicle])
        import_s = time.perf_counter() - t0
    finally:
        shutil.rmtree(work, ignore_errors=True)
    n = result.messages
    base_rate, import_rate = n_base / base_s, n / import_s
    bag_note = f"{fmt}, {hours:g} h at {rate:g} Hz, {n} messages, {size / 2**20:.0f} MiB"
    out = {
        "raw_iteration_msg_per_s": {"value": n_raw / raw_s, "unit": "msg/s", "target": None, "note": "rosbags, bytes"},
        "baseline_msg_per_s": {
            "value": base_rate,
            "unit": "msg/s",
            "target": None,
            "note": "rosbags iteration + deserialize",
        },  # fmt: skip
        "import_bag_msg_per_s": {"value": n / read_s, "unit": "msg/s", "target": None, "note": "read + resample"},
        "import_and_append_msg_per_s": {"value": import_rate, "unit": "msg/s", "target": None, "note": bag_note},
        "import_over_baseline": {"value": import_rate / base_rate, "unit": "x", "target": "> 1", "note": "same bag"},
        "import_seconds_per_hour": {
            "value": import_s / (n / (2 * rate * 3600)),
            "unit": "s",
            "target": "< 30",
            "note": f"one hour of data; {len(result.vehicle.steps_per_traj)} trajectories kept",
        },  # fmt: skip
    }
    if np.isfinite(export_s):
        out["export_msg_per_s"] = {"value": n / export_s, "unit": "msg/s", "target": None, "note": "write_bag"}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=None, help="hours of driving in the bag (default 1, quick 0.1)")
    ap.add_argument("--rate", type=float, default=100.0, help="message rate of both topics, Hz")
    ap.add_argument("--format", default="mcap", choices=("mcap", "ros2", "ros1"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep the bag in (reused if present)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    figures = run(args.quick, args.hours, args.rate, args.format, args.seed, args.keep)
    for name, f in figures.items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:28s} {f['value']:12,.2f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
