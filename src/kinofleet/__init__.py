"""kinofleet: cross-vehicle kinodynamics adaptation (CAR) for heterogeneous ground-vehicle fleets.

Heavy dependencies (mujoco, torch, pyarrow) are imported by the modules that need them, never here.
The Python API (:mod:`kinofleet.api`, docs/python-api.md) is reached from here lazily (PEP 562): the
first access to one of its names, e.g. ``kinofleet.adapt_vehicle``, imports it (``adapt_vehicle``, not
``adapt``: ``kinofleet.adapt`` is the adaptation subpackage).
"""

from __future__ import annotations

import importlib

from kinofleet._version import __version__

# the names of kinofleet.api offered here, imported on first access
API = (
    "KinofleetError", "NeighborReport", "Rollout", "VehicleSpec", "adapt_vehicle", "build_kb", "drive", "evaluate",
    "export_onnx", "load_model", "neighbors", "open_fleet", "open_kb", "rollout", "simulate", "train",
)  # fmt: skip

__all__ = ["__version__", *API]


def __getattr__(name: str):
    if name in API:
        value = getattr(importlib.import_module("kinofleet.api"), name)
        globals()[name] = value  # later accesses skip this function
        return value
    raise AttributeError(f"module 'kinofleet' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
