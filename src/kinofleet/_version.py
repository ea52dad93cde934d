"""The package version, in one place (recorded in every file kinofleet writes)."""

__version__ = "0.1.0"
