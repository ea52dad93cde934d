"""Vehicles and physical configurations (paper §IV-A, docs/protocol.md §1).

A vehicle is data: a name, an embodiment and a configuration ``c = [alpha_m, mu_f, alpha_s]``
(chassis-mass scale, tire friction coefficient, suspension spring-stiffness scale). The MJCF
builder (:mod:`kinofleet.sim.mjcf`) turns a :class:`VehicleSpec` into a MuJoCo model.

    >>> spec = VehicleSpec.create("heavy", [3.0, 0.75, 1.6])
    >>> spec.configuration
    (3.0, 0.75, 1.6)
    >>> parse_vehicle_arg("light=0.6,0.7,0.8").name
    'light'
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from kinofleet.data.files import read_yaml
from kinofleet.errors import KinofleetError

CONFIG_FIELDS: tuple[str, str, str] = ("alpha_m", "mu_f", "alpha_s")

# Nominal ranges of the paper (§IV-A); also the encoder's min-max normalisation ranges (docs/protocol.md §1).
CONFIG_RANGES: dict[str, tuple[float, float]] = {
    "alpha_m": (0.5, 4.0),
    "mu_f": (0.6, 0.9),
    "alpha_s": (0.6, 1.8),
}

NOMINAL_CONFIGURATION: tuple[float, float, float] = (1.0, 0.75, 1.0)

# Simulated embodiments (docs/protocol.md §11; kinofleet.sim.embodiments builds them, docs/simulator.md).
EMBODIMENTS: tuple[str, ...] = ("four_wheel", "rear_right_wheel_removed", "tracked", "heavy_payload")

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def validate_name(name: str, where: str = "vehicle name") -> str:
    """Return ``name`` if it is usable as a vehicle name (and a file name), else raise."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise KinofleetError(
            f"{where}: invalid vehicle name {name!r}; expected 1-64 characters of letters, digits, "
            "'_', '.' or '-', starting with a letter or digit"
        )
    return name


def validate_configuration(
    values: Sequence[float] | None, where: str = "configuration"
) -> tuple[float, float, float] | None:
    """Check a configuration: three finite, positive numbers (or ``None`` for unknown).

    Values outside :data:`CONFIG_RANGES` are allowed (users explore); the encoder warns about
    them. NaN, inf, non-positive values and a wrong length are rejected.
    """
    if values is None:
        return None
    try:
        vals = [float(v) for v in values]
    except (TypeError, ValueError):
        raise KinofleetError(f"{where}: expected three numbers [alpha_m, mu_f, alpha_s], got {values!r}") from None
    if len(vals) != 3:
        raise KinofleetError(f"{where}: expected three numbers [alpha_m, mu_f, alpha_s], got {len(vals)}")
    for field, v in zip(CONFIG_FIELDS, vals):
        if not math.isfinite(v) or v <= 0.0:
            raise KinofleetError(f"{where}: {field} must be a finite positive number, got {v!r}")
    return (vals[0], vals[1], vals[2])


def in_nominal_ranges(config: Sequence[float]) -> bool:
    """Whether every entry of ``config`` lies inside :data:`CONFIG_RANGES`."""
    return all(lo <= v <= hi for v, (lo, hi) in zip(config, CONFIG_RANGES.values()))


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of a fleet: name, embodiment and configuration (``None`` when unknown)."""

    name: str
    configuration: tuple[float, float, float] | None
    embodiment: str = "four_wheel"

    @classmethod
    def create(
        cls,
        name: str,
        configuration: Sequence[float] | None,
        embodiment: str = "four_wheel",
    ) -> VehicleSpec:
        """Validated constructor (use this rather than the bare dataclass)."""
        validate_name(name)
        where = f"vehicle {name!r}"
        if embodiment not in EMBODIMENTS:
            raise KinofleetError(
                f"{where}: unknown embodiment {embodiment!r}; expected one of {', '.join(EMBODIMENTS)}"
            )
        return cls(name, validate_configuration(configuration, f"{where} configuration"), embodiment)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "embodiment": self.embodiment,
            "configuration": None if self.configuration is None else list(self.configuration),
        }


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def parse_vehicle_arg(text: str) -> VehicleSpec:
    """Parse the CLI forms ``NAME=ALPHA_M,MU_F,ALPHA_S`` (a four-wheel vehicle) and
    ``NAME=EMBODIMENT[:ALPHA_M,MU_F,ALPHA_S]`` (no configuration: unknown, ``None``).

    >>> parse_vehicle_arg("hauler=heavy_payload").configuration is None
    True
    >>> parse_vehicle_arg("limp=rear_right_wheel_removed:1,0.8,1").embodiment
    'rear_right_wheel_removed'
    """
    forms = "NAME=ALPHA_M,MU_F,ALPHA_S or NAME=EMBODIMENT[:ALPHA_M,MU_F,ALPHA_S]"
    name, sep, rest = text.partition("=")
    if not sep:
        raise KinofleetError(f"--vehicle {text!r}: expected {forms} (e.g. heavy=3.0,0.75,1.6 or hauler=heavy_payload)")
    rest = rest.strip()
    embodiment = "four_wheel"
    head = rest.partition(":")[0].strip()
    if "," not in head and not _is_number(head):
        embodiment, colon, rest = rest.partition(":")
        embodiment = embodiment.strip()
        if embodiment not in EMBODIMENTS:
            raise KinofleetError(
                f"--vehicle {text!r}: unknown embodiment {embodiment!r}; expected one of {', '.join(EMBODIMENTS)}"
            )
        if not colon or not rest.strip():
            return VehicleSpec.create(name.strip(), None, embodiment)
    parts = [p.strip() for p in rest.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise KinofleetError(f"--vehicle {text!r}: expected {forms} with three numbers") from None
    return VehicleSpec.create(name.strip(), values, embodiment)


# --- The paper's fleets, as data --------------------------------------------------------------
# The eight training configurations were drawn once, uniformly from CONFIG_RANGES, with
# ``numpy.random.default_rng(20250321).uniform(lo, hi)`` per vehicle (alpha_m, mu_f, alpha_s in
# that order) and rounded to three decimals; ``tests/test_vehicle.py`` re-draws and checks them.
PAPER_TRAIN_SEED = 20250321
PAPER_TRAIN: tuple[VehicleSpec, ...] = (
    VehicleSpec("train1", (1.275, 0.885, 1.4)),
    VehicleSpec("train2", (2.448, 0.645, 0.953)),
    VehicleSpec("train3", (3.305, 0.713, 1.664)),
    VehicleSpec("train4", (3.517, 0.841, 1.578)),
    VehicleSpec("train5", (1.378, 0.782, 1.672)),
    VehicleSpec("train6", (1.726, 0.644, 1.301)),
    VehicleSpec("train7", (2.255, 0.633, 0.759)),
    VehicleSpec("train8", (0.677, 0.872, 1.172)),
)

# The paper's three new vehicles (docs/protocol.md §10).
PAPER_NEW: tuple[VehicleSpec, ...] = (
    VehicleSpec("new1", (3.0, 0.75, 1.6)),
    VehicleSpec("new2", (0.6, 0.7, 0.8)),
    VehicleSpec("new3", (0.6, 0.75, 1.2)),
)


def draw_paper_train(seed: int = PAPER_TRAIN_SEED, n: int = 8) -> list[tuple[float, float, float]]:
    """Re-draw the paper's training configurations (used once to write them down, and in tests)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        vals = [round(float(rng.uniform(lo, hi)), 3) for lo, hi in CONFIG_RANGES.values()]
        out.append((vals[0], vals[1], vals[2]))
    return out


# The paper's physical fleet (§V-D) in simulation (docs/protocol.md §11): embodiments at the
# nominal configuration, recorded as unknown.
PHYSICAL_TRAIN: tuple[VehicleSpec, ...] = (
    VehicleSpec("four-wheeled", None, "four_wheel"),
    VehicleSpec("wheel-removed", None, "rear_right_wheel_removed"),
    VehicleSpec("tracked", None, "tracked"),
)
PHYSICAL_NEW: tuple[VehicleSpec, ...] = (VehicleSpec("heavy-payload", None, "heavy_payload"),)

NAMED_FLEETS: dict[str, tuple[VehicleSpec, ...]] = {
    "paper-train": PAPER_TRAIN,
    "paper-new": PAPER_NEW,
    "physical-train": PHYSICAL_TRAIN,
    "physical-new": PHYSICAL_NEW,
}


def load_fleet_file(path: str | Path) -> list[VehicleSpec]:
    """Read a fleet YAML file: a list (or ``vehicles:`` list) of {name, configuration, embodiment}.

    ``embodiment`` defaults to ``four_wheel``; ``configuration`` may be null (unknown), and may be
    left out when an embodiment is given.
    """
    path = Path(path)
    doc = read_yaml(path, "fleet file")
    items = doc.get("vehicles") if isinstance(doc, dict) else doc
    if not isinstance(items, list) or not items:
        raise KinofleetError(f"{path}: expected a non-empty list 'vehicles' of {{name, configuration}} entries")
    specs = []
    for i, item in enumerate(items):
        if (
            not isinstance(item, dict)
            or "name" not in item
            or ("configuration" not in item and "embodiment" not in item)
        ):
            raise KinofleetError(
                f"{path}: vehicles[{i}] must have 'name' and 'configuration' [alpha_m, mu_f, alpha_s] "
                "(or null, with an 'embodiment')"
            )
        try:
            embodiment = str(item.get("embodiment", "four_wheel"))
            specs.append(VehicleSpec.create(str(item["name"]), item.get("configuration"), embodiment))
        except KinofleetError as e:
            raise KinofleetError(f"{path}: vehicles[{i}]: {e}") from None
    return specs


def fleet_specs(name_or_path: str | Path, option: str = "fleet") -> list[VehicleSpec]:
    """The vehicles of a named fleet (``paper-train``, ``paper-new``) or of a fleet YAML file."""
    text = str(name_or_path)
    if text in NAMED_FLEETS:
        return list(NAMED_FLEETS[text])
    path = Path(text)
    if path.suffix.lower() not in (".yaml", ".yml") and not path.exists():
        raise KinofleetError(f"{option} {text!r}: expected {' or '.join(NAMED_FLEETS)} or a YAML file")
    return load_fleet_file(path)
