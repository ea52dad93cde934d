"""The held-out error estimate (kinofleet.fleet.estimate) and the driving envelope (kinofleet.fleet.envelope)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kinofleet.data.transitions import Transitions
from kinofleet.errors import KinofleetError
from kinofleet.fleet.envelope import Envelope, coverage, envelope
from kinofleet.fleet.estimate import ErrorEstimate, fitted_with_estimate, leave_one_out
from kinofleet.models.scoring import evaluate_model

SCALES = np.ones(6)


def _traj(n: int, seed: int, speed: float = 5.0) -> Transitions:
    rng = np.random.default_rng(seed)
    states = np.column_stack([rng.normal(0, 0.02, n), rng.normal(0, 0.02, n), rng.normal(0, 0.3, n),
                              speed + rng.normal(0, 1.0, n), rng.normal(0, 0.2, n)])  # fmt: skip
    targets = rng.normal(0, 0.1, (n, 6))
    targets[:, 0] = states[:, 3] * 0.05
    return Transitions(states=states, actions=rng.normal(0, 1, (n, 2)), targets=targets)


class _Scaled:
    """``target = k * (v * 0.05, 0, ...)``: a model whose error depends on the fold it was 'fitted' on."""

    def __init__(self, k: float) -> None:
        self.k = k

    def __call__(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(state.shape[0], 6, dtype=state.dtype)
        out[:, 0] = self.k * state[:, 3] * 0.05
        return out


def test_leave_one_out_is_the_window_weighted_mean_of_the_folds():
    trajs = [_traj(160, 0), _traj(200, 1), _traj(130, 2)]
    calls = []

    def fit(indices):
        calls.append(list(indices))
        return _Scaled(1.0 + 0.1 * sum(indices))

    est = leave_one_out(fit, trajs, SCALES, min_start=100, stride=4)
    assert calls == [[1, 2], [0, 2], [0, 1]]
    # by hand: each held-out trajectory scored by the model of the other two, windows from 100
    scores = [evaluate_model(_Scaled(1.0 + 0.1 * sum(rest)), [trajs[held]], SCALES, stride=4, min_start=100)
              for held, rest in ((0, [1, 2]), (1, [0, 2]), (2, [0, 1]))]  # fmt: skip
    w = np.array([s.windows for s in scores], dtype=float)
    assert [f["windows"] for f in est.folds] == [s.windows for s in scores]
    assert w.tolist() == [12, 22, 4]  # starts 100, 104, ... up to N - 16
    assert est.rollout_mse == pytest.approx(float(w @ [s.rollout_mse for s in scores] / w.sum()), rel=1e-12)
    assert est.position_error_m == pytest.approx(
        float(w @ [s.horizon_position_error_m for s in scores] / w.sum()), rel=1e-12
    )
    assert est.coverage is None and ErrorEstimate.from_json(est.to_json()) == est
    assert "leave-one-trajectory-out, 3 folds" in est.line()


def test_a_short_trajectory_is_scored_from_its_start_and_one_trajectory_is_refused():
    trajs = [_traj(60, 0), _traj(200, 1)]
    est = leave_one_out(lambda idx: _Scaled(1.0), trajs, SCALES, min_start=100, stride=4)
    assert [f["min_start"] for f in est.folds] == [0, 100]
    # a trajectory without one window is neither scored nor fitted for
    calls = []
    est = leave_one_out(lambda idx: calls.append(list(idx)) or _Scaled(1.0), [_traj(10, 5), *trajs], SCALES)
    assert calls == [[0, 2], [0, 1]] and [f["held_out"] for f in est.folds] == [1, 2]
    with pytest.raises(KinofleetError, match="needs at least 2"):
        leave_one_out(lambda idx: _Scaled(1.0), trajs[:1], SCALES)


def test_fitted_with_estimate_trains_the_model_and_folds_in_one_call_and_scores_as_leave_one_out():
    trajs = [_traj(160, 0), _traj(200, 1), _traj(130, 2)]
    calls, kept = [], []

    def train(index_sets):  # one call for the model and its folds, the full set first
        calls.append([tuple(r) for r in index_sets])
        return [(_Scaled(1.0 + 0.1 * sum(r)), {"fitted_on": list(r)}) for r in index_sets]

    model, record, est = fitted_with_estimate(train, trajs, SCALES, keep=kept, min_start=100, stride=4)
    assert calls == [[(0, 1, 2), (1, 2), (0, 2), (0, 1)]]
    assert model.k == pytest.approx(1.3) and record == {"fitted_on": [0, 1, 2]}
    assert [m.k for m in kept] == pytest.approx([1.3, 1.2, 1.1])  # the folds, in the estimate's order
    by_hand = leave_one_out(lambda idx: _Scaled(1.0 + 0.1 * sum(idx)), trajs, SCALES, min_start=100, stride=4)
    assert est == by_hand
    trained = []  # one trajectory: refused before anything is trained
    with pytest.raises(KinofleetError, match="needs at least 2"):
        fitted_with_estimate(lambda sets: trained.append(sets) or [], trajs[:1], SCALES)
    assert trained == []


def test_envelope_is_the_central_95_percent_and_coverage_the_overlap():
    t = _traj(4000, 3)
    env = envelope([t])
    lo, hi = np.percentile(t.states[:, 3], [2.5, 97.5])
    assert env.ranges["v"] == pytest.approx((lo, hi))
    fleet = Envelope({"v": (0.0, 10.0), "yaw_rate": (-1.0, 1.0), "v_lat": (-0.5, 0.5)})
    new = Envelope({"v": (2.0, 6.0), "yaw_rate": (-2.0, 2.0), "v_lat": (0.6, 0.9)})
    assert coverage(new, fleet) == pytest.approx({"v": 0.4, "yaw_rate": 1.0, "v_lat": 0.0})
    assert Envelope.from_json(fleet.to_json()) == fleet
    with pytest.raises(ValueError, match="extended states"):
        envelope([Transitions(t.states[:, :4], t.actions, t.targets)])


def test_the_estimate_names_what_the_data_does_not_cover():
    slow = [_traj(200, i, speed=2.0) for i in range(3)]
    fleet = envelope([_traj(2000, 9, speed=5.0), _traj(2000, 10, speed=1.0)])
    est = leave_one_out(lambda idx: _Scaled(1.0), slow, SCALES, fleet_envelope=fleet)
    assert est.coverage is not None and est.coverage["v"] < 0.6
    assert "v" in dict(est.narrow())
    assert "of the fleet’s v range" in est.line()
