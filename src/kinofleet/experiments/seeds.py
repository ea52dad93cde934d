"""Seeds over the whole pipeline: each seed's neighbour sets and claims, counted (paper §V; docs/protocol.md §10).

Every seed of ``kinofleet reproduce`` has its own encoder, fleet models and pretrainings
(:func:`kinofleet.experiments.cells.pipeline_suffix`), so the mobility neighbours a new vehicle
gets may differ by seed. The tables average each method over the seeds as before; a neighbour row
holds the seeds that chose that neighbour (its ``seeds`` count says how many). These helpers give
what one seed alone cannot: how often each neighbour set was chosen, and for each claim of the
paper on how many seeds it holds, with the range of our relative change across them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def merged_identification(identification: Mapping[int, dict]) -> dict:
    """Seed 0's identification with each vehicle's conditional neighbours replaced by their union over
    the seeds (in order of first appearance; ``distance`` the mean over the seeds that chose it,
    ``seeds`` those seeds): what the tables' neighbour rows list."""
    seeds = sorted(identification)
    out = {}
    for v, entry in identification[seeds[0]].items():
        chosen: dict[str, list[tuple[int, dict]]] = {}
        for s in seeds:
            for n in identification[s][v]["conditional"]["neighbors"]:
                chosen.setdefault(n["name"], []).append((s, n))
        neighbours = [
            {"name": name, "distance": float(np.mean([n["distance"] for _, n in picks])),
             "weight": float(np.mean([n["weight"] for _, n in picks])), "seeds": [s for s, _ in picks]}
            for name, picks in chosen.items()
        ]  # fmt: skip
        out[v] = {**entry, "conditional": {**entry["conditional"], "neighbors": neighbours}}
    return out


def neighbour_sets(identification: Mapping[int, dict]) -> list[dict]:
    """Per new vehicle, each set of mobility neighbours (conditional encoder) the seeds chose:
    ``{"vehicle", "neighbours" (sorted names), "seeds", "count", "of", "out_of_distribution" (seeds)}``,
    the commonest set first."""
    seeds = sorted(identification)
    rows = []
    for v in identification[seeds[0]]:
        sets: dict[tuple[str, ...], list[int]] = {}
        ood: dict[tuple[str, ...], list[int]] = {}
        for s in seeds:
            res = identification[s][v]["conditional"]
            names = tuple(sorted(n["name"] for n in res["neighbors"]))
            sets.setdefault(names, []).append(s)
            if res.get("out_of_distribution"):
                ood.setdefault(names, []).append(s)
        for names, which in sorted(sets.items(), key=lambda kv: (-len(kv[1]), kv[1])):
            rows.append({"vehicle": v, "neighbours": list(names), "seeds": which, "count": len(which),
                         "of": len(seeds), "out_of_distribution": ood.get(names, [])})  # fmt: skip
    return rows


def cells_of_seed(cells: Mapping[str, dict], seed: int) -> dict:
    """The scored cells of one seed (pretraining cells, which score nothing, left out)."""
    return {cid: c for cid, c in cells.items() if c.get("vehicle") is not None and c["seed"] == seed}


def claims_over_seeds(claims: list[dict], per_seed: Mapping[int, list[dict]]) -> list[dict]:
    """``claims`` (checked on the means over seeds) each with how many seeds it holds on alone.

    ``per_seed[s]``: the claims checked on seed ``s``'s cells and neighbours only. A claim gains
    ``seeds_holding`` / ``seeds_testable`` (seeds on which it could be checked) and
    ``ours_relative_range`` (min, max over those seeds, or None), and its verdict says so. With one
    seed (``per_seed`` empty) the claims are returned unchanged.
    """
    if not per_seed:
        return claims
    index = {s: {(c["table"], c["vehicle"], c["claim"]): c for c in cs} for s, cs in per_seed.items()}
    out = []
    for c in claims:
        k = (c["table"], c["vehicle"], c["claim"])
        found = [index[s][k] for s in sorted(index) if k in index[s]]
        testable = [x for x in found if x["reproduced"] is not None]
        holding = sum(bool(x["reproduced"]) for x in testable)
        rel = [x["ours_relative"] for x in testable if x["ours_relative"] is not None]
        span = [float(min(rel)), float(max(rel))] if rel else None
        verdict = c["verdict"]
        if testable:
            verdict += f"; holds on {holding} of {len(testable)} seeds"
            if span is not None and len(rel) > 1:
                verdict += f" (ours {100 * span[0]:+.1f} % to {100 * span[1]:+.1f} %)"
        out.append({**c, "seeds_holding": holding, "seeds_testable": len(testable), "ours_relative_range": span,
                    "verdict": verdict})  # fmt: skip
    return out


def per_seed_counts(claims_per_seed: list[dict]) -> str:
    """``results.json``'s ``claims_per_seed`` as text: ``10 of 18, 10 of 18, 9 of 16`` (reproduced of testable)."""
    return ", ".join(f"{c['reproduced']} of {c['testable']}" for c in claims_per_seed)


def render_neighbour_sets(rows: list[dict]) -> list[str]:
    """The markdown section of :func:`neighbour_sets` (only with several seeds)."""
    if not rows or rows[0]["of"] < 2:
        return []
    lines = [
        "## Mobility neighbours over seeds",
        "",
        "Each seed trains its own encoder and fleet models; the neighbour sets (conditional encoder) each new "
        "vehicle got, and on which seeds.",
        "",
        "| vehicle | neighbours | seeds | chosen | out of distribution on |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        ood = ", ".join(map(str, r["out_of_distribution"])) or "–"
        lines.append(f"| {r['vehicle']} | {', '.join(r['neighbours']) or 'none'} | "
                     f"{', '.join(map(str, r['seeds']))} | {r['count']} of {r['of']} | {ood} |")  # fmt: skip
    return [*lines, ""]
