"""`kinofleet adapt --from MODEL`: an update of a kinofleet model with newly imported logs (issue 24, item 3).

The tests of the command share one tiny knowledge base, its pretrained fleet models and a model (``setup``,
about 8 s to build), so they are ``slow`` as the other kinofleet ``adapt`` tests are; the folder swap is fast.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from conftest import assert_user_error, snapshot, tiny_kb_and_pretrained, write_synthetic_fleet
from kinofleet.cli import app
from kinofleet.data import files
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.fleet import knowledge_base as kbm
from kinofleet.methods import NewVehicle
from kinofleet.methods import kinofleet as method
from kinofleet.models.plain_mlp import load_plain_mlp

runner = CliRunner()
SPEC = (VehicleSpec.create("newbie", [2.0, 0.75, 1.2]),)
TINY = ["--steps", 8, "--batch", 16]


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def setup(small_fleet_dir, tmp_path_factory) -> dict[str, Path]:
    """A tiny knowledge base and its pretrained fleet models; a kinofleet model of ``newbie`` adapted on
    3 trajectories (``old``, seed 1), 3 newly imported ones in a dataset of their own (``logs``, seed 3)
    and 2 test trajectories (seed 2). Read-only: copy what a test changes."""
    root = tmp_path_factory.mktemp("from")
    _, pre = tiny_kb_and_pretrained(small_fleet_dir, root)
    write_synthetic_fleet(root / "new", SPEC, 3, seed=1)
    write_synthetic_fleet(root / "logs", SPEC, 3, seed=3)
    write_synthetic_fleet(root / "test", SPEC, 2, seed=2)
    r = _run("adapt", root / "kb", root / "new", "--out", root / "old", *TINY, "--force", "--pretrained", pre,
             "--no-estimate")  # fmt: skip
    assert r.exit_code == 0, r.output
    return {"kb": root / "kb", "pre": pre, "new": root / "new", "logs": root / "logs", "test": root / "test",
            "old": root / "old"}  # fmt: skip


def _siblings(folder: Path) -> list[str]:
    """Hidden entries beside ``folder`` that name it (temporaries, a folder set aside)."""
    return sorted(p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}."))


@pytest.mark.slow
def test_update_writes_a_model_that_loads_and_evaluates_and_leaves_the_old_one(setup, tmp_path):
    s, out = setup, tmp_path / "upd"
    before = snapshot(s["old"])
    r = _run("adapt", s["kb"], s["logs"], "--from", s["old"], "--out", out, *TINY, "--old-weight", 0.5)
    assert r.exit_code == 0, r.output
    assert snapshot(s["old"]) == before  # not a byte of MODEL changed
    meta = json.loads((out / "config.json").read_text())
    assert meta["format"] == "kinofleet-plain-mlp-model" and meta["method"] == "kinofleet"
    u = meta["update"]
    old_config = (s["old"] / "config.json").read_bytes()
    assert u["from"] == str(s["old"].resolve()) and u["in_place"] is False
    assert u["from_config_sha256"] == hashlib.sha256(old_config).hexdigest()
    [src] = u["old_data"]  # the old model's provenance, read back
    assert src["used"] and src["trajectories"] == [0, 1, 2] and src["dataset"] == str(s["new"].resolve())
    assert u["old_trajectories_used"] == 3
    w = u["weights"]  # the vehicle's half of each batch split new : old = 1 : 0.5
    assert w["old_weight"] == 0.5 and w["new"] == pytest.approx(1 / 3) and w["old"] == pytest.approx(1 / 6)
    assert w["rehearsal"] == pytest.approx(0.5)
    assert [g["name"] for g in meta["adaptation"]["groups"]][:2] == ["new", "old"]
    assert meta["data"]["dataset"] == str(s["logs"].resolve()) and meta["data"]["trajectories"] == [0, 1, 2]
    # the recipe is the old model's (its condition kind), the steps the given ones
    old_meta = json.loads(old_config)
    assert meta["adaptation"]["settings"] == {**old_meta["adaptation"]["settings"], "steps": 8, "batch_size": 16}
    assert meta["adaptation"]["condition"] == old_meta["adaptation"]["condition"]
    # the estimate leaves one NEW trajectory out; the spread members are its folds
    est = meta["estimate"]
    assert [f["held_out"] for f in est["folds"]] == [0, 1, 2] and meta["spread"]["members"] == 3
    assert f"{out}: estimated rollout MSE" in " ".join(r.stdout.split()) and "unchanged" in r.stdout
    ev = _run("evaluate", out, s["test"], "--json")
    assert ev.exit_code == 0, ev.output
    score = json.loads(ev.stdout)
    assert score["method"] == "kinofleet" and score["rollout_mse"] > 0 and score["estimate"] == est
    # an update of the update keeps both old data sources; --no-estimate records none
    r = _run("adapt", s["kb"], s["test"], "--from", out, "--out", tmp_path / "upd2", *TINY, "--no-estimate")
    assert r.exit_code == 0, r.output
    meta2 = json.loads((tmp_path / "upd2" / "config.json").read_text())
    assert [o["dataset"] for o in meta2["update"]["old_data"]] == [str(s["logs"].resolve()), str(s["new"].resolve())]
    assert meta2["update"]["old_trajectories_used"] == 6 and meta2["update"]["updates"] == 2
    assert "estimate" not in meta2 and not (tmp_path / "upd2" / "members").exists()


@pytest.mark.slow
def test_update_starts_from_the_models_weights_and_trains_on_its_old_data(setup, tmp_path):
    """With 0 steps the update is the old model, bit for bit (not the fleet model it was adapted from);
    with steps, the old data's weight changes the result."""
    s = setup
    new = NewVehicle(FleetDataset.open(s["logs"]), "newbie", 3, kb=kbm.KnowledgeBase.open(s["kb"]))
    old, _ = load_plain_mlp(s["old"])
    fleet, _ = load_plain_mlp(s["pre"] / "fleet-configuration")
    same = method.update(new, s["old"], tmp_path / "zero", seed=0,
                         settings=method.UpdateSettings(steps=0, estimate=False))  # fmt: skip
    got, want, start = same.model.state_dict(), old.state_dict(), fleet.state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in got)
    assert not all(torch.equal(start[k], want[k]) for k in start if k != "condition")  # the test can tell them apart
    models = {}
    for w in (0.0, 1.0):
        adapted = method.update(new, s["old"], tmp_path / f"w{w}", seed=0,
                                settings=method.UpdateSettings(steps=5, batch_size=16, old_weight=w, estimate=False))  # fmt: skip
        models[w] = adapted.model.state_dict()
        groups = [g["name"] for g in adapted.record["adaptation"]["groups"]]
        assert ("old" in groups) == (w > 0) and adapted.record["update"]["weights"]["old"] == pytest.approx(w / 4)
    assert not all(torch.equal(models[0.0][k], models[1.0][k]) for k in models[0.0])


@pytest.mark.slow
def test_out_model_replaces_it_atomically(setup, tmp_path, monkeypatch):
    s, model = setup, tmp_path / "model"
    shutil.copytree(s["old"], model)
    before = snapshot(model)
    args = ["adapt", s["kb"], s["logs"], "--from", model, "--out", model, *TINY, "--no-estimate"]
    # a failure while the new folder is written (after all the training): the old folder as it was
    real = method.PlainMLP.save

    def broken(self, folder, record=None):
        real(self, folder, record)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(method.PlainMLP, "save", broken)
    r = _run(*args)
    assert r.exit_code != 0 and snapshot(model) == before and _siblings(model) == []
    monkeypatch.setattr(method.PlainMLP, "save", real)

    # a failure of the swap itself: the same
    def failing(a, b):
        raise OSError(5, "I/O error")

    monkeypatch.setattr(files, "_exchange", failing)
    r = _run(*args)
    assert r.exit_code != 0 and snapshot(model) == before and _siblings(model) == []
    monkeypatch.undo()
    # it succeeds: the folder is the update, which names the folder it replaced by its identity
    r = _run(*args)
    assert r.exit_code == 0, r.output
    meta = json.loads((model / "config.json").read_text())
    assert meta["update"]["in_place"] is True and "replaced" in r.stdout and _siblings(model) == []
    assert meta["update"]["from_config_sha256"] == hashlib.sha256(before["config.json"]).hexdigest()
    assert snapshot(model)["model.safetensors"] != before["model.safetensors"]


def test_replace_dir_swaps_or_renames_aside(tmp_path, monkeypatch):
    for swap in (True, False):  # Linux's atomic exchange, and the two renames where there is none
        if not swap:
            monkeypatch.setattr(files, "_exchange", lambda a, b: False)
        path, new = tmp_path / f"m{swap}", tmp_path / f".m{swap}.tmp"
        (path / "members").mkdir(parents=True)
        (path / "config.json").write_text("old")
        new.mkdir()
        (new / "config.json").write_text("new")
        files.replace_dir(new, path)
        assert snapshot(path) == {"config.json": b"new"} and not new.exists() and _siblings(path) == []
    # the second rename fails: the old folder is put back
    monkeypatch.setattr(files.os, "rename", _fail_second(files.os.rename))
    (new := tmp_path / ".x.tmp").mkdir()
    with pytest.raises(OSError, match="injected"):
        files.replace_dir(new, path)
    assert snapshot(path) == {"config.json": b"new"} and _siblings(path) == []


def _fail_second(real):
    calls = []

    def rename(a, b):
        calls.append((a, b))
        if len(calls) == 2:
            raise OSError(5, "injected")
        return real(a, b)

    return rename


@pytest.mark.slow
def test_wrong_models_and_options_are_one_line_errors(setup, small_fleet_dir, tmp_path):
    s = setup
    out = tmp_path / "x"
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--from", s["old"], "--out", out, "--method", "paper"),
                      "--from: updates a model of kinofleet's method")  # fmt: skip
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--out", out, "--old-weight", 0.5), "add --from MODEL")
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--from", s["old"], "--out", out, "--old-weight", -1),
                      "--old-weight")  # fmt: skip
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--from", s["old"], "--out", out, "--force"), "--force")
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--from", tmp_path / "nosuch", "--out", out),
                      "not a model folder (it does not exist)")  # fmt: skip
    # a kinodynamics model (train, CAR): its format and the expected one
    kd = tmp_path / "kd"
    r = _run("train", small_fleet_dir, "--vehicle", "light", "--out", kd, "--steps", 3, "--batch", 16, "--no-estimate")
    assert r.exit_code == 0, r.output
    r = _run("adapt", s["kb"], s["logs"], "--from", kd, "--out", out)
    assert_user_error(r, "format 'kinofleet-kinodynamics-model'")
    assert "'kinofleet-plain-mlp-model'" in r.stderr and str(kd) in r.stderr
    # the pretrained fleet model: the right format, but no adaptation
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--from", s["pre"] / "fleet", "--out", out),
                      "folder of kinofleet's method")  # fmt: skip
    # kinofleet's out-of-distribution choice of a bicycle model or one from scratch
    for chosen, fmt, what in (("bicycle", "kinofleet-bicycle-model", "bicycle model fitted without the fleet"),
                              ("scratch", "kinofleet-plain-mlp-model", "plain MLP trained from scratch")):  # fmt: skip
        folder = tmp_path / chosen
        folder.mkdir()
        (folder / "config.json").write_text(
            json.dumps({"format": fmt, "method": "kinofleet", "choice": {"chosen": chosen}})
        )
        r = _run("adapt", s["kb"], s["logs"], "--from", folder, "--out", out)
        assert_user_error(r, what)
        assert "updates only a fleet model fine-tuned with rehearsal" in r.stderr
    # the old model's own trajectories are not new logs; another non-empty --out is refused as ever
    assert_user_error(_run("adapt", s["kb"], s["new"], "--from", s["old"], "--out", out, *TINY),
                      "are among the ones")  # fmt: skip
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--from", s["old"], "--out", s["pre"], *TINY),
                      "exists and is not empty")  # fmt: skip
    assert_user_error(_run("adapt", s["kb"], s["logs"], "--from", s["old"], "--out", s["old"] / "v2", *TINY),
                      "which an update never writes into")  # fmt: skip
    assert not out.exists() and not (s["old"] / "v2").exists()


@pytest.mark.slow
def test_unreadable_old_data_is_one_warning_and_the_new_data_alone(setup, tmp_path):
    s = setup
    data = tmp_path / "data"
    shutil.copytree(s["new"], data)
    old = tmp_path / "old"
    r = _run("adapt", s["kb"], data, "--out", old, *TINY, "--force", "--pretrained", s["pre"], "--no-estimate")
    assert r.exit_code == 0, r.output
    shutil.rmtree(data)  # the logs it was adapted on are gone
    r = _run("adapt", s["kb"], s["logs"], "--from", old, "--out", tmp_path / "upd", *TINY, "--no-estimate")
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stderr.splitlines() if "cannot be read" in ln]
    assert len(lines) == 1 and lines[0].startswith("warning: old data of") and "new trajectories only" in lines[0]
    u = json.loads((tmp_path / "upd" / "config.json").read_text())["update"]
    assert u["old_data"][0]["used"] is False and "no dataset at" in u["old_data"][0]["why"]
    assert u["old_trajectories_used"] == 0 and u["weights"]["old"] == 0.0 and u["weights"]["new"] == 0.5
