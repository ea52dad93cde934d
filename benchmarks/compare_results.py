"""Compare the numbers of two ``kinofleet reproduce`` runs (``results.json``): did a change move any?

Walks both documents together and compares every number with a relative tolerance, skipping what
is expected to differ between runs: timestamps, wall times, versions, the stage/timing tables and
the paths of model folders. Prints each difference (up to ``--show``), then a summary line; exits
1 if any number differs by more than ``--rtol`` or the structure differs, else 0.

Usage: ``python -m benchmarks.compare_results BEFORE/results.json AFTER/results.json [--rtol 1e-6]``
(the check that a refactor leaves the quick profile's numbers unchanged: run
``kinofleet reproduce --profile quick --out DIR`` before and after, and compare).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SKIP_KEYS = frozenset({"created", "versions", "timing", "stages", "finished", "started", "model", "out", "root"})


def _skipped(key: str) -> bool:
    return key in SKIP_KEYS or "time" in key or "wall" in key or key.endswith("_s")


def compare(a, b, rtol: float, path: str = "", common: bool = False) -> tuple[int, list[str], float]:
    """``(numbers compared, differences, worst relative difference)`` of two JSON values; ``common``:
    compare only the keys both have (a run with an added table against one without it)."""
    if isinstance(a, dict) and isinstance(b, dict):
        n, diffs, worst = 0, [], 0.0
        for k in a:
            if _skipped(k):
                continue
            if k not in b:
                diffs += [] if common else [f"{path}/{k}: missing in the second"]
                continue
            m, d, w = compare(a[k], b[k], rtol, f"{path}/{k}", common)
            n, diffs, worst = n + m, diffs + d, max(worst, w)
        diffs += [] if common else [f"{path}/{k}: missing in the first" for k in b if k not in a and not _skipped(k)]
        return n, diffs, worst
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return 0, [f"{path}: {len(a)} items vs {len(b)}"], 0.0
        n, diffs, worst = 0, [], 0.0
        for i, (x, y) in enumerate(zip(a, b)):
            m, d, w = compare(x, y, rtol, f"{path}[{i}]", common)
            n, diffs, worst = n + m, diffs + d, max(worst, w)
        return n, diffs, worst
    numbers = (int, float)
    if isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool) and not isinstance(b, bool):
        rel = abs(a - b) / max(abs(a), abs(b), 1e-12)
        return 1, ([f"{path}: {a!r} vs {b!r} (relative {rel:.2e})"] if rel > rtol else []), rel
    return 0, ([] if a == b else [f"{path}: {str(a)[:60]!r} vs {str(b)[:60]!r}"]), 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("first", type=Path)
    ap.add_argument("second", type=Path)
    ap.add_argument("--rtol", type=float, default=1e-6, help="largest relative difference that counts as equal")
    ap.add_argument("--show", type=int, default=30, help="differences to print")
    ap.add_argument("--common", action="store_true", help="compare only what both runs have (e.g. a new table)")
    args = ap.parse_args()
    docs = []
    for p in (args.first, args.second):
        try:
            docs.append(json.loads(p.read_text()))
        except (OSError, ValueError) as e:
            sys.exit(f"error: {p}: not a readable results.json ({e})")
    n, diffs, worst = compare(*docs, args.rtol, common=args.common)
    for d in diffs[: args.show]:
        print(d)
    print(f"{n} numbers compared, {len(diffs)} differences, worst relative difference {worst:.2e}")
    sys.exit(1 if diffs else 0)


if __name__ == "__main__":
    main()
