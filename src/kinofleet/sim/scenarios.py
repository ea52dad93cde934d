"""Vehicles that change while they drive (issue 24): a payload loaded at a time, low-grip patches of ground.

A :class:`Scenario` acts on a running :class:`kinofleet.sim.simulator.VehicleSimulator` once per log
step (:meth:`Scenario.apply`, called by the closed loop before each step), so the change happens
in the physics, not in the model: the controller only sees the vehicle respond differently.

- :class:`Payload`: at drive time ``at_s`` a point mass ``mass_kg`` is fixed to the chassis at
  ``offset_m`` (chassis frame: x forward, y left, z up, from the chassis origin). The chassis'
  mass, centre of mass and inertia become those of the combined rigid body (parallel-axis
  theorem; the principal axes re-diagonalised), so the sprung mass, its pitch and roll inertia and
  the load on each axle all step at once — what loading a box onto the deck does.
- :class:`GripPatch`: ground where the tires' sliding friction is ``factor`` × the vehicle's own
  (wet or loose surface); a union of discs (``centres`` (N, 2) world m, ``radius`` m), so a
  corridor along any stretch of a course is one patch. Each tire is tested separately at every
  log step (its geom's centre), so a vehicle entering a patch loses grip axle by axle.

Deterministic: a scenario holds no random state, so a drive's numbers depend only on the
controller's seed. ``to_json`` / ``from_json`` round-trip (drive summaries record the scenario).

    >>> s = Scenario("payload", payload=Payload(at_s=10.0, mass_kg=3.5, offset_m=(-0.1, 0.0, 0.06)))
    >>> Scenario.from_json(s.to_json()) == s
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinofleet.errors import KinofleetError


@dataclass(frozen=True)
class Payload:
    """A point mass fixed to the chassis from drive time ``at_s`` on (see the module docstring)."""

    at_s: float
    mass_kg: float
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.at_s) and self.at_s >= 0):
            raise KinofleetError(f"payload time {self.at_s!r} s: expected a time >= 0")
        if not (np.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise KinofleetError(f"payload mass {self.mass_kg!r} kg: expected a positive mass")
        if len(self.offset_m) != 3 or not np.isfinite(self.offset_m).all():
            raise KinofleetError(f"payload offset {self.offset_m!r}: expected three finite numbers (x, y, z m)")

    def to_json(self) -> dict:
        return {"at_s": self.at_s, "mass_kg": self.mass_kg, "offset_m": list(self.offset_m)}


@dataclass(frozen=True)
class GripPatch:
    """Ground within ``radius`` m of any of ``centres`` (N, 2) where the tires' friction is ``factor`` × theirs."""

    centres: tuple[tuple[float, float], ...]
    radius: float
    factor: float

    def __post_init__(self) -> None:
        c = np.asarray(self.centres, dtype=float)
        if c.ndim != 2 or c.shape[1] != 2 or len(c) == 0 or not np.isfinite(c).all():
            raise KinofleetError("grip patch: expected one or more (x, y) centres in metres")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise KinofleetError(f"grip patch radius {self.radius!r} m: expected a positive radius")
        if not (np.isfinite(self.factor) and self.factor > 0):
            raise KinofleetError(
                f"grip patch factor {self.factor!r}: expected a positive multiple of the tires' friction"
            )

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Which of the points ``xy`` (P, 2) lie on the patch: (P,) bool."""
        c = np.asarray(self.centres)  # (N, 2)
        d2 = ((np.asarray(xy)[:, None, :] - c[None]) ** 2).sum(-1)  # (P, N)
        return (d2 <= self.radius**2).any(axis=1)

    def to_json(self) -> dict:
        return {"centres": [list(p) for p in self.centres], "radius": self.radius, "factor": self.factor}


@dataclass(frozen=True)
class Scenario:
    """What changes during a drive: an optional payload and any grip patches (see the module docstring)."""

    name: str
    payload: Payload | None = None
    patches: tuple[GripPatch, ...] = ()

    def apply(self, sim, t: float) -> None:
        """Bring ``sim`` (a :class:`~kinofleet.sim.simulator.VehicleSimulator` after ``start``) to the
        scenario's state at drive time ``t`` s: load the payload once ``t >= at_s``; set each tire's
        friction for the ground under it."""
        if self.payload is not None and t >= self.payload.at_s and not sim.payload_loaded:
            sim.add_payload(self.payload.mass_kg, self.payload.offset_m)
        if self.patches:
            xy = sim.tire_positions()[:, :2]  # (W, 2)
            factor = np.ones(len(xy))
            for p in self.patches:
                factor = np.where(p.contains(xy), factor * p.factor, factor)
            sim.set_tire_grip(factor)

    def change_time(self) -> float | None:
        """When the payload is loaded (None: no payload)."""
        return None if self.payload is None else self.payload.at_s

    def to_json(self) -> dict:
        return {"name": self.name, "payload": None if self.payload is None else self.payload.to_json(),
                "patches": [p.to_json() for p in self.patches]}  # fmt: skip

    @classmethod
    def from_json(cls, d: dict) -> Scenario:
        pl = d.get("payload")
        payload = None if pl is None else Payload(pl["at_s"], pl["mass_kg"], tuple(pl["offset_m"]))
        patches = tuple(
            GripPatch(tuple(tuple(c) for c in p["centres"]), p["radius"], p["factor"]) for p in d.get("patches", ())
        )
        return cls(d["name"], payload, patches)


def combined_inertia(
    mass: float, com: np.ndarray, inertia: np.ndarray, quat: np.ndarray, m_add: float, at: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """A body (``mass``, centre of mass ``com`` (3,), principal inertia ``inertia`` (3,) in the frame
    rotated by ``quat`` (4,), w x y z — MuJoCo's ``body_ipos``, ``body_inertia``, ``body_iquat``) with a
    point mass ``m_add`` fixed at ``at`` (3,), both in the body frame: ``(mass, com, principal
    inertia (3,), its frame quat (4,))`` of the combined rigid body (parallel-axis theorem)."""
    import mujoco

    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, np.asarray(quat, dtype=float))
    r = rot.reshape(3, 3)  # principal frame -> body frame
    i_body = r @ np.diag(inertia) @ r.T  # (3, 3) about the old centre, body axes
    total = mass + m_add
    c = (mass * np.asarray(com) + m_add * np.asarray(at)) / total  # (3,)

    def shift(m: float, d: np.ndarray) -> np.ndarray:  # a point mass m at offset d from the new centre
        return m * (float(d @ d) * np.eye(3) - np.outer(d, d))

    i_new = i_body + shift(mass, np.asarray(com) - c) + shift(m_add, np.asarray(at) - c)  # (3, 3)
    values, vectors = np.linalg.eigh(i_new)  # columns: principal axes in the body frame
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]  # a proper rotation
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, vectors.reshape(-1))
    return total, c, values, q
