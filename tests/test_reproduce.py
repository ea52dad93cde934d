"""kinofleet reproduce: profiles, the report's maths and verdicts, caching/resume, the quick profile end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from kinofleet.cli import app
from kinofleet.errors import KinofleetError
from kinofleet.experiments.figures import window_paths
from kinofleet.experiments.profiles import load_profile
from kinofleet.experiments.report import _claim, build_claims, summarize, validate_results
from kinofleet.fleet.evaluate import horizon_positions


def _run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


TINY = """
name: tiny
description: test profile
seeds: {seeds}
fleet: {{vehicles: {fleet}, trajectories: 4, duration_s: 8.0, seed: 0}}
new: {{vehicles: {new}, adapt_trajectories: 2, scratch_trajectories: 4, test_trajectories: 2, duration_s: 8.0, seed: 1}}
knowledge_base: {{encoder: quick, encoder_max_iters: 10, model_steps: 20, seed: 0}}
scratch: {{steps: 20}}
adaptation: {{steps: 10, batch: 32}}
baselines: {{maml: quick, anycar: quick}}
evaluation: {{horizon: 16, stride: 8, min_start: 40}}
tables: {{I: [newa], III: [newa]}}
"""


def _tiny_profile(tmp_path: Path, seeds: int = 1) -> Path:
    (tmp_path / "fleet.yaml").write_text(
        "vehicles:\n  - {name: light, configuration: [0.6, 0.7, 0.8]}\n"
        "  - {name: mid, configuration: [1.5, 0.75, 1.2]}\n  - {name: heavy, configuration: [3.0, 0.8, 1.6]}\n"
    )
    (tmp_path / "new.yaml").write_text("vehicles:\n  - {name: newa, configuration: [2.8, 0.78, 1.5]}\n")
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.format(seeds=seeds, fleet=tmp_path / "fleet.yaml", new=tmp_path / "new.yaml"))
    return path


# --- profiles -------------------------------------------------------------------------------------
def test_builtin_profiles_load_and_cover_every_table():
    for name in ("quick", "paper"):
        p = load_profile(name)
        assert set(p.tables) == {"I", "II", "III", "IV", "beyond"} and p.new_vehicles == ("new1", "new2", "new3")
        assert p.tables["beyond"] == ("new1", "new2", "new3")
        assert p.min_start >= 0 and p.new.adapt_trajectories == 3
    paper = load_profile("paper")
    assert (paper.fleet.trajectories, paper.new.scratch_trajectories, paper.adaptation_steps) == (400, 400, 2000)


def test_a_changed_kinofleet_recipe_re_runs_only_kinofleets_cells(monkeypatch):
    """The cache keys hold what a cell's result depends on: kinofleet's adaptation recipe is one of them."""
    from kinofleet import methods
    from kinofleet.adapt.pretrained_mlp import MethodConfig
    from kinofleet.experiments import cells
    from kinofleet.methods.base import CellInputs

    profile = load_profile("quick")
    ident = {v: {"conditional": {"neighbors": [{"name": "train3"}]}} for v in profile.new_vehicles}
    keys = {k: k for k in ("fleet", "new", "kb", "kb-simple")}

    def plan() -> dict:
        train, adapt = cells.plan_cells(profile, [0], {0: ident}, keys)
        return {c.id: c.key for c in (*train, *adapt)}

    before = plan()
    kf = methods.get("kinofleet")
    assert kf.ADAPTATION["paper"] == MethodConfig()  # the paper size's recipe is `kinofleet adapt`'s default
    monkeypatch.setitem(kf.ADAPTATION, "quick", MethodConfig(steps=7, average=0.9))
    after = plan()
    changed = {i for i in before if before[i] != after[i]}
    assert before.keys() == after.keys() and "kinofleet-3@new1#s0" in changed
    assert all(i.startswith(("kinofleet-3@", "oracle@")) for i in changed)  # the oracle trains with the recipe too
    # and the cell adapts with the recipe of its key
    cell = next(c for c in cells.plan_cells(profile, [0], {0: ident}, keys)[1] if c.id == "kinofleet-3@new1#s0")
    _, settings = kf.cell("new1", cell.params, CellInputs(None, None, Path("kb-simple"), Path("models")))
    assert settings.config == MethodConfig(steps=7, average=0.9)
    assert not settings.force and not settings.strict  # out of distribution it chooses its model, as `adapt` does


def test_the_demos_restriction_plans_only_its_vehicles_cells_and_reuses_a_full_runs():
    """`kinofleet demo`: Table I and kinofleet's beyond row for one vehicle; the cells (and keys) of a full run."""
    from kinofleet.experiments import cells

    profile = load_profile("quick")
    ident = {v: {"conditional": {"neighbors": [{"name": "train3"}]}} for v in profile.new_vehicles}
    keys = {k: k for k in ("fleet", "new", "kb", "kb-simple")}
    demo = profile.restricted({"I": ("new1",), "beyond": ("new1",)}, beyond_methods=("kinofleet",))
    train, adapt = cells.plan_cells(demo, [0], {0: ident}, keys)
    assert {c.id for c in train} == {"kinofleet-pretrain", "scratch@new1#s0"}
    assert {c.id for c in adapt} == {"car@new1#s0", "kinofleet-3@new1#s0", "neighbor-train3@new1"}
    full_train, full_adapt = cells.plan_cells(profile, [0], {0: ident}, keys)
    full = {c.id: c.key for c in (*full_train, *full_adapt)}
    assert all(full[c.id] == c.key for c in (*train, *adapt))  # a demo in a full run's folder runs nothing
    assert demo.to_json()["beyond_methods"] == ["kinofleet"] and "beyond_methods" not in profile.to_json()
    assert demo.restricted(demo.tables, seeds=2).beyond_methods == ("kinofleet",)  # kept by a further restriction
    with pytest.raises(KinofleetError, match="'nope' is not one of kinofleet, car"):
        profile.restricted(profile.tables, beyond_methods=("nope",))


ONLINE = (
    "online: {{vehicle: newa, scenarios: {scenarios}, path: oval, speed: 4.0, size: 3.0, laps: 2, samples: 8, "
    "horizon: 4, seed: 0, change_at: 1.0, period: 2.0}}\n"
)


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (
            lambda t: t.replace(
                "trajectories: 4, duration_s: 8.0, seed: 0", "trajectories: four, duration_s: 8.0, seed: 0"
            ),
            "field 'fleet.trajectories' must be int",
        ),
        (lambda t: t.replace("scratch: {steps: 20}\n", ""), "missing field 'scratch.steps'"),
        (lambda t: t.replace("III: [newa]", "VI: [newa]"), "tables.VI: unknown table"),
        (lambda t: t.replace("{I: [newa]", "{I: []"), "tables.I must be a non-empty list"),
        # a typo is an error, not a silently ignored setting (or a failure after the fleet stages)
        (
            lambda t: t.replace("encoder_max_iters:", "encoder_max_iter:"),
            "unknown field 'knowledge_base.encoder_max_iter'",
        ),
        (
            lambda t: t.replace("trajectories: 4, duration_s", "trajectores: 4, duration_s"),
            "unknown field 'fleet.trajectores'",
        ),
        (lambda t: t.replace("scratch: {", "scrach: {"), "unknown field 'scrach'"),
        (
            lambda t: t.replace("encoder: quick", "encoder: quik"),
            "'knowledge_base.encoder' must be one of quick, paper",
        ),
        (lambda t: t.replace("maml: quick", "maml: fast"), "'baselines.maml' must be one of"),
        (lambda t: t.replace("anycar: quick", "anycar: fast"), "'baselines.anycar' must be one of"),
        # the online section: its vehicle needs kinofleet's beyond cell; scenarios by name
        (lambda t: t + ONLINE.format(scenarios="[payload]"), "online.vehicle 'newa' is not in the beyond table"),
        (lambda t: t + ONLINE.format(scenarios="[flood]"), "online.scenarios must be a non-empty list of payload"),
        (lambda t: t + ONLINE.format(scenarios="[prior]").replace("oval", "slalom"), "'online.path' must be one of"),
    ],
)
def test_bad_profiles_name_the_file_and_field(tmp_path, edit, fragment):
    path = _tiny_profile(tmp_path)
    path.write_text(edit(path.read_text()))
    with pytest.raises(KinofleetError, match=fragment) as e:
        load_profile(path)
    assert str(path) in str(e.value)


def test_unknown_profile_is_a_one_line_error(tmp_path):
    r = _run("reproduce", "--profile", "huge", "--out", tmp_path / "r")
    assert r.exit_code == 2 and "expected quick or paper or physical or a profile YAML file" in r.output
    r = _run("reproduce", "--profile", tmp_path / "nope.yaml", "--out", tmp_path / "r")
    assert r.exit_code == 2 and f"--profile {tmp_path / 'nope.yaml'}: no such file" in r.output
    assert not (tmp_path / "r").exists()


def test_a_folder_holding_another_profiles_run_is_refused(tmp_path):
    """Resuming is for the same profile; another one would silently replace that run's stages."""
    from kinofleet.experiments.reproduce import StageLog

    root = tmp_path / "r"
    root.mkdir()
    StageLog(root, fresh=False, profile="paper").record("fleet", "k1", 1.0, ran=True)
    assert json.loads((root / "stages.json").read_text())["profile"] == "paper"
    StageLog(root, fresh=False, profile="paper")  # the same profile resumes
    with pytest.raises(KinofleetError, match="holds a reproduce run of profile 'paper', not 'quick'; give another"):
        StageLog(root, fresh=False, profile="quick")
    assert StageLog(root, fresh=True, profile="quick").data == {}  # --fresh replaces it


# --- report maths -----------------------------------------------------------------------------------
def _score(mse: float, std: float = 0.1) -> dict:
    return {
        "rollout_mse": mse, "rollout_mse_std": std, "rollout_mse_5d": mse, "horizon_position_error_m": 1.0,
        "horizon_position_error_std_m": 0.5, "windows": 10,
    }  # fmt: skip


def test_summary_averages_seeds_and_reports_their_spread():
    s = summarize([{"score": _score(1.0, 0.2)}, {"score": _score(3.0, 0.4)}])
    assert s["mse"] == pytest.approx(2.0) and s["mse_std"] == pytest.approx(0.3)
    assert s["seed_spread"] == pytest.approx(1.0) and (s["seed_min"], s["seed_max"], s["seeds"]) == (1.0, 3.0, 2)


def _rowlike(label, mse, paper, seeds=1, spread=0.0):
    return {"label": label, "mse": mse, "paper_mse": paper, "seeds": seeds, "seed_spread": spread}


def test_claims_compare_relative_changes_with_the_paper():
    c = _claim("I", "v", "CAR beats N", _rowlike("CAR", 0.5, 0.632), _rowlike("N", 1.0, 1.261))
    assert c["reproduced"] is True
    assert c["ours_relative"] == pytest.approx(-0.5) and c["paper_relative"] == pytest.approx(0.632 / 1.261 - 1)
    c = _claim("I", "v", "CAR beats N", _rowlike("CAR", 1.2, 0.632), _rowlike("N", 1.0, 1.261))
    assert c["reproduced"] is False and c["verdict"].startswith("not reproduced")
    c = _claim("I", "v", "x", _rowlike("A", 0.9, 1, 3, 0.2), _rowlike("B", 1.0, 2, 3, 0.2))
    assert c["reproduced"] and c["within_seed_spread"]
    c = _claim("III", "v", "x", _rowlike("A", 1.0, 1), _rowlike("B", 1.0, 2), untestable="one neighbour")
    assert c["reproduced"] is None and "one neighbour" in c["verdict"]


def test_wd_wl_with_one_neighbour_are_not_testable_and_mn_is():
    def row(method, mse):
        return {"vehicle": "v", "method": method, "label": method, "mse": mse, "paper_mse": None, "seeds": 1,
                "seed_spread": 0.0}  # fmt: skip

    tables = {"III": [row("car", 1.0), row("car-wo-MN", 2.0), row("car-wo-WD", 1.0), row("car-wo-WL", 1.0),
                      row("car-wo-GR", 0.9)]}  # fmt: skip
    cells = {"car@v#s0": {"kind": "car", "seed": 0, "info": {"neighbors": [{"name": "a"}]}}}
    verdicts = {c["claim"]: c["reproduced"] for c in build_claims(tables, cells)}
    assert verdicts == {
        "removing MN makes CAR worse": True, "removing WD makes CAR worse": None,
        "removing WL makes CAR worse": None, "removing GR makes CAR worse": False,
    }  # fmt: skip


def test_window_paths_end_at_the_metric_horizon_position():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5, 16, 6)) * [0.3, 0.05, 0.001, 0.01, 0.01, 0.1]
    p = window_paths(y)
    assert p.shape == (5, 17, 2) and np.allclose(p[:, 0], 0)
    np.testing.assert_allclose(p[:, -1], horizon_positions(y)[:, :2], atol=1e-12)
    # a straight drive along x stays on the x axis; a constant turn bends to the left
    straight = np.zeros((1, 4, 6))
    straight[..., 0] = 1.0
    np.testing.assert_allclose(window_paths(straight)[0, :, 0], [0, 1, 2, 3, 4])
    straight[..., 5] = 0.3
    assert (window_paths(straight)[0, 2:, 1] > 0).all()


def test_schema_validator_rejects_what_it_should():
    schema = {
        "type": "object", "required": ["a", "rows"],
        "properties": {"a": {"type": "integer", "minimum": 1}, "rows": {"type": "array", "items": {
            "type": "object", "required": ["x"], "additionalProperties": False,
            "properties": {"x": {"type": ["number", "null"]}, "k": {"enum": ["I", "II"]}}}}},
    }  # fmt: skip
    assert validate_results({"a": 2, "rows": [{"x": 1.5}, {"x": None, "k": "I"}]}, schema) == []
    errors = validate_results({"a": 0, "rows": [{"x": "1"}, {"y": 1}, {"x": 1, "k": "V"}, {"x": float("nan")}]}, schema)
    assert errors == [
        "results.a: 0 is less than the minimum of 1",
        "results.rows[0].x: expected number or null, got str",
        "results.rows[1]: 'x' is a required property",
        "results.rows[1]: Additional properties are not allowed ('y' was unexpected)",
        "results.rows[2].k: 'V' is not one of ['I', 'II']",
        "results.rows[3].x: not a finite number",
    ]
    assert validate_results({"rows": [], "a": True}, schema) == ["results.a: expected integer, got bool"]
    # the shipped schema: a missing top-level field and a negative MSE, each one line naming the field
    errors = validate_results({"format": "kinofleet-results", "tables": {"I": [{"mse": -1.0}]}})
    assert "results: 'format_version' is a required property" in errors
    assert "results.tables.I[0].mse: -1.0 is less than the minimum of 0" in errors
    assert all("\n" not in e and e.startswith("results") for e in errors)


# --- runs ---------------------------------------------------------------------------------------------
def _numbers(results: dict) -> list[float]:
    return [r[k] for rows in results["tables"].values() for r in rows for k in ("mse", "mse_std", "pos_err_m")]


@pytest.mark.slow
def test_an_interrupted_run_resumes_and_gives_the_same_numbers(tmp_path):
    from kinofleet.experiments.reproduce import reproduce

    profile = load_profile(_tiny_profile(tmp_path))
    whole = reproduce(profile, tmp_path / "whole", workers=1)
    assert validate_results(whole.results) == []
    part = reproduce(profile, tmp_path / "part", workers=1, stop_after="identify")
    assert part.results is None and not (tmp_path / "part" / "results.json").exists()
    assert [t["stage"] for t in part.timing] == ["fleet", "new", "kb", "identify"]
    resumed = reproduce(profile, tmp_path / "part", workers=1)
    status = {t["stage"]: t["status"] for t in resumed.timing}
    assert status == {"fleet": "cached", "new": "cached", "kb": "cached", "identify": "cached", "train": "ran",
                      "adapt": "ran", "report": "ran"}  # fmt: skip
    log = (tmp_path / "part" / "stages.log").read_text()
    assert "fleet: cached" in log and "adapt: ran in" in log
    assert _numbers(resumed.results) == _numbers(whole.results)
    # a finished run re-renders from its cache alone; a changed setting re-runs only what depends on it
    again = reproduce(profile, tmp_path / "part", workers=1)
    assert {t["status"] for t in again.timing if t["stage"] != "report"} == {"cached"} and _numbers(
        again.results
    ) == _numbers(whole.results)
    from dataclasses import replace

    changed = reproduce(replace(profile, adaptation_steps=12), tmp_path / "part", workers=1)
    status = {t["stage"]: t["status"] for t in changed.timing}
    assert status["kb"] == "cached" and status["train"] == "cached" and status["adapt"] == "ran"
    # --fresh ignores the cache
    fresh = reproduce(profile, tmp_path / "part", workers=1, fresh=True)
    assert {t["status"] for t in fresh.timing} == {"ran"} and _numbers(fresh.results) == _numbers(whole.results)


def test_reproduce_refuses_a_folder_that_is_not_a_run(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "precious.txt").write_text("keep")
    r = _run("reproduce", "--profile", _tiny_profile(tmp_path), "--out", out, "--tables", "I")
    assert r.exit_code == 2 and "is not a reproduce results folder" in r.output
    assert (out / "precious.txt").read_text() == "keep" and len(list(out.iterdir())) == 1
    r = _run("reproduce", "--profile", _tiny_profile(tmp_path), "--out", tmp_path / "r2", "--tables", "II,VI")
    assert r.exit_code == 2 and "unknown table 'VI'" in r.output
    # --methods restricts the beyond table's few-shot methods: named ones only, and only with a beyond table
    r = _run("reproduce", "--profile", _tiny_profile(tmp_path), "--out", tmp_path / "r3", "--tables", "I",
             "--methods", "kinofleet")  # fmt: skip
    assert r.exit_code == 2 and "no beyond table" in r.output
    r = _run("reproduce", "--profile", "quick", "--out", tmp_path / "r4", "--methods", "kinofleet,nope")
    assert r.exit_code == 2 and "'nope' is not one of" in r.output
    assert not (tmp_path / "r3").exists() and not (tmp_path / "r4").exists()


def _is_png(path: Path) -> bool:
    import matplotlib.image

    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and matplotlib.image.imread(path).ndim == 3


# The quick profile's shape (its fleets, tables, methods, closed loop) on a smaller budget: fewer and
# shorter trajectories, fewer training steps, one worker (in this process, so the budgets patched
# below reach every cell). The real quick profile runs in ~12 min on 2 cores, too long for the
# suite; benchmarks/compare_results.py compares two real runs (docs/decisions.md, test budget).
SCALED_QUICK = """
name: quick
description: the quick profile's shape on a test budget
seeds: 1
fleet: {vehicles: paper-train, trajectories: 4, duration_s: 10.0, seed: 0}
new: {vehicles: paper-new, adapt_trajectories: 3, scratch_trajectories: 6, test_trajectories: 3, duration_s: 10.0,
      seed: 1}
knowledge_base: {encoder: quick, encoder_max_iters: 30, model_steps: 40, seed: 0}
scratch: {steps: 40}
adaptation: {steps: 30, batch: 64}
baselines: {maml: quick, anycar: quick}
evaluation: {horizon: 16, stride: 8, min_start: 60}
tables: {I: [new1, new2, new3], II: [new2], III: [new2], IV: [new2], beyond: [new1, new2, new3]}
closed_loop: {vehicles: [new2], paths: [figure8], speed: 5.0, size: 6.0, samples: 64, horizon: 16, seed: 0,
              max_time_s: 4.0, risk: 1.0}
online: {vehicle: new3, scenarios: [payload, prior], path: oval, speed: 4.0, size: 3.0, laps: 2, samples: 32,
         horizon: 8, seed: 0, change_at: 1.0, period: 3.0}
"""


@pytest.fixture
def scaled_quick(tmp_path, monkeypatch):
    """``load_profile("quick")`` gives :data:`SCALED_QUICK`, and the named budgets it uses shrink."""
    from conftest import small_baseline_budgets, small_kinofleet_budget
    from kinofleet.experiments import profiles

    path = tmp_path / "scaled-quick.yaml"
    path.write_text(SCALED_QUICK)
    real = profiles.load_profile
    monkeypatch.setattr(profiles, "load_profile", lambda name: real(path if str(name) == "quick" else name))
    small_kinofleet_budget(monkeypatch)
    small_baseline_budgets(monkeypatch)
    return path


@pytest.mark.slow
def test_quick_profile_end_to_end_then_the_demo(tmp_path, scaled_quick):
    out = tmp_path / "quick"
    r = _run("reproduce", "--profile", "quick", "--out", out, "--workers", 1)
    assert r.exit_code == 0, r.output
    results = json.loads((out / "results.json").read_text())
    assert validate_results(results) == []
    t = results["tables"]
    methods = {k: [row["method"] for row in rows] for k, rows in t.items()}
    assert set(methods) == {"I", "II", "III", "IV", "beyond"}
    for v in ("new1", "new2", "new3"):  # beyond the paper: every few-shot method, best neighbour, From Scratch
        rows = [row["method"] for row in t["beyond"] if row["vehicle"] == v]
        assert rows[:5] == ["kinofleet-3", "car", "anycar-3", "maml-3", "bicycle-3"] and rows[-2:] == [
            "scratch",
            "oracle",
        ]
        assert len(rows) == 8 and rows[5].startswith("neighbor-")
    assert methods["II"] == ["car", "maml-3", "maml-400", "anycar-3", "anycar-400"]
    assert methods["III"] == ["car", "car-wo-MN", "car-wo-WD", "car-wo-WL", "car-wo-GR"]
    assert methods["IV"] == ["car", "car-unconditional", "car-simple"]
    assert {row["vehicle"] for row in t["I"]} == {"new1", "new2", "new3"}
    for v in ("new1", "new2", "new3"):
        rows = [row["method"] for row in t["I"] if row["vehicle"] == v]
        assert rows[0] == "car" and rows[-1] == "scratch" and any(m.startswith("neighbor-") for m in rows)
    assert all(np.isfinite(x) and x >= 0 for x in _numbers(results))
    assert results["claims"] and all(c["verdict"] for c in results["claims"])
    # kinofleet's models carry a predictive spread, scored on the test trajectories, and drive with risk too
    assert {r["vehicle"] for r in results["spread"]} == {"new1", "new2", "new3"}
    assert all(0 <= r["coverage_90"] <= 1 and r["members"] == 3 for r in results["spread"])
    drives = {r["method"] for r in results["closed_loop"]["rows"]}
    assert {"kinofleet-3", "kinofleet-3+risk"} <= drives
    # the online section: each scenario's static, online and reference drives, and the targets
    on = results["online"]
    assert [(r["scenario"], r["row"]) for r in on["rows"]] == [
        (s, r) for s in ("payload", "prior") for r in ("static", "online", "reference")
    ]
    assert all(r["updates"] >= 1 for r in on["rows"] if r["row"] == "online")
    assert (out / "stages" / "online" / "reference-payload" / "config.json").is_file()
    assert len(on["targets"]) == 5 and all("holds" in t for t in on["targets"])
    md = (out / "results.md").read_text()
    for title in (
        "Table I",
        "Table II",
        "Table III",
        "Table IV",
        "Beyond the paper",
        "Targets of kinofleet",
        "Where the time went",
        "Predictive spread",
        "Estimated vs measured",
        "Online adaptation",
    ):
        assert title in md
    assert all(f"{v}: kinofleet / the oracle = " in md for v in ("new1", "new2", "new3"))  # read against the limit
    figures = [out / f for f in results["figures"]]
    assert {f.name for f in figures} >= {"latent-new1.png", "rollouts-new1.png", "table3-ablations.png"}
    assert all(_is_png(f) for f in figures)
    # the demo on the same folder reuses every stage and only re-renders its report
    r = _run("demo", "--out", out, "--workers", 1)
    assert r.exit_code == 0, r.output
    assert "mobility neighbours" in r.stdout and "From Scratch" in r.stdout
    # kinofleet's own method beside CAR, the best neighbour and From Scratch, and the closing comparison
    assert "kinofleet (3 traj.)" in r.stdout and "CAR, the paper's method" in r.stdout and "Best neighbour" in r.stdout
    assert "kinofleet's own method (the default of `kinofleet adapt`)" in " ".join(r.stdout.split())
    demo = json.loads((out / "results.json").read_text())
    assert [row["method"] for row in demo["tables"]["beyond"]][0] == "kinofleet-3"
    assert demo["tables"]["beyond"][-1]["method"] == "scratch" and set(demo["tables"]) == {"I", "beyond"}
    stages = [line for line in (out / "stages.log").read_text().splitlines() if "T" in line]
    assert any("fleet: cached" in line for line in stages[-8:])
    assert all("cached" in line for line in stages[-8:] if " train:" in line or " adapt:" in line)
