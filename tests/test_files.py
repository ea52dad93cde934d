"""Atomic writes (kinofleet.data.files): a killed writer's hidden temporaries are swept by the next
writer of the same file or folder, never a live writer's, never another file's."""

from __future__ import annotations

import os
import subprocess
import sys

from kinofleet.data.files import atomic_write_bytes, atomic_write_json, sweep_temps, temp_dir_for


def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_killed_writers_temporaries_are_swept_by_the_next_write(tmp_path):
    dead = _dead_pid()
    stale_file = tmp_path / f".fleet.json.{dead}-abcd1234.tmp"
    stale_file.write_text("{half")
    stale_dir = tmp_path / f".model.{dead}-x_y9.tmp"
    (stale_dir / "inner").mkdir(parents=True)
    (stale_dir / "inner" / "model.safetensors").write_bytes(b"half")
    live = tmp_path / f".fleet.json.{os.getppid()}-live0000.tmp"  # a running process (our parent)
    live.write_text("in progress")
    other = tmp_path / f".other.json.{dead}-abcd1234.tmp"  # another file's: its own writer sweeps it
    other.write_text("x")
    legacy = tmp_path / ".fleet.json.k2j3h4g5.tmp"  # no process id: cannot tell whether its writer lives
    legacy.write_text("x")

    atomic_write_json(tmp_path / "fleet.json", {"a": 1})

    assert (tmp_path / "fleet.json").read_text() == '{\n  "a": 1\n}\n'
    assert not stale_file.exists()
    assert live.exists() and other.exists() and legacy.exists() and stale_dir.exists()
    made = temp_dir_for(tmp_path / "model")
    assert not stale_dir.exists() and made.is_dir() and made.name.startswith(f".model.{os.getpid()}-")
    # our own process's temporaries are never swept (a write in progress in this process)
    assert sweep_temps(tmp_path / "model") == []
    assert made.exists()


def test_a_write_leaves_no_temporary_behind(tmp_path):
    atomic_write_bytes(tmp_path / "sub" / "x.bin", b"\x00\x01")
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["x.bin"]
