"""The protocol every method implements, and the data a method adapts from (see :mod:`kinofleet.methods`)."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.files import CONFIG_FILE, atomic_write_json, read_json_or_empty, replace_dir, temp_dir_for
from kinofleet.data.transitions import Transitions, read_metric_scales
from kinofleet.errors import KinofleetError
from kinofleet.fleet.envelope import Envelope, envelope
from kinofleet.fleet.estimate import ErrorEstimate, k_fold
from kinofleet.fleet.knowledge_base import KnowledgeBase


@dataclass(frozen=True)
class NewVehicle:
    """What a method adapts from: the first ``trajectories`` trajectories of ``vehicle`` in ``dataset``.

    ``kb`` is the training fleet's knowledge base (CAR's neighbours and their models) and
    ``pretrained`` a folder of the method's fleet-wide :attr:`Method.pretraining`; a method that
    needs one of them and finds None raises :class:`KinofleetError`.
    """

    dataset: FleetDataset
    vehicle: str
    trajectories: int
    kb: KnowledgeBase | None = None
    pretrained: Path | None = None

    def transitions(self, extended: bool = False) -> list[Transitions]:
        """Its first ``trajectories`` trajectories (a count beyond the recorded ones is a KinofleetError)."""
        return self.dataset.first_transitions(self.vehicle, self.trajectories, extended)

    def provenance(self) -> dict:
        """The ``data`` record of a model adapted from it: dataset, its sha256, vehicle, trajectory indices."""
        return {
            "dataset": str(Path(self.dataset.root).resolve()),
            "dataset_sha256": self.dataset.vehicle(self.vehicle).sha256,
            "vehicle": self.vehicle,
            "trajectories": list(range(self.trajectories)),
        }


@dataclass(frozen=True)
class Adapted:
    """A method's model for the new vehicle, saved to ``out_dir`` by :meth:`Method.adapt`.

    ``record`` is what its ``config.json`` stores; ``summary`` the short JSON a reproduce cell
    keeps (``cells/ID.json`` ``info``: training or fine-tuning record without the curve, CAR's
    neighbours).
    """

    model: Any  # callable (state (B, S), action (B, A)) -> target (B, 6), see kinofleet.fleet.evaluate
    record: dict
    summary: dict


@dataclass(frozen=True)
class Pretraining:
    """A method's fleet-wide stage before a new vehicle (MAML meta-training, AnyCar pre-training)."""

    label: str  # what the folder holds, e.g. "MAML meta-initialisation"
    profiles: Mapping[str, Any]  # budget name -> the method's config
    steps: Callable[[str], int]  # progress total of a profile
    run: Callable[..., dict]  # (source_dir, out_dir, *, profile, seed, progress) -> record
    inputs: str = "fleet"  # what source_dir is: the training fleet dataset, or a knowledge base ("kb")


@dataclass(frozen=True)
class CellInputs:
    """What a ``kinofleet reproduce`` cell can adapt from: the run's knowledge bases, new fleet and models."""

    kb: KnowledgeBase  # stages/kb: the conditional encoder and the fleet's models
    new: FleetDataset  # stages/new
    simple_kb_dir: Path  # stages/kb-simple: the simple encoder (Table IV)
    models_dir: Path  # ROOT/models: the pretraining folders, models/<method>-pretrain
    pipeline: str = ""  # the seed's suffix of those folders ('' for seed 0, '_s1' ...: each seed its own pretrainings)

    def pretrained(self, method: str) -> Path:
        """The folder of ``method``'s fleet-wide pretraining for this cell's seed: ``models/<method>-pretrain[_sN]``."""
        return self.models_dir / f"{method}-pretrain{self.pipeline}"


class Method(Protocol):
    """One way to get a model of a new vehicle; registered in :data:`kinofleet.methods.METHODS`."""

    name: str  # registry key, and the ``method`` recorded in its folders
    formats: tuple[str, ...]  # config.json ``format`` of the folders it writes (loaded by kinofleet.models.folders)
    pretraining: Pretraining | None  # fleet-wide stage, or None

    def adapt(
        self,
        new: NewVehicle,
        out_dir: Path,
        *,
        seed: int,
        settings: Any = None,
        progress: Callable[[int], None] | None = None,
        warn: Callable[[str], None] | None = None,
    ) -> Adapted:
        """Train or adapt a model of ``new`` (``settings``: the method's own frozen dataclass, None = defaults)."""
        ...

    def cell(self, vehicle: str, params: Mapping, inputs: CellInputs) -> tuple[NewVehicle, Any]:
        """The ``(new vehicle, settings)`` of a reproduce cell, from the params ``kinofleet.experiments.reproduce`` planned."""
        ...


def check_model_out(out: Path) -> None:
    """``out`` can take a new model folder: absent or an empty folder."""
    if out.exists() and not out.is_dir():
        raise KinofleetError(f"{out}: is a file; give a new folder for the model")
    if out.exists() and any(out.iterdir()):
        raise KinofleetError(f"{out}: exists and is not empty; give a new folder for the model")


def without_curve(record: Mapping | None) -> dict:
    """A training record without its loss curve (what a reproduce cell keeps)."""
    return {k: v for k, v in (record or {}).items() if k != "curve"}


def write_with_estimate(
    out_dir: Path, write: Callable[[Path], dict], estimate: Callable[[Path], ErrorEstimate]
) -> dict:
    """``write(folder) -> record`` writes a model folder, ``estimate(folder)`` its held-out error
    estimate; the folder (written into a hidden temporary sibling of ``out_dir``, its ``config.json``
    then given the ``estimate``) appears at ``out_dir`` (absent or empty) complete, or not at all: a
    kill during the estimate's fits leaves no model without its estimate. Returns the record with it."""

    def write_estimated(tmp: Path) -> dict:
        record = write(tmp)
        est = estimate(tmp).to_json()
        meta = json.loads((tmp / CONFIG_FILE).read_text())
        atomic_write_json(tmp / CONFIG_FILE, {**meta, "estimate": est})
        return {**record, "estimate": est}

    return write_folder(out_dir, write_estimated)


def write_folder(out_dir: Path, write: Callable[[Path], Any], *, replace: bool = False) -> Any:
    """``write(folder)`` into a hidden temporary sibling of ``out_dir`` (absent or empty), then renamed
    into place: the folder appears complete or not at all. Returns what ``write`` returns.

    ``replace``: ``out_dir`` may hold a folder (the model ``adapt --from`` updates), replaced by the
    new one in one step (:func:`kinofleet.data.files.replace_dir`) once it is complete; any failure
    before leaves the old folder as it was."""
    out_dir = Path(out_dir)
    swap = replace and out_dir.is_dir() and any(out_dir.iterdir())
    if not swap:
        check_model_out(out_dir)
    tmp = temp_dir_for(out_dir)
    try:
        result = write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp creates 0700; give the folder normal permissions
        if swap:
            replace_dir(tmp, out_dir)
        else:
            os.replace(tmp, out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone after the rename
    return result


def pretraining_envelope(pretrained: Path) -> Envelope | None:
    """The driving envelope of the fleet a pretraining folder (MAML, AnyCar) was trained on: its
    recorded vehicles' trajectories, where that dataset is at hand and they are unchanged (same
    sha256); else None (an estimate then records no coverage)."""
    data = read_json_or_empty(Path(pretrained) / CONFIG_FILE).get("data")
    if not isinstance(data, dict) or not isinstance(data.get("dataset"), str):
        return None
    names, sha = data.get("vehicles"), data.get("sha256")
    if not isinstance(names, list) or not isinstance(sha, dict) or not (Path(data["dataset"]) / "fleet.json").is_file():
        return None
    try:
        fleet = FleetDataset.open(data["dataset"])
        if any(n not in fleet.names or fleet.vehicle(n).sha256 != sha.get(n) for n in names):
            return None
        return envelope([t for n in names for t in fleet.transitions(n, extended=True)])
    except (KinofleetError, ValueError):
        return None


@dataclass(frozen=True)
class FinetuneSettings:
    """Settings of MAML's and AnyCar's fine-tuning (the rest is recorded in the pretraining folder)."""

    estimate: bool = False  # record a held-out error estimate (one more fine-tuning per fold; `finetune` sets it)


def finetune_pretrained(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    finetune_dir: Callable[..., dict],
    load: Callable[[Path], tuple[Any, dict]],
    missing: str,
    progress: Callable[[int], None] | None = None,
    settings: FinetuneSettings | None = None,
) -> Adapted:
    """What MAML and AnyCar share: fine-tune the pretraining folder ``new.pretrained`` on ``new``'s
    trajectories with the baseline's ``finetune_dir`` into ``out_dir`` and load the result
    (``missing``: the one-line error when no pretraining folder is given).

    With ``settings.estimate`` (and two trajectories or more), the record's ``estimate`` is the
    held-out error estimate (:func:`kinofleet.fleet.estimate.k_fold`: the same fine-tuning of the
    same folder, same seed, on the other trajectories, scored in the record's metric scales from the
    model's history on) with the coverage of the pretraining fleet's envelope where it is at hand.
    """
    s = settings or FinetuneSettings()
    if new.pretrained is None:
        raise KinofleetError(missing)
    pretrained, trajs = new.pretrained, new.transitions()

    def write(folder: Path) -> dict:
        return finetune_dir(pretrained, trajs, folder, seed=seed, data=new.provenance(), progress=progress)

    def estimate(folder: Path) -> ErrorEstimate:
        written, meta = load(folder)

        def fit_on(indices) -> Any:
            tmp = temp_dir_for(Path(out_dir))
            try:
                finetune_dir(pretrained, [trajs[i] for i in indices], tmp, seed=seed, data=new.provenance())
                return load(tmp)[0]
            finally:
                shutil.rmtree(tmp, ignore_errors=True)

        scales = (
            read_metric_scales(meta["metric_scales"], str(folder / CONFIG_FILE))
            if meta.get("metric_scales")
            else new.dataset.metric_scales
        )
        return k_fold(fit_on, trajs, scales, fleet_envelope=pretraining_envelope(pretrained),
                      reach=new.transitions(extended=True), history=int(getattr(written, "history", 0)))  # fmt: skip

    rec = write_with_estimate(out_dir, write, estimate) if s.estimate and len(trajs) >= 2 else write(out_dir)
    model, _ = load(out_dir)
    return Adapted(model, rec, {"finetuning": without_curve(rec.get("finetuning") or rec.get("training"))})
