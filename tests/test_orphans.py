"""No process left behind (issue 14): SIGKILL of a pool's parent ends its workers within seconds.

A real ``kinofleet simulate --workers 2`` appending to a small dataset is started in its own
session, killed with SIGKILL once its two workers exist, and then no process that descended from
it (the forkserver, the resource tracker, the workers) may be alive after a few seconds, and the
dataset must be byte-identical to before. Processes are found through ``/proc`` (Linux only).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc"),
]

SURVIVOR_WAIT_S = 5.0  # every descendant must be gone this long after the kill
START_WAIT_S = 120.0  # the CLI imports torch and MuJoCo: generous on a loaded machine


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, start time) of ``pid`` from /proc/PID/stat, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = text[text.rindex(")") + 2 :].split()  # the command name may hold spaces and brackets
    return fields[0], int(fields[1]), int(fields[19])


def _descendants(root: int) -> dict[int, int]:
    """Every live descendant of ``root``: pid -> start time (the pair names a process uniquely)."""
    children: dict[int, list[tuple[int, int]]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := _stat(int(entry))) is not None and st[0] != "Z":
            children.setdefault(st[1], []).append((int(entry), st[2]))
    out: dict[int, int] = {}
    todo = [root]
    while todo:
        for pid, start in children.get(todo.pop(), []):
            if pid not in out:
                out[pid] = start
                todo.append(pid)
    return out


def _alive(procs: dict[int, int]) -> dict[int, int]:
    """The processes of ``procs`` still running (a zombie or a reused pid does not count)."""
    return {p: s for p, s in procs.items() if (st := _stat(p)) is not None and st[0] != "Z" and st[2] == s}


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:120]
    except OSError:
        return "?"


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "kinofleet.cli", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "KINOFLEET_FAULTS": ""}


def test_sigkill_of_simulate_leaves_no_process_and_no_change(tmp_path: Path) -> None:
    data = tmp_path / "fleet"
    subprocess.run(
        _cli("simulate", str(data), "--vehicle", "base=1,0.75,1", "--trajectories", "1", "--workers", "1"),
        env=_env(), check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    before = _files(data)
    assert "fleet.json" in before and any(k.endswith(".parquet") for k in before)

    # 8 trajectories of 60 s on 2 workers: several seconds of work after the workers exist
    args = ("simulate", str(data), "--vehicle", "a=1,0.75,1", "--trajectories", "8", "--duration", "60")
    proc = subprocess.Popen(
        _cli(*args, "--workers", "2"), env=_env(), start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    seen: dict[int, int] = {}
    try:
        deadline = time.monotonic() + START_WAIT_S
        while time.monotonic() < deadline and proc.poll() is None:
            seen.update(_descendants(proc.pid))
            # the resource tracker, the forkserver and its two workers (grandchildren of the CLI)
            grandchildren = [p for p in seen if (st := _stat(p)) is not None and st[1] != proc.pid]
            if len(seen) >= 4 and len(grandchildren) >= 2:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"simulate ended (exit {proc.returncode}) before its workers were seen"
        assert len(seen) >= 4, f"expected the forkserver, resource tracker and 2 workers, saw {sorted(seen)}"
        seen.update(_descendants(proc.pid))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

        deadline = time.monotonic() + SURVIVOR_WAIT_S
        while _alive(seen) and time.monotonic() < deadline:
            time.sleep(0.05)
        survivors = _alive(seen)
        names = {p: _cmdline(p) for p in survivors}
        assert not survivors, f"alive {SURVIVOR_WAIT_S:g} s after SIGKILL of the parent: {names}"
        assert _files(data) == before, "the dataset changed although the append was killed"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        for pid in _alive(seen):  # never leak a process, whatever failed above
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
