"""Start-up time of the CLI's help (issue 21): `kinofleet --help` and every subcommand's `--help`.

Each command's help runs in a fresh process (the installed ``kinofleet`` entry point beside this
interpreter, else ``python -m kinofleet.cli``), ``repeats`` times, interleaved with the baseline:
a fresh process doing ``import torch, mujoco, pyarrow``, what every ``--help`` paid while the CLI's
modules imported the library at their top. Each figure is the median wall time over the repeats,
printed as a ratio to the baseline's median measured in the same run (< 1: faster than importing
the heavy libraries alone) and in seconds (target: under 0.5 s). The children's CPU time is
noted beside the wall time: on a loaded machine the wall time includes waiting for a core.
The commands are found by walking the app's command tree, so a new command is timed too.

    .venv/bin/python benchmarks/bench_cli.py              # 5 repeats
    .venv/bin/python benchmarks/bench_cli.py --quick      # 2 repeats
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

TARGET_S = 0.5
BASELINE = "import torch, mujoco, pyarrow"


def commands() -> list[tuple[str, ...]]:
    """Every command and sub-group of the app, as argument paths (``()`` is ``kinofleet`` itself)."""
    import typer.main

    from kinofleet.cli import app

    def walk(cmd, path: tuple[str, ...] = ()):
        yield path
        for name in sorted(getattr(cmd, "commands", {})):
            yield from walk(cmd.commands[name], (*path, name))

    return list(walk(typer.main.get_command(app)))


def _entry() -> list[str]:
    script = Path(sys.executable).parent / "kinofleet"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "kinofleet.cli"]


def _timed(argv: list[str]) -> tuple[float, float]:
    """(wall s, CPU s of the child) of one fresh process; it must succeed."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(argv, capture_output=True, text=True, timeout=120, env=dict(os.environ, OMP_NUM_THREADS="1"))
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: exit {p.returncode}: {p.stderr.strip()[-300:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _name(path: tuple[str, ...]) -> str:
    return "_".join(["kinofleet", *path]).replace("-", "_")


def run(quick: bool = False, repeats: int | None = None) -> dict:
    """The named figures of this benchmark (see ``benchmarks/__main__.py`` for the format)."""
    repeats = repeats or (2 if quick else 5)
    paths = commands()
    entry = _entry()
    samples: dict[tuple[str, ...] | None, list[tuple[float, float]]] = {p: [] for p in [None, *paths]}
    for _ in range(repeats):  # interleaved: a change of load falls on the baseline and the commands alike
        samples[None].append(_timed([sys.executable, "-c", BASELINE]))
        for path in paths:
            samples[path].append(_timed([*entry, *path, "--help"]))
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in samples.items()}
    base_wall, base_cpu = med[None]
    out = {
        "baseline_heavy_import_s": {
            "value": base_wall,
            "unit": "s",
            "target": None,
            "note": f"fresh `python -c '{BASELINE}'`, median of {repeats}; CPU {base_cpu:.2f} s",
        },
    }
    for path in paths:
        wall, cpu = med[path]
        cmd = " ".join(["kinofleet", *path, "--help"])
        out[f"{_name(path)}_help_vs_baseline"] = {
            "value": wall / base_wall,
            "unit": "x",
            "target": None,
            "note": f"`{cmd}` over the heavy imports, same run",
        }
        out[f"{_name(path)}_help_s"] = {
            "value": wall,
            "unit": "s",
            "target": f"< {TARGET_S:g}",
            "note": f"`{cmd}`, fresh process, median of {repeats}; CPU {cpu:.2f} s",
        }
    slowest = max(paths, key=lambda p: med[p][0])
    out["slowest_help_s"] = {
        "value": med[slowest][0],
        "unit": "s",
        "target": f"< {TARGET_S:g}",
        "note": f"`{' '.join(['kinofleet', *slowest, '--help'])}`, {med[slowest][0] / base_wall:.2f}x the heavy imports",
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=None, help="fresh processes per command (default 5, quick 2)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    for name, f in run(args.quick, args.repeats).items():
        target = f" (target {f['target']})" if f["target"] else ""
        print(f"{name:42s} {f['value']:8.3f} {f['unit']}{target}  {f['note']}")


if __name__ == "__main__":
    main()
