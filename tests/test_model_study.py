"""The model study harness (benchmarks/model_study.py): its grid, and the tiny profile end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import model_study as ms


def test_plan_covers_every_class_and_case_few_shot_first():
    p = ms.PROFILES["quick"]
    cells = ms.plan(p, ms.CLASSES)
    per_vehicle = [c for c in ms.CLASSES if not c.fleet_wide]
    fleet_wide = [c for c in ms.CLASSES if c.fleet_wide]
    n_cases = len(p.new) * len(p.amounts) + len(p.lovo)
    assert len(cells) == len(ms.CLASSES) * n_cases + len(fleet_wide) * (len(p.new) + len(p.lovo))
    assert len(set((c.name, case) for c, case in cells)) == len(cells)
    assert all(case.n > 0 for c, case in cells if c in per_vehicle)  # N = 0 only for pre-trained models
    ns = [case.n for _, case in cells]
    assert ns == sorted(ns, key=[0, 3, 40, 10].index)  # few-shot cells first, then the largest N


def test_cases_use_disjoint_data_and_test_trajectories_and_one_split_for_all_classes():
    p = ms.PROFILES["quick"]

    class _Fleet:
        def vehicle(self, name):
            return type("E", (), {"trajectories": 10})()

    data = ms.Data(p, _Fleet(), None)  # type: ignore[arg-type]
    d, t = ms._data_indices(data, ms.Case("train8", True, 3))
    assert d == [0, 1, 2] and t == [6, 7, 8, 9]
    d, t = ms._data_indices(data, ms.Case("new2", False, 10))
    assert d == list(range(10)) and t == list(range(40, 48))
    tr, val = ms._split(d, ms.Case("new2", False, 10), seed=0)
    assert sorted(tr + val) == d and len(val) == 1 and not set(tr) & set(val)
    assert (tr, val) == ms._split(d, ms.Case("new2", False, 10), seed=0)


@pytest.mark.slow
def test_tiny_study_runs_end_to_end_and_reuses_its_cells(tmp_path, monkeypatch):
    out = tmp_path / "study"
    p = ms.PROFILES["tiny"]
    assert ms.main(["--profile", "tiny", "--seeds", "0", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    cells = res["cells"]
    assert len(cells) == len(ms.plan(p, ms.CLASSES))
    assert {c["class"] for c in cells} == {c.name for c in ms.CLASSES}
    for c in cells:
        assert np.isfinite(c["score"]["rollout_mse"]) and c["score"]["horizon"] == 16
    # every class is scored on the same windows of a case
    for key in {(c["vehicle"], c["lovo"]) for c in cells}:
        assert len({c["score"]["windows"] for c in cells if (c["vehicle"], c["lovo"]) == key}) == 1
    md = (out / "results.md").read_text()
    assert "python -m benchmarks.model_study --profile tiny" in md and "| AnyCar (reference) + fine-tune |" in md
    assert (out / "model-study.png").stat().st_size > 10_000
    assert (out / "data" / "fleet" / "fleet.json").is_file() and (out / "data" / "new" / "fleet.json").is_file()

    def boom(*a, **k):
        raise AssertionError("a cached cell was run again")

    monkeypatch.setattr(ms, "run_cell", boom)
    monkeypatch.setattr(ms, "simulate_fleet", boom)
    assert ms.main(["--profile", "tiny", "--seeds", "0", "--out", str(out)]) == 0
    assert json.loads((out / "results.json").read_text())["cells"] == cells
    # the report alone, from the cells of one trajectory count: the others are shown missing
    for f in (out / "cells").glob("*-n2-*.json"):
        f.unlink()
    assert ms.main(["--profile", "tiny", "--seeds", "0", "--out", str(out), "--report-only"]) == 0
    n_missing = sum(c["n"] == 2 for c in cells)
    assert f"{n_missing} of {len(cells)} cells were not run" in (out / "results.md").read_text()
