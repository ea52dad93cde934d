"""Mobility-neighbour identification against hand-computed references (paper §III-C, docs/protocol.md §5)."""

import numpy as np
import pytest

from kinofleet.errors import KinofleetError
from kinofleet.fleet.neighbors import (
    LatentSpace,
    adaptive_threshold,
    cosine_distance_matrix,
    inverse_square_weights,
    pca_fit,
    select_cumulative,
)


def test_pca_keeps_fewest_components_for_90_percent():
    # points on the axes with variances 10, 5, 1, 0.1 (exactly, by construction)
    var = np.array([10.0, 5.0, 1.0, 0.1])
    x = np.concatenate([np.diag(np.sqrt(2 * var)), -np.diag(np.sqrt(2 * var))])  # mean 0, var_i * 8 / 8
    x = x * np.sqrt(len(x) / 2)
    mean, comps, ratio = pca_fit(x)
    assert np.allclose(ratio, var / var.sum())
    assert len(comps) == 2  # 10/16.1 = 0.62 < 0.9 <= 15/16.1 = 0.93
    assert np.allclose(np.abs(comps), np.eye(4)[:2])
    _, comps3, _ = pca_fit(x, variance=0.95)
    assert len(comps3) == 3
    _, comps_exact, _ = pca_fit(np.array([[0.0, 0], [2, 0], [0, 2], [2, 2]]), variance=0.5)
    assert len(comps_exact) == 1  # exactly 50 % with one component is enough: ">= 90 %", not ">"
    # uncentred: the first component is the common direction of the rows
    mean0, comps0, ratio0 = pca_fit(np.array([[10.0, 1.0], [10.0, -1.0]]), center=False)
    assert np.allclose(mean0, 0) and np.allclose(np.abs(comps0[0]), [1, 0])
    assert ratio0[0] == pytest.approx(100 / 101)


def test_threshold_reference():
    c = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # distances d12 = 1, d13 = 2, d23 = 1
    eps, d = adaptive_threshold(c)
    mean, std = 4 / 3, np.sqrt(2 / 9)
    assert eps == pytest.approx(mean + 2 * std)
    assert d[0, 2] == pytest.approx(2.0) and d[0, 1] == pytest.approx(1.0)
    with pytest.raises(KinofleetError, match="at least two training vehicles"):
        adaptive_threshold(c[:1])


def test_inverse_square_weights_and_cumulative_rule():
    w = inverse_square_weights(np.array([0.1, 0.2, 0.4]))  # 100, 25, 6.25
    assert np.allclose(w, np.array([100, 25, 6.25]) / 131.25)
    keep = select_cumulative(w)  # 0.762 < 0.9 <= 0.762 + 0.190
    assert list(keep) == [0, 1]
    assert list(select_cumulative(np.array([0.05, 0.9, 0.05]))) == [1]  # reaching 0.9 exactly suffices
    # a neighbour at zero distance takes all the weight; two share it
    assert np.allclose(inverse_square_weights(np.array([0.0, 0.3])), [1.0, 0.0])
    assert np.allclose(inverse_square_weights(np.array([0.0, 0.3, 0.0])), [0.5, 0.0, 0.5])
    assert np.allclose(inverse_square_weights(np.array([0.7])), [1.0])


def _space():
    # three well-separated vehicles in 3-D (orthogonal directions), a few trajectories each
    rng = np.random.default_rng(0)
    centres = {"a": [5.0, 0, 0], "b": [0, 5.0, 0], "c": [0, 0, 5.0]}
    emb = [np.asarray(c) + rng.normal(0, 0.3, (6, 3)) for c in centres.values()]
    return LatentSpace.fit(list(centres), emb), emb


def test_identify_selects_renormalised_neighbours():
    space, emb = _space()
    res = space.identify(emb[0][:3] + 0.01)  # a new vehicle that drives like "a"
    assert not res.out_of_distribution
    assert res.neighbors[0].name == "a"
    assert sum(n.weight for n in res.neighbors) == pytest.approx(1.0)
    assert all(n.distance <= res.threshold for n in res.candidates)
    d = np.array([res.distances[n] for n in space.names])
    ref = cosine_distance_matrix(space.project(emb[0][:3].mean(0, keepdims=True) + 0.01), space.centroids)[0]
    assert np.allclose(d, ref)


def test_identify_single_neighbour_and_out_of_distribution():
    space, emb = _space()
    res = space.identify(emb[1])
    assert [n.name for n in res.neighbors] == ["b"] and res.neighbors[0].weight == pytest.approx(1.0)
    # centroids pairwise ~orthogonal: eps ~ 1; a vehicle pointing away from all of them is beyond it
    assert res.threshold == pytest.approx(1.0, abs=0.1)
    res = space.identify(np.array([[-5.0, -5.0, -5.0]]))
    assert res.out_of_distribution and res.neighbors == []
    assert min(res.distances.values()) > res.threshold
    assert min(res.distances.values()) == pytest.approx(1 + 1 / np.sqrt(3), abs=0.05)


def test_latent_space_json_round_trip():
    space, emb = _space()
    back = LatentSpace.from_json(space.to_json())
    assert back.names == space.names and back.pca_dim == space.pca_dim
    r1, r2 = space.identify(emb[2]), back.identify(emb[2])
    assert r1.to_json() == r2.to_json()
