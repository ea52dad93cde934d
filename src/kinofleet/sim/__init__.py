"""The MuJoCo fleet simulator: vehicle spec -> MJCF / MjSpec, embodiments, the exploration driver, seeded collection.
May import only ``kinofleet.data``, ``.backends``, ``.errors``, ``._version``: no learning code (pyproject.toml ``[tool.importlinter]``)."""
