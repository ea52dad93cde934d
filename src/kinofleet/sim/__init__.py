"""The MuJoCo fleet simulator: vehicle spec -> MJCF / MjSpec, embodiments, the exploration driver
and seeded collection. Imports :mod:`kinofleet.data` and :mod:`kinofleet.backends` (no learning code)."""
