"""Kinodynamics model ``f_θ(s_t, u_t) -> y_t``, its H-step rollout, rollout loss and model folder
(paper §IV-C, docs/protocol.md §6).

The network (:class:`KinodynamicsNet`) works in normalised units: a state branch and an action
branch, each two layers {8, 16} with LayerNorm and Tanh, concatenated, then two heads — the
translation-yaw head predicting ``[dx, dy, dz, dyaw]`` and the roll-pitch head predicting
``[roll, pitch]`` — each two layers {32, 16} with BatchNorm, ReLU and dropout and a linear output.
:class:`KinodynamicsModel` wraps it with the normalisation of its training data (kept out of the
network, as mbrl-lib does) and the autoregressive rollout: each predicted target becomes the next
state through :func:`kinofleet.data.transitions.next_state`, exactly as the data defines the state
(docs/protocol.md §3). The training loss (:func:`rollout_sample_losses`) is the rollout MSE on
normalised targets over ``H = 16`` steps; :mod:`kinofleet.fleet.vehicle_models` trains the model on one
vehicle. A model folder (:mod:`kinofleet.data.files`) holds ``model.safetensors`` and a
``config.json`` with the format version, kinofleet version, architecture, normalisation, state kind
and training record, and :meth:`KinodynamicsModel.load` rebuilds the model from it alone.

    >>> trajs = FleetDataset.open("fleet").transitions("train1")          # doctest: +SKIP
    >>> result = train_model(trajs[:-20], trajs[-20:], seed=0)            # doctest: +SKIP
    >>> result.model.save("models/train1", record=result.record)          # doctest: +SKIP
    >>> model = KinodynamicsModel.load("models/train1")                   # doctest: +SKIP
    >>> y = model.rollout(state0, actions)  # (B, S), (B, H, 2) -> (B, H, 6), physical units

The two heads run as one block-diagonal network, the action branch once over all H steps, the
next-state map as one ``addmm``; training gathers windows from flat preloaded tensors
(:class:`kinofleet.data.windows.WindowStore`). Why: docs/decisions.md, 'Kinodynamics model (paper
§IV-C, docs/protocol.md §6)' and 'Model modules: notes moved from their docstrings (issue 21)'.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kinofleet.data.files import CONFIG_FILE, load_weights, read_model_config, save_model_folder
from kinofleet.data.transitions import Normalization, model_io_fields, next_state, state_names
from kinofleet.data.windows import HORIZON, WindowStore
from kinofleet.errors import KinofleetError

FORMAT = "kinofleet-kinodynamics-model"
FORMAT_VERSION = 1

# Target columns (TARGET_NAMES = dx, dy, dz, roll, pitch, dyaw) of the two heads' outputs.
TRANSLATION_YAW_COLUMNS: tuple[int, ...] = (0, 1, 2, 5)  # dx, dy, dz, dyaw
ROLL_PITCH_COLUMNS: tuple[int, ...] = (3, 4)  # roll_{t+1}, pitch_{t+1}


@dataclass(frozen=True)
class KinodynamicsConfig:
    """Architecture of :class:`KinodynamicsNet` (paper §IV-C); stored in every checkpoint."""

    state_dim: int = 4  # S: 4 for the paper's state, 5 for the extended state (adds v_lat, docs/protocol.md §3)
    action_dim: int = 2  # A: steer_cmd, speed_cmd
    branch_widths: tuple[int, int] = (8, 16)  # state and action branches: Linear+LayerNorm+Tanh each
    head_widths: tuple[int, int] = (32, 16)  # both heads: Linear+BatchNorm+ReLU+dropout each
    dropout: float = 0.1  # the paper gives none; see docs/decisions.md

    def __post_init__(self) -> None:
        def count(v) -> bool:
            return isinstance(v, int) and not isinstance(v, bool) and v >= 1

        if self.state_dim not in (4, 5) or isinstance(self.state_dim, bool):
            raise ValueError(f"state_dim must be 4 (paper state) or 5 (extended), got {self.state_dim!r}")
        if not count(self.action_dim):
            raise ValueError(f"action_dim must be a positive integer, got {self.action_dim!r}")
        for name in ("branch_widths", "head_widths"):
            widths = getattr(self, name)
            if not (isinstance(widths, tuple) and len(widths) == 2 and all(count(w) for w in widths)):
                raise ValueError(f"{name} must be two positive integers, got {widths!r}")
        d = self.dropout
        if isinstance(d, bool) or not isinstance(d, int | float) or not 0.0 <= d < 1.0:
            raise ValueError(f"dropout must be a number in [0, 1), got {d!r}")

    @property
    def extended(self) -> bool:
        return self.state_dim == 5

    @property
    def state_kind(self) -> str:
        return "extended" if self.extended else "paper"

    @classmethod
    def for_state(cls, extended: bool, **kw) -> KinodynamicsConfig:
        return cls(state_dim=len(state_names(extended)), **kw)

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict) -> KinodynamicsConfig:
        kw = {k: tuple(d[k]) if isinstance(d[k], list) else d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**kw)


class Branch(nn.Module):
    """Two layers ``Linear -> LayerNorm -> Tanh`` (the state and the action branch, paper §IV-C)."""

    def __init__(self, in_dim: int, widths: tuple[int, int]) -> None:
        super().__init__()
        w1, w2 = widths
        self.layers = nn.Sequential(
            nn.Linear(in_dim, w1), nn.LayerNorm(w1), nn.Tanh(), nn.Linear(w1, w2), nn.LayerNorm(w2), nn.Tanh()
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class TwoHeads(nn.Module):
    """The translation-yaw head and the roll-pitch head (paper §IV-C), evaluated side by side.

    Each head is ``Linear(D, h1) -> BatchNorm -> ReLU -> dropout -> Linear(h1, h2) -> BatchNorm ->
    ReLU -> dropout -> Linear(h2, k)`` with k = 4 (``dx, dy, dz, dyaw``) and k = 2 (``roll,
    pitch``). Both read the same input, so their first layers stacked are one ``Linear(D, 2·h1)``
    (features ``[:h1]`` belong to the translation-yaw head, ``[h1:]`` to the roll-pitch head);
    BatchNorm and the activations act per feature, so one layer of twice the width is exactly the
    two; the second and output layers are block-diagonal. :meth:`fused` assembles those weights
    once per rollout and :meth:`step` then runs both heads in 9 operations instead of 20.
    :meth:`forward_separately` computes the heads one by one (the reference the tests compare to).
    The output is in target order ``[dx, dy, dz, roll, pitch, dyaw]``.
    """

    def __init__(self, in_dim: int, widths: tuple[int, int], dropout: float) -> None:
        super().__init__()
        h1, h2 = widths
        self.h1, self.h2, self.p = h1, h2, dropout
        self.fc1 = nn.Linear(in_dim, 2 * h1)
        self.bn1 = nn.BatchNorm1d(2 * h1)
        self.fc2_weight = nn.Parameter(torch.empty(2, h2, h1))  # [translation-yaw, roll-pitch] blocks
        self.fc2_bias = nn.Parameter(torch.empty(2 * h2))
        self.bn2 = nn.BatchNorm1d(2 * h2)
        self.out_translation_yaw = nn.Linear(h2, len(TRANSLATION_YAW_COLUMNS))
        self.out_roll_pitch = nn.Linear(h2, len(ROLL_PITCH_COLUMNS))
        bound = 1.0 / math.sqrt(h1)  # nn.Linear(h1, h2)'s default initialisation, per block
        nn.init.uniform_(self.fc2_weight, -bound, bound)
        nn.init.uniform_(self.fc2_bias, -bound, bound)
        # rows of block_diag(translation-yaw (4), roll-pitch (2)) -> target order
        order = list(TRANSLATION_YAW_COLUMNS) + list(ROLL_PITCH_COLUMNS)  # target column of each row
        self.register_buffer("to_target", torch.tensor([order.index(c) for c in range(6)]), persistent=False)

    def fused(self) -> tuple[Tensor, Tensor, Tensor]:
        """Block-diagonal second layer (2·h2, 2·h1) and output layer (6, 2·h2) + bias (6,), target order."""
        w2 = torch.block_diag(self.fc2_weight[0], self.fc2_weight[1])
        w3 = torch.block_diag(self.out_translation_yaw.weight, self.out_roll_pitch.weight)[self.to_target]
        b3 = torch.cat([self.out_translation_yaw.bias, self.out_roll_pitch.bias])[self.to_target]
        return w2, w3, b3

    def step(self, z: Tensor, fused: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        """(B, D) features -> (B, 6) normalised targets, with the weights of :meth:`fused`."""
        w2, w3, b3 = fused
        x = F.dropout(F.relu(self.bn1(self.fc1(z))), self.p, self.training)  # (B, 2·h1)
        x = F.dropout(F.relu(self.bn2(F.linear(x, w2, self.fc2_bias))), self.p, self.training)  # (B, 2·h2)
        return F.linear(x, w3, b3)  # (B, 6)

    def forward(self, z: Tensor) -> Tensor:
        return self.step(z, self.fused())

    def forward_separately(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """Each head on its own (the reference for :meth:`step`): ``[dx, dy, dz, dyaw]`` (B, 4) and
        ``[roll, pitch]`` (B, 2). Reads, never updates, the BatchNorm running statistics."""
        h1, h2 = self.h1, self.h2
        outs = []
        for k, out in enumerate((self.out_translation_yaw, self.out_roll_pitch)):
            s1, s2 = slice(k * h1, (k + 1) * h1), slice(k * h2, (k + 1) * h2)
            x = F.linear(z, self.fc1.weight[s1], self.fc1.bias[s1])  # (B, h1): this head's first layer
            x = F.dropout(F.relu(_batch_norm_slice(self.bn1, x, s1, self.training)), self.p, self.training)
            x = F.linear(x, self.fc2_weight[k], self.fc2_bias[s2])  # (B, h2)
            x = F.dropout(F.relu(_batch_norm_slice(self.bn2, x, s2, self.training)), self.p, self.training)
            outs.append(out(x))
        return outs[0], outs[1]


def _batch_norm_slice(bn: nn.BatchNorm1d, x: Tensor, sl: slice, training: bool) -> Tensor:
    """BatchNorm ``bn`` restricted to features ``sl``, without touching its running statistics."""
    return F.batch_norm(
        x, bn.running_mean[sl].clone(), bn.running_var[sl].clone(), bn.weight[sl], bn.bias[sl], training, 0.0, bn.eps
    )


class KinodynamicsNet(nn.Module):
    """State branch + action branch -> concatenated features -> two heads (paper §IV-C).

    Works in normalised units: ``(s_n (B, S), u_n (B, A)) -> y_n (B, 6)``.
    """

    def __init__(self, config: KinodynamicsConfig) -> None:
        super().__init__()
        self.config = config
        self.state_branch = Branch(config.state_dim, config.branch_widths)
        self.action_branch = Branch(config.action_dim, config.branch_widths)
        self.heads = TwoHeads(2 * config.branch_widths[1], config.head_widths, config.dropout)

    def forward(self, s: Tensor, u: Tensor) -> Tensor:
        return self.heads(torch.cat([self.state_branch(s), self.action_branch(u)], dim=-1))


class KinodynamicsModel(nn.Module):
    """A kinodynamics model of one vehicle in physical units: network + normalisation + rollout.

    ``forward(state (B, S), action (B, A)) -> target (B, 6)`` is one step in physical units (the
    interface :mod:`kinofleet.fleet.evaluate` takes from any model); :meth:`rollout` is the H-step
    autoregressive rollout (paper §IV-C) and :meth:`rollout_normalized` the same in normalised
    units (the training loss).

        >>> model = KinodynamicsModel(KinodynamicsConfig(), Normalization.fit(trajs))  # doctest: +SKIP
        >>> y = model.rollout(torch.tensor(w.state0), torch.tensor(w.actions))          # doctest: +SKIP
        >>> model.save("models/car"); KinodynamicsModel.load("models/car")              # doctest: +SKIP
    """

    def __init__(self, config: KinodynamicsConfig, normalization: Normalization) -> None:
        super().__init__()
        self.config = config
        self.normalization = normalization
        self.net = KinodynamicsNet(config)
        f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        n = normalization
        if len(n.state_mean) != config.state_dim or len(n.action_mean) != config.action_dim:
            raise ValueError(
                f"normalisation has {len(n.state_mean)} state / {len(n.action_mean)} action features, "
                f"the model {config.state_dim} / {config.action_dim}"
            )
        for name in n.__dataclass_fields__:
            self.register_buffer(name, f32(getattr(n, name)), persistent=False)
        # next_state is linear in the target (selection and 1/dt scaling): s = y @ M + m0. In
        # normalised units s_n = y_n @ W + b, with W = diag(y_std) M / s_std and
        # b = (y_mean @ M + m0 - s_mean) / s_std -- one addmm per rollout step.
        eye = torch.eye(6, dtype=torch.float64)
        m0 = next_state(torch.zeros(1, 6, dtype=torch.float64), extended=config.extended)[0]  # (S,)
        m = next_state(eye, extended=config.extended) - m0  # (6, S)
        d = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
        w = d(n.target_std)[:, None] * m / d(n.state_std)[None, :]
        b = (d(n.target_mean) @ m + m0 - d(n.state_mean)) / d(n.state_std)
        self.register_buffer("next_state_weight", w.float(), persistent=False)  # (6, S)
        self.register_buffer("next_state_bias", b.float(), persistent=False)  # (S,)

    # -- normalisation --
    def normalize_state(self, s: Tensor) -> Tensor:
        return (s - self.state_mean) / self.state_std

    def normalize_action(self, u: Tensor) -> Tensor:
        return (u - self.action_mean) / self.action_std

    def normalize_target(self, y: Tensor) -> Tensor:
        return (y - self.target_mean) / self.target_std

    def denormalize_target(self, y_n: Tensor) -> Tensor:
        return y_n * self.target_std + self.target_mean

    # -- prediction --
    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        """One step in physical units: (B, S), (B, A) -> (B, 6) targets."""
        return self.denormalize_target(self.net(self.normalize_state(state), self.normalize_action(action)))

    def rollout_normalized(self, s0: Tensor, actions: Tensor) -> Tensor:
        """Autoregressive rollout in normalised units: s0 (B, S), actions (B, H, A) -> targets (B, H, 6).

        The state at step h+1 is ``next_state`` of the target predicted at step h (docs/protocol.md §3).
        """
        net = self.net
        b, h, a = actions.shape
        # all steps at once, unbound (not indexed per step: the backward stacks once, no zero-fill per step)
        act = net.action_branch(actions.reshape(b * h, a)).reshape(b, h, -1).unbind(1)  # H x (B, D/2)
        fused = net.heads.fused()
        w, bias = self.next_state_weight, self.next_state_bias
        s = s0
        out = []
        for k in range(h):
            y = net.heads.step(torch.cat([net.state_branch(s), act[k]], dim=1), fused)  # (B, 6)
            out.append(y)
            s = torch.addmm(bias, y, w)  # (B, S): next state from the predicted target
        return torch.stack(out, dim=1)  # (B, H, 6)

    def rollout(self, state0: Tensor, actions: Tensor) -> Tensor:
        """Autoregressive rollout in physical units: (B, S), (B, H, A) -> (B, H, 6) targets."""
        return self.denormalize_target(
            self.rollout_normalized(self.normalize_state(state0), self.normalize_action(actions))
        )

    # -- checkpoints --
    def save(self, model_dir: str | Path, record: dict | None = None) -> Path:
        """Write ``model.safetensors`` then ``config.json`` (atomically) into ``model_dir``."""
        fields = {"model": self.config.to_json(), **model_io_fields(self.config.extended, self.normalization, HORIZON)}
        return save_model_folder(self, model_dir, FORMAT, FORMAT_VERSION, {**fields, **(record or {})})

    @classmethod
    def load(cls, model_dir: str | Path) -> KinodynamicsModel:
        """Rebuild a saved model (in eval mode); :class:`KinofleetError` on anything malformed."""
        model, _ = load_model(model_dir)
        return model


def load_model(model_dir: str | Path) -> tuple[KinodynamicsModel, dict]:
    """``(model in eval mode, config.json contents)`` of a saved model folder."""
    model_dir = Path(model_dir)
    meta = read_model_config(model_dir, FORMAT, FORMAT_VERSION, ("model", "normalization", "weights", "state_kind"),
                             "a kinodynamics model")  # fmt: skip
    path = model_dir / CONFIG_FILE
    what = "field 'model' is malformed"
    try:
        config = KinodynamicsConfig.from_json(meta["model"])
        what = "field 'normalization' is malformed"
        norm = Normalization.from_json(meta["normalization"])
        what = "fields 'model' and 'normalization' do not fit together"
        model = KinodynamicsModel(config, norm)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise KinofleetError(f"{path}: {what} ({e})") from None
    if meta["state_kind"] != config.state_kind:
        raise KinofleetError(
            f"{path}: state_kind {meta['state_kind']!r} contradicts model.state_dim {config.state_dim}"
        )
    load_weights(model, model_dir, meta)
    return model, meta


def rollout_sample_losses(model: KinodynamicsModel, s0: Tensor, actions: Tensor, targets: Tensor) -> Tensor:
    """Per-window rollout MSE on normalised targets (mean over H and the 6 targets): (B,)."""
    return (model.rollout_normalized(s0, actions) - targets).pow(2).mean(dim=(1, 2))


@torch.no_grad()
def evaluate_loss(
    model: KinodynamicsModel, store: WindowStore, windows: Tensor | None = None, chunk: int = 8192
) -> float:
    """Mean rollout loss (normalised targets) of ``model`` in eval mode over ``windows`` of ``store``."""
    was = model.training
    model.eval()
    idx = torch.arange(len(store)) if windows is None else windows
    total = 0.0
    for i in range(0, len(idx), chunk):
        total += float(rollout_sample_losses(model, *store.gather(idx[i : i + chunk])).sum())
    model.train(was)
    return total / len(idx)
