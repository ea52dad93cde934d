"""The closed-loop section of ``kinofleet reproduce`` (kinofleet.experiments.closed_loop): the profile's
``closed_loop`` settings, the models that drive, the results.md section, and a tiny run end to end (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kinofleet.errors import KinofleetError
from kinofleet.experiments.closed_loop import closed_loop_models, render_closed_loop
from kinofleet.experiments.profiles import load_profile
from kinofleet.experiments.report import validate_results
from test_reproduce import TINY as REPRODUCE_TINY

# the reproduce tests' tiny profile, one table, plus a closed-loop section (docs/reproduce.md)
TINY = (
    REPRODUCE_TINY.replace("seeds: {seeds}", "seeds: 1").replace(
        "tables: {{I: [newa], III: [newa]}}", "tables: {{I: [newa]}}"
    )
    + """closed_loop: {{vehicles: [newa], paths: [oval, slalom], speed: 4.0, size: 6.0, samples: 32, horizon: 8, seed: 0,
              max_time_s: 2.0}}
"""
)
assert "tables: {{I: [newa]}}" in TINY


def _profile(tmp_path: Path, text: str = TINY) -> Path:
    (tmp_path / "fleet.yaml").write_text(
        "vehicles:\n  - {name: light, configuration: [0.6, 0.7, 0.8]}\n"
        "  - {name: heavy, configuration: [3.0, 0.8, 1.6]}\n"
    )
    (tmp_path / "new.yaml").write_text("vehicles:\n  - {name: newa, configuration: [2.8, 0.78, 1.5]}\n")
    path = tmp_path / "tiny.yaml"
    path.write_text(text.format(fleet=tmp_path / "fleet.yaml", new=tmp_path / "new.yaml"))
    return path


def test_profile_reads_the_closed_loop_section(tmp_path):
    p = load_profile(_profile(tmp_path))
    cl = p.closed_loop
    assert cl.vehicles == ("newa",) and cl.paths == ("oval", "slalom") and (cl.samples, cl.max_time_s) == (32, 2.0)
    assert p.to_json()["closed_loop"]["paths"] == ["oval", "slalom"]
    assert p.restricted({"I": ("newa",)}).closed_loop == cl
    assert p.restricted({"I": ("other",)}).closed_loop is None  # its vehicle is no longer covered
    without = TINY[: TINY.index("closed_loop:")]
    assert "closed_loop" not in load_profile(_profile(tmp_path, without)).to_json()  # profiles without it: unchanged
    assert load_profile("quick").closed_loop.vehicles == ("new2",) and len(load_profile("paper").closed_loop.paths) == 3


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (lambda t: t.replace("[oval, slalom]", "[oval, spiral]"), "closed_loop.paths: 'spiral' is not one of"),
        (lambda t: t.replace("vehicles: [newa], paths", "vehicles: [newb], paths"), "'newb' is in no table"),
        (lambda t: t.replace("samples: 32", "samples: 0"), "'closed_loop.samples' must be >= 1"),
        (lambda t: t.replace("seed: 0,\n", "sed: 0,\n"), "unknown field 'closed_loop.sed'"),
    ],
)
def test_bad_closed_loop_sections_name_the_field(tmp_path, edit, fragment):
    with pytest.raises(KinofleetError, match=fragment):
        load_profile(_profile(tmp_path, edit(TINY)))


def test_the_models_that_drive_and_the_table():
    score = lambda m: {"score": {"rollout_mse": m}}  # noqa: E731
    cells = {
        "car@v#s0": {"model": "m/car", **score(1.0)},
        "car@v#s1": {"model": "m/car1", **score(1.0)},
        "scratch@v#s0": {"model": "m/scratch", **score(0.5)},
        "neighbor-a@v": {"model": "kb/a", **score(2.0)},
        "neighbor-b@v": {"model": "kb/b", **score(1.5)},
        "neighbor-c@w": {"model": "kb/c", **score(0.1)},
    }
    got = [(m, label, str(p)) for m, label, p in closed_loop_models(cells, "v")]
    assert got == [("car", "CAR", "m/car"), ("neighbor-b", "Best neighbour (b)", "kb/b"),
                   ("scratch", "From Scratch", "m/scratch")]  # fmt: skip
    doc = {
        "settings": {"samples": 8, "horizon": 4, "seed": 0, "speed": 4.0, "size": 6.0},
        "rows": [{"vehicle": "v", "label": "CAR", "path": "oval", "mean_abs_cross_track_m": 0.1234,
                  "max_abs_cross_track_m": 0.5, "lap_time_s": None, "failure": "timeout"}],
    }  # fmt: skip
    text = "\n".join(render_closed_loop(doc))
    assert "| v | CAR | oval | 0.123 | 0.500 | – | timeout |" in text and "8 samples × 4 steps" in text


@pytest.mark.slow
def test_reproduce_runs_the_closed_loop_stage_and_reports_it(tmp_path):
    from kinofleet.experiments.reproduce import reproduce

    profile = load_profile(_profile(tmp_path))
    run = reproduce(profile, tmp_path / "r", workers=1)
    assert validate_results(run.results) == []
    rows = run.results["closed_loop"]["rows"]
    methods = {r["method"] for r in rows}
    assert {"car", "scratch"} <= methods and any(m.startswith("neighbor-") for m in methods)
    assert {r["path"] for r in rows} == {"oval", "slalom"} and all(r["steps"] >= 2 for r in rows)
    assert all((tmp_path / "r" / r["log"]).is_file() for r in rows)
    assert "figures/closed-loop-newa.png" in run.results["figures"]
    md = run.results_md.read_text()
    assert "## Closed loop: the models driving the new vehicles" in md and "| newa | CAR | oval |" in md
    again = reproduce(profile, tmp_path / "r", workers=1)
    assert {t["stage"]: t["status"] for t in again.timing}["closed-loop"] == "cached"
    assert json.loads((tmp_path / "r" / "results.json").read_text())["closed_loop"]["rows"] == rows
