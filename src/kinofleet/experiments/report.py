"""The reproduce report: Tables I-V beside the paper's, the claims' verdicts, ``results.json`` and figures.

Each table row aggregates one method on one new vehicle over the seeds: the rollout MSE (docs/protocol.md §8,
6 dimensions) as the mean over seeds of the window mean, ± the window standard deviation (the
paper's "MSE ± Std"), the 5-dimensional MSE, the position error at the horizon, the seed count and
the spread across seeds (population std of the per-seed means, and their range). Each claim of
the paper (who beats whom, by how much) is checked on our numbers: *reproduced* when the order is
the paper's, with our and the paper's relative change side by side; with several seeds a
difference smaller than the seed spreads is flagged. The paper's numbers come from another
simulator: compare orders and ratios, never absolute values (docs/protocol.md §10).

``results.json`` follows ``kinofleet/experiments/results.schema.json`` (a JSON Schema);
:func:`validate_results` checks a document against it with ``jsonschema``.
"""

from __future__ import annotations

import functools
import json
import math
import platform
from datetime import UTC, datetime
from pathlib import Path

import mujoco
import numpy as np
import torch

from kinofleet._version import __version__
from kinofleet.data.files import atomic_write_bytes, atomic_write_json
from kinofleet.experiments.closed_loop import render_closed_loop, write_closed_loop_figures
from kinofleet.experiments.figures import write_figures
from kinofleet.experiments.online import render_online
from kinofleet.experiments.profiles import HERE, Profile, paper_results
from kinofleet.experiments.seeds import (
    cells_of_seed,
    claims_over_seeds,
    merged_identification,
    neighbour_sets,
    per_seed_counts,
    render_neighbour_sets,
)
from kinofleet.experiments.trust import estimate_rows, render_estimates, render_spread, spread_rows

SCHEMA_PATH = HERE / "results.schema.json"
RESULTS_FORMAT = "kinofleet-results"
RESULTS_FORMAT_VERSION = 1


# --- aggregation --------------------------------------------------------------------------------
def summarize(records: list[dict]) -> dict:
    """One table row's numbers from a method's cells on one vehicle (one per seed)."""
    s = [r["score"] for r in records]
    mse = np.array([x["rollout_mse"] for x in s])
    return {
        "mse": float(mse.mean()),
        "mse_std": float(np.mean([x["rollout_mse_std"] for x in s])),
        "mse_5d": float(np.mean([x["rollout_mse_5d"] for x in s])),
        "pos_err_m": float(np.mean([x["horizon_position_error_m"] for x in s])),
        "pos_err_std_m": float(np.mean([x["horizon_position_error_std_m"] for x in s])),
        "seeds": len(s),
        "seed_spread": float(mse.std()),
        "seed_min": float(mse.min()),
        "seed_max": float(mse.max()),
        "windows": int(s[0]["windows"]),
    }


def _group(cells: dict, prefix: str, vehicle: str) -> list[dict]:
    """Cells ``prefix@vehicle#sN`` (every seed) or the seedless ``prefix@vehicle``."""
    out = [c for cid, c in cells.items() if cid == f"{prefix}@{vehicle}" or cid.startswith(f"{prefix}@{vehicle}#")]
    return sorted(out, key=lambda c: c["seed"])


def _row(table: str, vehicle: str, method: str, label: str, recs: list[dict], paper, distance=None) -> dict:
    row = {"table": table, "vehicle": vehicle, "method": method, "label": label, "distance": distance}
    row.update(summarize(recs))
    row["paper_mse"] = None if paper is None else float(paper[0])
    row["paper_std"] = None if paper is None else float(paper[1])
    return row


def build_tables(profile: Profile, cells: dict, identification: dict) -> dict[str, list[dict]]:
    paper = paper_results()
    n_many = profile.new.scratch_trajectories
    tables: dict[str, list[dict]] = {}
    for t in ("I", "V"):  # V, the physical experiment, has Table I's rows, with kinofleet's first
        rows = []
        for v in profile.tables.get(t, ()):
            pv = paper.get(t, {}).get(v, {})
            if t == "V":  # kinofleet and the few-shot baselines beyond the paper's rows, where they ran
                n3 = profile.new.adapt_trajectories
                for prefix, label in BEYOND_METHODS:
                    if prefix != "car" and (recs := _group(cells, prefix, v)):
                        rows.append(_row(t, v, prefix, label.format(n3=n3), recs, None))
            rows.append(_row(t, v, "car", "CAR (proposed)", _group(cells, "car", v), pv.get("car")))
            pnb = pv.get("neighbors", [])
            for k, n in enumerate(identification[v]["conditional"]["neighbors"]):
                p = pnb[k][1:] if k < len(pnb) else None
                label = f"Neighbour {k + 1} ({n['name']})"
                recs = _group(cells, f"neighbor-{n['name']}", v)
                rows.append(_row(t, v, f"neighbor-{n['name']}", label, recs, p, distance=n["distance"]))
            rows.append(
                _row(t, v, "scratch", f"From Scratch ({n_many} traj.)", _group(cells, "scratch", v), pv.get("scratch"))
            )
            if t == "V" and (recs := _group(cells, "oracle", v)):
                rows.append(_row(t, v, "oracle", ORACLE_LABEL.format(n=n_many), recs, None))
        if t in profile.tables:
            tables[t] = rows
    if "II" in profile.tables:
        rows = []
        p2 = paper["II"]
        n3 = profile.new.adapt_trajectories
        for v in profile.tables["II"]:
            rows.append(_row("II", v, "car", f"CAR ({n3} traj.)", _group(cells, "car", v), p2["car-3"]))
            for m, name in (("maml", "MAML"), ("anycar", "AnyCar")):
                for label, n in (("3", n3), ("400", n_many)):
                    recs = _group(cells, f"{m}-{label}", v)
                    rows.append(_row("II", v, f"{m}-{label}", f"{name} ({n} traj.)", recs, p2[f"{m}-{label}"]))
        tables["II"] = rows
    if "III" in profile.tables:
        rows = []
        p3 = paper["III"]
        for v in profile.tables["III"]:
            rows.append(_row("III", v, "car", "CAR (proposed)", _group(cells, "car", v), p3["car"]))
            for w in ("MN", "WD", "WL", "GR"):
                rows.append(
                    _row("III", v, f"car-wo-{w}", f"CAR w/o {w}", _group(cells, f"car-wo-{w}", v), p3[f"wo-{w}"])
                )
        tables["III"] = rows
    if "IV" in profile.tables:
        rows = []
        p4 = paper["IV"]
        for v in profile.tables["IV"]:
            rows.append(_row("IV", v, "car", "Conditional (proposed)", _group(cells, "car", v), p4["conditional"]))
            rows.append(
                _row(
                    "IV",
                    v,
                    "car-unconditional",
                    "Unconditional",
                    _group(cells, "car-unconditional", v),
                    p4["unconditional"],
                )
            )
            rows.append(_row("IV", v, "car-simple", "Simple", _group(cells, "car-simple", v), p4["simple"]))
        tables["IV"] = rows
    if "beyond" in profile.tables:
        tables["beyond"] = _beyond_rows(profile, cells, identification)
    return tables


ORACLE_LABEL = "Oracle: kinofleet's model, all {n} traj."  # the limit every few-shot figure is read against
BEYOND_METHODS = (  # (cell prefix, label): the few-shot comparison beyond the paper, best tool first
    ("kinofleet-3", "kinofleet ({n3} traj.)"),
    ("car", "CAR, the paper's method ({n3} traj.)"),
    ("anycar-3", "AnyCar ({n3} traj.)"),
    ("maml-3", "MAML ({n3} traj.)"),
    ("bicycle-3", "Dynamic bicycle, fitted ({n3} traj.)"),
)


def _beyond_rows(profile: Profile, cells: dict, identification: dict) -> list[dict]:
    """Every few-shot method on each vehicle, its best neighbour (lowest MSE, untouched; with several
    seeds each seed's best of its own neighbours), From Scratch and the oracle (where it ran)."""
    n3, n_many = profile.new.adapt_trajectories, profile.new.scratch_trajectories
    rows = []
    for v in profile.tables["beyond"]:
        for prefix, label in BEYOND_METHODS:
            recs = _group(cells, prefix, v)
            if recs:  # kinofleet's own method is absent from runs made before it existed
                rows.append(_row("beyond", v, prefix, label.format(n3=n3), recs, None))
        best: dict[int, tuple[dict, dict]] = {}  # seed -> its best neighbour's cell (and identification entry)
        for n in identification[v]["conditional"]["neighbors"]:
            for c in _group(cells, f"neighbor-{n['name']}", v):
                if c["seed"] not in best or c["score"]["rollout_mse"] < best[c["seed"]][0]["score"]["rollout_mse"]:
                    best[c["seed"]] = (c, n)
        if best:  # each seed's best neighbour (seeds may choose different ones), averaged over the seeds
            picks = [best[s] for s in sorted(best)]
            names = list(dict.fromkeys(n["name"] for _, n in picks))
            method = f"neighbor-{names[0]}" if len(names) == 1 else "neighbor-best"
            distance = picks[0][1]["distance"] if len(names) == 1 else None
            rows.append(_row("beyond", v, method, f"Best neighbour ({'/'.join(names)}), untouched",
                             [c for c, _ in picks], None, distance=distance))  # fmt: skip
        rows.append(
            _row("beyond", v, "scratch", f"From Scratch, paper MLP ({n_many} traj.)", _group(cells, "scratch", v), None)
        )
        if recs := _group(cells, "oracle", v):
            rows.append(_row("beyond", v, "oracle", ORACLE_LABEL.format(n=n_many), recs, None))
    return rows


# kinofleet's targets on each vehicle (issue 23: clearly the most accurate, read against what the data allows)
BEYOND_TARGETS = (
    ("anycar-3", "AnyCar (3)", 0.8),
    ("neighbor-", "its best neighbour", 0.6),
    ("scratch", "From Scratch (many)", 1.3),
    ("oracle", "the oracle", 1.5),
)


def beyond_targets(rows: list[dict]) -> list[str]:
    """One line per vehicle and target: kinofleet's MSE (6-D and 5-D) as a ratio of the reference's, met or missed."""
    lines = []
    for v in dict.fromkeys(r["vehicle"] for r in rows):
        mine = next((r for r in rows if r["vehicle"] == v and r["method"] == "kinofleet-3"), None)
        if mine is None:
            continue
        for prefix, name, bound in BEYOND_TARGETS:
            ref = next((r for r in rows if r["vehicle"] == v and r["method"].startswith(prefix)), None)
            if ref is None:
                continue
            r6, r5 = mine["mse"] / ref["mse"], mine["mse_5d"] / ref["mse_5d"]
            both = prefix == "anycar-3"  # AnyCar's target holds in both metrics; the others in the 6-D MSE
            met = r6 <= bound and (r5 <= bound or not both)
            lines.append(
                f"{v}: kinofleet / {name} = {r6:.2f} (6-D), {r5:.2f} (5-D); target <= {bound:g}"
                f"{' in both' if both else ''} — {'met' if met else 'missed'}"
            )
    return lines


# --- claims ---------------------------------------------------------------------------------------
def _pct(x: float) -> str:
    return f"{100 * x:+.1f} %"


def _claim(
    table: str,
    vehicle: str,
    text: str,
    better: dict,
    worse: dict,
    untestable: str | None = None,
    note: str | None = None,
) -> dict:
    """The paper claims ``better`` has a lower MSE than ``worse``; check it on ours.

    ``untestable`` (a reason) marks a comparison our setting cannot make (e.g. WD with a single
    neighbour changes nothing): ``reproduced`` is then None and the verdict says why.
    """
    ours = better["mse"] / worse["mse"] - 1.0  # relative change of `better` against `worse`
    paper = None
    if better["paper_mse"] is not None and worse["paper_mse"] is not None:
        paper = better["paper_mse"] / worse["paper_mse"] - 1.0
    ok = None if untestable else better["mse"] < worse["mse"]
    gap = abs(better["mse"] - worse["mse"])
    within = better["seeds"] > 1 and gap < better["seed_spread"] + worse["seed_spread"]
    verdict = "not testable here" if untestable else "reproduced" if ok else "not reproduced"
    line = (
        f"{verdict}: ours {better['label']} {better['mse']:.3f} vs {worse['label']} {worse['mse']:.3f} ({_pct(ours)})"
    )
    line += f", paper {_pct(paper)}" if paper is not None else ", no paper value"
    if within:
        line += "; within the spread across seeds"
    if untestable or note:
        line += f" — {untestable or note}"
    return {
        "table": table,
        "vehicle": vehicle,
        "claim": text,
        "ours_relative": ours,
        "paper_relative": paper,
        "reproduced": ok,
        "within_seed_spread": within,
        "verdict": line,
    }


def build_claims(tables: dict[str, list[dict]], cells: dict | None = None, seed: int = 0) -> list[dict]:
    """The paper's claims checked on ``tables``; ``cells`` (seed ``seed``'s) tell which neighbours each CAR variant used."""
    neighbors: dict[str, list[str]] = {}
    for cid, c in (cells or {}).items():
        if c["kind"] == "car" and c["seed"] == seed:
            neighbors[cid.split("#")[0]] = sorted(n["name"] for n in c["info"].get("neighbors", []))
    claims = []
    by = lambda t, v: {r["method"]: r for r in tables.get(t, []) if r["vehicle"] == v}  # noqa: E731
    for t, v in [(tb, v) for tb in ("I", "V") for v in dict.fromkeys(r["vehicle"] for r in tables.get(tb, []))]:
        rows = by(t, v)
        nbrs = [r for m, r in rows.items() if m.startswith("neighbor-")]
        if nbrs:
            best = min(nbrs, key=lambda r: r["mse"])
            claims.append(_claim(t, v, f"CAR beats its best mobility neighbour on {v}", rows["car"], best))
        claims.append(_claim(t, v, f"From Scratch (many trajectories) beats CAR on {v}", rows["scratch"], rows["car"]))
        if t == "V" and (names := paper_results()["V"].get(v, {}).get("neighbor_names")):
            ours = sorted(r["method"].removeprefix("neighbor-") for r in nbrs)
            same = ours == sorted(names)
            claims.append({
                "table": t, "vehicle": v, "claim": f"the mobility neighbours of {v} are {' and '.join(names)}",
                "ours_relative": None, "paper_relative": None, "reproduced": same, "within_seed_spread": False,
                "verdict": f"{'reproduced' if same else 'not reproduced'}: ours {', '.join(ours) or 'none'}",
            })  # fmt: skip
        if len(nbrs) >= 2:
            ordered = sorted(nbrs, key=lambda r: r["distance"])
            mono = all(a["mse"] <= b["mse"] for a, b in zip(ordered, ordered[1:]))
            claims.append({
                "table": t, "vehicle": v, "claim": f"neighbour error grows with latent distance on {v}",
                "ours_relative": None, "paper_relative": None, "reproduced": mono, "within_seed_spread": False,
                "verdict": ("reproduced" if mono else "not reproduced") + ": ours "
                + ", ".join(f"{r['label']} d={r['distance']:.3f} MSE {r['mse']:.3f}" for r in ordered),
            })  # fmt: skip
    for v in dict.fromkeys(r["vehicle"] for r in tables.get("II", [])):
        rows = by("II", v)
        for m in ("maml-3", "anycar-3", "maml-400", "anycar-400"):
            claims.append(_claim("II", v, f"CAR with 3 trajectories beats {rows[m]['label']}", rows["car"], rows[m]))
    for v in dict.fromkeys(r["vehicle"] for r in tables.get("III", [])):
        rows = by("III", v)
        single = len(neighbors.get(f"car@{v}", [])) == 1
        for w in ("MN", "WD", "WL", "GR"):
            why = None
            if single and w in ("WD", "WL"):
                why = f"{v} has a single mobility neighbour, so {w} changes nothing"
            claims.append(_claim("III", v, f"removing {w} makes CAR worse", rows["car"], rows[f"car-wo-{w}"], why))
    for v in dict.fromkeys(r["vehicle"] for r in tables.get("IV", [])):
        rows = by("IV", v)
        pairs = (
            ("the conditional encoder beats the unconditional one", "car", "car-unconditional"),
            ("the conditional encoder beats the simple one", "car", "car-simple"),
            ("the unconditional encoder beats the simple one", "car-unconditional", "car-simple"),
        )
        for text, a, b in pairs:
            na, nb = neighbors.get(f"{a}@{v}"), neighbors.get(f"{b}@{v}")
            why = None
            if na is not None and na == nb:
                why = f"both encoders chose the same neighbours ({', '.join(na)}), so the adapted models are the same"
            claims.append(_claim("IV", v, text, rows[a], rows[b], note=why))
    return claims


def best_neighbor_comparison(rows: list[dict]) -> dict:
    """CAR against the best neighbour model in Table I rows of one vehicle (what ``kinofleet demo`` reports).

    ``{"car", "scratch", "best_neighbor"}`` rows (``best_neighbor`` None without neighbour rows) and
    ``change`` = 1 - CAR's MSE / the best neighbour's (positive: CAR is better; None without one).
    """
    by = {r["method"]: r for r in rows}
    nbrs = [r for m, r in by.items() if m.startswith("neighbor-")]
    best = min(nbrs, key=lambda r: r["mse"]) if nbrs else None
    change = None if best is None else 1 - by["car"]["mse"] / best["mse"]
    return {"car": by["car"], "scratch": by["scratch"], "best_neighbor": best, "change": change}


def kinofleet_comparison(rows: list[dict]) -> dict:
    """kinofleet's method against CAR, the best neighbour and From Scratch in beyond rows of one vehicle
    (what ``kinofleet demo`` reports).

    ``{"kinofleet", "car", "best_neighbor", "scratch"}`` rows (None where absent) and ``change``: per
    reference present, 1 - kinofleet's MSE / the reference's (positive: kinofleet's is lower; empty
    without a kinofleet row).
    """
    by = {r["method"]: r for r in rows}
    nbrs = [r for m, r in by.items() if m.startswith("neighbor-")]
    out = {
        "kinofleet": by.get("kinofleet-3"),
        "car": by.get("car"),
        "best_neighbor": min(nbrs, key=lambda r: r["mse"]) if nbrs else None,
        "scratch": by.get("scratch"),
    }
    mine = out["kinofleet"]
    refs = ("car", "best_neighbor", "scratch")
    out["change"] = {} if mine is None else {k: 1 - mine["mse"] / out[k]["mse"] for k in refs if out[k] is not None}
    return out


def count_reproduced(claims: list[dict]) -> tuple[int, int]:
    """``(reproduced, testable)`` claim counts."""
    testable = [c for c in claims if c["reproduced"] is not None]
    return sum(bool(c["reproduced"]) for c in testable), len(testable)


# --- markdown -------------------------------------------------------------------------------------
TITLES = {
    "I": "Table I — cross-vehicle few-shot adaptation (CAR, its mobility neighbours, From Scratch)",
    "II": "Table II — few-shot generalisation against MAML and AnyCar",
    "III": "Table III — ablation of the adaptation mechanism",
    "IV": "Table IV — ablation of the encoder",
    "V": "Table V — the physical experiment in simulation: embodiments, configuration unknown (docs/protocol.md §11)",
    "beyond": "Beyond the paper: few-shot accuracy (every method from the same few trajectories)",
}


def _fmt_row(r: dict) -> str:
    dist = "–" if r["distance"] is None else f"{r['distance']:.4f}"
    spread = f"{r['seeds']}" + (
        f" (±{r['seed_spread']:.3f}, {r['seed_min']:.3f}–{r['seed_max']:.3f})" if r["seeds"] > 1 else ""
    )
    paper = "–" if r["paper_mse"] is None else f"{r['paper_mse']:.3f} ± {r['paper_std']:.3f}"
    return (
        f"| {r['vehicle']} | {r['label']} | {dist} | {r['mse']:.3f} ± {r['mse_std']:.3f} | {r['mse_5d']:.3f} | "
        f"{r['pos_err_m']:.3f} ± {r['pos_err_std_m']:.3f} | {spread} | {paper} |"
    )


def render_markdown(results: dict) -> str:
    p = results["profile"]
    lines = [
        f"# kinofleet reproduce — profile `{p['name']}`",
        "",
        f"{p['description']}. Seeds {results['seeds']}; created {results['created']}; "
        + ", ".join(f"{k} {v}" for k, v in results["versions"].items())
        + ".",
        "",
        f"Every method is scored on the same windows: {p['horizon']}-step rollouts from the true initial state, "
        f"windows starting every {p['stride']} step(s) from transition {p['min_start']} of each of the "
        f"{p['new']['test_trajectories']} held-out test trajectories of the new vehicle; rollout MSE over the six "
        "targets in the training fleet's standardised units (docs/protocol.md §8). MSE ± std is over windows (the paper's); "
        '"seeds" gives the count and, with several, the std and range of the per-seed means. The paper\'s numbers '
        "come from another simulator: compare orders and ratios, not absolute values.",
        "",
    ]
    header = (
        "| vehicle | model | dist. | rollout MSE ± std | MSE 5-d (no dz) | position error at H (m) | seeds | paper MSE ± std |\n"
        "|---|---|---|---|---|---|---|---|"
    )
    for t, rows in results["tables"].items():
        lines += [f"## {TITLES[t]}", "", header, *(_fmt_row(r) for r in rows), ""]
        if t == "beyond" and (targets := beyond_targets(rows)):
            lines += ["Targets of kinofleet's method:", "", *(f"- {x}" for x in targets), ""]
        claims = [c for c in results["claims"] if c["table"] == t]
        if claims:
            lines += [f"Claims of Table {t}:", ""]
            lines += [f"- **{c['claim']}** — {c['verdict']}" for c in claims]
            lines.append("")
    n_ok, n_test = count_reproduced(results["claims"])
    per_seed = results.get("claims_per_seed", [])
    each = f" (on the means over {len(per_seed)} seeds; per seed {per_seed_counts(per_seed)})" if per_seed else ""
    lines += [f"**{n_ok} of {n_test} testable claims reproduced on our simulator{each}.**", ""]
    lines += render_neighbour_sets(results.get("neighbour_sets", []))
    lines += render_estimates(results.get("estimates", []))
    lines += render_spread(results.get("spread", []))
    if results.get("closed_loop"):
        lines += render_closed_loop(results["closed_loop"])
    if results.get("online"):
        lines += render_online(results["online"])
    lines += [
        "## Where the time went",
        "",
        "Wall time of each stage in this run, and what it cost when it ran (for a cached stage: the earlier run "
        "whose artefacts this one reuses; train/adapt also give the summed time of their cells).",
        "",
        "| stage | status | wall time, this run | wall time when it ran | detail |",
        "|---|---|---|---|---|",
    ]
    for s in results["timing"]:
        wall = f"{s['wall_s']:.1f} s" if s["status"] != "cached" else "–"
        ran = f"{s.get('ran_wall_s', s['wall_s']):.1f} s" + (
            f" ({s['ran_at']})" if s.get("ran_at") and s["status"] == "cached" else ""
        )
        lines.append(f"| {s['stage']} | {s['status']} | {wall} | {ran} | {s['detail']} |")
    lines += ["", "## Figures", ""]
    lines += [f"- [{Path(f).name}]({f})" for f in results["figures"]]
    lines.append("")
    return "\n".join(lines)


# --- schema -----------------------------------------------------------------------------------
def validate_results(doc, schema: dict | None = None) -> list[str]:
    """Errors of ``doc`` against the results JSON Schema (``jsonschema``, draft 2020-12), one line each
    naming the field (``results.tables.I[0].mse: -1 is less than the minimum of 0``); empty when it
    validates. Non-finite floats are errors too: JSON has no NaN or infinity, JSON Schema does not
    see them."""
    from jsonschema import Draft202012Validator  # lazy: ~0.1 s of imports, needed only when a run ends

    validator = _results_validator() if schema is None else Draft202012Validator(schema)
    errors = []
    for e in validator.iter_errors(doc):
        where = _json_path(e.absolute_path)
        if e.validator == "type":  # the instance's type, not its (possibly huge) repr
            names = e.validator_value if isinstance(e.validator_value, list) else [e.validator_value]
            errors.append(f"{where}: expected {' or '.join(names)}, got {type(e.instance).__name__}")
        else:
            errors.append(f"{where}: {' '.join(e.message.split())}")
    errors += [f"{where}: not a finite number" for where in _non_finite(doc, "results")]
    return errors


@functools.cache
def _results_validator():
    from jsonschema import Draft202012Validator

    schema = json.loads(SCHEMA_PATH.read_text())
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


def _json_path(path) -> str:
    """``results.rows[0].x`` from a jsonschema error path (``deque(['rows', 0, 'x'])``)."""
    return "results" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)


def _non_finite(x, where: str):
    """Paths of the NaN and infinite floats in a JSON-like document."""
    if isinstance(x, float) and not math.isfinite(x):
        yield where
    elif isinstance(x, dict):
        for k, v in x.items():
            yield from _non_finite(v, f"{where}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _non_finite(v, f"{where}[{i}]")


def write_report(
    root: Path, profile: Profile, seeds, cells: dict, identification: dict, timing, stages, *,
    closed_loop: dict | None = None, online: dict | None = None,
) -> dict:  # fmt: skip
    """Write ``results.json``, ``results.md`` and ``figures/`` into ``root``; returns the results
    (``identification[s]``: seed ``s``'s identify stage; ``closed_loop``, ``online``: those stages'
    documents, when the run has them). The tables average over the seeds (a neighbour row over the
    seeds that chose it); each claim also counts the seeds it holds on alone."""

    seeds = list(seeds)
    tables = build_tables(profile, cells, merged_identification(identification))
    per_seed = {}
    if len(seeds) > 1:
        for s in seeds:
            own = cells_of_seed(cells, s)
            per_seed[s] = build_claims(build_tables(profile, own, identification[s]), own, seed=s)
    claims = claims_over_seeds(build_claims(tables, cells), per_seed)
    figures = write_figures(root, profile, cells, identification[seeds[0]], tables)
    if closed_loop is not None:
        figures += write_closed_loop_figures(root, closed_loop)
    results = {
        "format": RESULTS_FORMAT,
        "format_version": RESULTS_FORMAT_VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "profile": profile.to_json(),
        "seeds": seeds,
        "versions": versions(),
        "tables": tables,
        "claims": claims,
        "identification": identification[seeds[0]],
        "timing": list(timing),
        "stages": stages,
        "cells": cells,
        "figures": [str(Path(f).relative_to(root)) for f in figures],
        **({"closed_loop": closed_loop} if closed_loop is not None else {}),
        **({"online": online} if online is not None else {}),
    }
    if per_seed:
        results["neighbour_sets"] = neighbour_sets(identification)
        results["claims_per_seed"] = [
            dict(zip(("seed", "reproduced", "testable"), (s, *count_reproduced(cs)))) for s, cs in per_seed.items()
        ]
    if rows := estimate_rows(cells):
        results["estimates"] = rows
    if rows := spread_rows(cells):
        results["spread"] = rows
    errors = validate_results(results)
    if errors:  # a bug, not a user error: never write a results.json that does not validate
        raise AssertionError("results.json does not validate: " + "; ".join(errors[:5]))
    atomic_write_json(root / "results.json", results)
    atomic_write_bytes(root / "results.md", render_markdown(results).encode())
    return results


def versions() -> dict:
    """Versions of what produced a result (kinofleet, Python and the numerical stack)."""
    return {
        "kinofleet": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
    }
