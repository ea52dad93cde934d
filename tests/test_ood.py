"""The out-of-distribution verdict (kinofleet.fleet.ood): the maths against hand-built tables, the
calibration cache, and the verdict through `neighbors --json` and `adapt` (CAR: exit 2 unless --force)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import assert_user_error, write_synthetic_fleet
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.fleet import knowledge_base as kbm
from kinofleet.fleet import ood
from kinofleet.fleet.neighbors import NeighborResult

runner = CliRunner()


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


# --- the maths ---------------------------------------------------------------------------------
def test_best_ratio_is_the_smallest_loss_relative_to_home():
    own = {"a": 0.1, "b": 1.0, "c": 0.5}
    # raw losses favour a (0.3), but relative to home b does best: 1.2 / 1.0 < 0.3 / 0.1
    assert ood.best_ratio({"a": 0.3, "b": 1.2, "c": 1.5}, own) == ("b", pytest.approx(1.2))
    assert ood.best_ratio({"a": 0.2, "b": 2.0}, own) == ("a", pytest.approx(2.0))  # ties: first in order


def test_leave_one_out_never_scores_a_vehicle_with_its_own_model_and_takes_the_worst_group():
    own = {"a": 1.0, "b": 2.0, "c": 4.0}
    groups = {
        # a's own model would fit it perfectly (0.0): it must be ignored
        "a": [{"a": 0.0, "b": 4.0, "c": 4.0}, {"a": 0.0, "b": 6.0, "c": 20.0}],  # groups: min(2, 1) = 1; min(3, 5) = 3
        "b": [{"a": 1.5, "b": 0.0, "c": 12.0}],  # 1.5
        "c": [{"a": 9.0, "b": 2.0, "c": 0.0}],  # min(9, 1) = 1
    }
    got = ood.leave_one_out(groups, own)
    assert got == {"a": ("b", pytest.approx(3.0)), "b": ("a", pytest.approx(1.5)), "c": ("b", pytest.approx(1.0))}
    cal = ood.Calibration(list(own), own, {j: r for j, (_, r) in got.items()}, {j: i for j, (i, _) in got.items()},
                          configurations={}, lovo_config_excess={"a": 0.2, "b": 0.0, "c": 0.01}, margin=1.5, group=3,
                          fingerprint=None)  # fmt: skip
    assert cal.worst_vehicle == "a" and cal.worst == pytest.approx(3.0) and cal.threshold == pytest.approx(4.5)
    assert cal.config_threshold == pytest.approx(0.3)  # 1.5 x the largest excess
    small = ood.Calibration([], {}, {}, {}, {}, {"a": 0.01}, 1.5, 3, None)
    assert small.config_threshold == ood.MIN_CONFIG_EXCESS  # never below the floor


def test_lovo_groups_are_consecutive_runs_of_a_vehicles_trajectories():
    assert ood.lovo_groups(10) == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]  # at most MAX_GROUPS
    assert ood.lovo_groups(6) == [[0, 1, 2], [3, 4, 5]]
    assert ood.lovo_groups(2) == [[0, 1]]  # fewer than a group: one group of all


def test_disagreement_is_the_models_spread_over_the_variance_of_the_motion_in_dy_and_dyaw():
    import numpy as np

    rng = np.random.default_rng(0)
    true = rng.normal(0.0, 2.0, size=(40, 16, 6))
    var = true.var(axis=(0, 1))
    off = np.zeros(6)
    off[[0, 2, 3, 4]] = 5.0  # dx, dz, roll, pitch: the test does not look at them
    off[1], off[5] = 0.5, 1.0  # dy, dyaw
    # two models, one above and one below the truth: unbiased variance across them 2 a^2
    got = ood.disagreement([true + off, true - off], true)
    assert ood.DISAGREEMENT_DIMS == ("dy", "dyaw")
    assert got == pytest.approx([2 * 0.25 / var[1], 2 * 1.0 / var[5]])
    assert ood.disagreement([true, true, true], true) == pytest.approx([0.0, 0.0])  # agreeing models
    with pytest.raises(ValueError, match="at least two"):
        ood.disagreement([true], true)
    cal = ood.Calibration(["a", "b", "c"], {}, {}, {}, {}, {}, 1.5, 3, None,
                          lovo_disagreement={"a": [0.1, 0.4], "b": [0.3, 0.2], "c": [0.2, 0.1]})  # fmt: skip
    assert cal.disagreement_threshold == pytest.approx([0.45, 0.6])  # per dimension: margin x the worst vehicle
    assert ood.Calibration([], {}, {}, {}, {}, {}, 1.5, 3, None).disagreement_threshold is None  # not calibrated


def test_paper_verdict_reads_the_identification():
    res = NeighborResult([], 0.3, 3, True, {"t1": 0.9, "t2": 0.4}, mode="conditional")
    v = ood.paper_verdict(res)
    assert (v.rule, v.statistic, v.threshold, v.out_of_distribution) == ("paper", 0.4, 0.3, True)
    assert v.evidence["nearest"] == "t2" and "t2 at cosine distance 0.4000" in v.describe()
    assert json.loads(json.dumps(v.to_json()))["evidence"]["nearest"] == "t2"


def test_judge_names_an_unknown_rule():
    with pytest.raises(KinofleetError, match="--ood-rule 'latent': expected one of calibrated, paper"):
        ood.judge(None, None, "latent", lambda e: [])


# --- on a knowledge base -----------------------------------------------------------------------
FLEET = (
    VehicleSpec.create("light", [0.8, 0.85, 1.0]),
    VehicleSpec.create("mid", [2.0, 0.75, 1.3]),
    VehicleSpec.create("heavy", [3.5, 0.65, 1.5]),
)


@pytest.fixture(scope="module")
def kb_dirs(tmp_path_factory) -> dict[str, Path]:
    """Three synthetic vehicles x 6 trajectories, a barely trained encoder and models; two new vehicles."""
    from kinofleet.fleet.vehicle_models import TrainConfig, train_fleet_models

    root = tmp_path_factory.mktemp("ood")
    write_synthetic_fleet(root / "fleet", FLEET, 6)
    write_synthetic_fleet(root / "new", (VehicleSpec.create("newbie", [1.5, 0.8, 1.2]),), 3, seed=1)
    cfg = TrainConfig(steps=40, batch_size=32, eval_every=20, val_fraction=0.34)
    kbm.build_knowledge_base(
        root / "fleet", root / "kb", profile="quick", max_iters=10, seed=0,
        extra_stage=lambda ds, tmp: train_fleet_models(ds, tmp / "models", seed=0, config=cfg, workers=1),
    )  # fmt: skip
    return {"kb": root / "kb", "new": root / "new", "fleet": root / "fleet"}


def test_calibration_is_cached_beside_the_kb_and_recomputed_when_stale(kb_dirs, tmp_path):
    import shutil

    kb_dir = tmp_path / "kb"
    shutil.copytree(kb_dirs["kb"], kb_dir)
    kb = kbm.KnowledgeBase.open(kb_dir)
    cal = ood.calibration(kb)
    cached = json.loads((kb_dir / ood.CALIBRATION_FILE).read_text())
    assert cached["threshold"] == pytest.approx(cal.threshold) and cached["fingerprint"] == kb.manifest["fingerprint"]
    assert set(cal.lovo_ratio) == {"light", "mid", "heavy"} and cal.threshold == pytest.approx(ood.MARGIN * cal.worst)
    assert all(cal.lovo_best_model[j] != j for j in cal.lovo_ratio)
    assert ood.calibration(kbm.KnowledgeBase.open(kb_dir)) == cal  # read back, same numbers
    (kb_dir / ood.CALIBRATION_FILE).write_text(json.dumps({**cached, "fingerprint": "another fleet", "worst": 99}))
    assert ood.calibration(kbm.KnowledgeBase.open(kb_dir)) == cal  # stale: recomputed, and identical (seeded)
    kbm.KnowledgeBase.open(kb_dir)  # the cache is not part of the manifest: the KB still opens


def test_calibrated_verdict_of_a_training_vehicle_uses_every_model_and_its_configuration(kb_dirs):
    kb = kbm.KnowledgeBase.open(kb_dirs["kb"])
    fleet = FleetDataset.open(kb_dirs["fleet"])
    v = ood.calibrated_verdict(kb, lambda e: fleet.transitions("mid", [0, 1, 2], extended=e), [2.0, 0.75, 1.3])
    p, c = v.evidence["prediction"], v.evidence["configuration"]
    assert set(p["ratios"]) == {"light", "mid", "heavy"}
    assert p["statistic"] == pytest.approx(min(p["ratios"].values()))
    assert p["new_loss"] / p["own_loss"] == pytest.approx(p["statistic"])
    assert c["statistic"] == 0.0  # mid's configuration lies inside the fleet's range
    d = v.evidence["disagreement"]  # three fleet models: the disagreement test runs
    assert d["models"] == 3 and set(d["per_dimension"]) == set(ood.DISAGREEMENT_DIMS)
    assert d["statistic"] / d["threshold"] == pytest.approx(
        max(x["statistic"] / x["threshold"] for x in d["per_dimension"].values())
    )
    ratios = [t["statistic"] / t["threshold"] for t in (p, d, c)]
    assert v.statistic == pytest.approx(max(ratios)) and v.threshold == 1.0
    assert v.out_of_distribution == (v.statistic > 1.0) == bool(v.evidence["fired"])
    # an unknown configuration: only the prediction test
    v = ood.calibrated_verdict(kb, lambda e: fleet.transitions("mid", [0, 1, 2], extended=e), None)
    assert v.evidence["configuration"] is None and "configuration unknown: not checked" in v.describe()


def test_configuration_excess_in_units_of_each_parameters_range():
    fleet = [[1.0, 0.7, 1.0], [3.0, 0.8, 1.5]]
    assert ood.configuration_excess([2.0, 0.75, 1.2], fleet) == ("alpha_m", 0.0)  # inside: 0
    # alpha_m 7 is 4 beyond 3.0 over a range of width 3.5; mu_f 0.6 is 0.1 below 0.7 over 0.3
    assert ood.configuration_excess([7.0, 0.6, 1.2], fleet) == ("alpha_m", pytest.approx(4 / 3.5))
    assert ood.configuration_excess([2.0, 0.6, 1.2], fleet) == ("mu_f", pytest.approx(0.1 / 0.3))
    lovo = ood.configuration_lovo({"a": [1.0, 0.7, 1.0], "b": [3.0, 0.8, 1.5], "c": [2.0, 0.75, 1.2], "d": None})
    assert lovo == {"a": pytest.approx(1 / 3.5), "b": pytest.approx(1 / 3.5), "c": 0.0}


@pytest.mark.parametrize("rule", ["calibrated", "paper"])
def test_neighbors_json_gives_the_rule_statistic_threshold_and_verdict(kb_dirs, rule):
    r = _run("neighbors", kb_dirs["kb"], kb_dirs["new"], "--json", "--ood-rule", rule)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    v = out["verdict"]
    assert v["rule"] == rule and out["out_of_distribution"] == v["out_of_distribution"]
    assert v["out_of_distribution"] == (v["statistic"] > v["threshold"])
    if rule == "calibrated":
        assert {"best_model", "new_loss", "own_loss", "ratios", "calibration_ratios"} <= set(
            v["evidence"]["prediction"]
        )
        assert v["evidence"]["configuration"]["parameter"] in ("alpha_m", "mu_f", "alpha_s")
    else:
        assert v["threshold"] == out["threshold"] and v["statistic"] == min(out["distances"].values())


def test_adapt_refuses_a_flagged_vehicle_in_one_line_and_force_records_the_evidence(kb_dirs, tmp_path, monkeypatch):
    monkeypatch.setattr(ood, "MARGIN", 1e-9)  # every vehicle is now beyond the threshold
    # the paper's CAR refuses it, and kinofleet's method with --strict (without it, it chooses a model: test_cli_adapt)
    for method, strict, hint in (("kinofleet", ["--strict"], "Without --strict"), ("paper", [], "--force")):
        r = _run("adapt", kb_dirs["kb"], kb_dirs["new"], "--out", tmp_path / "m", "--method", method,
                 "--steps", 3, "--batch", 16, "--pretrained", tmp_path / "never-made", *strict)  # fmt: skip
        assert_user_error(r, "newbie is out of distribution")
        assert "calibrated rule: prediction over threshold: the best-fitting fleet model" in r.stderr
        assert hint in r.stderr
        assert not (tmp_path / "m").exists() and not (tmp_path / "never-made").exists()
    r = _run("adapt", kb_dirs["kb"], kb_dirs["new"], "--out", tmp_path / "m", "--method", "paper", "--steps", 3,
             "--batch", 16, "--force")  # fmt: skip
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "m" / "config.json").read_text())
    assert meta["out_of_distribution"]["forced"] is True and meta["out_of_distribution"]["rule"] == "calibrated"
    assert meta["adaptation"]["forced_out_of_distribution"] is True


def test_adapt_with_the_paper_rule_does_not_need_the_calibration(kb_dirs, tmp_path):
    r = _run("adapt", kb_dirs["kb"], kb_dirs["new"], "--out", tmp_path / "m", "--method", "paper", "--steps", 3,
             "--batch", 16, "--ood-rule", "paper")  # fmt: skip
    assert r.exit_code == 0, r.output
    v = json.loads((tmp_path / "m" / "config.json").read_text())["out_of_distribution"]
    assert v["rule"] == "paper" and v["forced"] is False
    r = _run("adapt", kb_dirs["kb"], kb_dirs["new"], "--out", tmp_path / "m2", "--ood-rule", "latent")
    assert_user_error(r, "--ood-rule 'latent': expected one of calibrated, paper")


def test_rollout_loss_is_the_fraction_of_variance_unexplained_without_dz():
    import numpy as np
    import torch

    from kinofleet.data.transitions import Transitions, make_windows

    rng = np.random.default_rng(0)
    trajs = [Transitions(rng.normal(size=(60, 4)), rng.normal(size=(60, 2)), rng.normal(2.0, 3.0, size=(60, 6)))
             for _ in range(2)]  # fmt: skip
    true = make_windows(trajs, ood.HORIZON, ood.STRIDE).targets  # (W, H, 6)
    mean, std = true.mean(axis=(0, 1)), true.std(axis=(0, 1))

    class Constant(torch.nn.Module):  # predicts the same targets for every window and step
        def __init__(self, value):
            super().__init__()
            self.value = torch.as_tensor(value, dtype=torch.float32)

        def rollout(self, s0, actions):  # (B, S), (B, H, A) -> (B, H, 6)
            return self.value.expand(len(s0), actions.shape[1], 6)

    assert ood.rollout_loss(Constant(mean), trajs) == pytest.approx(1.0, rel=1e-5)  # the mean explains nothing
    off = mean + std
    off[2] += 1e3  # dz is left out: any error there does not count
    assert ood.rollout_loss(Constant(off), trajs) == pytest.approx(2.0, rel=1e-5)  # one std off: 1 + 1


# --- end to end, at the shipped margin ----------------------------------------------------------
@pytest.mark.parametrize("unconditional", [False, True], ids=["configuration-known", "configuration-unknown"])
def test_a_vehicle_far_outside_the_fleet_is_flagged_and_one_inside_it_is_not(kb_dirs, tmp_path, unconditional):
    """`neighbors --json` with the rule as shipped (MARGIN, thresholds from the tiny fleet's own
    leave-one-out): a heavy, low-grip, stiff vehicle far outside the fleet's box is flagged, one
    inside it is not, with its configuration and without it (only the trajectories' tests). The
    far one lies 1.5-3x over its threshold: a tenfold threshold would pass it (and fail this test)."""
    probes = {
        "faraway": ([7.5, 0.35, 2.8], True),  # fleet: alpha_m 0.8-3.5, mu_f 0.65-0.85, alpha_s 1.0-1.5
        "inside": ([2.5, 0.72, 1.35], False),
    }
    for name, (config, expected) in probes.items():
        write_synthetic_fleet(tmp_path / name, (VehicleSpec.create(name, config),), 3, seed=2)
        r = _run("neighbors", kb_dirs["kb"], tmp_path / name, "--json", *(["--unconditional"] if unconditional else []))
        assert r.exit_code == 0, r.output
        v = json.loads(r.stdout)["verdict"]
        e = v["evidence"]
        assert v["rule"] == "calibrated" and e["margin"] == ood.MARGIN
        assert (e["configuration"] is None) == unconditional and e["disagreement"]["models"] == 3
        assert v["out_of_distribution"] is expected, (name, e["fired"], v["statistic"])
        if expected:  # the evidence names what fired: here the lateral motion the fleet's models disagree on
            assert any(f.startswith("disagreement (") for f in e["fired"]), e["fired"]
            assert ("configuration (alpha_m)" in e["fired"]) != unconditional
        else:
            assert e["fired"] == []
