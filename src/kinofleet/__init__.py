"""kinofleet: cross-vehicle kinodynamics adaptation (CAR) for heterogeneous ground-vehicle fleets.

Heavy dependencies (mujoco, torch, pyarrow) are imported by the modules that need them, never here.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
