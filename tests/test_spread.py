"""The predictive spread (kinofleet.models.spread): poses, the tables, the rule, calibration, folders."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from kinofleet.data.transitions import Windows
from kinofleet.errors import KinofleetError
from kinofleet.models import spread
from kinofleet.models.scoring import horizon_positions


class Fixed:
    """A model whose rollout gives the same per-step targets (6,) plus ``offset`` in dx from any state."""

    def __init__(self, target, offset: float = 0.0) -> None:
        self.target = torch.as_tensor(target, dtype=torch.float64) + torch.tensor([offset, 0, 0, 0, 0, 0.0])

    def rollout(self, state0, actions):
        return self.target.expand(actions.shape[0], actions.shape[1], 6).clone()


def _windows(n: int, horizon: int, target) -> Windows:
    tg = np.broadcast_to(np.asarray(target, dtype=np.float64), (n, horizon, 6)).copy()
    return Windows(np.zeros((n, 5)), np.zeros((n, horizon, 2)), tg, np.zeros((n, horizon, 5)))


def test_poses_accumulate_in_the_start_frame_against_a_hand_built_square():
    # one metre forward, then a quarter turn: the vehicle drives the corners of a unit square
    t = np.zeros((1, 4, 6))
    t[..., 0], t[..., 5] = 1.0, math.pi / 2
    p = spread.poses(t)[0]
    np.testing.assert_allclose(p[:, :2], [[1, 0], [1, 1], [0, 1], [0, 0]], atol=1e-12)
    np.testing.assert_allclose(p[:, 2], [math.pi / 2, math.pi, 3 * math.pi / 2, 2 * math.pi])
    rng = np.random.default_rng(0)
    t = rng.normal(size=(7, 16, 6))
    np.testing.assert_allclose(spread.poses(t)[:, -1, :2], horizon_positions(t)[:, :2], atol=1e-12)


def test_the_widened_rule_never_narrows_and_grows_with_disagreement():
    res = np.full((2, 3), 0.5)
    ref = np.array([[0.1, 0.2, 0.0], [0.1, 0.2, 0.4]])
    tables = spread.SpreadTables(res, ref, members=3)
    s = np.array([[0.05, 0.4, 0.0], [0.3, 0.2, 0.8]])
    np.testing.assert_allclose(tables.std(s), [[0.5, 1.0, 0.5], [1.5, 0.5, 1.0]])
    const = spread.SpreadTables(res, ref, members=3, rule="constant")
    np.testing.assert_allclose(const.std(s), res)
    back = spread.SpreadTables.from_json(tables.to_json())
    np.testing.assert_array_equal(back.residual_std, res)
    np.testing.assert_array_equal(back.reference_spread, ref)
    with pytest.raises(KinofleetError, match="spread rule 'wide'"):
        spread.SpreadTables(res, ref, members=3, rule="wide")
    with pytest.raises(KinofleetError, match=r"two \(H, 3\) tables"):
        spread.SpreadTables.from_json({**tables.to_json(), "residual_std": [[1.0, 2.0]]}, "m/config.json")


def test_calibration_of_a_true_gaussian_covers_90_percent_and_has_its_entropy():
    rng = np.random.default_rng(1)
    n, sx, sy = 40000, 0.3, 0.7
    mean = np.zeros((n, 1, 6))
    true = np.zeros((n, 1, 6))
    true[:, 0, 0], true[:, 0, 1] = rng.normal(0, sx, n), rng.normal(0, sy, n)
    std = np.broadcast_to([sx, sy, 1.0], (n, 1, 3))
    cal = spread.calibration(mean, std, true)
    assert abs(cal["coverage_90"] - 0.9) < 0.01
    assert cal["nll"] == pytest.approx(1.0 + math.log(2 * math.pi * sx * sy), abs=0.02)  # E[m^2 / 2] = 1
    too_narrow = spread.calibration(mean, std / 2, true)
    assert too_narrow["coverage_90"] < 0.5 and too_narrow["nll"] > cal["nll"]


def test_tables_from_fold_models_match_a_hand_computation():
    h, target = 4, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # straight ahead, 1 m a step
    members = [Fixed(target, 0.1), Fixed(target, -0.1), Fixed(target, 0.3)]
    folds = [(m, _windows(5, h, target)) for m in members]
    tables = spread.fit_tables(folds, members, _windows(6, h, target))
    # fold errors in x after k steps: 0.1k, -0.1k, 0.3k -> RMS k * sqrt((0.01 + 0.01 + 0.09) / 3)
    k = np.arange(1, h + 1)
    np.testing.assert_allclose(tables.residual_std[:, 0], k * math.sqrt(0.11 / 3))
    np.testing.assert_allclose(tables.residual_std[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(tables.reference_spread[:, 0], k * np.std([0.1, -0.1, 0.3]))
    with pytest.raises(KinofleetError, match="at least 2 fold models"):
        spread.fit_tables(folds[:1], members[:1], _windows(6, h, target))
    # the model itself 0.05 m a step off on its own windows: inner_std 0.05k, base blends the squares
    blended = spread.fit_tables(folds, members, _windows(6, h, target), inner=(Fixed(target, 0.05), _windows(6, h, target)),
                                blend=0.8)  # fmt: skip
    np.testing.assert_allclose(blended.inner_std[:, 0], 0.05 * k)
    np.testing.assert_allclose(blended.base()[:, 0], k * np.sqrt(0.8 * 0.05**2 + 0.2 * 0.11 / 3))
    np.testing.assert_allclose(blended.std(np.zeros((h, 3)))[:, 0], blended.scale * blended.base()[:, 0])
    assert tables.inner_std is None and tables.blend == 0.0  # without the model: the folds' residual alone
    np.testing.assert_array_equal(tables.base(), tables.residual_std)
    back = spread.SpreadTables.from_json(blended.to_json())
    np.testing.assert_array_equal(back.base(), blended.base())
    with pytest.raises(KinofleetError, match="blend 1.5"):
        spread.SpreadTables(tables.residual_std, tables.reference_spread, members=3, blend=1.5)


def test_folder_without_a_spread_has_none(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    assert spread.load_spread(tmp_path) is None


def test_the_controllers_torch_spread_equals_the_numpy_one():
    rng = np.random.default_rng(2)
    h = 5
    members = [Fixed(rng.normal(0, 0.1, 6) + [0.25, 0, 0, 0, 0, 0.05]) for _ in range(3)]
    tables = spread.SpreadTables(rng.uniform(0.05, 0.2, (h, 3)), rng.uniform(0.001, 0.02, (h, 3)), members=3,
                                 scale=0.8, inner_std=rng.uniform(0.01, 0.1, (h, 3)), blend=0.8)  # fmt: skip
    sm = spread.SpreadModel(members[0], members, tables)
    s0, acts = np.zeros((4, 5)), np.zeros((4, h, 2))
    _, std = spread.predict(members[0], members, tables, s0, acts)
    torch_std = sm.pose_std(torch.zeros(4, 5), torch.zeros(4, h, 2))
    np.testing.assert_allclose(torch_std.numpy(), std, rtol=1e-5)
    np.testing.assert_allclose(sm.pose_std(torch.zeros(4, 5), torch.zeros(4, 3, 2)).numpy(), std[:, :3], rtol=1e-5)
    with pytest.raises(KinofleetError, match="covers 5 steps"):
        sm.pose_std(torch.zeros(4, 5), torch.zeros(4, 6, 2))


def test_bicycle_members_run_as_one_simulation_with_the_same_numbers():
    from kinofleet.models.bicycle import NOMINAL, PARAM_NAMES, BicycleModel
    from kinofleet.models.scoring import rollout_predictions

    rng = np.random.default_rng(3)
    members = [BicycleModel(dict(zip(PARAM_NAMES, np.asarray(NOMINAL) * rng.uniform(0.9, 1.1, len(NOMINAL)))),
                            state_kind="extended") for _ in range(3)]  # fmt: skip
    s0 = np.column_stack([np.zeros((6, 2)), rng.normal(0, 0.3, 6), rng.uniform(2, 6, 6), rng.normal(0, 0.1, 6)])
    acts = np.stack([rng.uniform(-0.5, 0.5, (6, 16)), rng.uniform(2, 6, (6, 16))], axis=-1)
    one_by_one = np.stack([rollout_predictions(m, s0, acts) for m in members])
    # rollout_predictions hands a model float32 inputs; the one simulation takes them in float64
    np.testing.assert_allclose(spread.member_targets(members, s0, acts), one_by_one, atol=1e-6)
    tables = spread.SpreadTables(np.full((16, 3), 0.1), np.full((16, 3), 0.01), members=3)
    sm = spread.SpreadModel(members[0], members, tables)
    _, std = spread.predict(members[0], members, tables, s0, acts)
    np.testing.assert_allclose(sm.pose_std(torch.as_tensor(s0), torch.as_tensor(acts)).numpy(), std, rtol=1e-5)
