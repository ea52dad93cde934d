"""Report helpers that need no run: the demo's comparison of CAR with the best neighbour model."""

from __future__ import annotations

import pytest

from kinofleet.experiments.report import best_neighbor_comparison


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
