"""The ``kinofleet`` command line (the only place that parses arguments or prints).

One module per command group, parsing and printing only: :mod:`~kinofleet.cli.data` (simulate,
inspect, import, export), :mod:`~kinofleet.cli.kb` (build-kb, neighbors, plot-latent),
:mod:`~kinofleet.cli.models` (train, evaluate, adapt, baseline, finetune) and
:mod:`~kinofleet.cli.reproduce` (reproduce, demo, version), :mod:`~kinofleet.cli.deploy` (export onnx,
drive); :mod:`~kinofleet.cli.common` holds
the app, the consoles and the error handling. Bad input anywhere ends as ``error: <one line>`` on
stderr and exit code 2.
"""

from __future__ import annotations

from kinofleet.cli import data, deploy, kb, models, reproduce  # noqa: F401  (registers the commands, in --help order)
from kinofleet.cli.common import app, console, err_console, user_errors

__all__ = ["app", "console", "err_console", "main", "user_errors"]


def main() -> None:
    app()
