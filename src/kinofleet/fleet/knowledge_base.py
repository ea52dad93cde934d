"""Knowledge base: the trained encoder and the fleet's latent structure (paper §III-B–§III-D).

Layout and interfaces are in ``docs/knowledge-base.md``. The KB is built in a temporary sibling
folder and renamed into place at the end, and ``manifest.json`` (written last) lists every file
with its sha256, so an interrupted build leaves nothing and a corrupted KB is refused.

    >>> kb = build_knowledge_base("fleet", "kb", profile="quick", seed=0)        # doctest: +SKIP
    >>> kb = KnowledgeBase.open("kb")                                            # doctest: +SKIP
    >>> kb.latent("conditional").threshold                                       # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from kinofleet._version import __version__
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import atomic_write_bytes, atomic_write_json, read_versioned_json, temp_dir_for
from kinofleet.data.transitions import read_metric_scales
from kinofleet.errors import KinofleetError
from kinofleet.fleet.encoder_training import (
    PROFILES,
    EncoderTrainingConfig,
    TrajectoryEmbedder,
    VehicleTrajectories,
    train_encoder,
)
from kinofleet.fleet.neighbors import LatentSpace
from kinofleet.models.encoder import MobilityEncoderConfig

KB_FORMAT = "kinofleet-kb"
KB_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
VAL_FRACTION = 0.1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fleet_fingerprint(ds: FleetDataset) -> str:
    """sha256 over the fleet's per-vehicle Parquet hashes, in name order."""
    h = hashlib.sha256()
    for v in sorted(ds.vehicles, key=lambda v: v.name):
        h.update(f"{v.name}:{v.sha256}\n".encode())
    return h.hexdigest()


def write_manifest(root: Path, meta: dict) -> None:
    """Write ``manifest.json`` last, listing every other file under ``root`` with its sha256."""
    files = {
        str(p.relative_to(root)): _sha256(p)
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != MANIFEST and not p.name.endswith(".tmp")
    }
    atomic_write_json(root / MANIFEST, {**meta, "files": files})


class KnowledgeBase:
    """A validated knowledge-base folder."""

    def __init__(self, root: Path, manifest: dict) -> None:
        self.root = root
        self.manifest = manifest
        self._embedder: TrajectoryEmbedder | None = None
        self._latent: dict | None = None

    @classmethod
    def open(cls, root: str | Path) -> KnowledgeBase:
        root = Path(root)
        path = root / MANIFEST
        if not path.is_file():
            raise KinofleetError(f"{path}: missing; {root} is not a knowledge base (build one with build-kb)")
        manifest = read_versioned_json(
            path,
            KB_FORMAT,
            KB_FORMAT_VERSION,
            reads="knowledge bases of format_version",
            hint="; rebuild it with build-kb",
        )
        files = manifest.get("files")
        if not isinstance(files, dict) or not files:
            raise KinofleetError(f"{path}: field 'files' must list the knowledge base's files")
        for rel, digest in files.items():
            f = root / rel
            if not f.is_file():
                raise KinofleetError(f"{f}: missing from the knowledge base (listed in {MANIFEST})")
            if _sha256(f) != digest:
                raise KinofleetError(f"{f}: sha256 differs from {MANIFEST}; the knowledge base is corrupted")
        return cls(root, manifest)

    @property
    def fleet_vehicles(self) -> list[str]:
        return [v["name"] for v in self.manifest["fleet"]["vehicles"]]

    @property
    def fleet_path(self) -> Path:
        return Path(self.manifest["fleet"]["path"])

    @property
    def metric_scales(self) -> np.ndarray:
        return read_metric_scales(self.manifest["fleet"].get("metric_scales"), str(self.root / MANIFEST))

    def vehicle_configuration(self, name: str):
        for v in self.manifest["fleet"]["vehicles"]:
            if v["name"] == name:
                return None if v["configuration"] is None else tuple(v["configuration"])
        raise KinofleetError(f"{self.root / MANIFEST}: no training vehicle {name!r}")

    def model_dir(self, name: str) -> Path:
        return self.root / "models" / name

    @property
    def embedder(self) -> TrajectoryEmbedder:
        if self._embedder is None:
            self._embedder = TrajectoryEmbedder.load(self.root / "encoder")
        return self._embedder

    def latent(self, mode: str) -> LatentSpace:
        if self._latent is None:
            self._latent = json.loads((self.root / "latent.json").read_text())
        if mode not in self._latent:
            raise KinofleetError(f"{self.root / 'latent.json'}: no latent space for mode {mode!r}")
        try:
            return LatentSpace.from_json(self._latent[mode])
        except (KeyError, TypeError, ValueError) as e:
            raise KinofleetError(f"{self.root / 'latent.json'}: field {mode!r} is malformed ({e})") from None

    def embeddings(self) -> dict[str, np.ndarray]:
        """Per-trajectory fleet embeddings: ``conditional``/``unconditional`` or ``simple`` (N, D), ``vehicle`` (N,)."""
        from safetensors.numpy import load_file

        return load_file(str(self.root / "embeddings.safetensors"))


def split_trajectories(n: int) -> tuple[list[int], list[int]]:
    """Training / validation trajectory indices of a vehicle: the last 10 % held out (at least 2 from 4 on)."""
    n_val = max(2 if n >= 4 else 1, round(VAL_FRACTION * n))  # two or more, so a silhouette means something
    return list(range(n - n_val)), list(range(n - n_val, n))


def build_knowledge_base(
    fleet_dir: str | Path,
    out_dir: str | Path,
    *,
    profile: str = "quick",
    seed: int = 0,
    max_iters: int | None = None,
    variant: str = "conditional",
    training: EncoderTrainingConfig | None = None,
    progress: Callable[[dict], None] | None = None,
    extra_stage: Callable[[FleetDataset, Path], None] | None = None,
    beside: bool = False,
) -> KnowledgeBase:
    """Train the encoder on a fleet and write a knowledge base to ``out_dir``.

    ``extra_stage(fleet, tmp_root)`` runs after the encoder stage and before the manifest (the
    adaptation issue trains the per-vehicle kinodynamics models there); with ``beside``, during the
    encoder's training instead, in a thread — for a stage whose work runs in worker processes (it
    must not run torch in this process, whose thread count the encoder pins), so that the cores the
    one-thread encoder leaves idle are used.
    """
    fleet_dir, out_dir = Path(fleet_dir), Path(out_dir)
    if profile not in PROFILES:
        raise KinofleetError(f"--profile {profile!r}: expected one of {', '.join(PROFILES)}")
    if variant not in ("conditional", "simple"):
        raise KinofleetError(f"--encoder {variant!r}: expected conditional or simple")
    if out_dir.exists() and not out_dir.is_dir():
        raise KinofleetError(f"{out_dir}: is a file; give a new folder for the knowledge base")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise KinofleetError(f"{out_dir}: exists and is not empty; give a new folder for the knowledge base")
    ds = FleetDataset.open(fleet_dir)
    if len(ds.names) < 2:
        raise KinofleetError(
            f"{fleet_dir}: a knowledge base needs at least two training vehicles, found {len(ds.names)}"
        )
    cfg = training or PROFILES[profile]
    if max_iters is not None:
        if max_iters < 1:
            raise KinofleetError(f"--max-iters: expected a positive count, got {max_iters}")
        cfg = replace(cfg, iterations=max_iters, eval_interval=min(cfg.eval_interval, max_iters))
    train, val, everything = [], [], []
    for name in ds.names:
        entry = ds.vehicle(name)
        if entry.trajectories < 2:
            raise KinofleetError(
                f"{fleet_dir}: vehicle {name!r} has {entry.trajectories} trajectory; the encoder needs at least 2 "
                "per training vehicle (one is held out for validation)"
            )
        trajs = ds.transitions(name)
        short = [i for i, t in enumerate(trajs) if len(t) < cfg.window]
        if short:
            raise KinofleetError(
                f"{fleet_dir}: vehicle {name!r} trajectory {short[0]} has {len(trajs[short[0]])} transitions, "
                f"fewer than one encoder window of {cfg.window}"
            )
        tr_idx, val_idx = split_trajectories(len(trajs))
        config = entry.spec.configuration
        train.append(VehicleTrajectories(name, [trajs[i] for i in tr_idx], config))
        val.append(VehicleTrajectories(name, [trajs[i] for i in val_idx], config))
        everything.append(VehicleTrajectories(name, trajs, config))

    architecture = MobilityEncoderConfig(conditioning=variant == "conditional")
    tmp = temp_dir_for(out_dir)
    try:
        with ThreadPoolExecutor(1, thread_name_prefix="kb-extra-stage") as side:  # leaving waits for it
            extra = side.submit(extra_stage, ds, tmp) if extra_stage is not None and beside else None
            embedder, curves = train_encoder(train, val, cfg, seed=seed, architecture=architecture,
                                             progress=progress)  # fmt: skip
        embedder.training["profile"] = profile
        embedder.save(tmp / "encoder")
        atomic_write_json(tmp / "encoder" / "curves.json", {"curves": curves})
        modes = ("unconditional", "conditional") if variant == "conditional" else ("simple",)
        emb = {
            mode: [
                embedder.embed(v.trajectories, v.configuration, unconditional=mode != "conditional") for v in everything
            ]
            for mode in modes
        }
        latent = {mode: LatentSpace.fit(ds.names, emb[mode]).to_json() for mode in modes}
        atomic_write_json(tmp / "latent.json", latent)
        from safetensors.numpy import save

        arrays = {mode: np.concatenate(emb[mode]).astype(np.float32) for mode in modes}
        arrays["vehicle"] = np.concatenate(
            [np.full(len(v.trajectories), i, dtype=np.int32) for i, v in enumerate(everything)]
        )
        atomic_write_bytes(tmp / "embeddings.safetensors", save(arrays))
        if extra is not None:
            extra.result()  # its error, if it failed
        elif extra_stage is not None:
            extra_stage(ds, tmp)
        meta = {
            "format": KB_FORMAT,
            "format_version": KB_FORMAT_VERSION,
            "kinofleet_version": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "seed": seed,
            "profile": profile,
            "encoder_variant": variant,
            "fleet": {
                "path": str(fleet_dir.resolve()),
                "metric_scales": ds.meta.get("metric_scales"),
                "vehicles": [
                    {**v.spec.to_json(), "trajectories": v.trajectories, "sha256": v.sha256} for v in ds.vehicles
                ],
            },
            "fingerprint": fleet_fingerprint(ds),
            "encoder_training": embedder.training,
        }
        write_manifest(tmp, meta)
        if out_dir.exists():
            out_dir.rmdir()  # empty, checked above
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return KnowledgeBase.open(out_dir)
