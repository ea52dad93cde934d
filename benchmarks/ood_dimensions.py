"""Two candidate out-of-distribution tests with the configuration withheld, measured on the probes of
``benchmarks/ood_study.py`` (issue 22, item 3; neither is in the product: docs/decisions.md,
'Out of distribution without the configuration: two tests that did not separate').

1. *per-dimension prediction*: the prediction test's ratio ``min_i L_i,d(new) / L_i,d(own)`` per
   target dimension d (dx, dy, roll, pitch, dyaw) instead of their mean, each dimension with its
   own leave-one-vehicle-out threshold; and ``min_i max_d`` of the same ratios;
2. *response features*: least-squares gains from the driving itself (speed response
   ``Δv = a·cmd + b·v + c`` → steady gain ``-a/b`` and rate ``-b``; yaw rate per ``v·steer``; roll and
   lateral slip per lateral acceleration ``v·r``; pitch per longitudinal acceleration; the 95th
   percentile of ``|v·r|``), flagged when beyond the training vehicles' range by more than ``margin ×``
   the largest leave-one-vehicle-out excess (in units of the fleet's range; floor 0.05).

Usage: ``OMP_NUM_THREADS=1 python -m benchmarks.ood_dimensions KB --new NEW [--seed 0]`` (KB a
knowledge base with its models, NEW the new-vehicle dataset of the same reproduce run). About a
minute on one core.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.ood_study import drive, probes
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.schema import DT
from kinofleet.data.transitions import trajectory_transitions
from kinofleet.fleet import ood
from kinofleet.fleet.knowledge_base import KnowledgeBase

DIMS = ood.LOSS_DIMS
KINDS = ("paper-new", "in-box", "far", "one-out", "geometry")


def features(trajs) -> dict[str, float]:
    """The response features of extended-state transitions (see the module docstring)."""
    s = np.concatenate([t.states for t in trajs])
    a = np.concatenate([t.actions for t in trajs])
    y = np.concatenate([t.targets for t in trajs])
    _, _, r, v, _ = s.T
    steer, cmd = a.T
    v1, r1, vl1 = y[:, 0] / DT, y[:, 5] / DT, y[:, 1] / DT
    fit = lambda x, t: np.linalg.lstsq(np.column_stack([*x, np.ones_like(t)]), t, rcond=None)[0]  # noqa: E731
    c = fit([cmd, v], v1 - v)
    m = (v > 1.0) & (np.abs(steer) < 0.5)
    ay, ax = v * r, (v1 - v) / DT
    return {"speed_gain": -c[0] / c[1], "speed_rate": -c[1], "yaw_gain": fit([v[m] * steer[m]], r1[m])[0],
            "roll_gain": fit([ay], y[:, 3])[0], "pitch_gain": fit([ax], y[:, 4])[0], "slip_gain": fit([ay], vl1)[0],
            "ay_p95": float(np.percentile(np.abs(ay), 95))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kb")
    ap.add_argument("--new", required=True, help="the new-vehicle dataset (its first 10 groups of 3 are in-box probes)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    kb = KnowledgeBase.open(a.kb)
    fleet = FleetDataset.open(kb.fleet_path)
    loaded = ood._fleet_models(kb)
    models = {n: m for n, (m, _) in loaded.items()}
    own = {}
    for n, (m, meta) in loaded.items():
        val = ood.held_out(meta, kb.model_dir(n))[: ood.OWN_TRAJECTORIES]
        own[n] = np.array(
            ood.score({n: m}, lambda e, n=n, val=val: fleet.transitions(n, val, extended=e)).per_dimension[n]
        )

    def ratios(trans, exclude=None):  # (models, 5) per-dimension ratios to home
        s = ood.score({n: m for n, m in models.items() if n != exclude}, lambda e: trans[e])
        return np.array([np.array(s.per_dimension[n]) / own[n] for n in s.per_dimension])

    lovo_dim, lovo_mm, lovo_feat = {}, {}, {}
    for j in loaded:
        rs, fs = [], []
        for idx in ood.lovo_groups(fleet.vehicle(j).trajectories, ood.GROUP):
            trans = {e: fleet.transitions(j, idx, extended=e) for e in (False, True)}
            rs.append(ratios(trans, exclude=j))
            fs.append(features(trans[True]))
        lovo_dim[j] = np.max([r.min(0) for r in rs], axis=0)
        lovo_mm[j] = max(r.max(1).min() for r in rs)
        lovo_feat[j] = fs
    trials = []
    new = FleetDataset.open(a.new)
    for v in new.names:
        for g in range(min(10, new.vehicle(v).trajectories // ood.GROUP)):
            idx = list(range(g * ood.GROUP, (g + 1) * ood.GROUP))
            trials.append(("paper-new", f"{v}#g{g}", {e: new.transitions(v, idx, extended=e) for e in (False, True)}))
    for p in probes(a.seed, 10, 6):
        rows = drive(p, ood.GROUP, a.seed, 20.0)
        if not isinstance(rows, str):
            trials.append(
                (p["kind"], p["name"], {e: [trajectory_transitions(r, e) for r in rows] for e in (False, True)})
            )
    names = list(lovo_feat[next(iter(lovo_feat))][0])
    every = [f for fs in lovo_feat.values() for f in fs]

    def excess(f, others):  # per feature, beyond the others' range in units of that range
        lo = {q: min(o[q] for o in others) for q in names}
        hi = {q: max(o[q] for o in others) for q in names}
        return {q: max(0.0, lo[q] - f[q], f[q] - hi[q]) / max(hi[q] - lo[q], 1e-12) for q in names}

    feat_thr = {q: max(max(excess(f, [o for i, gs in lovo_feat.items() if i != j for o in gs])[q] for f in fs)
                       for j, fs in lovo_feat.items()) for q in names}  # fmt: skip
    dim_thr, mm_thr = np.max(list(lovo_dim.values()), axis=0), max(lovo_mm.values())
    print("leave-one-vehicle-out worst: per dimension", dict(zip(DIMS, np.round(dim_thr, 2).tolist())),
          f"; min over models of max over dimensions {mm_thr:.2f}")  # fmt: skip
    print("leave-one-vehicle-out worst feature excess", {q: round(float(x), 2) for q, x in feat_thr.items()})
    scored = []
    for kind, name, trans in trials:
        r = ratios(trans)
        scored.append((kind, name, r.min(0), r.max(1).min(), excess(features(trans[True]), every)))
    print(f"\nflagged / trials, seed {a.seed}")
    print("| test | margin | " + " | ".join(KINDS) + " |")
    print("| --- | --- |" + " --- |" * len(KINDS))
    for margin in (1.25, 1.5, 2.0):
        rules = {
            "per-dimension prediction": lambda x, m=margin: bool((x[2] > m * dim_thr).any()),
            "min over models of max over dimensions": lambda x, m=margin: x[3] > m * mm_thr,
            "response features": lambda x, m=margin: any(x[4][q] > m * max(feat_thr[q], 0.05) for q in names),
        }
        for rule, flag in rules.items():
            counts = [[flag(x) for x in scored if x[0] == k] for k in KINDS]
            print(f"| {rule} | {margin} | " + " | ".join(f"{sum(c)}/{len(c)}" for c in counts) + " |")


if __name__ == "__main__":
    main()
