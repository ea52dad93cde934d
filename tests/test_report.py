"""Report helpers that need no run: the demo's comparisons (CAR with the best neighbour model, kinofleet's method with all)."""

from __future__ import annotations

import pytest

from kinofleet.experiments.report import best_neighbor_comparison, kinofleet_comparison


def _row(method: str, mse: float) -> dict:
    return {"method": method, "mse": mse}


def test_best_neighbor_comparison_picks_the_lowest_neighbour_error():
    rows = [_row("car", 0.3), _row("neighbor-a", 0.6), _row("neighbor-b", 0.4), _row("scratch", 0.9)]
    cmp = best_neighbor_comparison(rows)
    assert cmp["best_neighbor"]["method"] == "neighbor-b"
    assert cmp["change"] == pytest.approx(1 - 0.3 / 0.4)
    assert cmp["car"]["mse"] == 0.3 and cmp["scratch"]["mse"] == 0.9


def test_best_neighbor_comparison_without_neighbours_or_when_car_is_worse():
    assert best_neighbor_comparison([_row("car", 0.3), _row("scratch", 0.9)])["change"] is None
    worse = best_neighbor_comparison([_row("car", 0.5), _row("neighbor-a", 0.4), _row("scratch", 0.9)])
    assert worse["change"] == pytest.approx(-0.25)


def test_kinofleet_comparison_against_car_the_best_neighbour_and_from_scratch():
    """The demo's closing sentence: kinofleet's method's error relative to each reference in the beyond rows."""
    rows = [_row("kinofleet-3", 0.2), _row("car", 0.4), _row("neighbor-a", 0.5), _row("neighbor-b", 0.8),
            _row("scratch", 0.16)]  # fmt: skip
    cmp = kinofleet_comparison(rows)
    assert cmp["kinofleet"]["mse"] == 0.2 and cmp["best_neighbor"]["method"] == "neighbor-a"
    assert cmp["change"] == pytest.approx({"car": 0.5, "best_neighbor": 0.6, "scratch": -0.25})
    partial = kinofleet_comparison([_row("kinofleet-3", 0.2), _row("scratch", 0.4)])
    assert partial["car"] is None and partial["best_neighbor"] is None
    assert partial["change"] == pytest.approx({"scratch": 0.5})
    assert kinofleet_comparison([_row("car", 0.4), _row("scratch", 0.4)])["change"] == {}
