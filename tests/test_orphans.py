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
import time
from pathlib import Path

import pytest

from conftest import snapshot
from procs import HAS_PROC, SURVIVOR_WAIT_S, alive, cli, cli_env, cmdline, descendants, stat

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not HAS_PROC, reason="needs Linux /proc"),
]

START_WAIT_S = 120.0  # the CLI imports torch and MuJoCo: generous on a loaded machine


def test_sigkill_of_simulate_leaves_no_process_and_no_change(tmp_path: Path) -> None:
    data = tmp_path / "fleet"
    subprocess.run(
        cli("simulate", str(data), "--vehicle", "base=1,0.75,1", "--trajectories", "1", "--workers", "1"),
        env=cli_env(), check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    before = snapshot(data)
    assert "fleet.json" in before and any(k.endswith(".parquet") for k in before)

    # 8 trajectories of 60 s on 2 workers: several seconds of work after the workers exist
    args = ("simulate", str(data), "--vehicle", "a=1,0.75,1", "--trajectories", "8", "--duration", "60")
    proc = subprocess.Popen(
        cli(*args, "--workers", "2"), env=cli_env(), start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    seen: dict[int, int] = {}
    try:
        deadline = time.monotonic() + START_WAIT_S
        while time.monotonic() < deadline and proc.poll() is None:
            seen.update(descendants(proc.pid))
            # the resource tracker, the forkserver and its two workers (grandchildren of the CLI)
            grandchildren = [p for p in seen if (st := stat(p)) is not None and st[1] != proc.pid]
            if len(seen) >= 4 and len(grandchildren) >= 2:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"simulate ended (exit {proc.returncode}) before its workers were seen"
        assert len(seen) >= 4, f"expected the forkserver, resource tracker and 2 workers, saw {sorted(seen)}"
        seen.update(descendants(proc.pid))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

        deadline = time.monotonic() + SURVIVOR_WAIT_S
        while alive(seen) and time.monotonic() < deadline:
            time.sleep(0.05)
        survivors = alive(seen)
        names = {p: cmdline(p) for p in survivors}
        assert not survivors, f"alive {SURVIVOR_WAIT_S:g} s after SIGKILL of the parent: {names}"
        assert snapshot(data) == before, "the dataset changed although the append was killed"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        for pid in alive(seen):  # never leak a process, whatever failed above
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
