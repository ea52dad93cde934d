"""The method registry: every way kinofleet gets a model of a new vehicle, behind one protocol.
May import ``kinofleet.adapt``, ``.baselines``, ``.control`` and everything below them; never ``experiments``, ``api`` or ``cli``.

A method is one module of this package with three attributes and two functions
(:class:`~kinofleet.methods.base.Method`): ``name``, ``formats`` (the ``config.json`` formats its
folders use), ``pretraining`` (a :class:`Pretraining` fleet-wide stage such as MAML meta-training,
or None), ``adapt(new, out_dir, *, seed, settings, progress, warn) -> Adapted`` (train or adapt a
model from a :class:`NewVehicle`'s first trajectories, save it) and ``cell(vehicle, params, inputs)``
(what a ``kinofleet reproduce`` cell of the method adapts from, and its settings). A saved folder
is loaded by its format, whatever the method (:func:`kinofleet.models.folders.load_folder`). The CLI's ``train``,
``adapt``, ``baseline`` and ``finetune`` and :func:`kinofleet.experiments.cells.run_cell` dispatch through :data:`METHODS`. Adding a method is
one new module plus one line in the tuple below, e.g. a fitted bicycle model::

    # kinofleet/methods/bicycle.py
    name, formats, pretraining = "bicycle", ("kinofleet-bicycle-model",), None
    def adapt(new, out_dir, *, seed, settings=None, progress=None, warn=None):
        model = fit_bicycle(new.transitions(), seed=seed); model.save(out_dir)
        return Adapted(model, model.record, {"fit": model.record["fit"]})
    def cell(vehicle, params, inputs): return NewVehicle(inputs.new, vehicle, params["trajectories"]), None
"""

from __future__ import annotations

from kinofleet.errors import KinofleetError
from kinofleet.methods import anycar, bicycle, car, kinodynamics, kinofleet, maml, mlp, oracle
from kinofleet.methods.base import (
    Adapted,
    CellInputs,
    Method,
    NewVehicle,
    Pretraining,
    check_model_out,
)

METHODS: dict[str, Method] = {m.name: m for m in (kinodynamics, car, maml, anycar, bicycle, kinofleet, mlp, oracle)}
ALIASES = {"scratch": "kinodynamics"}  # the paper's name of the method (reproduce's cell kind)

__all__ = [
    "ALIASES", "METHODS", "Adapted", "CellInputs", "Method", "NewVehicle", "Pretraining", "check_model_out", "get",
    "pretrained_methods",
]  # fmt: skip


def get(name: str) -> Method:
    """The registered method ``name`` (or its alias)."""
    key = ALIASES.get(name, name)
    if key not in METHODS:
        raise KinofleetError(f"method {name!r}: expected one of {', '.join(METHODS)}")
    return METHODS[key]


def pretrained_methods() -> tuple[str, ...]:
    """Names of the methods pretrained on a fleet dataset (the ``kinofleet baseline`` ones), in registry order."""
    return tuple(n for n, m in METHODS.items() if m.pretraining is not None and m.pretraining.inputs == "fleet")
