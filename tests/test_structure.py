"""The package's import structure, enforced by import-linter (issue 21): the layering of
docs/architecture.md (the contracts of ``[tool.importlinter]`` in pyproject.toml) and no import cycles.

``lint-imports`` (the import-linter CLI, beside this interpreter) checks every import, at the top of a
file and inside functions alike, so the CLI may import the library inside its commands (fast
``--help``, tests/test_cli_start.py) and still be held to the layers. The last tests plant a
forbidden import in a copy of the package to show the contracts can fail.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import kinofleet

PACKAGE = Path(kinofleet.__file__).parent
PYPROJECT = PACKAGE.parents[1] / "pyproject.toml"
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"
# No import cycles: between the modules of each package and between sibling packages, at every level.
# Checked from the project's config when it has an acyclic_siblings contract, else from this one.
ACYCLIC = {"name": "no import cycles between sibling modules or packages", "type": "acyclic_siblings",
           "ancestors": ["kinofleet"]}  # fmt: skip


def _config() -> dict:
    return tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]


def _write_toml(path: Path, root_package: str, contracts: list[dict]) -> Path:
    """An import-linter TOML config (strings, numbers, booleans and lists of them: JSON's literals are TOML's)."""
    lines = ["[tool.importlinter]", f"root_package = {json.dumps(root_package)}"]
    for c in contracts:
        lines += ["", "[[tool.importlinter.contracts]]"]
        lines += [f"{k} = {json.dumps(v, ensure_ascii=False)}" for k, v in c.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _lint(*args: str, cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    assert LINT_IMPORTS.is_file(), f"{LINT_IMPORTS}: missing; install the dev extras (pip install -e '.[dev]')"
    env = dict(os.environ, COLUMNS="400")  # one contract per line in the report
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run([str(LINT_IMPORTS), "--no-logo", "--no-cache", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def _said(p: subprocess.CompletedProcess, name: str, verdict: str) -> bool:
    """The report names contract ``name`` with ``verdict`` (KEPT or BROKEN), however it wraps lines."""
    return " ".join(f"{name} {verdict}".split()) in " ".join(p.stdout.split())


def _acyclic_contract() -> dict:
    return next((c for c in _config()["contracts"] if c["type"] == "acyclic_siblings"), ACYCLIC)


def test_the_import_contracts_hold():
    """``lint-imports`` on the project itself, with its own config (what ``make test`` runs)."""
    p = _lint(cwd=PYPROJECT.parent)
    assert p.returncode == 0, p.stdout + p.stderr
    contracts = _config()["contracts"]
    assert any(c["type"] == "layers" for c in contracts)
    for c in contracts:
        assert _said(p, c["name"], "KEPT"), c["name"]


def test_no_import_cycles(tmp_path):
    c = _acyclic_contract()
    p = _lint("--config", str(_write_toml(tmp_path / "cycles.toml", "kinofleet", [c])), cwd=PYPROJECT.parent)
    assert p.returncode == 0 and _said(p, c["name"], "KEPT"), p.stdout + p.stderr


def _planted_copy(tmp_path: Path, module: str, line: str) -> Path:
    """A copy of the package under ``tmp_path/src`` with ``line`` appended to ``module`` (a path in it)."""
    src = tmp_path / "src"
    shutil.copytree(PACKAGE, src / "kinofleet", ignore=shutil.ignore_patterns("__pycache__"))
    target = src / "kinofleet" / module
    target.write_text(target.read_text() + f"\n{line}  # planted by tests/test_structure.py\n")
    return src


def test_a_forbidden_import_breaks_the_layers(tmp_path):
    """The simulator importing the CLI: a lower layer importing the top one, and a module importing the CLI."""
    src = _planted_copy(tmp_path, "sim/simulator.py", "import kinofleet.cli")
    config = _config()
    cfg = _write_toml(tmp_path / "contracts.toml", config["root_package"], config["contracts"])
    p = _lint("--config", str(cfg), cwd=tmp_path, pythonpath=src)
    assert p.returncode != 0, p.stdout + p.stderr
    by_type = {c["type"]: c["name"] for c in config["contracts"]}
    assert _said(p, by_type["layers"], "BROKEN"), p.stdout
    assert _said(p, "nothing but the CLI's own modules imports the CLI", "BROKEN"), p.stdout
    assert "kinofleet.sim.simulator -> kinofleet.cli" in p.stdout
    assert _said(p, "models import no fleet, adaptation, method, experiment or CLI", "KEPT"), p.stdout


def test_an_import_cycle_breaks_the_acyclic_contract(tmp_path):
    """The report importing the reproduce run that imports it: a cycle inside kinofleet.experiments."""
    src = _planted_copy(tmp_path, "experiments/report.py", "import kinofleet.experiments.reproduce")
    c = _acyclic_contract()
    p = _lint("--config", str(_write_toml(tmp_path / "cycles.toml", "kinofleet", [c])), cwd=tmp_path, pythonpath=src)
    assert p.returncode != 0 and _said(p, c["name"], "BROKEN"), p.stdout + p.stderr
    assert "in kinofleet.experiments" in p.stdout and ".reproduce -> .report" in p.stdout
