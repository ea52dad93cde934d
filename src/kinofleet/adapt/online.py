"""kinofleet's fine-tuning with rehearsal, run online on the drive's recent transitions (issue 24).

:class:`OnlineFineTune` is the :class:`kinofleet.control.online.Learner` of ``kinofleet drive
--online``: each update trains its model — kept between updates, so learning accumulates — for
``steps`` more steps of :func:`kinofleet.adapt.group_training.train_groups` on the buffer (half of
every batch, ``new_share``) and on the fleet vehicles it rehearses (the rest, in proportion to
their weights), exactly the offline recipe's mixture, with the model's condition held fixed.

Two starts (:func:`learner_from_model`, :func:`learner_from_fleet`):
- an adapted kinofleet model folder: its weights, its condition, and the neighbours and weights its
  adaptation recorded for rehearsal;
- the fleet prior alone (a vehicle with no data yet): the pretrained fleet model conditioned on what
  is known — the configuration-conditioned fleet model where the configuration is given and was
  pretrained, else the latent one at the fleet's mean condition (the zero vector of the
  standardised latent: the average vehicle) — rehearsing every fleet vehicle uniformly.

Deterministic: update ``j`` trains with seed ``seed + j`` on one torch thread.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from kinofleet.adapt.group_training import Group, train_groups
from kinofleet.adapt.pretrained_mlp import configuration_rows, fleet_model_folder, kb_embeddings, load_pretrained
from kinofleet.adapt.update import condition_rows
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.transitions import Transitions
from kinofleet.errors import KinofleetError
from kinofleet.models.plain_mlp import FORMAT, PlainMLP, load_plain_mlp
from kinofleet.models.predictors import Predictor, predictor_for


@dataclass(frozen=True)
class OnlineRecipe:
    """One online update: steps and batch of the offline recipe's mixture (docs/decisions.md, "Online adaptation")."""

    steps: int = 150
    batch_size: int = 128
    lr: float = 5e-4
    new_share: float = 0.5
    horizon: int = 16
    cosine: bool = False  # the rate decays on a half cosine to 0 over each update (else constant)

    def to_json(self) -> dict:
        return {"steps": self.steps, "batch_size": self.batch_size, "lr": self.lr, "new_share": self.new_share,
                "horizon": self.horizon, "cosine": self.cosine}  # fmt: skip


class OnlineFineTune:
    """The learner (see the module docstring); picklable: its model, rehearsal data and recipe."""

    def __init__(self, model: PlainMLP, condition: np.ndarray, rehearsal: list[Group], *,
                 recipe: OnlineRecipe = OnlineRecipe(), seed: int = 0, start: str = "") -> None:  # noqa: B008  # fmt: skip
        self.model = copy.deepcopy(model)
        self.condition = np.asarray(condition, dtype=np.float32)  # (C,)
        self.model.set_condition(self.condition)
        self.rehearsal, self.recipe, self.seed, self.start = rehearsal, recipe, seed, start
        self.updates = 0

    def update(self, states: np.ndarray, actions: np.ndarray, targets: np.ndarray) -> dict[str, np.ndarray]:
        """Fine-tune on the buffer (N, S), (N, 2), (N, 6); the new weights (name -> array)."""
        r = self.recipe
        if len(targets) < r.horizon + 1:
            raise KinofleetError(f"online update: {len(targets)} transitions buffered, need more than {r.horizon}")
        buf = Transitions(
            np.asarray(states, np.float32), np.asarray(actions, np.float32), np.asarray(targets, np.float32)
        )
        share = r.new_share if self.rehearsal else 1.0
        groups = [Group("drive", [buf], self.condition[None], share)]
        total = sum(g.share for g in self.rehearsal)
        groups += [Group(g.name, g.trajectories, g.conditions, (1.0 - share) * g.share / total) for g in self.rehearsal]
        self.model.train()
        with torch.random.fork_rng(devices=[]):
            train_groups(self.model, groups, steps=r.steps, batch_size=r.batch_size, lr=r.lr,
                         seed=self.seed + self.updates, horizon=r.horizon, cosine=r.cosine)  # fmt: skip
        self.model.eval()
        self.model.set_condition(self.condition)
        self.updates += 1
        return {k: v.detach().cpu().numpy().copy() for k, v in self.model.state_dict().items()}

    def predictor(self, weights: dict[str, np.ndarray]) -> Predictor:
        """A copy of the model with ``weights``, behind a plain predictor."""
        m = copy.deepcopy(self.model)
        m.load_state_dict({k: torch.as_tensor(v) for k, v in weights.items()})
        m.eval()
        m.set_condition(self.condition)
        return predictor_for(m, 0, {"state_kind": "extended" if m.config.state_dim == 5 else "paper"})

    def initial_predictor(self) -> Predictor:
        """The model it starts from, behind a plain predictor."""
        return self.predictor({k: v.detach().numpy() for k, v in self.model.state_dict().items()})

    def describe(self) -> dict:
        return {"start": self.start, "recipe": self.recipe.to_json(), "seed": self.seed,
                "rehearsal": [{"name": g.name, "weight": g.share} for g in self.rehearsal]}  # fmt: skip


def _rehearsal(kb, names_weights: list[tuple[str, float]], conditions: dict[str, np.ndarray]) -> list[Group]:
    fleet = FleetDataset.open(kb.fleet_path)
    return [Group(n, fleet.transitions(n, extended=True), conditions[n][None], float(w)) for n, w in names_weights]


def learner_from_model(model_dir: str | Path, kb, *, recipe: OnlineRecipe = OnlineRecipe(),  # noqa: B008
                       seed: int = 0) -> OnlineFineTune:  # fmt: skip
    """The learner that continues an adapted kinofleet model (``kinofleet adapt``) with the
    neighbours its adaptation rehearsed, conditioned as they were (knowledge base ``kb``)."""
    model, meta = load_plain_mlp(model_dir)
    if meta.get("format") != FORMAT:
        raise KinofleetError(f"{model_dir}: online adaptation continues a kinofleet model ({FORMAT})")
    a = meta.get("adaptation") or {}
    if "condition" not in a or "neighbors" not in a:
        raise KinofleetError(f"{model_dir}/config.json: no adaptation record (condition, neighbors) to continue from")
    cond = np.asarray(a["condition"], dtype=np.float32)
    conditioned = bool(a.get("conditioned")) and model.config.cond_dim > 0
    settings = a.get("settings") or {}
    nbrs = [(n["name"], n["weight"]) for n in a["neighbors"]]
    if conditioned:
        kind = settings.get("condition", "latent")
        pre = meta.get("pretrained")
        if pre is None or not Path(pre).is_dir():
            raise KinofleetError(
                f"{model_dir}: its pretrained fleet models {pre!r} are gone; they condition the rehearsal"
            )
        latent, rows = condition_rows(kb, Path(pre), kind, model.config.cond_dim, [n for n, _ in nbrs])
        conditions = {n: latent.vector(rows[n]) for n, _ in nbrs}
    else:
        conditions = {n: np.zeros(model.config.cond_dim, np.float32) for n, _ in nbrs}
    return OnlineFineTune(model, cond, _rehearsal(kb, nbrs, conditions), recipe=recipe, seed=seed,
                          start=f"model {Path(model_dir).resolve()}")  # fmt: skip


def learner_from_fleet(kb, pretrained: str | Path, *, configuration=None, recipe: OnlineRecipe = OnlineRecipe(),  # noqa: B008
                       seed: int = 0) -> OnlineFineTune:  # fmt: skip
    """The learner that starts from the fleet prior alone (see the module docstring): ``pretrained``
    a kinofleet pretrain folder (``KB_DIR/kinofleet``), ``configuration`` the vehicle's if known."""
    names = list(kb.fleet_vehicles)
    use_config = configuration is not None and (Path(pretrained) / fleet_model_folder("configuration")).is_dir()
    if configuration is not None and not use_config:
        raise KinofleetError(f"{pretrained}: no configuration-conditioned fleet model to condition the prior on")
    kind = "configuration" if use_config else "latent"
    model, latent = load_pretrained(pretrained, kind)
    if use_config:
        rows = configuration_rows(kb, names)
        condition = latent.vector(np.asarray(configuration, dtype=np.float64)[None])
        conditions = {n: latent.vector(rows[n]) for n in names}
    else:
        emb = kb_embeddings(kb)
        condition = np.zeros(model.config.cond_dim, np.float32)  # the fleet's mean condition
        conditions = {n: latent.vector(emb[n]) for n in names}
    weights = [(n, 1.0 / len(names)) for n in names]
    return OnlineFineTune(
        model,
        condition,
        _rehearsal(kb, weights, conditions),
        recipe=recipe,
        seed=seed,
        start=f"fleet prior ({fleet_model_folder(kind)} of {Path(pretrained).resolve()})",
    )
