"""benchmarks/compare_results.py: the check that a change leaves reproduce's numbers unchanged."""

from __future__ import annotations

from benchmarks.compare_results import compare

DOC = {
    "created": "2026-01-01",
    "tables": {"I": [{"mse": 0.5, "seeds": 1, "label": "CAR"}]},
    "cells": {"car@new1#s0": {"score": {"rollout_mse": 0.5}, "wall_s": 3.0, "model": "/tmp/a"}},
}


def _with(**changes) -> dict:
    doc = {"created": "2026-02-02", "tables": {"I": [{"mse": 0.5, "seeds": 1, "label": "CAR"}]},
           "cells": {"car@new1#s0": {"score": {"rollout_mse": 0.5}, "wall_s": 9.0, "model": "/tmp/b"}}}  # fmt: skip
    for key, value in changes.items():
        doc[key] = value
    return doc


def test_equal_runs_differ_only_in_skipped_fields():
    n, diffs, worst = compare(DOC, _with(), 1e-6)
    assert (n, diffs, worst) == (3, [], 0.0)  # mse, seeds, rollout_mse; times, dates and paths skipped


def test_a_moved_number_a_new_table_and_a_changed_label_are_reported():
    moved = _with(tables={"I": [{"mse": 0.5 * (1 + 1e-4), "seeds": 1, "label": "CAR"}]})
    n, diffs, worst = compare(DOC, moved, 1e-6)
    assert len(diffs) == 1 and diffs[0].startswith("/tables/I[0]/mse") and 9e-5 < worst < 1.1e-4
    assert compare(DOC, moved, 1e-3)[1] == []  # within a looser tolerance
    extra = _with(tables={"I": DOC["tables"]["I"], "beyond": [{"mse": 1.0}]})
    assert compare(DOC, extra, 1e-6)[1] == ["/tables/beyond: missing in the first"]
    assert compare(DOC, extra, 1e-6, common=True)[1] == []
    relabelled = _with(tables={"I": [{"mse": 0.5, "seeds": 1, "label": "CAR w/o GR"}]})
    assert len(compare(DOC, relabelled, 1e-6)[1]) == 1
