"""Data: the row schema, frames, vehicle specs, transitions and windows, the fleet dataset, model
folders, and the log importers and exporters. Imports only :mod:`kinofleet.errors` (no learning code)."""
