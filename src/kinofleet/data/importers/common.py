"""Pieces shared by the bag and CSV importers: source-file records, the result, the short-log check."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from kinofleet.data.dataset import NewVehicle
from kinofleet.data.importers.resample import NS, Resampled, ResampleOptions
from kinofleet.data.schema import RATE_HZ
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError


@dataclass(frozen=True)
class ImportResult:
    """The vehicle to append, and how the log was resampled."""

    vehicle: NewVehicle
    resampled: Resampled
    messages: int  # pose + command messages read


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def file_records(path: Path) -> list[dict]:
    """``{"path", "size", "sha256"}`` of a file, or of every file in a bag folder."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return [{"path": p.as_posix(), "size": p.stat().st_size, "sha256": sha256_file(p)} for p in files]


def check_long_enough(label: str, what: str, res: Resampled, ro: ResampleOptions) -> None:
    """Raise when resampling kept nothing: the log is shorter than one window (or all gaps)."""
    if res.steps_per_traj:
        return
    need_s = (ro.min_steps - 1) / ro.rate_hz
    longest_s = max(res.longest_stretch_steps - 1, 0) / ro.rate_hz
    raise KinofleetError(
        f"{label}: {what} give no stretch of at least {need_s:.2f} s ({ro.min_steps} steps at {ro.rate_hz:g} Hz, "
        f"one {ro.min_steps - 2}-transition window) without pose or command gaps over {ro.max_gap_s:g} s; "
        f"the longest is {longest_s:.2f} s"
    )


def resample_summary(res: Resampled, ro: ResampleOptions, span_ns: int) -> dict:
    """The resampling settings and what they kept, for ``fleet.json``'s source entry."""
    dt = 1.0 / ro.rate_hz
    return {
        "rate_hz": ro.rate_hz,
        "max_gap_s": ro.max_gap_s,
        "trajectory_length_s": ro.trajectory_length_s,
        "log_span_s": round(span_ns / NS, 6),
        "covered_s": round(res.grid_steps * dt, 6),  # grid steps inside continuous pose stretches
        "kept_s": round(sum(res.steps_per_traj) * dt, 6),
        "stretches": res.stretches,
        "discarded_pieces": res.discarded,
        "discarded_s": round(res.discarded_steps * dt, 6),
        "trajectory_start_ns": list(res.start_ns),
    }


def check_resample_options(ro: ResampleOptions) -> None:
    """Reject settings that cannot give a valid fleet dataset, before any file is read."""
    if not ro.rate_hz == RATE_HZ:
        raise KinofleetError(
            f"--rate {ro.rate_hz:g}: fleet datasets are logged at {RATE_HZ:g} Hz (docs/protocol.md §2); use --rate {RATE_HZ:g}"
        )
    if not (ro.max_gap_s > 0 and ro.max_gap_s < float("inf")):
        raise KinofleetError(f"--max-gap {ro.max_gap_s!r}: expected a positive number of seconds")
    shortest = (ro.min_steps - 1) / ro.rate_hz
    if not (ro.trajectory_steps >= ro.min_steps and ro.trajectory_length_s < float("inf")):
        raise KinofleetError(
            f"--trajectory-length {ro.trajectory_length_s!r}: expected at least {shortest + 1 / ro.rate_hz:g} s "
            f"({ro.min_steps} steps, one {ro.min_steps - 2}-transition window)"
        )


def new_vehicle(spec: VehicleSpec, res: Resampled, source: dict) -> NewVehicle:
    """The vehicle to append; stretches too short for a window are recorded as discarded."""
    return NewVehicle(
        spec=spec,
        rows=res.rows,
        steps_per_traj=res.steps_per_traj,
        source=source,
        discarded={"shorter_than_window": res.discarded} if res.discarded else None,
    )
