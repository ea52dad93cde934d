"""Data: row schema, frames, vehicle specs, transitions, windows, the fleet dataset, model-folder files, log import/export.
May import only ``kinofleet.backends``, ``.errors``, ``._version``: no training or other learning code (pyproject.toml ``[tool.importlinter]``)."""
