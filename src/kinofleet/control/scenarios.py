"""The preset scenarios of ``kinofleet drive --scenario`` on a course (issue 24; :mod:`kinofleet.sim.scenarios`).

- ``payload``: at ``at_s`` a payload of ``mass_kg`` (``kinofleet drive``'s default: the vehicle's
  sprung mass, so that it doubles) is fixed on the deck behind the centre
  (``PAYLOAD_OFFSET``: 10 cm behind, 6 cm above the chassis origin), so the centre of mass moves
  back and up with it;
- ``low-grip``: a stretch of the course — arc length ``from_frac`` to ``to_frac`` of a lap
  (default 0.25 to 0.6: for the figure8 and the oval, a curve and what follows it) — where the tires
  have ``factor`` (default 0.5) of their friction, as wide as the course (the half-width + 0.5 m);
- ``none``: the vehicle as built.

    >>> from kinofleet.control.paths import make_path
    >>> s = make_scenario("low-grip", make_path("oval"))
    >>> s.patches[0].factor
    0.5
"""

from __future__ import annotations

from kinofleet.control.paths import ReferencePath
from kinofleet.errors import KinofleetError
from kinofleet.sim.scenarios import GripPatch, Payload, Scenario

SCENARIOS = ("none", "payload", "low-grip")
PAYLOAD_OFFSET = (-0.10, 0.0, 0.06)  # m, chassis frame: behind the centre, on the deck


def make_scenario(
    name: str,
    path: ReferencePath,
    *,
    at_s: float = 10.0,
    mass_kg: float = 3.5,
    factor: float = 0.5,
    from_frac: float = 0.25,
    to_frac: float = 0.6,
    half_width: float = 2.0,
) -> Scenario | None:
    """The scenario ``name`` (one of :data:`SCENARIOS`) on ``path`` (see the module docstring); None for ``none``."""
    if name not in SCENARIOS:
        raise KinofleetError(f"--scenario {name!r}: expected one of {', '.join(SCENARIOS)}")
    if name == "none":
        return None
    if name == "payload":
        return Scenario(name, payload=Payload(float(at_s), float(mass_kg), PAYLOAD_OFFSET))
    if not 0.0 <= from_frac < to_frac <= 1.0:
        raise KinofleetError(f"low-grip stretch {from_frac:g}..{to_frac:g} of a lap: expected 0 <= from < to <= 1")
    s = path.arclength
    lap = path.length
    keep = (s >= from_frac * lap) & (s <= to_frac * lap)
    centres = tuple((float(x), float(y)) for x, y in path.points[keep][::2])  # every other point: discs overlap
    return Scenario(name, patches=(GripPatch(centres, half_width + 0.5, float(factor)),))
