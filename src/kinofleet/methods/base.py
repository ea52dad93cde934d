"""The protocol every method implements, and the data a method adapts from (see :mod:`kinofleet.methods`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import Transitions
from kinofleet.errors import KinofleetError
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


def finetune_pretrained(
    new: NewVehicle,
    out_dir: Path,
    *,
    seed: int,
    finetune_dir: Callable[..., dict],
    load: Callable[[Path], tuple[Any, dict]],
    missing: str,
    progress: Callable[[int], None] | None = None,
) -> Adapted:
    """What MAML and AnyCar share: fine-tune the pretraining folder ``new.pretrained`` on ``new``'s
    trajectories with the baseline's ``finetune_dir`` into ``out_dir`` and load the result
    (``missing``: the one-line error when no pretraining folder is given)."""
    if new.pretrained is None:
        raise KinofleetError(missing)
    rec = finetune_dir(new.pretrained, new.transitions(), out_dir, seed=seed, data=new.provenance(), progress=progress)
    model, _ = load(out_dir)
    return Adapted(model, rec, {"finetuning": without_curve(rec.get("finetuning") or rec.get("training"))})
