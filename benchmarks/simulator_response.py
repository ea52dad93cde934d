"""How the configuration changes the simulated vehicle (docs/simulator.md, docs/protocol.md §2).

Three experiments on the MuJoCo vehicle, one parameter varied from the nominal
``[1.0, 0.75, 1.0]`` at a time (the same experiments ``tests/test_simulator.py`` asserts the
orderings of):

- ``alpha_m``: straight line, 3 m/s held for 5 s, then a 12 m/s command; the time from 3 to 8 m/s;
- ``mu_f``: full lock at a 4 m/s command for 8 s; the peak lateral acceleration after 2 s;
- ``alpha_s``: 0.5 Hz full-lock steering at 5 m/s for 15 s; the RMS roll after 3 s.

Usage: ``python -m benchmarks.simulator_response`` (prints a Markdown table; a few seconds).
"""

from __future__ import annotations

import numpy as np

from kinofleet.data.schema import DT, FLOAT_COLUMNS
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.sim.simulator import VehicleSimulator

COL = {c: i for i, c in enumerate(FLOAT_COLUMNS)}


def _sim(config) -> VehicleSimulator:
    return VehicleSimulator(VehicleSpec.create("v", list(config)))


def acceleration_time(alpha_m: float) -> float:
    """Seconds from 3 to 8 m/s after the speed command steps from 3 to 12 m/s."""
    speed = np.r_[np.full(100, 3.0), np.full(200, 12.0)]
    rows = _sim((alpha_m, 0.75, 1.0)).run(np.zeros(300), speed, n_runup=0).rows
    v, t = np.hypot(rows[:, COL["vx"]], rows[:, COL["vy"]]), rows[:, COL["t"]]
    return float(t[100 + np.argmax(v[100:] >= 8.0)] - t[100 + np.argmax(v[100:] >= 3.0)])


def peak_lateral_acceleration(mu_f: float) -> float:
    """Peak world-frame lateral acceleration (m/s²) at full lock and a 4 m/s command."""
    rows = _sim((1.0, mu_f, 1.0)).run(np.ones(160), np.full(160, 4.0), n_runup=0).rows
    a = np.gradient(rows[:, [COL["vx"], COL["vy"]]], DT, axis=0)  # (T, 2)
    yaw = rows[:, COL["yaw"]]
    a_lat = -np.sin(yaw) * a[:, 0] + np.cos(yaw) * a[:, 1]
    return float(np.abs(a_lat[40:]).max())


def roll_rms_deg(alpha_s: float) -> float:
    """RMS roll (degrees) under 0.5 Hz full-lock steering at 5 m/s."""
    t = np.arange(300) * DT
    rows = _sim((1.0, 0.75, alpha_s)).run(np.sin(2 * np.pi * 0.5 * t), np.full(300, 5.0), n_runup=0).rows
    return float(np.degrees(np.sqrt(np.mean(rows[60:, COL["roll"]] ** 2))))


def main() -> None:
    acc = [acceleration_time(a) for a in (0.5, 1.0, 2.0, 4.0)]
    lat = [peak_lateral_acceleration(m) for m in (0.6, 0.75, 0.9)]
    roll = [roll_rms_deg(s) for s in (0.6, 1.0, 1.8)]
    print("| parameter | experiment | result |")
    print("| --- | --- | --- |")
    print(
        "| `alpha_m` 0.5 / 1.0 / 2.0 / 4.0 | straight line, time from 3 to 8 m/s | "
        + " / ".join(f"{x:.2f}" for x in acc)
        + " s |"
    )
    print(
        "| `mu_f` 0.6 / 0.75 / 0.9 | full lock at 4 m/s, peak lateral acceleration | "
        + " / ".join(f"{x:.1f}" for x in lat)
        + f" m/s² (≈ {np.mean([p / (m * 9.81) for p, m in zip(lat, (0.6, 0.75, 0.9))]):.2f} μg) |"
    )
    print(
        "| `alpha_s` 0.6 / 1.0 / 1.8 | 0.5 Hz full-lock steering at 5 m/s, roll RMS | "
        + " / ".join(f"{x:.1f}°" for x in roll)
        + " |"
    )


if __name__ == "__main__":
    main()
