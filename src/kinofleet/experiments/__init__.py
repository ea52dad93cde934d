"""``kinofleet reproduce``: profiles (YAML), the cell grid, cached stages, the report, figures and
the closed-loop stage. Imports everything below it except the CLI."""
