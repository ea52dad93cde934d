"""``kinofleet reproduce`` (paper §V): profiles (YAML), the cell grid, cached stages, report, figures, the closed loop.
May import ``kinofleet.methods`` and everything below it; never ``kinofleet.api`` or ``kinofleet.cli``."""
