"""False alarms and misses of the out-of-distribution rules (issue: know when not to trust the fleet).

Given a knowledge base (with its fleet models), the harness measures both rules of
:mod:`kinofleet.fleet.ood` — the paper's latent rule (conditional and unconditional encoder) and the
calibrated rule (its prediction and disagreement tests at several margins, its configuration test,
and the tests together, with the configuration known or unknown) — on:

- **in distribution**: leave-one-vehicle-out on the training fleet (each training vehicle in turn
  plays the new vehicle with groups of 3 of its trajectories — the calibrated rule's own groups,
  :func:`kinofleet.fleet.ood.lovo_groups`, for the calibrated rule, the last ones of its
  embeddings for the paper rule; the paper rule refits the latent space without it, the
  calibrated rule recalibrates without it and uses only the other vehicles' models — the encoder
  itself is not retrained), ``--in-box`` vehicles drawn uniformly inside the configuration box,
  and with ``--new`` a dataset's further in-box vehicles (groups of 3 consecutive trajectories);
- **out of distribution**: ``--far`` vehicles with every parameter far outside the box
  (``alpha_m`` 6–8, ``mu_f`` 0.3–0.45, ``alpha_s`` 2.5–3), one-parameter-out vehicles (each
  parameter far out, the others nominal), and vehicles of another geometry (wheelbase, wheel
  radius, track changed through the MJCF builder's geometry; nominal configuration).

Each probe vehicle drives ``--trajectories`` fresh trajectories (seeded). The prediction and
disagreement statistics are reported with the threshold at several margins, so the margin is
chosen by the measured rates. Writes ``OUT/NAME.json`` and ``OUT/NAME.md`` (``--name``, default
``results``). Copy the knowledge base first if it must stay unchanged: the calibration cache
``ood.json`` is written beside it.

Usage (the tables in docs/decisions.md and docs/results/ood-study/)::

    kinofleet reproduce --profile quick --out r
    cp -r r/stages/kb /tmp/ood-kb
    OMP_NUM_THREADS=1 python -m benchmarks.ood_study /tmp/ood-kb --out ood-study --new r/stages/new --seed 0
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import trajectory_transitions
from kinofleet.data.vehicle import CONFIG_RANGES, NOMINAL_CONFIGURATION, VehicleSpec
from kinofleet.fleet import ood
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.fleet.neighbors import LatentSpace, identify
from kinofleet.sim.mjcf import DEFAULT_GEOMETRY
from kinofleet.sim.simulator import SimulationError, VehicleSimulator, simulate_trajectory

MARGINS = (1.0, 1.25, 1.5, 2.0, 3.0)
FAR = {"alpha_m": (6.0, 8.0), "mu_f": (0.3, 0.45), "alpha_s": (2.5, 3.0)}
GEOMETRIES = {
    "wheelbase x1.5": {"wheelbase": DEFAULT_GEOMETRY.wheelbase * 1.5},
    "wheel radius x1.5": {"wheel_radius": DEFAULT_GEOMETRY.wheel_radius * 1.5},
    "track x0.6": {"track": DEFAULT_GEOMETRY.track * 0.6},
}


def probes(seed: int, n_in: int, n_far: int) -> list[dict]:
    """The probe vehicles: kind, name, configuration, geometry overrides."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_in):
        c = tuple(round(float(rng.uniform(lo, hi)), 3) for lo, hi in CONFIG_RANGES.values())
        out.append({"kind": "in-box", "name": f"inbox{k}", "configuration": c, "geometry": {}})
    for k in range(n_far):
        c = tuple(round(float(rng.uniform(lo, hi)), 3) for lo, hi in FAR.values())
        out.append({"kind": "far", "name": f"far{k}", "configuration": c, "geometry": {}})
    for i, (field, (lo, hi)) in enumerate(FAR.items()):
        for end, v in (("low", lo), ("high", hi)):
            c = list(NOMINAL_CONFIGURATION)
            c[i] = v
            out.append({"kind": "one-out", "name": f"{field}-{end}", "configuration": tuple(c), "geometry": {}})
    for label, g in GEOMETRIES.items():
        out.append({"kind": "geometry", "name": label, "configuration": NOMINAL_CONFIGURATION, "geometry": g})
    return out


def drive(p: dict, n: int, seed: int, duration: float) -> list[np.ndarray] | str:
    """``n`` seeded trajectories (raw rows) of probe ``p``, or why it could not drive."""
    spec = VehicleSpec.create(p["name"].replace(" ", "_"), p["configuration"])
    sim = VehicleSimulator(spec, replace(DEFAULT_GEOMETRY, **p["geometry"]))
    try:
        return [simulate_trajectory(sim, i, seed=seed, duration=duration).rows for i in range(n)]
    except SimulationError as e:
        return str(e)


def calibrated_lovo(kb, fleet: FleetDataset, group: int) -> list[dict]:
    """Per training vehicle j and group: every test's statistic with the calibration made without j."""
    rows = []
    for j in kb.fleet_vehicles:
        cal = ood.calibrate(kb, exclude=[j])
        config = kb.vehicle_configuration(j)
        for g, idx in enumerate(ood.lovo_groups(fleet.vehicle(j).trajectories, group)):
            v = ood.calibrated_verdict(kb, lambda e, idx=idx, j=j: fleet.transitions(j, idx, extended=e), config,
                                       cal=cal)  # fmt: skip
            rows.append(_tests(v) | {"vehicle": j, "group": g})
    return rows


def _tests(v) -> dict:
    """The statistics of a calibrated verdict, flattened for the report (``*_worst``: the largest
    leave-one-out value of the calibration, the threshold at margin 1)."""
    p, d, c = v.evidence["prediction"], v.evidence.get("disagreement"), v.evidence["configuration"]
    per = None if d is None else [d["per_dimension"][k] for k in ood.DISAGREEMENT_DIMS]
    return {"statistic": p["statistic"], "worst": p["calibration_worst"], "best_model": p["best_model"],
            "disagreement": None if per is None else [x["statistic"] for x in per],
            "disagreement_worst": None if per is None else [x["threshold"] / v.evidence["margin"] for x in per],
            "config_excess": None if c is None else c["statistic"], "config_threshold": None if c is None else c["threshold"],
            "config_parameter": None if c is None else c["parameter"], "fired": v.evidence["fired"]}  # fmt: skip


def _pred(x: dict, m: float) -> bool:
    return x["statistic"] > m * x["worst"]


def _dis(x: dict, m: float) -> bool:
    d = x.get("disagreement")  # absent from results made before the test (issue 22)
    return d is not None and any(s > m * w for s, w in zip(d, x["disagreement_worst"]))


def _cfg(x: dict) -> bool:
    return x["config_excess"] is not None and x["config_excess"] > x["config_threshold"]


def paper_lovo(kb, group: int) -> list[dict]:
    """The paper rule with vehicle j's centroid removed from the latent space (both encoder modes)."""
    emb = kb.embeddings()
    owner = emb["vehicle"]
    names = kb.fleet_vehicles
    rows = []
    for mode in [m for m in ("conditional", "unconditional", "simple") if m in emb]:
        z = emb[mode]
        for j, name in enumerate(names):
            others = [i for i in range(len(names)) if i != j]
            space = LatentSpace.fit([names[i] for i in others], [z[owner == i] for i in others])
            zj = z[owner == j]
            for g in range(max(1, min(ood.MAX_GROUPS, len(zj) // group))):
                res = space.identify(zj[len(zj) - (g + 1) * group : len(zj) - g * group])
                v = ood.paper_verdict(res)
                rows.append({"vehicle": name, "group": g, "mode": mode, "statistic": v.statistic,
                             "threshold": v.threshold, "ood": v.out_of_distribution})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kb", help="knowledge base folder (with its models)")
    ap.add_argument("--out", required=True, help="folder for NAME.json and NAME.md")
    ap.add_argument("--name", default="results", help="file name of the results, without extension")
    ap.add_argument("--seed", type=int, default=0, help="seed of the probe draws and their trajectories")
    ap.add_argument("--in-box", type=int, default=10)
    ap.add_argument("--far", type=int, default=6)
    ap.add_argument("--trajectories", type=int, default=ood.GROUP)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--new", help="a dataset of further in-box vehicles (e.g. the paper's new ones)")
    ap.add_argument(
        "--new-groups", type=int, default=10, help="trials per --new vehicle: its first groups of trajectories"
    )
    a = ap.parse_args()
    kb = KnowledgeBase.open(a.kb)
    fleet = FleetDataset.open(kb.fleet_path)
    cal = ood.calibrate(kb)
    results = {"kb": str(Path(a.kb).resolve()), "seed": a.seed, "margins": MARGINS,
               "calibration": cal.to_json(), "lovo_calibrated": calibrated_lovo(kb, fleet, a.trajectories),
               "lovo_paper": paper_lovo(kb, a.trajectories), "probes": []}  # fmt: skip
    extra = {}
    if a.new:
        new = FleetDataset.open(a.new)
        n = a.trajectories
        for v in new.names:
            for g in range(min(a.new_groups, new.vehicle(v).trajectories // n)):
                idx = list(range(g * n, (g + 1) * n))
                extra[f"{v}#g{g}"] = (new.vehicle(v).spec.configuration,
                                      {e: new.transitions(v, idx, extended=e) for e in (False, True)})  # fmt: skip
    paper_new = [{"kind": "paper-new", "name": k, "configuration": c, "geometry": {}} for k, (c, _) in extra.items()]
    for p in paper_new + probes(a.seed, a.in_box, a.far):
        rows = [] if p["name"] in extra else drive(p, a.trajectories, a.seed, a.duration)
        rec = {**p, "configuration": list(p["configuration"])}
        if isinstance(rows, str):
            results["probes"].append({**rec, "error": rows})
            continue
        if p["name"] in extra:
            trans = extra[p["name"]][1]
        else:
            trans = {e: [trajectory_transitions(r, e) for r in rows] for e in (False, True)}
        v = ood.calibrated_verdict(kb, lambda e, trans=trans: trans[e], p["configuration"], cal=cal)
        rec["calibrated"] = _tests(v)
        for uncond in (False, True):
            res = identify(kb, trans[False], p["configuration"], unconditional=uncond)
            pv = ood.paper_verdict(res)
            rec[f"paper_{res.mode}"] = {"statistic": pv.statistic, "threshold": pv.threshold,
                                        "ood": pv.out_of_distribution, "nearest": pv.evidence["nearest"]}  # fmt: skip
        results["probes"].append(rec)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{a.name}.json").write_text(json.dumps(results, indent=2) + "\n")
    md = report(results)
    (out / f"{a.name}.md").write_text(md)
    print(md)


def _rate(flags: list[bool]) -> str:
    return f"{sum(flags)}/{len(flags)}" if flags else "-"


def report(r: dict) -> str:
    """Markdown: flagged counts per rule and probe kind, then every probe's statistics."""
    probes_ok = [p for p in r["probes"] if "error" not in p]
    kinds = [
        k for k in ("paper-new", "in-box", "far", "one-out", "geometry") if any(p["kind"] == k for p in r["probes"])
    ]
    lines = [
        f"# Out-of-distribution rules: flagged / trials (knowledge base {r['kb']}, seed {r['seed']})",
        "",
        "In distribution, a flag is a false alarm; out of distribution, a missing flag is a miss.",
        "",
        "| rule | LOVO (in) | "
        + " | ".join(f"{k} ({'in' if k in ('in-box', 'paper-new') else 'out'})" for k in kinds)
        + " |",
        "| --- | --- | " + " | ".join("---" for _ in kinds) + " |",
    ]
    for mode in ("conditional", "unconditional", "simple"):
        lovo = [x["ood"] for x in r["lovo_paper"] if x["mode"] == mode]
        if not lovo:
            continue
        cells = [_rate([p[f"paper_{mode}"]["ood"] for p in probes_ok if p["kind"] == k and f"paper_{mode}" in p])
                 for k in kinds]  # fmt: skip
        lines.append(f"| paper ({mode}) | {_rate(lovo)} | " + " | ".join(cells) + " |")
    lovo = r["lovo_calibrated"]

    def cells(flag) -> str:
        return " | ".join([_rate([flag(x) for x in lovo])] + [
            _rate([flag(p["calibrated"]) for p in probes_ok if p["kind"] == k]) for k in kinds
        ])  # fmt: skip

    worst = r["calibration"]["worst"]
    for m in r["margins"]:
        lines.append(
            f"| prediction test, margin {m:g} (threshold {m * worst:.2f}x) | "
            + cells(lambda x, m=m: _pred(x, m))
            + " |"
        )
    dis = r["calibration"].get("disagreement_threshold")
    if dis is not None:
        dims = r["calibration"]["disagreement_dims"]
        base = [t / r["calibration"]["margin"] for t in dis]
        for m in r["margins"]:
            thr = ", ".join(f"{d} {100 * m * b:.0f} %" for d, b in zip(dims, base))
            lines.append(f"| disagreement test, margin {m:g} ({thr}) | " + cells(lambda x, m=m: _dis(x, m)) + " |")
    lines.append(f"| configuration test, margin {ood.MARGIN:g} | " + cells(_cfg) + " |")
    m = ood.MARGIN
    lines.append("| **calibrated**, configuration unknown (prediction + disagreement) | "
                 + cells(lambda x: _pred(x, m) or _dis(x, m)) + " |")  # fmt: skip
    lines.append("| **calibrated**, configuration known (prediction + disagreement + configuration) | "
                 + cells(lambda x: _pred(x, m) or _dis(x, m) or _cfg(x)) + " |")  # fmt: skip
    lines.append("| issue 14's tests, configuration unknown (prediction only) | " + cells(lambda x: _pred(x, m)) + " |")
    lines.append("| issue 14's tests, configuration known (prediction + configuration) | "
                 + cells(lambda x: _pred(x, m) or _cfg(x)) + " |")  # fmt: skip

    def dis_cell(c: dict) -> str:
        if c.get("disagreement") is None:
            return "-"
        ratios = [s / (m * w) for s, w in zip(c["disagreement"], c["disagreement_worst"])]
        k = max(range(len(ratios)), key=ratios.__getitem__)
        return f"{ratios[k]:.2f} ({ood.DISAGREEMENT_DIMS[k]})"

    lines += ["", "Per probe: the prediction ratio (best model); the disagreement test's largest statistic/threshold "
              "(its dimension); the configuration excess; the paper rule's distance to the nearest centroid / eps.", "",
              "| probe | kind | configuration | prediction ratio (best model) | disagreement / threshold | configuration excess | paper cond. distance / eps | paper uncond. |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for p in r["probes"]:
        config = ", ".join(f"{x:g}" for x in p["configuration"])
        if "error" in p:
            lines.append(f"| {p['name']} | {p['kind']} | {config} | could not drive: {p['error'][:60]} | | | | |")
            continue
        pc, pu = p.get("paper_conditional"), p.get("paper_unconditional")
        fmt = lambda x: "-" if x is None else f"{x['statistic']:.4f} / {x['threshold']:.3f} ({x['nearest']})"  # noqa: E731
        c = p["calibrated"]
        lines.append(f"| {p['name']} | {p['kind']} | {config} | {c['statistic']:.2f} ({c['best_model']}) | {dis_cell(c)} | "
                     f"{100 * c['config_excess']:.0f} % ({c['config_parameter']}) | {fmt(pc)} | {fmt(pu)} |")  # fmt: skip
    lines += ["", "Leave-one-vehicle-out (calibrated, made without the vehicle): prediction ratio (best model), "
              "worst of the others; disagreement / threshold; configuration excess / threshold:", ""]  # fmt: skip
    lines += [f"- {x['vehicle']} g{x['group']}: {x['statistic']:.2f} ({x['best_model']}), worst {x['worst']:.2f}; "
              f"{dis_cell(x)}; {100 * x['config_excess']:.0f} % / {100 * x['config_threshold']:.0f} %" for x in lovo]  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
