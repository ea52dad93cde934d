"""Kinodynamics model ``f_θ(s_t, u_t) -> y_t``, its H-step rollout, trainer and checkpoints
(paper §IV-C, docs/protocol.md §6).

The network (:class:`KinodynamicsNet`) works in normalised units: a state branch and an action
branch, each two layers {8, 16} with LayerNorm and Tanh, concatenated, then two heads — the
translation-yaw head predicting ``[dx, dy, dz, dyaw]`` and the roll-pitch head predicting
``[roll, pitch]`` — each two layers {32, 16} with BatchNorm, ReLU and dropout and a linear output.
:class:`KinodynamicsModel` wraps it with the normalisation of its training data (kept out of the
network, as mbrl-lib does) and the autoregressive rollout: each predicted target becomes the next
state through :func:`kinofleet.transitions.next_state`, exactly as the data defines the state
(docs/protocol.md §3). Training minimises the rollout MSE on normalised targets over ``H = 16`` steps (Adam
1e-3) with validation-based early stopping; a checkpoint folder holds ``model.safetensors`` and a
``config.json`` with the format version, kinofleet version, architecture, normalisation, state kind
and training record, and :meth:`KinodynamicsModel.load` rebuilds the model from it alone.

    >>> trajs = FleetDataset.open("fleet").transitions("train1")          # doctest: +SKIP
    >>> result = train_model(trajs[:-20], trajs[-20:], seed=0)            # doctest: +SKIP
    >>> result.model.save("models/train1", record=result.record)          # doctest: +SKIP
    >>> model = KinodynamicsModel.load("models/train1")                   # doctest: +SKIP
    >>> y = model.rollout(state0, actions)  # (B, S), (B, H, 2) -> (B, H, 6), physical units

Speed (docs/protocol.md §7: one rollout step is dominated by per-operation overhead): the two heads are
evaluated as one block-diagonal network — the same maths in a third of the kernel launches — the
action branch runs once over all H steps, the next-state map is a single ``addmm`` and training
gathers windows from flat preloaded tensors with preallocated index tensors.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kinofleet import __version__
from kinofleet.errors import KinofleetError
from kinofleet.transitions import (
    ACTION_NAMES,
    TARGET_NAMES,
    Normalization,
    Transitions,
    next_state,
    state_names,
)

FORMAT = "kinofleet-kinodynamics-model"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
HORIZON = 16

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
    interface :mod:`kinofleet.evaluate` takes from any model); :meth:`rollout` is the H-step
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
        act = net.action_branch(actions.reshape(b * h, a)).reshape(b, h, -1)  # (B, H, D/2): all steps at once
        fused = net.heads.fused()
        w, bias = self.next_state_weight, self.next_state_bias
        s = s0
        out = []
        for k in range(h):
            y = net.heads.step(torch.cat([net.state_branch(s), act[:, k]], dim=1), fused)  # (B, 6)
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
        fields = {
            "model": self.config.to_json(),
            "state_kind": self.config.state_kind,
            "state_names": list(state_names(self.config.extended)),
            "action_names": list(ACTION_NAMES),
            "target_names": list(TARGET_NAMES),
            "horizon": HORIZON,
            "normalization": self.normalization.to_json(),
        }
        return save_model_folder(self, model_dir, FORMAT, FORMAT_VERSION, {**fields, **(record or {})})

    @classmethod
    def load(cls, model_dir: str | Path) -> KinodynamicsModel:
        """Rebuild a saved model (in eval mode); :class:`KinofleetError` on anything malformed."""
        model, _ = load_model(model_dir)
        return model


def read_model_config(
    model_dir: str | Path,
    fmt: str = FORMAT,
    version: int = FORMAT_VERSION,
    required: Sequence[str] = ("model", "normalization", "weights", "state_kind"),
    kind: str = "a kinodynamics model",
) -> dict:
    """The validated ``config.json`` of a model folder (format, version and ``required`` fields checked)."""
    model_dir = Path(model_dir)
    path = model_dir / CONFIG_FILE
    if not model_dir.is_dir():
        why = "it is a file" if model_dir.exists() else "it does not exist"
        raise KinofleetError(f"{model_dir}: not {kind} folder ({why})")
    if not path.is_file():
        raise KinofleetError(f"{path}: missing; {kind} folder holds {CONFIG_FILE} and {WEIGHTS_FILE}")
    from kinofleet.dataset import read_versioned_json

    meta = read_versioned_json(path, fmt, version)
    for key in required:
        if key not in meta:
            raise KinofleetError(f"{path}: missing field {key!r}")
    return meta


def load_model(model_dir: str | Path) -> tuple[KinodynamicsModel, dict]:
    """``(model in eval mode, config.json contents)`` of a saved model folder."""
    model_dir = Path(model_dir)
    meta = read_model_config(model_dir)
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


def save_model_folder(model: nn.Module, model_dir: str | Path, fmt: str, version: int, fields: dict) -> Path:
    """Write ``model``'s weights (safetensors) then ``config.json`` (format, versions, ``fields``), atomically.

    Every model folder kinofleet writes goes through here; :func:`load_weights` reads the weights back.
    """
    from safetensors.torch import save as st_save

    from kinofleet.dataset import atomic_write_bytes, atomic_write_json

    model_dir = Path(model_dir)
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    blob = st_save(tensors, metadata={"format": fmt, "format_version": str(version)})
    atomic_write_bytes(model_dir / WEIGHTS_FILE, blob)
    meta = {
        "format": fmt,
        "format_version": version,
        "kinofleet_version": __version__,
        **fields,
        "weights": {"file": WEIGHTS_FILE, "sha256": hashlib.sha256(blob).hexdigest(), "tensors": len(tensors)},
    }
    atomic_write_json(model_dir / CONFIG_FILE, meta)
    return model_dir


def load_weights(model: nn.Module, model_dir: str | Path, meta: dict) -> None:
    """Load ``meta["weights"]`` (safetensors, sha256-checked) of a model folder into ``model``, then eval mode.

    Shared by every model folder kinofleet writes; :class:`KinofleetError` names the file and what is wrong.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    config_path = Path(model_dir) / CONFIG_FILE
    if not isinstance(meta.get("weights"), dict):
        raise KinofleetError(f"{config_path}: field 'weights' must be an object with 'file' and 'sha256'")
    wpath = Path(model_dir) / str(meta["weights"].get("file", WEIGHTS_FILE))
    if not wpath.is_file():
        raise KinofleetError(f"{wpath}: missing weights file of the model")
    blob = wpath.read_bytes()
    sha = meta["weights"].get("sha256")
    if sha is not None and hashlib.sha256(blob).hexdigest() != sha:
        raise KinofleetError(
            f"{wpath}: sha256 differs from the one in {CONFIG_FILE}; the file was replaced or is corrupt"
        )
    try:
        tensors = st_load(blob)
    except (SafetensorError, ValueError, OSError) as e:
        raise KinofleetError(f"{wpath}: not a readable safetensors file ({e})") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise KinofleetError(
            f"{wpath}: tensors do not match the architecture (missing {missing[:3]}, unexpected {extra[:3]})"
        )
    for k, v in tensors.items():
        if v.shape != expected[k].shape:
            raise KinofleetError(
                f"{wpath}: tensor {k!r} has shape {tuple(v.shape)}, expected {tuple(expected[k].shape)}"
            )
    model.load_state_dict(tensors)
    model.eval()


# --- data: flat window store ----------------------------------------------------------------
@dataclass(frozen=True)
class WindowStore:
    """H-step windows of a set of trajectories, as flat normalised tensors plus window starts.

    Storing transitions once (N rows) instead of materialised windows (W × H rows) keeps a
    400-trajectory vehicle at a few MB; :meth:`gather` builds a batch of windows with three
    ``index_select``-like operations.
    """

    states: Tensor  # (N, S) normalised
    actions: Tensor  # (N, A) normalised
    targets: Tensor  # (N, 6) normalised
    starts: Tensor  # (W,) int64: row of each window's first transition
    window_traj: Tensor  # (W,) int64: index (in the given list) of each window's trajectory
    horizon: int
    offsets: Tensor  # (H,) int64: 0..H-1

    @classmethod
    def build(cls, trajs: Sequence[Transitions], norm: Normalization, horizon: int = HORIZON, stride: int = 1):
        s, a, y, starts, owner = [], [], [], [], []
        row = 0
        for i, tr in enumerate(trajs):
            n = len(tr)
            if n >= horizon:
                st = np.arange(0, n - horizon + 1, stride) + row
                starts.append(st)
                owner.append(np.full(len(st), i))
            s.append((tr.states - norm.state_mean) / norm.state_std)
            a.append((tr.actions - norm.action_mean) / norm.action_std)
            y.append((tr.targets - norm.target_mean) / norm.target_std)
            row += n
        if not starts:
            raise KinofleetError(f"no trajectory has the {horizon + 2} logged steps one {horizon}-step window needs")
        f32 = lambda x: torch.as_tensor(np.concatenate(x), dtype=torch.float32)  # noqa: E731
        return cls(
            f32(s), f32(a), f32(y),
            torch.as_tensor(np.concatenate(starts), dtype=torch.int64),
            torch.as_tensor(np.concatenate(owner), dtype=torch.int64),
            horizon, torch.arange(horizon),
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.starts)

    def gather(self, windows: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Window indices (B,) -> s0 (B, S), actions (B, H, A), targets (B, H, 6), normalised."""
        first = self.starts[windows]  # (B,)
        rows = first[:, None] + self.offsets  # (B, H)
        return self.states[first], self.actions[rows], self.targets[rows]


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


# --- training -------------------------------------------------------------------------------
class BestWeights:
    """Early-stopping bookkeeping shared by every trainer: the weights at the best held-out score.

    :meth:`update` is called at each evaluation with the score; it keeps a copy of the module's
    state when the score improves (lower, or higher with ``maximize``; by more than ``min_delta``)
    and counts the evaluations since. :attr:`exhausted` says when ``patience`` evaluations in a
    row have not improved (never, for ``patience=None``); :meth:`restore` loads the kept weights.
    ``keep_weights=False`` tracks the best score and step only (e.g. adaptation without
    selecting the best checkpoint).
    """

    def __init__(
        self, *, patience: int | None = None, maximize: bool = False, min_delta: float = 0.0, keep_weights: bool = True
    ) -> None:
        self.patience, self.maximize, self.min_delta, self.keep_weights = patience, maximize, min_delta, keep_weights
        self.value = -math.inf if maximize else math.inf
        self.step = 0
        self.state: dict[str, Tensor] | None = None
        self.since = 0  # evaluations since the best

    def update(self, step: int, value: float, module: nn.Module, *, force: bool = False) -> bool:
        """Record the score at ``step``; True (and a copy of ``module``'s state) when it is the best.

        ``force`` makes it the best whatever its value (the starting point of a fine-tuning, which
        is returned if nothing beats it — even when its score is not finite).
        """
        better = value > self.value + self.min_delta if self.maximize else value < self.value - self.min_delta
        if better or force:
            self.value, self.step, self.since = value, step, 0
            if self.keep_weights:
                self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}
        else:
            self.since += 1
        return better

    @property
    def exhausted(self) -> bool:
        return self.patience is not None and self.since >= self.patience

    def restore(self, module: nn.Module) -> bool:
        """Load the kept weights into ``module``; False when none were kept (no evaluation improved)."""
        if self.state is None:
            return False
        module.load_state_dict(self.state)
        return True


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (None: leave as is), restoring the count afterwards.

    The rollout is a long chain of small operations (docs/protocol.md §7): one thread per process is as fast
    as two on an idle machine and many times faster on a busy one (measured: 60 training steps,
    batch 32, took 1.4 s with one thread and 24 s with two on a loaded 2-core machine).
    """
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :func:`train_model` (docs/protocol.md §6); recorded in the checkpoint."""

    steps: int = 3000  # maximum gradient steps (docs/protocol.md §6 prototype: 3000 at batch 256)
    batch_size: int = 256  # windows per step
    lr: float = 1e-3  # Adam (paper §IV-C)
    horizon: int = HORIZON  # rollout steps of the loss (paper: T_pred = 16)
    eval_every: int = 100  # steps between validation evaluations
    patience: int = 10  # evaluations without improvement before stopping early
    val_fraction: float = 0.1  # share of trajectories held out for validation (at least one)
    val_windows: int = 4096  # at most this many validation windows (evenly spaced, for speed)

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrainResult:
    model: KinodynamicsModel
    record: dict  # training record, stored under "training" in config.json


def split_trajectories(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Seeded split of trajectory indices 0..n-1 into (train, validation); no validation if n < 2."""
    if n < 2:
        return list(range(n)), []
    n_val = min(n - 1, max(1, round(n * val_fraction)))
    perm = rng.permutation(n)
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def torch_seed(seed: int, *key: int) -> int:
    """A 63-bit torch seed from ``seed`` and an optional key (independent streams per purpose)."""
    return int(np.random.SeedSequence([seed, *key]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def train_model(
    train_trajs: Sequence[Transitions],
    val_trajs: Sequence[Transitions] = (),
    *,
    seed: int,
    config: TrainConfig = TrainConfig(),  # noqa: B008
    model_config: KinodynamicsConfig | None = None,
    progress: Callable[[int], None] | None = None,
    threads: int | None = 1,
) -> TrainResult:
    """Train a kinodynamics model on one vehicle's trajectories (paper §IV-C, docs/protocol.md §6).

    Minimises the H-step rollout MSE on targets normalised by the training data's statistics, with
    Adam; every ``eval_every`` steps the validation rollout loss is measured, the best parameters
    are kept and training stops after ``patience`` evaluations without improvement (without
    validation trajectories it runs all ``steps``). Runs on ``threads`` torch threads (see
    :func:`torch_threads`); deterministic for a given ``seed`` and thread count, and the caller's
    global torch RNG is left untouched. ``progress(n)`` gets step counts.
    """
    train_trajs = list(train_trajs)
    val_trajs = list(val_trajs)
    if not train_trajs:
        raise KinofleetError("no training trajectories")
    extended = train_trajs[0].states.shape[1] == 5
    model_config = model_config or KinodynamicsConfig.for_state(extended)
    if model_config.state_dim != train_trajs[0].states.shape[1]:
        raise ValueError(
            f"model expects {model_config.state_dim} state features, data has {train_trajs[0].states.shape[1]}"
        )
    t0 = time.perf_counter()
    norm = Normalization.fit(train_trajs)
    store = WindowStore.build(train_trajs, norm, config.horizon)
    val_store = val_idx = None
    if val_trajs:
        val_store = WindowStore.build(val_trajs, norm, config.horizon)
        val_idx = evenly_spaced(len(val_store), config.val_windows)
    gen = torch.Generator().manual_seed(torch_seed(seed, 1))
    with torch.random.fork_rng(devices=[]), torch_threads(threads):
        torch.manual_seed(torch_seed(seed, 0))  # initial weights and dropout masks
        model = KinodynamicsModel(model_config, norm)
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)
        grad = flat_grad_buffer(model)
        best = BestWeights(patience=config.patience)
        curve: list[dict] = []
        running, n_run, reported = 0.0, 0, 0
        step = 0
        for step in range(1, config.steps + 1):
            windows = torch.randint(len(store), (config.batch_size,), generator=gen)
            loss = rollout_sample_losses(model, *store.gather(windows)).mean()
            grad.zero_()
            loss.backward()
            opt.step()
            running += float(loss.detach())
            n_run += 1
            if step % config.eval_every == 0 or step == config.steps:
                point = {"step": step, "train_loss": running / n_run}
                running, n_run = 0.0, 0
                if val_store is not None:
                    point["val_loss"] = val = evaluate_loss(model, val_store, val_idx)
                    best.update(step, val, model)
                curve.append(point)
                if progress:
                    progress(step - reported)
                    reported = step
                if best.exhausted:
                    break
    kept = best.restore(model)
    model.eval()
    record = {
        "training": {
            "kind": "supervised",
            "seed": seed,
            "settings": config.to_json(),
            "steps_run": step,
            "best_step": best.step if kept else step,
            "best_val_loss": best.value if kept else None,
            "train_trajectories": len(train_trajs),
            "val_trajectories": len(val_trajs),
            "train_windows": len(store),
            "wall_s": time.perf_counter() - t0,
            "curve": curve,
        }
    }
    return TrainResult(model, record)


def flat_grad_buffer(model: nn.Module) -> Tensor:
    """One flat (P,) gradient tensor whose slices are every parameter's ``.grad``.

    Backward accumulates into existing ``.grad`` tensors in place, so after ``buffer.zero_()`` and
    ``loss.backward()`` the buffer is the whole gradient: zeroing is one operation and the gradient
    projection of adaptation works on it directly, with no flatten/unflatten copies.
    """
    params = [p for p in model.parameters() if p.requires_grad]
    buffer = torch.zeros(sum(p.numel() for p in params), dtype=params[0].dtype)
    offset = 0
    for p in params:
        p.grad = buffer[offset : offset + p.numel()].view_as(p)
        offset += p.numel()
    return buffer


def evenly_spaced(n: int, k: int) -> Tensor:
    """At most ``k`` indices spread evenly over 0..n-1 (all of them if n <= k)."""
    if n <= k:
        return torch.arange(n)
    return torch.as_tensor(np.linspace(0, n - 1, k).round().astype(np.int64))


# --- one model per fleet vehicle (the knowledge base's "mobility neighbour models") ----------
def vehicle_seed(seed: int, name: str) -> int:
    """Seed of one vehicle's model: independent of worker count and of the order of vehicles."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{name}".encode()).digest()[:4], "little")


def train_vehicle(
    fleet_root: str | Path,
    name: str,
    out_dir: str | Path,
    *,
    seed: int,
    config: TrainConfig = TrainConfig(),  # noqa: B008
    extended: bool = False,
    trajectories: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Train the model of vehicle ``name`` of the fleet at ``fleet_root`` and save it to ``out_dir``.

    Uses the first ``trajectories`` trajectories (default all), of which a seeded ``val_fraction``
    is held out for early stopping. Returns the training record.
    """
    from kinofleet.dataset import FleetDataset

    fleet = FleetDataset.open(fleet_root)
    entry = fleet.vehicle(name)
    n = entry.trajectories if trajectories is None else trajectories
    if not 1 <= n <= entry.trajectories:
        raise KinofleetError(
            f"{Path(fleet_root) / 'fleet.json'}: vehicle {name!r} has {entry.trajectories} trajectories, "
            f"--trajectories asks for {n}"
        )
    trajs = fleet.transitions(name, list(range(n)), extended=extended)
    vseed = vehicle_seed(seed, name)
    tr_idx, val_idx = split_trajectories(n, config.val_fraction, np.random.default_rng(vseed))
    try:
        result = train_model(
            [trajs[i] for i in tr_idx], [trajs[i] for i in val_idx], seed=vseed, config=config,
            model_config=KinodynamicsConfig.for_state(extended), progress=progress,
        )  # fmt: skip
    except KinofleetError as e:  # e.g. trajectories too short for one window: say whose
        raise KinofleetError(f"{Path(fleet_root)}: vehicle {name!r}: {e}") from None
    rec = result.record
    rec["training"].update(seed=seed, vehicle_seed=vseed)
    rec["vehicle"] = {
        "name": name,
        "embodiment": entry.spec.embodiment,
        "configuration": None if entry.spec.configuration is None else list(entry.spec.configuration),
    }
    rec["data"] = {
        "dataset": str(Path(fleet_root).resolve()),
        "dataset_sha256": entry.sha256,
        "vehicle": name,
        "train_trajectories": tr_idx,
        "val_trajectories": val_idx,
    }
    rec["metric_scales"] = {k: float(v) for k, v in zip(TARGET_NAMES, fleet.metric_scales)}
    rec["metric_scales_source"] = f"fleet {Path(fleet_root).resolve()}"
    result.model.save(out_dir, record=rec)
    return rec


def _train_vehicle_unit(args: tuple) -> dict:
    """One unit of work for a backend: train one vehicle's model on one torch thread."""
    fleet_root, name, out_dir, seed, config, extended = args
    with torch_threads(1):
        return train_vehicle(fleet_root, name, out_dir, seed=seed, config=config, extended=extended)


def train_fleet_models(
    fleet,
    out_dir: str | Path,
    *,
    seed: int,
    steps: int | None = None,
    extended: bool = False,
    workers: int | None = None,
    config: TrainConfig | None = None,
    progress: Callable[[int], None] | None = None,
    backend=None,
    address: str | None = None,
) -> dict[str, dict]:
    """Train one model per vehicle of ``fleet`` (a FleetDataset) into ``out_dir/NAME/``.

    Each vehicle's model sees only its own trajectories (a seeded validation split held out for
    early stopping) — the knowledge base's mobility-neighbour models (docs/protocol.md §6). Vehicles are the
    units of work of ``backend`` (:func:`kinofleet.backends.map_on`: an open backend, ``"local"``
    — default, a process pool of ``workers`` — or ``"ray"`` at ``address``), one torch thread each
    (docs/protocol.md §6: faster than two threads in one process), so results are identical for any
    ``workers`` and backend; a vehicle whose worker dies is retried, then named. Workers read the
    fleet and write the models at these paths (on a cluster: storage every node mounts).
    ``progress(n)`` is called with 1 after each finished vehicle. Returns ``{name: record}``.
    """
    from kinofleet.backends import map_on

    config = config or TrainConfig()
    if steps is not None:
        if steps < 1:
            raise KinofleetError(f"--steps: expected a positive count, got {steps}")
        config = TrainConfig(**{**config.to_json(), "steps": steps})
    out_dir = Path(out_dir)
    tasks = [(str(fleet.root), name, str(out_dir / name), seed, config, extended) for name in fleet.names]
    records = map_on(
        backend, _train_vehicle_unit, tasks, workers=workers, address=address, preload=["kinofleet.dynamics"],
        describe=lambda t: f"vehicle {t[1]} (model training)", progress=(lambda _i: progress(1)) if progress else None,
    )  # fmt: skip
    return dict(zip(fleet.names, records))
