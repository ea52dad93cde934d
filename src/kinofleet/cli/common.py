"""What every command group of the ``kinofleet`` CLI shares: the app, consoles, errors, progress bars, formats.

Bad input anywhere ends as ``error: <one line>`` on stderr and exit code 2 (:func:`user_errors`).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from kinofleet.errors import KinofleetError

app = typer.Typer(
    name="kinofleet",
    help="Cross-vehicle kinodynamics adaptation (CAR) for heterogeneous ground-vehicle fleets.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
# Rich wraps at 80 columns when not on a terminal; tables of a fleet need more (logs, CI, pipes).
console = Console(width=None if sys.stdout.isatty() else 160)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else 160)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a :class:`KinofleetError` into a one-line message and exit code 2."""
    try:
        yield
    except KinofleetError as e:
        err_console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        err_console.print("interrupted; nothing was written")
        raise typer.Exit(130) from None


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    )


def stop(progress: Progress) -> None:
    """Stop a bar that was shown (rich's ``Progress.stop`` prints a blank line even for one never started)."""
    if progress.live.is_started:
        progress.stop()


@contextmanager
def step_progress(description: str, total: int | None) -> Iterator:
    """A progress bar shown from the first reported step on (an input error before it prints alone).

    Yields ``on_steps(k)`` for the library's ``progress`` callbacks; a block that finishes fills the bar.
    """
    progress = progress_bar()
    task = progress.add_task(description, total=total)

    def on_steps(k: int) -> None:
        if not progress.live.is_started:
            progress.start()
        progress.advance(task, k)

    try:
        yield on_steps
        if total is not None:
            progress.update(task, completed=total)
    finally:
        stop(progress)


def fmt_range(r, fmt: str = ".2f") -> str:
    return "-" if r is None else f"{r[0]:{fmt}} … {r[1]:{fmt}}"


def fmt_config(c) -> str:
    return "unknown" if c is None else ", ".join(f"{x:g}" for x in c)


OOD_RULE_HELP = (
    "Out-of-distribution rule: calibrated (default; the fleet's models must predict the new trajectories, and a "
    "known configuration must lie near the fleet's, each calibrated leave-one-vehicle-out) or paper (the paper's "
    "latent-distance test)."
)
STATE_HELP = "State kind: paper (roll, pitch, yaw rate, v) or extended (adds lateral velocity, docs/protocol.md §3)."


def parse_state(state: str, allow_auto: bool = False) -> bool | None:
    """``--state`` -> extended (True/False), or None for ``auto``."""
    kinds = ("auto", "paper", "extended") if allow_auto else ("paper", "extended")
    if state not in kinds:
        raise KinofleetError(f"--state {state!r}: expected {' or '.join(kinds)}")
    return None if state == "auto" else state == "extended"


def positive(value: int, option: str) -> None:
    if value < 1:
        raise KinofleetError(f"{option}: expected a positive count, got {value}")


def default_threads() -> int:
    """``--threads`` when not given: 2, or the machine's cores if fewer (the product's target is a 2-core machine)."""
    return max(1, min(2, os.cpu_count() or 1))


def print_estimate(out, record: dict) -> None:
    """``OUT: estimated rollout MSE ...``: a model's recorded error estimate, if it has one."""
    if (est := record.get("estimate")) is not None:
        from kinofleet.fleet.estimate import ErrorEstimate

        console.print(f"{out}: {ErrorEstimate.from_json(est).line()}", highlight=False)
