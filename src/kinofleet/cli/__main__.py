"""``python -m kinofleet.cli``: the same as the ``kinofleet`` entry point."""

from kinofleet.cli import main

main()
