"""Names of the control layer that importing costs nothing (no torch): the CLI's option help reads them here.

:data:`PATHS` are the reference paths of :func:`kinofleet.control.paths.make_path`, which re-exports it.
"""

from __future__ import annotations

PATHS: tuple[str, ...] = ("figure8", "oval", "slalom")
