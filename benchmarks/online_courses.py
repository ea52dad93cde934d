"""Where does a change of the vehicle matter in closed loop? (issue 24; docs/decisions.md "Online adaptation")

For one new vehicle of a finished ``kinofleet reproduce`` folder, its kinofleet model (3
trajectories, seed 0) drives the changed vehicle — a payload of its sprung mass loaded at 0 s, or
``--grip`` × the tires' friction on the whole course — against a reference adapted with
kinofleet's method on 3 trajectories of the changed vehicle (configuration unknown), on each
course of ``--courses`` (``PATH:SPEED:SIZE``), ``--laps`` laps, MPPI ``--samples``. Prints the
mean |cross-track| per lap of both and their ratio on the last lap.

Usage::

    kinofleet reproduce --profile quick --out q
    OMP_NUM_THREADS=1 python -m benchmarks.online_courses q --vehicle new3 --courses figure8:5:6,oval:6:6
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from kinofleet.control.drive import DriveConfig, drive
from kinofleet.control.mppi import MPPIConfig
from kinofleet.control.paths import make_path
from kinofleet.control.scenarios import PAYLOAD_OFFSET
from kinofleet.data.dataset import FleetDataset
from kinofleet.experiments.online import adapt_to_changed, model_predictor, sprung_mass
from kinofleet.fleet.knowledge_base import KnowledgeBase
from kinofleet.sim.scenarios import GripPatch, Payload, Scenario


def reference(q: Path, kb, spec, kind: str, grip: float, work: Path) -> Path:
    """kinofleet's method on 3 trajectories of the changed vehicle (the quick recipe)."""
    from kinofleet.methods.kinofleet import ADAPTATION

    return adapt_to_changed(kb, spec, kind, grip, 20.0, data=work / f"data-{kind}", out=work / f"reference-{kind}",
                            pretrained=q / "models/kinofleet-pretrain", recipe=ADAPTATION["quick"].to_json())  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reproduce", type=Path, help="a finished kinofleet reproduce folder (quick profile)")
    ap.add_argument("--vehicle", default="new3")
    ap.add_argument("--courses", default="figure8:5:6,oval:6:6", help="PATH:SPEED:SIZE, comma-separated")
    ap.add_argument("--kinds", default="payload,low-grip")
    ap.add_argument("--grip", type=float, default=0.5)
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0, help="controller seed")
    a = ap.parse_args()
    q = a.reproduce
    kb = KnowledgeBase.open(q / "stages/kb")
    spec = FleetDataset.open(q / "stages/new").vehicle(a.vehicle).spec
    static = model_predictor(q / "models" / f"kinofleet-3_at_{a.vehicle}_s0")
    kinds = a.kinds.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        refs = {k: model_predictor(reference(q, kb, spec, k, a.grip, Path(tmp))) for k in kinds}
        print("| course | change | static, laps (m) | reference, laps (m) | static / reference, last lap |")
        print("| --- | --- | --- | --- | --- |")
        for course in a.courses.split(","):
            name, speed, size = course.split(":")
            path = make_path(name, size=float(size))
            dc = DriveConfig(
                speed=float(speed), laps=a.laps, mppi=MPPIConfig(samples=a.samples, horizon=16, seed=a.seed)
            )
            for k in kinds:
                scen = (Scenario(k, payload=Payload(0.0, sprung_mass(spec), PAYLOAD_OFFSET)) if k == "payload"
                        else Scenario(k, patches=(GripPatch(((0.0, 0.0),), 1000.0, a.grip),)))  # fmt: skip
                laps = {}
                for who, pred in (("static", static), ("reference", refs[k])):
                    s = drive(pred, spec, path, dc, scenario=scen).summary
                    laps[who] = ([x["mean_abs_cross_track_m"] for x in s["laps"]], s["failure"])
                cells = {w: ", ".join(f"{x:.3f}" for x in v) + (f" ({f})" if f else "") for w, (v, f) in laps.items()}
                ok = all(laps[w][0] and laps[w][1] is None for w in laps)
                ratio = f"{laps['static'][0][-1] / laps['reference'][0][-1]:.1f}" if ok else "–"
                print(f"| {name}, size {size}, {speed} m/s | {k} | {cells['static']} | {cells['reference']} | {ratio} |",
                      flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
