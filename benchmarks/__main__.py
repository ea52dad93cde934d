"""Run every benchmark of the project: ``python -m benchmarks [--quick] [--only NAME ...]`` (``make bench``).

Discovers each ``benchmarks/bench_*.py`` module that has a ``run`` function, calls
``run(quick=...)`` in turn (in this process, one after the other: the machine's cores belong to the
benchmark that is running), prints one table and writes ``benchmarks/results.json``.

The ``run`` convention (issue 8): ``run(quick: bool = False) -> dict`` returns the module's named
figures, each ``{"value": float, "unit": str, "target": str | None, "note": str}`` where
``target`` is ``"<op> <number>"`` with op one of ``<``, ``<=``, ``>``, ``>=`` (checked here and
shown as ok / MISS) or None (a figure with no target). ``quick=True`` does the same measurements
on less work (for CI and for a first look). A module keeps its own ``main()`` so that
``python benchmarks/bench_x.py`` works alone. A benchmark that raises is recorded with its error
and the others still run; the exit status is 1 if any raised (a missed target is reported, not an
error).
"""

from __future__ import annotations

import argparse
import importlib
import json
import operator
import os
import pkgutil
import platform
import sys
import time
import traceback
from datetime import UTC, datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
OPS = {"<=": operator.le, ">=": operator.ge, "<": operator.lt, ">": operator.gt}


def discover() -> list[str]:
    """Names (``sim``, ``ray``, ...) of the ``bench_*`` modules beside this file, sorted."""
    return sorted(
        m.name.removeprefix("bench_") for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_")
    )


def check_target(value: float, target: str | None) -> bool | None:
    """True/False if ``value`` meets ``target`` (``"<= 1.2"``), None without a target."""
    if not target:
        return None
    for sym, op in OPS.items():  # two-character operators first
        if target.startswith(sym):
            return bool(op(value, float(target[len(sym) :])))
    raise ValueError(f"target {target!r}: expected '<op> <number>' with op one of {', '.join(OPS)}")


def _fmt(v: float) -> str:
    if v != v:  # NaN
        return "nan"
    return f"{v:,.0f}" if abs(v) >= 1000 else f"{v:.1f}" if abs(v) >= 10 else f"{v:.3f}"


def run_all(names: list[str], quick: bool) -> dict:
    """Run the benchmarks ``names``; returns the results document (also what results.json holds)."""
    doc = {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "quick": quick,
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "usable_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "load_average_at_start": list(os.getloadavg()),
        },
        "benchmarks": {},
    }
    t_all = time.perf_counter()
    for name in names:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        if not callable(getattr(module, "run", None)):
            continue
        print(f"[{name}] running{' (quick)' if quick else ''} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        entry: dict = {"module": f"benchmarks/bench_{name}.py"}
        try:
            figures = module.run(quick=quick)
            entry["figures"] = {
                k: {**f, "value": float(f["value"]), "ok": check_target(float(f["value"]), f.get("target"))}
                for k, f in figures.items()
            }
        except Exception as e:  # recorded; the other benchmarks still run
            entry["error"] = f"{type(e).__name__}: {e}"
            entry["traceback"] = traceback.format_exc()
            print(f"[{name}] failed: {entry['error']}", file=sys.stderr, flush=True)
        entry["wall_s"] = time.perf_counter() - t0
        doc["benchmarks"][name] = entry
    doc["wall_s"] = time.perf_counter() - t_all
    doc["machine"]["load_average_at_end"] = list(os.getloadavg())
    try:
        from kinofleet._version import __version__

        doc["kinofleet_version"] = __version__
    except ImportError:
        pass
    return doc


def format_table(doc: dict) -> str:
    """The printed table: one row per figure, then a line per failed benchmark."""
    rows = [("benchmark", "figure", "value", "unit", "target", "", "note")]
    for name, entry in doc["benchmarks"].items():
        for fig, f in entry.get("figures", {}).items():
            ok = {True: "ok", False: "MISS", None: ""}[f["ok"]]
            rows.append((name, fig, _fmt(f["value"]), f["unit"], f.get("target") or "", ok, f.get("note", "")))
        if "error" in entry:
            rows.append((name, "(failed)", "", "", "", "ERROR", entry["error"]))
    widths = [max(len(r[i]) for r in rows) for i in range(6)]
    lines = []
    for j, r in enumerate(rows):
        cells = [r[0].ljust(widths[0]), r[1].ljust(widths[1]), r[2].rjust(widths[2]), r[3].ljust(widths[3])]
        cells += [r[4].ljust(widths[4]), r[5].ljust(widths[5]), r[6]]
        lines.append("  ".join(cells).rstrip())
        if j == 0:
            lines.append("-" * min(160, len(lines[0]) + 20))
    m = doc["machine"]
    walls = ", ".join(f"{n} {e['wall_s']:.0f} s" for n, e in doc["benchmarks"].items())
    lines.append(
        f"\n{len(doc['benchmarks'])} benchmarks in {doc['wall_s'] / 60:.1f} min ({walls}); "
        f"{m['usable_cpus']} usable CPUs, load average {m['load_average_at_start'][0]:.1f} at start, "
        f"{m['load_average_at_end'][0]:.1f} at end{'; --quick' if doc['quick'] else ''}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the same figures on less work (a few minutes)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks (e.g. sim ray)")
    ap.add_argument("--out", type=Path, default=HERE / "results.json", help="where to write the results JSON")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    args = ap.parse_args(argv)
    names = discover()
    if args.list:
        print("\n".join(names))
        return 0
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            ap.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(names)}")
        names = [n for n in names if n in args.only]
    doc = run_all(names, args.quick)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(args.out)
    print(format_table(doc))
    print(f"written: {args.out}")
    return 1 if any("error" in e for e in doc["benchmarks"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
