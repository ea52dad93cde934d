"""The online learner's settings, compared on training vehicles (issue 24; docs/decisions.md "Online adaptation").

For each ``--vehicles`` vehicle of a finished ``kinofleet reproduce`` folder's *training* fleet (the
new vehicles are not used): its kinofleet model from its first 3 trajectories (the profile's
recipe) drives the reproduce section's payload scenario — its sprung mass loaded at ``--change-at``
s, the section's path, speed, laps and MPPI samples — static, online with each learner variant,
and as the reference a model adapted the same way on 3 trajectories of the loaded vehicle. The
figure is the section's: the online model's 2nd lap after the loading over the reference's (same
controller seed), per vehicle and seed, and its median. Caveat: the knowledge base and the fleet
pre-training saw these vehicles (they are the training fleet), which flatters every row alike; the
ranking of learner variants is what this measures.

Variants (``--variants``, default all): ``base`` (the default ``OnlineRecipe``/``OnlineConfig``),
``cosine`` (the rate decays to 0 over each update), ``steps300`` (300 steps an update),
``buffer60`` (the last 60 s of driving), ``lr1e-3``.

Usage::

    OMP_NUM_THREADS=1 python -m benchmarks.online_settings RUN --profile paper --vehicles train3 train6 \\
        --seeds 0 1 --work WORK
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from kinofleet.adapt.online import OnlineRecipe, learner_from_model
from kinofleet.control.drive import DriveConfig, drive
from kinofleet.control.mppi import MPPIConfig
from kinofleet.control.online import BackgroundUpdates, OnlineConfig
from kinofleet.control.paths import make_path
from kinofleet.control.scenarios import make_scenario
from kinofleet.data.dataset import FleetDataset
from kinofleet.experiments.online import adapt_kinofleet, adapt_to_changed, model_predictor, sprung_mass
from kinofleet.experiments.profiles import load_profile
from kinofleet.fleet.knowledge_base import KnowledgeBase

VARIANTS = {
    "base": (OnlineRecipe(), OnlineConfig()),
    "cosine": (OnlineRecipe(cosine=True), OnlineConfig()),
    "steps300": (OnlineRecipe(steps=300), OnlineConfig()),
    "buffer60": (OnlineRecipe(), OnlineConfig(buffer_s=60.0)),
    "lr1e-3": (OnlineRecipe(lr=1e-3), OnlineConfig()),
}


def _lap2(summary: dict) -> float | None:
    laps = [lap["mean_abs_cross_track_m"] for lap in summary["laps_after_change"] if lap["complete"]]
    return laps[1] if summary["failure"] in (None, "timeout") and len(laps) >= 2 else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--profile", default="paper", help="the run's profile: its online section and recipe")
    ap.add_argument("--vehicles", nargs="+", required=True)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--change-at", type=float, default=None, help="default: the profile's")
    ap.add_argument("--work", type=Path, required=True)
    a = ap.parse_args()
    prof = load_profile(a.profile)
    st, on = prof.online, a.run / "stages"
    from kinofleet.methods.kinofleet import ADAPTATION

    recipe = ADAPTATION[prof.name if prof.name in ADAPTATION else "quick"].to_json()  # as reproduce's references
    kb = KnowledgeBase.open(on / "kb")
    pretrained = a.run / "models" / "kinofleet-pretrain"
    fleet = FleetDataset.open(kb.fleet_path)
    path = make_path(st.path, size=st.size)
    change_at = st.change_at if a.change_at is None else a.change_at
    a.work.mkdir(parents=True, exist_ok=True)
    log = a.work / "drives.jsonl"
    rows = [json.loads(x) for x in log.read_text().splitlines()] if log.is_file() else []
    done = {(r["vehicle"], r["row"], r["seed"]) for r in rows}
    for v in a.vehicles:
        spec = fleet.vehicle(v).spec
        own = adapt_kinofleet(kb, kb.fleet_path, v, pretrained, a.work / f"own-{v}", recipe)
        ref = adapt_to_changed(kb, spec, "payload", st.grip, prof.new.duration_s, data=a.work / f"data-{v}",
                               out=a.work / f"ref-{v}", pretrained=pretrained, recipe=recipe)  # fmt: skip
        change = make_scenario("payload", path, at_s=change_at, mass_kg=sprung_mass(spec), factor=st.grip)
        for seed in a.seeds:
            config = DriveConfig(speed=st.speed, laps=st.laps, mppi=MPPIConfig(samples=st.samples, horizon=st.horizon,
                                                                              seed=seed))  # fmt: skip
            for row in ["static", "reference", *a.variants]:
                if (v, row, seed) in done or (row == "static" and seed != a.seeds[0]):
                    continue
                if row in ("static", "reference"):
                    res = drive(model_predictor(own if row == "static" else ref), spec, path, config, scenario=change)
                else:
                    rec, oc = VARIANTS[row]
                    learner = learner_from_model(own, kb, recipe=rec, seed=seed)
                    with BackgroundUpdates(learner, replace(oc, period_s=st.period), extended=True) as up:
                        res = drive(model_predictor(own), spec, path, config, scenario=change, online=up)
                s = res.summary
                r = {"vehicle": v, "row": row, "seed": seed, "lap2": _lap2(s), "failure": s["failure"],
                     "max_control_ms": s["max_control_ms"]}  # fmt: skip
                rows.append(r)
                with log.open("a") as f:
                    f.write(json.dumps(r) + "\n")
                print(json.dumps(r), flush=True)
    ref = {(r["vehicle"], r["seed"]): r["lap2"] for r in rows if r["row"] == "reference"}
    print(
        "\n| variant | 2nd lap after the payload, m (per vehicle and seed) | failures | median lap | "
        "online / reference (where both finished) | median ratio | worst control step |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for variant in ["static", "reference", *a.variants]:
        mine = [r for r in rows if r["row"] == variant and r["vehicle"] in a.vehicles]
        laps = [r["lap2"] for r in mine]
        done_laps = [x for x in laps if x is not None]
        ratios = [r["lap2"] / ref[(r["vehicle"], r["seed"])] for r in mine
                  if r["lap2"] is not None and ref.get((r["vehicle"], r["seed"]))]  # fmt: skip
        print(
            f"| {variant} | "
            + ", ".join("failed" if x is None else f"{x:.3f}" for x in laps)
            + f" | {len(laps) - len(done_laps)}/{len(laps)} | "
            + (f"{np.median(done_laps):.3f}" if done_laps else "-")
            + " | "
            + ", ".join(f"{x:.2f}" for x in ratios)
            + " | "
            + (f"{np.median(ratios):.2f}" if ratios else "-")
            + f" | {max(r['max_control_ms'] for r in mine):.1f} ms |"
        )


if __name__ == "__main__":
    main()
