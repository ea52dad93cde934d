"""Knowledge base, neighbours on a simulated fleet, and the build-kb / neighbors / plot-latent CLI."""

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import assert_user_error, snapshot, write_fleet, write_synthetic_fleet
from kinofleet.cli import app
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.vehicle import VehicleSpec
from kinofleet.errors import KinofleetError
from kinofleet.fleet.encoder_training import EncoderTrainingConfig
from kinofleet.fleet.knowledge_base import KnowledgeBase, build_knowledge_base
from kinofleet.fleet.neighbors import identify

runner = CliRunner()
# Four well-separated corners of the configuration box, and new vehicles near one and far outside.
CORNERS = (
    VehicleSpec.create("light_grippy", [0.6, 0.9, 1.7]),
    VehicleSpec.create("heavy_slippery", [3.8, 0.62, 0.65]),
    VehicleSpec.create("light_slippery", [0.6, 0.62, 0.65]),
    VehicleSpec.create("heavy_grippy", [3.8, 0.9, 1.7]),
)
NEW = (
    VehicleSpec.create("near_light_grippy", [0.7, 0.88, 1.6]),
    VehicleSpec.create("far_heavy", [9.0, 0.35, 0.5]),
)
FAST = EncoderTrainingConfig(window=32, triplets=16, iterations=300, eval_interval=100, lr=1e-3)


@pytest.fixture(scope="session")
def corner_fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("corners")
    write_fleet(root / "fleet", CORNERS, 8, seed=0, duration=20.0)
    write_fleet(root / "new", NEW, 3, seed=1, duration=20.0)
    kb = build_knowledge_base(root / "fleet", root / "kb", training=FAST, seed=0)
    return root, kb


@pytest.mark.slow
def test_held_out_trajectories_are_nearest_their_own_centroid(corner_fleet):
    root, kb = corner_fleet
    fleet = FleetDataset.open(root / "fleet")
    assert kb.manifest["encoder_training"]["separation"] > 0.3
    for name in fleet.names:
        held_out = fleet.transitions(name, [6, 7])  # the validation split of the KB build
        for unconditional in (False, True):
            res = identify(kb, held_out, fleet.vehicle(name).spec.configuration, unconditional)
            assert min(res.distances, key=res.distances.get) == name, (name, unconditional, res.distances)


@pytest.mark.slow
def test_new_vehicle_near_a_training_vehicle(corner_fleet):
    root, kb = corner_fleet
    new = FleetDataset.open(root / "new")
    for unconditional in (False, True):
        near = identify(kb, new.first_transitions("near_light_grippy", 3), (0.7, 0.88, 1.6), unconditional)
        assert not near.out_of_distribution and near.neighbors[0].name == "light_grippy"
        assert near.mode == ("unconditional" if unconditional else "conditional")
    far = identify(kb, new.first_transitions("far_heavy", 3), (9.0, 0.35, 0.5))
    assert any("extrapolates" in w for w in far.warnings)


def _with_latent(kb, dst, space):
    """A copy of ``kb`` whose conditional latent space is replaced (manifest re-hashed)."""
    from kinofleet.fleet.knowledge_base import write_manifest

    shutil.copytree(kb.root, dst)
    latent = json.loads((dst / "latent.json").read_text())
    latent["conditional"] = space.to_json()
    (dst / "latent.json").write_text(json.dumps(latent))
    write_manifest(dst, {k: v for k, v in kb.manifest.items() if k != "files"})
    return dst


@pytest.mark.slow
def test_out_of_distribution_verdict_end_to_end(corner_fleet, tmp_path):
    """The verdict through the CLI, on a latent geometry where the new vehicle is beyond eps.

    The fleet's centroids are replaced by three pointing away from the new vehicle's embedding
    (pairwise cosine distance ~0.5, so eps ~0.5; the new vehicle at ~1.8 from each): the rule of
    docs/protocol.md §5 must say out of distribution. (On the simulated corner fleet no simulated vehicle we tried lands beyond
    eps: see docs/decisions.md.)
    """
    from kinofleet.fleet.neighbors import LatentSpace

    root, kb = corner_fleet
    new = FleetDataset.open(root / "new")
    z = kb.embedder.embed(new.first_transitions("far_heavy", 3), (9.0, 0.35, 0.5)).mean(0)
    basis = np.linalg.qr(np.c_[z, np.random.default_rng(0).normal(size=(16, 3))])[0].T  # z's direction, then 3 more
    b0 = basis[0] * np.sign(basis[0] @ z)
    rng = np.random.default_rng(1)
    # three centroids, pairwise at cosine distance ~0.5, all pointing away from the new vehicle
    emb = [np.tile(5 * basis[i] - 5 * b0, (6, 1)) + rng.normal(0, 0.05, (6, 16)) for i in (1, 2, 3)]
    space = LatentSpace.fit(["light_grippy", "heavy_slippery", "light_slippery"], emb)
    bad = _with_latent(kb, tmp_path / "kb_ood", space)
    r = runner.invoke(
        app, ["neighbors", str(bad), str(root / "new"), "--vehicle", "far_heavy", "--json", "--ood-rule", "paper"]
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["out_of_distribution"] is True and out["neighbors"] == []
    assert min(out["distances"].values()) > out["threshold"]
    r = runner.invoke(app, ["neighbors", str(bad), str(root / "new"), "--vehicle", "far_heavy", "--ood-rule", "paper"])
    assert r.exit_code == 0 and "out of distribution" in r.stdout


@pytest.mark.slow
def test_knowledge_base_files_and_validation(corner_fleet, tmp_path):
    root, kb = corner_fleet
    m = kb.manifest
    assert m["format"] == "kinofleet-kb" and m["fleet"]["vehicles"][0]["sha256"]
    for rel in ("encoder/config.json", "encoder/model.safetensors", "encoder/curves.json", "latent.json"):
        assert rel in m["files"]
    curves = json.loads((kb.root / "encoder" / "curves.json").read_text())["curves"]
    assert curves[-1]["iteration"] == 300 and all("separation" in c for c in curves)
    emb = kb.embeddings()
    assert emb["conditional"].shape == (32, 16) and emb["vehicle"].tolist() == sorted(emb["vehicle"].tolist())
    # corrupted, missing, other version: clear errors
    for how in ("corrupt", "missing", "version"):
        bad = tmp_path / how
        shutil.copytree(kb.root, bad)
        if how == "corrupt":
            (bad / "latent.json").write_text("{}")
            frag = "sha256 differs"
        elif how == "missing":
            (bad / "encoder" / "model.safetensors").unlink()
            frag = "missing from the knowledge base"
        else:
            meta = json.loads((bad / "manifest.json").read_text())
            meta["format_version"] = 7
            (bad / "manifest.json").write_text(json.dumps(meta))
            frag = "format_version 7 is not supported"
        with pytest.raises(KinofleetError, match=frag):
            KnowledgeBase.open(bad)
        assert_user_error(
            runner.invoke(app, ["neighbors", str(bad), str(root / "new"), "--vehicle", "far_heavy"]), frag
        )


def _edited_kb(kb_root: Path, dst: Path, rel: str, edit) -> Path:
    """A copy of a knowledge base with one JSON file edited and the manifest's hashes made to match."""
    import hashlib

    shutil.copytree(kb_root, dst)
    doc = json.loads((dst / rel).read_text())
    edit(doc)
    (dst / rel).write_text(json.dumps(doc))
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["files"][rel] = hashlib.sha256((dst / rel).read_bytes()).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


@pytest.mark.slow
@pytest.mark.parametrize(
    "rel, edit, fragment",
    [
        ("encoder/config.json", lambda d: d["architecture"].update(heads=3), "field 'architecture' is malformed"),
        ("encoder/config.json", lambda d: d.update(token_mean=d["token_mean"][:3]), "'token_mean' must be 12 finite"),
        ("encoder/config.json", lambda d: d.update(token_std=[0.0] * 12), "'token_std' must be 12 finite numbers, all"),
        ("encoder/config.json", lambda d: d.update(window="x"), "field 'window' must be an integer"),
        (
            "latent.json",
            lambda d: d["conditional"].update(threshold="x"),
            "latent.json: field 'conditional' is malformed",
        ),
    ],
)
def test_edited_knowledge_base_files_are_one_line_errors(corner_fleet, tmp_path, rel, edit, fragment):
    """Files whose hashes were made to match (a deliberate edit): the field is named, no traceback."""
    root, kb = corner_fleet
    bad = _edited_kb(kb.root, tmp_path / "kb", rel, edit)
    r = runner.invoke(app, ["neighbors", str(bad), str(root / "new"), "--vehicle", "far_heavy"])
    assert_user_error(r, fragment)


def _neighbors(*args):
    return runner.invoke(app, ["neighbors", *map(str, args)])


@pytest.mark.slow
def test_neighbors_cli_json_and_plot(corner_fleet, tmp_path):
    root, kb = corner_fleet
    r = _neighbors(kb.root, root / "new", "--vehicle", "near_light_grippy", "--json", "--ood-rule", "paper")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert set(out) >= {"vehicle", "threshold", "neighbors", "out_of_distribution"}
    assert out["neighbors"][0]["name"] == "light_grippy"
    assert sum(n["weight"] for n in out["neighbors"]) == pytest.approx(1.0)
    r = _neighbors(kb.root, root / "new", "--vehicle", "far_heavy", "--unconditional", "--ood-rule", "paper")
    assert r.exit_code == 0 and "unconditional encoder" in r.stdout and "threshold eps" in r.stdout
    # this knowledge base has no vehicle models: the default (calibrated) rule says what it needs, in one line
    r = runner.invoke(app, ["neighbors", str(kb.root), str(root / "new"), "--vehicle", "far_heavy"])
    assert_user_error(r, "or use --ood-rule paper")
    png = tmp_path / "latent.png"
    r = runner.invoke(
        app, ["plot-latent", str(kb.root), str(root / "new"), "--vehicle", "near_light_grippy", "--out", str(png)]
    )
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    # --out naming a folder: one line, nothing left beside it
    (tmp_path / "afolder").mkdir()
    r = runner.invoke(app, ["plot-latent", str(kb.root), str(root / "new"), "--vehicle", "far_heavy",
                            "--out", str(tmp_path / "afolder")])  # fmt: skip
    assert_user_error(r, "afolder: is a folder; expected the path of a PNG file to write")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afolder", "latent.png"]


@pytest.mark.slow
def test_neighbors_bad_input(corner_fleet, tmp_path):
    root, kb = corner_fleet
    assert_user_error(runner.invoke(app, ["neighbors", str(kb.root), str(root / "new")]), "pass --vehicle")
    assert_user_error(
        runner.invoke(
            app, ["neighbors", str(kb.root), str(root / "new"), "--vehicle", "far_heavy", "--trajectories", "5"]
        ),
        "has 3 trajectories, 5 asked for",
    )
    assert_user_error(runner.invoke(app, ["neighbors", str(tmp_path), str(root / "new")]), "not a knowledge base")
    with pytest.raises(KinofleetError, match="expected three numbers"):
        identify(kb, FleetDataset.open(root / "new").first_transitions("far_heavy", 1), [1.0, 0.7])


def test_short_new_vehicle_is_a_clear_error(small_fleet_dir, tmp_path):
    """A new vehicle with fewer transitions than one encoder window."""
    from kinofleet.fleet.encoder_training import TrajectoryEmbedder
    from kinofleet.models.encoder import MobilityEncoder, MobilityEncoderConfig

    short = write_synthetic_fleet(tmp_path / "short", [VehicleSpec.create("stub", [1, 0.75, 1])], 1, duration=1.0)
    emb = TrajectoryEmbedder(MobilityEncoder(MobilityEncoderConfig()), np.zeros(12), np.ones(12), window=32)
    with pytest.raises(KinofleetError, match="fewer than one encoder window of 32"):
        emb.embed(short.transitions("stub"), where="new trajectory")


def test_build_kb_needs_two_vehicles_and_writes_nothing(small_fleet_dir, tmp_path):
    one = write_synthetic_fleet(tmp_path / "one", [VehicleSpec.create("solo", [1, 0.75, 1])], 2, duration=3.0)
    out = tmp_path / "kb"
    r = runner.invoke(app, ["build-kb", str(one.root), "--out", str(out), "--max-iters", "5"])
    assert_user_error(r, "at least two")
    assert r.stderr.startswith("error:")  # no blank line from a progress bar that never started
    assert not out.exists()
    assert_user_error(
        runner.invoke(app, ["build-kb", str(small_fleet_dir), "--out", str(out), "--profile", "huge"]), "--profile"
    )
    before = snapshot(small_fleet_dir)
    args = ["--max-iters", "4", "--model-steps", "3", "--workers", "1"]
    r = runner.invoke(app, ["build-kb", str(small_fleet_dir), "--out", str(out), *args])
    assert r.exit_code == 0, r.output
    assert snapshot(small_fleet_dir) == before  # the fleet is only read
    kb = KnowledgeBase.open(out)
    assert kb.manifest["encoder_training"]["iterations_run"] == 4
    for name in ("light", "heavy"):  # one kinodynamics model per training vehicle, listed in the manifest
        assert f"models/{name}/model.safetensors" in kb.manifest["files"]
    assert_user_error(
        runner.invoke(app, ["build-kb", str(small_fleet_dir), "--out", str(out), "--max-iters", "4"]), "not empty"
    )
    assert not list(tmp_path.glob(".kb.*"))  # no temporary build folder left behind


@pytest.mark.slow
def test_models_trained_beside_the_encoder_give_the_same_knowledge_base(small_fleet_dir, tmp_path):
    """``beside``: the fleet models train in worker processes while the encoder trains here; the
    knowledge base (encoder, embeddings, models) is byte for byte the one built one stage after the
    other, and the models' stage did start before the encoder finished."""
    from kinofleet.fleet.vehicle_models import TrainConfig, train_fleet_models

    cfg = TrainConfig(steps=20, batch_size=16, eval_every=10)
    steps_seen: list[int] = []
    started: dict[str, int] = {}

    def models(ds, tmp, key):
        started[key] = len(steps_seen)
        train_fleet_models(ds, tmp / "models", seed=0, config=cfg, workers=2)

    def progress(_record):
        steps_seen.append(1)
        time.sleep(0.005)  # the encoder's steps take a while, as they do at a real size

    out = {}
    for key, beside in (("after", False), ("beside", True)):
        steps_seen.clear()
        build_knowledge_base(small_fleet_dir, tmp_path / key, profile="quick", max_iters=60, seed=0,
                             progress=progress, extra_stage=lambda ds, tmp, k=key: models(ds, tmp, k),
                             beside=beside)  # fmt: skip
        out[key] = {k: v for k, v in snapshot(tmp_path / key).items() if k != "manifest.json"}
        out[key + "-encoder"] = json.loads((tmp_path / key / "manifest.json").read_text())["encoder_training"]
    assert started["after"] == 60 and started["beside"] < 60
    assert out["after"].keys() == out["beside"].keys() and any(k.startswith("models/") for k in out["after"])
    for k in out["after"]:
        if k.endswith("curves.json"):  # the curve's points carry their elapsed time
            a, b = (json.loads(out[x][k])["curves"] for x in ("after", "beside"))
            assert [{**p, "elapsed_s": 0} for p in a] == [{**p, "elapsed_s": 0} for p in b]
        elif not k.endswith("config.json"):  # records carry wall times
            assert out["after"][k] == out["beside"][k], k
    drop = ("iterations_per_s",)
    assert {k: v for k, v in out["after-encoder"].items() if k not in drop} == {
        k: v for k, v in out["beside-encoder"].items() if k not in drop
    }
