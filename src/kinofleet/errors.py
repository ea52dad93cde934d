"""User-facing errors.

Every error a user can cause with bad input (a malformed configuration, a broken dataset, a name
clash) is raised as :class:`KinofleetError` with a one-line message that names the file, the field
and the expected form. The CLI turns it into ``error: <message>`` on stderr and exit code 2; the
library never prints.
"""

from __future__ import annotations


class KinofleetError(Exception):
    """A problem with the user's input, reported as one line (CLI exit code 2)."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))
