"""Experiment profiles of ``kinofleet reproduce`` as data (docs/protocol.md §10, §11): ``quick.yaml``, ``paper.yaml``, ``physical.yaml``.

A profile fixes everything a reproduce run depends on besides the seeds: the fleets, the budgets
of the encoder, the neighbour models, From Scratch, CAR and the baselines, the evaluation windows
and which new vehicles each table covers. :func:`load_profile` takes a profile name or a path to
a YAML file of the same shape and returns a validated :class:`Profile`; ``paper-results.yaml``
holds the paper's own numbers that ``results.md`` shows beside ours.

    >>> p = load_profile("quick")
    >>> p.fleet.trajectories, p.tables["II"]
    (10, ('new2',))
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

from kinofleet.baselines.anycar import PROFILES as anycar_profiles
from kinofleet.baselines.maml import PROFILES as maml_profiles
from kinofleet.control.paths import PATHS
from kinofleet.data.files import read_yaml
from kinofleet.errors import KinofleetError
from kinofleet.fleet.encoder_training import PROFILES as encoder_profiles

HERE = Path(__file__).parent
PROFILE_NAMES = ("quick", "paper", "physical")
# beyond: the few-shot comparison beyond the paper; V: the physical experiment (docs/protocol.md §11)
TABLES = ("I", "II", "III", "IV", "V", "beyond")
# the methods of the beyond table, best tool first: the few-shot ones (each from the new vehicle's few
# trajectories), then the oracle (kinofleet's model class on all of its data), the limit they are read against
FEW_SHOT_METHODS = ("kinofleet", "car", "anycar", "maml", "bicycle", "oracle")


@dataclass(frozen=True)
class FleetSettings:
    vehicles: str  # named fleet (paper-train, paper-new) or a fleet YAML file
    trajectories: int  # per vehicle
    duration_s: float  # logged seconds per trajectory
    seed: int  # simulation seed


@dataclass(frozen=True)
class NewSettings:
    vehicles: str  # named fleet or fleet YAML of the new vehicles
    adapt_trajectories: int  # the few trajectories CAR, MAML(3), AnyCar(3) use (paper: 3)
    scratch_trajectories: int  # From Scratch and the many-trajectory baselines (paper: 400)
    test_trajectories: int  # held out after the scratch trajectories; every method is scored on them
    duration_s: float
    seed: int


@dataclass(frozen=True)
class ClosedLoopSettings:
    """The closed-loop section (docs/deployment.md): which new vehicles' models drive which paths, how."""

    vehicles: tuple[str, ...]  # new vehicles whose models drive (each must be in some table)
    paths: tuple[str, ...]  # of kinofleet.control.paths.PATHS
    speed: float  # m/s, reference speed
    size: float  # m, path scale
    samples: int  # MPPI samples per step
    horizon: int  # MPPI horizon, steps
    seed: int  # controller seed
    max_time_s: float | None = None  # cap on each drive (small test profiles)
    risk: float = 0.0  # > 0: kinofleet's model also drives with this risk weight on its predicted spread


ONLINE_SCENARIOS = ("payload", "low-grip", "prior")  # kinofleet.experiments.online


@dataclass(frozen=True)
class OnlineSettings:
    """The online-adaptation section (issue 24, docs/deployment.md): one new vehicle's kinofleet model
    (seed 0, the beyond table's) driving laps of a course on which the vehicle changes."""

    vehicle: str  # a new vehicle of the beyond table
    scenarios: tuple[str, ...]  # of ONLINE_SCENARIOS
    path: str  # a closed path of kinofleet.control.paths.PATHS
    speed: float  # m/s
    size: float  # m
    laps: int
    samples: int  # MPPI samples per step
    horizon: int  # MPPI horizon, steps
    seed: int  # controller seed
    change_at: float  # s of drive time: the payload's loading
    period: float  # s between online updates
    grip: float = 0.5  # low-grip: the tires' friction there, a multiple of theirs
    controller_seeds: int = 1  # every row driven with controller (and learner) seeds seed .. seed + n - 1


@dataclass(frozen=True)
class Profile:
    """One reproduce configuration (see the YAML files for each field's meaning)."""

    name: str
    description: str
    seeds: int  # seeds of the cells: 0..seeds-1
    fleet: FleetSettings
    new: NewSettings
    encoder: str  # encoder budget, kinofleet.fleet.encoder_training.PROFILES
    encoder_max_iters: int | None  # optional cap on the encoder's iterations (small test profiles)
    model_steps: int  # neighbour models' training steps
    kb_seed: int
    scratch_steps: int
    adaptation_steps: int
    adaptation_batch: int
    maml: str  # kinofleet.baselines.maml.PROFILES
    anycar: str  # kinofleet.baselines.anycar.PROFILES
    horizon: int
    stride: int
    min_start: int  # windows need this many transitions before them (AnyCar's history)
    tables: dict[str, tuple[str, ...]]  # table -> new vehicles it covers
    closed_loop: ClosedLoopSettings | None = None  # the closed-loop section, if the profile has one
    online: OnlineSettings | None = None  # the online-adaptation section, if the profile has one
    # the few-shot methods the beyond table runs (of FEW_SHOT_METHODS; None: all); From Scratch and the
    # best neighbour, its references, always run. Set by restricted() (the demo: kinofleet's only)
    beyond_methods: tuple[str, ...] | None = None

    def to_json(self) -> dict:
        d = asdict(self)
        d["tables"] = {k: list(v) for k, v in self.tables.items()}
        if self.beyond_methods is None:
            del d["beyond_methods"]  # a full profile's results.json: unchanged
        else:
            d["beyond_methods"] = list(self.beyond_methods)
        if self.online is None:
            del d["online"]
        else:
            d["online"] = {**d["online"], "scenarios": list(self.online.scenarios)}
            if self.online.controller_seeds == 1:  # one drive a row: the stage key of a profile without the field
                del d["online"]["controller_seeds"]
        if self.closed_loop is None:
            del d["closed_loop"]
        else:
            d["closed_loop"] = {**d["closed_loop"], "vehicles": list(self.closed_loop.vehicles),
                                "paths": list(self.closed_loop.paths)}  # fmt: skip
        return d

    def restricted(
        self,
        tables: dict[str, tuple[str, ...]],
        seeds: int | None = None,
        beyond_methods: tuple[str, ...] | None = None,
    ) -> Profile:
        """The same profile covering only ``tables`` (e.g. the demo's Tables I and beyond for one vehicle),
        and with ``beyond_methods``, only those few-shot methods of the beyond table (the demo: kinofleet);
        the closed-loop section keeps the vehicles those tables still cover (none: no section)."""
        cl = self.closed_loop
        if cl is not None:
            kept = tuple(v for v in cl.vehicles if any(v in vs for vs in tables.values()))
            cl = replace(cl, vehicles=kept) if kept else None
        if beyond_methods is not None:
            if bad := [m for m in beyond_methods if m not in FEW_SHOT_METHODS]:
                raise KinofleetError(f"beyond methods: {bad[0]!r} is not one of {', '.join(FEW_SHOT_METHODS)}")
            beyond_methods = tuple(beyond_methods)
        few = self.beyond_methods if beyond_methods is None else beyond_methods
        on = self.online  # needs kinofleet's beyond cell of its vehicle
        if on is not None and (
            on.vehicle not in tables.get("beyond", ()) or (few is not None and "kinofleet" not in few)
        ):
            on = None
        return replace(
            self, tables=dict(tables), seeds=self.seeds if seeds is None else seeds, closed_loop=cl,
            beyond_methods=few, online=on,
        )  # fmt: skip

    @property
    def new_vehicles(self) -> tuple[str, ...]:
        """Every new vehicle some table covers, in first-mention order."""
        out: list[str] = []
        for t in TABLES:
            for v in self.tables.get(t, ()):
                if v not in out:
                    out.append(v)
        return tuple(out)


def _read_yaml(path: Path) -> dict:
    data = read_yaml(path, "profile")
    if not isinstance(data, dict):
        raise KinofleetError(f"{path}: a profile is a YAML mapping of sections (see kinofleet/experiments/quick.yaml)")
    return data


# Every field a profile may have: a section's keys (None: a plain value or a free mapping).
FIELDS: dict[str, tuple[str, ...] | None] = {
    "name": None, "description": None, "seeds": None, "tables": None,
    "fleet": ("vehicles", "trajectories", "duration_s", "seed"),
    "new": ("vehicles", "adapt_trajectories", "scratch_trajectories", "test_trajectories", "duration_s", "seed"),
    "knowledge_base": ("encoder", "encoder_max_iters", "model_steps", "seed"),
    "scratch": ("steps",), "adaptation": ("steps", "batch"), "baselines": ("maml", "anycar"),
    "evaluation": ("horizon", "stride", "min_start"),
    "closed_loop": ("vehicles", "paths", "speed", "size", "samples", "horizon", "seed", "max_time_s", "risk"),
    "online": ("vehicle", "scenarios", "path", "speed", "size", "laps", "samples", "horizon", "seed", "change_at",
               "period", "grip", "controller_seeds"),
}  # fmt: skip


def _check_fields(path: Path, d: dict) -> None:
    """A mistyped field is an error, not a silently ignored setting."""
    for section, value in d.items():
        if section not in FIELDS:
            raise KinofleetError(f"{path}: unknown field {section!r}; expected some of {', '.join(FIELDS)}")
        keys = FIELDS[section]
        if keys is not None and isinstance(value, dict):
            for key in value:
                if key not in keys:
                    raise KinofleetError(f"{path}: unknown field '{section}.{key}'; {section} has {', '.join(keys)}")


def load_profile(name_or_path: str | Path) -> Profile:
    """The profile ``quick`` or ``paper``, or one read from a YAML file of the same shape."""
    text = str(name_or_path)
    if text in PROFILE_NAMES:
        path = HERE / f"{text}.yaml"
    else:
        path = Path(text)
        if path.suffix not in (".yaml", ".yml"):
            raise KinofleetError(f"--profile {text!r}: expected {' or '.join(PROFILE_NAMES)} or a profile YAML file")
        if not path.is_file():
            why = "is a folder" if path.is_dir() else "no such file"
            raise KinofleetError(
                f"--profile {text}: {why}; expected {' or '.join(PROFILE_NAMES)} or a profile YAML file"
            )
    d = _read_yaml(path)
    _check_fields(path, d)

    def get(section: str, key: str | None, kind: type, *, minimum: float | None = None):
        where = f"{section}.{key}" if key else section
        try:
            value = d[section] if key is None else d[section][key]
        except (KeyError, TypeError):
            raise KinofleetError(f"{path}: missing field {where!r}") from None
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise KinofleetError(f"{path}: field {where!r} must be {kind.__name__}, got {value!r}")
        if minimum is not None and value < minimum:
            raise KinofleetError(f"{path}: field {where!r} must be >= {minimum}, got {value!r}")
        return value

    def choice(section: str, key: str, options) -> str:
        value = get(section, key, str)
        if value not in options:
            raise KinofleetError(f"{path}: field '{section}.{key}' must be one of {', '.join(options)}, got {value!r}")
        return value

    tables_raw = d.get("tables")
    if not isinstance(tables_raw, dict) or not tables_raw:
        raise KinofleetError(f"{path}: field 'tables' must map table names ({', '.join(TABLES)}) to new vehicles")
    tables: dict[str, tuple[str, ...]] = {}
    for t, vs in tables_raw.items():
        if str(t) not in TABLES:
            raise KinofleetError(f"{path}: tables.{t}: unknown table; expected one of {', '.join(TABLES)}")
        if not isinstance(vs, list) or not vs or not all(isinstance(v, str) for v in vs):
            raise KinofleetError(f"{path}: tables.{t} must be a non-empty list of new-vehicle names")
        tables[str(t)] = tuple(vs)
    new = NewSettings(
        get("new", "vehicles", str), get("new", "adapt_trajectories", int, minimum=1),
        get("new", "scratch_trajectories", int, minimum=2), get("new", "test_trajectories", int, minimum=1),
        get("new", "duration_s", float, minimum=1.0), get("new", "seed", int),
    )  # fmt: skip
    if new.adapt_trajectories > new.scratch_trajectories:
        raise KinofleetError(f"{path}: new.adapt_trajectories must not exceed new.scratch_trajectories")
    closed_loop = None
    if "closed_loop" in d:
        cl = d["closed_loop"]
        lists = {}
        for key, allowed in (("vehicles", None), ("paths", PATHS)):
            vs = cl.get(key) if isinstance(cl, dict) else None
            if not isinstance(vs, list) or not vs or not all(isinstance(v, str) for v in vs):
                raise KinofleetError(f"{path}: closed_loop.{key} must be a non-empty list of names")
            if allowed is not None and (bad := [v for v in vs if v not in allowed]):
                raise KinofleetError(f"{path}: closed_loop.paths: {bad[0]!r} is not one of {', '.join(allowed)}")
            lists[key] = tuple(vs)
        covered = {v for vs in tables.values() for v in vs}
        if bad := [v for v in lists["vehicles"] if v not in covered]:
            raise KinofleetError(f"{path}: closed_loop.vehicles: {bad[0]!r} is in no table; its models are not made")
        closed_loop = ClosedLoopSettings(
            vehicles=lists["vehicles"], paths=lists["paths"], speed=get("closed_loop", "speed", float, minimum=0.1),
            size=get("closed_loop", "size", float, minimum=1.0), samples=get("closed_loop", "samples", int, minimum=1),
            horizon=get("closed_loop", "horizon", int, minimum=1), seed=get("closed_loop", "seed", int, minimum=0),
            max_time_s=get("closed_loop", "max_time_s", float, minimum=0.1) if "max_time_s" in cl else None,
            risk=get("closed_loop", "risk", float, minimum=0.0) if "risk" in cl else 0.0,
        )  # fmt: skip
    online = None
    if "online" in d:
        on = d["online"] if isinstance(d["online"], dict) else {}
        scen = on.get("scenarios")
        if not isinstance(scen, list) or not scen or (bad := [x for x in scen if x not in ONLINE_SCENARIOS]):
            raise KinofleetError(f"{path}: online.scenarios must be a non-empty list of {', '.join(ONLINE_SCENARIOS)}")
        path_name = choice("online", "path", ("figure8", "oval"))  # laps: a closed path
        vehicle = get("online", "vehicle", str)
        if vehicle not in tables.get("beyond", ()):
            raise KinofleetError(
                f"{path}: online.vehicle {vehicle!r} is not in the beyond table; its kinofleet model is not made"
            )
        online = OnlineSettings(
            vehicle=vehicle, scenarios=tuple(scen), path=path_name, speed=get("online", "speed", float, minimum=0.1),
            size=get("online", "size", float, minimum=1.0), laps=get("online", "laps", int, minimum=2),
            samples=get("online", "samples", int, minimum=1), horizon=get("online", "horizon", int, minimum=1),
            seed=get("online", "seed", int, minimum=0), change_at=get("online", "change_at", float, minimum=0.0),
            period=get("online", "period", float, minimum=0.1),
            grip=get("online", "grip", float, minimum=0.01) if "grip" in on else 0.5,
            controller_seeds=get("online", "controller_seeds", int, minimum=1) if "controller_seeds" in on else 1,
        )  # fmt: skip
    return Profile(
        name=get("name", None, str),
        description=str(d.get("description", "")),
        seeds=get("seeds", None, int, minimum=1),
        fleet=FleetSettings(
            get("fleet", "vehicles", str),
            get("fleet", "trajectories", int, minimum=2),
            get("fleet", "duration_s", float, minimum=1.0),
            get("fleet", "seed", int),
        ),  # fmt: skip
        new=new,
        encoder=choice("knowledge_base", "encoder", encoder_profiles),
        encoder_max_iters=(
            get("knowledge_base", "encoder_max_iters", int, minimum=1)
            if "encoder_max_iters" in (d.get("knowledge_base") or {})
            else None
        ),
        model_steps=get("knowledge_base", "model_steps", int, minimum=1),
        kb_seed=get("knowledge_base", "seed", int),
        scratch_steps=get("scratch", "steps", int, minimum=1),
        adaptation_steps=get("adaptation", "steps", int, minimum=1),
        adaptation_batch=get("adaptation", "batch", int, minimum=1),
        maml=choice("baselines", "maml", maml_profiles),
        anycar=choice("baselines", "anycar", anycar_profiles),
        horizon=get("evaluation", "horizon", int, minimum=1),
        stride=get("evaluation", "stride", int, minimum=1),
        min_start=get("evaluation", "min_start", int, minimum=0),
        tables=tables,
        closed_loop=closed_loop,
        online=online,
    )


def paper_results() -> dict:
    """The paper's Tables I-V (``paper-results.yaml``)."""
    return _read_yaml(HERE / "paper-results.yaml")
