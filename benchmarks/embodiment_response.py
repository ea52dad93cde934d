"""What each embodiment changes in the simulated vehicle (docs/simulator.md "Embodiments", docs/protocol.md §11).

Experiments at the nominal configuration ``[1.0, 0.75, 1.0]``, constant commands from rest (after
the simulator's 0.5 s settling), the same experiments ``tests/test_embodiments.py`` asserts on:

- at rest: roll and pitch after settling;
- straight ahead at 5 m/s for 4 s: the heading change;
- launch, a 6 m/s step: speed after 1 s, and the largest pitch change in that second;
- full left at 2 m/s for 4 s: the yaw rate over the last second, and the mean sideways speed
  (along the axle) of the tire contact points over the next 0.2 s;
- tracked only: the yaw rate at 3 m/s against the steering command, nominal and ``alpha_m`` = 4,
  and with the plain throttle differential tried first (``±0.8 · steer`` on each side, no speed
  feedback: the same :class:`~kinofleet.sim.embodiments.SkidMixer` with ``kp = 0`` and a 25.6 m/s
  ``diff_speed``), and with other gains of the controller.

Usage: ``python -m benchmarks.embodiment_response`` (prints Markdown tables; a few seconds).
"""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np

from kinofleet.data.schema import COL, DT
from kinofleet.data.vehicle import EMBODIMENTS, NOMINAL_CONFIGURATION, VehicleSpec
from kinofleet.sim.simulator import VehicleSimulator


def drive(embodiment: str, steer: float, speed: float, seconds: float, config=NOMINAL_CONFIGURATION, **mixer):
    """Constant commands from rest, every step logged: ``(simulator, rows)`` (rows: (T, 15)).

    ``mixer``: fields of the tracked vehicle's :class:`~kinofleet.sim.embodiments.SkidMixer` to change.
    """
    sim = VehicleSimulator(VehicleSpec.create("v", config, embodiment))
    if mixer:
        sim._skid = replace(sim._skid, **mixer)
    n = round(seconds / DT)
    out = sim.run(np.full(n, float(steer)), np.full(n, float(speed)), 0)
    if out.rows is None:
        raise RuntimeError(f"{embodiment}: the run was discarded ({out.reason})")
    return sim, out.rows


def wheel_lateral_slip(sim: VehicleSimulator, steps: int = 100) -> tuple[np.ndarray, set[str]]:
    """|velocity along the axle| (m/s) of every tire–ground contact point over ``steps`` more
    physics steps (commands held), and the names of the tires that touched."""
    m, d = sim.model, sim.data
    vel = np.zeros(6)
    slip, touched = [], set()
    for _ in range(steps):
        mujoco.mj_step(m, d)
        for c in d.contact[: d.ncon]:
            g = c.geom1 if m.geom_bodyid[c.geom1] > 0 else c.geom2
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
            if not name.startswith("tire_"):
                continue
            b = m.geom_bodyid[g]
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel, 0)  # (angular, linear), world axes
            v = vel[3:] + np.cross(vel[:3], c.pos - d.xpos[b])
            slip.append(abs(v @ d.xmat[b].reshape(3, 3)[:, 1]))
            touched.add(name)
    return np.array(slip), touched


def forward_speed(rows: np.ndarray) -> np.ndarray:
    """(T,) speed along the heading (m/s)."""
    yaw = rows[:, COL["yaw"]]
    return rows[:, COL["vx"]] * np.cos(yaw) + rows[:, COL["vy"]] * np.sin(yaw)


def launch(embodiment: str, config=NOMINAL_CONFIGURATION) -> tuple[float, float]:
    """(speed after 1 s of a 6 m/s step from rest, largest |pitch change| in that second, rad)."""
    _, rows = drive(embodiment, 0.0, 6.0, 1.5, config)
    return float(forward_speed(rows)[20]), float(np.abs(rows[:20, COL["pitch"]] - rows[0, COL["pitch"]]).max())


def heading_change(embodiment: str, config=NOMINAL_CONFIGURATION) -> float:
    """Heading change (rad, positive = left) after 4 s straight ahead at 5 m/s."""
    _, rows = drive(embodiment, 0.0, 5.0, 4.0, config)
    return float(np.unwrap(rows[:, COL["yaw"]])[-1] - rows[0, COL["yaw"]])


def main() -> None:
    print("| embodiment | rest roll / pitch | heading after 4 s straight | speed 1 s after launch | launch pitch | "
          "full left at 2 m/s: yaw rate | tire sideways speed |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for e in EMBODIMENTS:
        _, rest = drive(e, 0.0, 0.0, 0.1)
        v1, pitch = launch(e)
        sim, rows = drive(e, 1.0, 2.0, 4.0)
        slip, _ = wheel_lateral_slip(sim)
        print(
            f"| `{e}` | {np.degrees(rest[-1, COL['roll']]):.1f}° / {np.degrees(rest[-1, COL['pitch']]):.1f}° | "
            f"{heading_change(e):+.3f} rad | {v1:.2f} m/s | {np.degrees(pitch):.2f}° | "
            f"{rows[-20:, COL['wz']].mean():.2f} rad/s | {slip.mean():.3f} m/s |"
        )
    steers = (0.2, 0.4, 0.6, 0.8, 1.0)
    print()
    print("| tracked, 3 m/s | " + " | ".join(f"steer {s:g}" for s in steers) + " |")
    print("| --- |" + " --- |" * len(steers))
    variants = (
        ("nominal", NOMINAL_CONFIGURATION, {}),
        ("`alpha_m` 4", (4.0, 0.75, 1.0), {}),
        ("nominal, plain ±0.8 · steer differential", NOMINAL_CONFIGURATION, {"kp": 0.0, "diff_speed": 25.6}),
        *((f"nominal, controller gain {kp:g}", NOMINAL_CONFIGURATION, {"kp": kp}) for kp in (2.0, 4.0, 6.0, 8.0)),
    )
    for label, config, mixer in variants:
        runs = [drive("tracked", s, 3.0, 5.0, config, **mixer)[1][-40:, COL["wz"]] for s in steers]
        print(
            f"| {label}: yaw rate (rad/s), last 2 s of 5 | "
            + " | ".join(f"{w.mean():.2f} ± {w.std():.2f}" for w in runs)
            + " |"
        )


if __name__ == "__main__":
    main()
