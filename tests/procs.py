"""The real CLI in a subprocess, and the processes it leaves: shared by the kill tests (issue 14).

:func:`cli` is ``kinofleet ARGS`` run by this interpreter; :func:`run_until` starts it in its own
session and SIGKILLs its whole process group the first time a trigger fires, then waits until no
process that descended from it is alive. Processes are found through ``/proc`` (Linux only).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

SURVIVOR_WAIT_S = 5.0  # every descendant must be gone this long after the kill
HAS_PROC = Path("/proc/self/stat").exists()


def stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, start time) of ``pid`` from /proc/PID/stat, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = text[text.rindex(")") + 2 :].split()  # the command name may hold spaces and brackets
    return fields[0], int(fields[1]), int(fields[19])


def descendants(root: int) -> dict[int, int]:
    """Every live descendant of ``root``: pid -> start time (the pair names a process uniquely)."""
    children: dict[int, list[tuple[int, int]]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := stat(int(entry))) is not None and st[0] != "Z":
            children.setdefault(st[1], []).append((int(entry), st[2]))
    out: dict[int, int] = {}
    todo = [root]
    while todo:
        for pid, start in children.get(todo.pop(), []):
            if pid not in out:
                out[pid] = start
                todo.append(pid)
    return out


def alive(procs: dict[int, int]) -> dict[int, int]:
    """The processes of ``procs`` still running (a zombie or a reused pid does not count)."""
    return {p: s for p, s in procs.items() if (st := stat(p)) is not None and st[0] != "Z" and st[2] == s}


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:120]
    except OSError:
        return "?"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "kinofleet.cli", *(str(a) for a in args)]


def cli_env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "KINOFLEET_FAULTS": ""}


def wait_gone(seen: dict[int, int], wait_s: float = SURVIVOR_WAIT_S) -> dict[int, str]:
    """Wait up to ``wait_s`` for every process of ``seen`` to end; SIGKILL (and return, with their
    command lines) those still alive then, so that a failing test never leaks a process."""
    deadline = time.monotonic() + wait_s
    while alive(seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    survivors = {p: cmdline(p) for p in alive(seen)}
    for pid in survivors:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return survivors


@dataclass(frozen=True)
class Outcome:
    """How a :func:`run_until` run ended."""

    killed: bool  # SIGKILLed by the trigger (False: it ended by itself first)
    returncode: int
    elapsed_s: float  # from the start to the kill (or to its end)
    stderr: str
    survivors: dict[int, str]  # descendants alive SURVIVOR_WAIT_S after the end (then killed)


def run_until(args, trigger: Callable[[float], bool], *, timeout_s: float = 300.0, poll_s: float = 0.002) -> Outcome:
    """Run ``kinofleet ARGS`` in its own session; SIGKILL its process group the first time
    ``trigger(seconds since the start)`` is true (polled every ``poll_s``)."""
    seen: dict[int, int] = {}
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            cli(*args), env=cli_env(), start_new_session=True, stdout=subprocess.DEVNULL, stderr=err
        )
        t0 = time.monotonic()
        killed, last_scan, elapsed = False, 0.0, 0.0
        try:
            while proc.poll() is None:
                elapsed = time.monotonic() - t0
                if trigger(elapsed) or elapsed > timeout_s:
                    seen.update(descendants(proc.pid))
                    os.killpg(proc.pid, signal.SIGKILL)
                    killed = True
                    break
                if elapsed - last_scan > 0.1:  # the pool's processes, to check none outlives the kill
                    seen.update(descendants(proc.pid))
                    last_scan = elapsed
                time.sleep(poll_s)
            else:
                elapsed = time.monotonic() - t0
        finally:
            if proc.poll() is None and not killed:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            survivors = wait_gone(seen)
        assert elapsed <= timeout_s, f"{' '.join(map(str, args))}: still running after {timeout_s:g} s"
        err.seek(0)
        return Outcome(killed, proc.returncode, elapsed, err.read().decode(errors="replace"), survivors)
