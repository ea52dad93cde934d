"""`kinofleet --help` and every subcommand's `--help` load no torch, MuJoCo or pyarrow (issue 21).

The CLI's modules import the library (which loads them) inside the commands, and take their option
defaults from light modules (kinofleet.adapt.config, kinofleet.fleet.config, kinofleet.control.config):
the help of every command then starts at once. Checked in a fresh interpreter, since this one has
long imported them all; how fast it is, is measured by benchmarks/bench_cli.py, not asserted here.
"""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("torch", "mujoco", "pyarrow")

# Run in a fresh interpreter: every command and sub-group of the app, found by walking the click
# command tree, asked for --help; prints the commands and the heavy modules loaded afterwards.
SCRIPT = f"""
import json, sys
import typer.main
from typer.testing import CliRunner
from kinofleet.cli import app

def walk(cmd, path=()):
    yield path
    for name in sorted(getattr(cmd, "commands", {{}})):
        yield from walk(cmd.commands[name], (*path, name))

runner = CliRunner()
failed, commands = {{}}, [list(p) for p in walk(typer.main.get_command(app))]
for path in commands:
    r = runner.invoke(app, [*path, "--help"])
    if r.exit_code != 0 or "Usage" not in r.output:
        failed[" ".join(path)] = r.output[-500:]
print(json.dumps({{"commands": commands, "failed": failed, "loaded": [m for m in {HEAVY!r} if m in sys.modules]}}))
"""


def _help_everything() -> dict:
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_every_help_loads_no_heavy_module():
    out = _help_everything()
    names = {" ".join(c) for c in out["commands"]}
    # the walk found the whole app: top level, commands, sub-groups and their commands
    assert {"", "adapt", "train", "build-kb", "demo", "reproduce", "drive", "import", "import csv"} <= names
    assert {"import bag", "export", "export bag", "export onnx", "simulate", "inspect", "neighbors"} <= names
    assert not out["failed"], out["failed"]
    assert out["loaded"] == [], f"--help loaded {', '.join(out['loaded'])}"


def test_an_error_still_ends_as_one_line_and_exit_2(tmp_path):
    """The imports inside the commands keep the error handling: ``error: <one line>`` on stderr, exit 2."""
    for args in (["inspect", str(tmp_path / "nope")], ["adapt", str(tmp_path), str(tmp_path), "--out", str(tmp_path / "o"),
                                                          "--ood-rule", "nope"]):  # fmt: skip
        p = subprocess.run([sys.executable, "-m", "kinofleet.cli", *args], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, (args, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in p.stderr
