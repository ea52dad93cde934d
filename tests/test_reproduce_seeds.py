"""Seeds over the whole pipeline (issue 23, item 4): each seed its own encoder, fleet models and
pretrainings; the report counts neighbour sets and, per claim, the seeds it holds on."""

from __future__ import annotations

import json

import pytest
from safetensors.numpy import load_file

from kinofleet.experiments import cells
from kinofleet.experiments.profiles import load_profile
from kinofleet.experiments.report import validate_results
from kinofleet.experiments.seeds import claims_over_seeds, merged_identification, neighbour_sets
from test_reproduce import _tiny_profile


def _ident(*sets, ood=()):
    """An identification of one vehicle ``v`` per seed: ``sets[s]`` its neighbours (name, distance)."""
    return {
        s: {"v": {"conditional": {"neighbors": [{"name": n, "distance": d, "weight": 1 / len(names)}
                                                for n, d in names],
                                  "out_of_distribution": s in ood}}}
        for s, names in enumerate(sets)
    }  # fmt: skip


def test_each_seed_plans_its_own_pretrainings_and_neighbours_and_seed_0_is_a_one_seed_run():
    profile = load_profile("quick")
    one = {v: {"conditional": {"neighbors": [{"name": "train3"}]}} for v in profile.new_vehicles}
    other = {v: {"conditional": {"neighbors": [{"name": "train8"}, {"name": "train1"}]}} for v in profile.new_vehicles}
    keys = {"fleet": "F", "new": "N", "kb": "K0", "kb-simple": "S0", "kb_s1": "K1", "kb-simple_s1": "S1"}
    single = {c.id: c for c in sum(cells.plan_cells(profile, [0], {0: one}, keys), [])}
    both = {c.id: c for c in sum(cells.plan_cells(profile, [0, 1], {0: one, 1: other}, keys), [])}
    assert all(both[i].key == c.key for i, c in single.items())  # seed 0: the ids and keys of a one-seed run
    extra = {i: c for i, c in both.items() if i not in single}
    # seed 1's own pretrainings, drawn with the knowledge-base seed + 1, from its own knowledge base
    for method in ("anycar", "maml", "kinofleet"):
        c = extra[f"{method}-pretrain#s1"]
        assert c.seed == profile.kb_seed + 1 and c.params["pipeline"] == 1 and c.folder == f"{method}-pretrain_s1"
    assert extra["kinofleet-pretrain#s1"].params["upstream"] == {"kb": "K1"}
    # its neighbour cells follow its own identification, and every seed-1 cell depends on its knowledge base
    assert {i for i in extra if i.startswith("neighbor-")} == {
        f"neighbor-{n}@{v}#s1" for n in ("train8", "train1") for v in profile.new_vehicles
    }
    for c in extra.values():
        if c.vehicle is not None:
            assert c.params["pipeline"] == 1 and c.params["upstream"]["kb"] == "K1" and c.seed == 1
    assert extra["car-simple@new2#s1"].params["upstream"]["kb-simple"] == "S1"
    assert extra["anycar-3@new1#s1"].params["pretrain"] == extra["anycar-pretrain#s1"].key
    assert extra["kinofleet-3@new1#s1"].params["pretrain"] == extra["kinofleet-pretrain#s1"].key
    assert cells.pipeline_suffix(0) == "" and cells.pipeline_suffix(2) == "_s2"


def test_neighbour_sets_are_counted_and_merged_over_seeds():
    ident = _ident([("a", 0.1)], [("b", 0.3), ("a", 0.2)], [("a", 0.3)], ood=(1,))
    rows = neighbour_sets(ident)
    assert [(r["neighbours"], r["seeds"], r["count"], r["of"], r["out_of_distribution"]) for r in rows] == [
        (["a"], [0, 2], 2, 3, []),
        (["a", "b"], [1], 1, 3, [1]),
    ]
    merged = merged_identification(ident)["v"]["conditional"]["neighbors"]
    assert [(n["name"], n["seeds"]) for n in merged] == [("a", [0, 1, 2]), ("b", [1])]
    assert merged[0]["distance"] == pytest.approx(0.2) and merged[1]["distance"] == pytest.approx(0.3)


def test_each_claim_counts_the_seeds_it_holds_on():
    def claim(ok, rel, text="CAR beats X"):
        return {"table": "I", "vehicle": "v", "claim": text, "reproduced": ok, "ours_relative": rel,
                "verdict": "reproduced" if ok else "not reproduced"}  # fmt: skip

    means = [claim(True, -0.1), claim(None, None, "removing WD makes CAR worse")]
    per_seed = {0: [claim(True, -0.3), claim(None, None, "removing WD makes CAR worse")],
                1: [claim(False, 0.2), claim(True, -0.1, "removing WD makes CAR worse")],
                2: [claim(True, -0.05)]}  # fmt: skip
    out = claims_over_seeds(means, per_seed)
    assert (out[0]["seeds_holding"], out[0]["seeds_testable"]) == (2, 3)
    assert out[0]["ours_relative_range"] == [-0.3, 0.2]
    assert out[0]["verdict"] == "reproduced; holds on 2 of 3 seeds (ours -30.0 % to +20.0 %)"
    # testable on one seed only (seed 1 had two neighbours), absent on seed 2
    assert (out[1]["seeds_holding"], out[1]["seeds_testable"]) == (1, 1) and out[1]["reproduced"] is None
    assert claims_over_seeds(means, {}) is means  # one seed: unchanged


@pytest.mark.slow
def test_two_seeds_train_two_encoders_and_the_report_counts_over_them(tmp_path):
    from kinofleet.experiments.reproduce import reproduce

    profile = load_profile(_tiny_profile(tmp_path, seeds=2))
    run = reproduce(profile, tmp_path / "r", workers=1, tables=["I"])
    st = tmp_path / "r" / "stages"
    assert validate_results(run.results) == []
    w0 = load_file(st / "kb" / "encoder" / "model.safetensors")
    w1 = load_file(st / "kb_s1" / "encoder" / "model.safetensors")
    assert w0.keys() == w1.keys() and any((w0[k] != w1[k]).any() for k in w0)  # another draw of the encoder
    assert (st / "identify_s1.json").is_file()
    stages = [t["stage"] for t in run.timing]
    assert stages[:6] == ["fleet", "new", "kb", "kb_s1", "identify", "identify_s1"]
    res = run.results
    sets = [r for r in res["neighbour_sets"] if r["vehicle"] == "newa"]
    assert sum(r["count"] for r in sets) == 2 and all(r["of"] == 2 for r in sets)
    ident1 = json.loads((st / "identify_s1.json").read_text())
    for n in ident1["newa"]["conditional"]["neighbors"]:  # seed 1's neighbours scored with seed 1's models
        c = res["cells"][f"neighbor-{n['name']}@newa#s1"]
        assert c["seed"] == 1 and c["model"].startswith(str(st / "kb_s1"))
    car = next(r for r in res["tables"]["I"] if r["method"] == "car")
    assert car["seeds"] == 2
    assert all(c["seeds_testable"] <= 2 for c in res["claims"]) and len(res["claims_per_seed"]) == 2
    md = (tmp_path / "r" / "results.md").read_text()
    assert "## Mobility neighbours over seeds" in md and "of 2 seeds" in md
    # the command re-renders the cached run and gives each seed's own count beside the means'
    from test_reproduce import _run

    r = _run("reproduce", "--profile", _tiny_profile(tmp_path, seeds=2), "--out", tmp_path / "r", "--tables", "I",
             "--workers", 1)  # fmt: skip
    counts = ", ".join(f"{c['reproduced']} of {c['testable']}" for c in res["claims_per_seed"])
    assert r.exit_code == 0 and f"(per seed {counts})" in " ".join(r.output.split()), r.output


def test_the_best_neighbour_is_each_seeds_own_best():
    """beyond's best-neighbour row: per seed the best of that seed's neighbours, then the mean over seeds."""
    from dataclasses import replace

    from kinofleet.experiments.report import _beyond_rows

    def cell(name, seed, mse):
        score = {"rollout_mse": mse, "rollout_mse_std": 0.1, "rollout_mse_5d": mse, "horizon_position_error_m": 0.2,
                 "horizon_position_error_std_m": 0.1, "windows": 5}  # fmt: skip
        cid = f"neighbor-{name}@v" + ("" if seed == 0 else f"#s{seed}")
        return cid, {"kind": "neighbor", "vehicle": "v", "seed": seed, "score": score}

    cells = dict([cell("a", 0, 1.0), cell("b", 0, 2.0), cell("a", 1, 3.0), cell("c", 1, 0.5)])
    cells["scratch@v#s0"] = {**cell("x", 0, 4.0)[1], "kind": "scratch"}  # the row beyond always has
    ident = merged_identification(_ident([("a", 0.1), ("b", 0.2)], [("a", 0.1), ("c", 0.3)]))
    profile = replace(load_profile("quick"), tables={"beyond": ("v",)})
    row = next(r for r in _beyond_rows(profile, cells, ident) if r["method"].startswith("neighbor-"))
    assert row["method"] == "neighbor-best" and row["label"] == "Best neighbour (a/c), untouched"
    assert row["mse"] == pytest.approx(0.75) and row["seeds"] == 2  # seed 0's a (1.0), seed 1's c (0.5)
