"""AnyCar: a universal history-conditioned dynamics Transformer (paper §VI, docs/protocol.md §9; Xiao et al. 2025).

One model for the whole fleet, with no vehicle identity: what the vehicle is must be read from
the last K steps of its own driving. A window whose targets are ``y_t .. y_{t+H-1}`` is predicted
from the K transitions before it (rows ``t-K .. t-1``) and the H future actions ``u_t ..
u_{t+H-1}``, all H targets in one pass (no autoregressive rollout):

- **history tokens**: for every history step j a *state token* ``x_j = [s_j, y_j]`` (our state and
  the observed pose change from j to j+1 — AnyCar's ``[dx, dy, dyaw, vx, vy, wz]`` is exactly
  such a mix of velocities and pose increments; ``s_t`` itself is ``next_state(y_{t-1})``, so the
  history holds the current state) and an *action token* ``u_j``, each embedded by its own linear
  layer to width D = 64, interleaved ``x_{t-K}, u_{t-K}, …, x_{t-1}, u_{t-1}`` (2K tokens), plus
  learned positional encodings;
- **queries**: the H future actions through the same action embedding (as the public AnyCar
  code), plus learned query positions;
- **decoder**: 2 pre-LayerNorm blocks of causal self-attention over the queries, cross-attention
  to the history tokens and an MLP (256, GELU), 4 heads, dropout 0.1; a final LayerNorm and a
  linear layer give the H normalised targets. Dropout acts on the residual branches, not on the
  attention weights: attention dropout forces PyTorch's slow unfused attention path on CPU (measured
  ~30 % of a training step for bernoulli masks alone).

Speed on one CPU core: the history tokens are a linear function of the inputs (embedding plus
position, no normalisation or dropout before the cross-attention), so the key/value projections
of both blocks are folded into the embeddings — one ``(K, S+6+A) @ (S+6+A, 2·L·2D)`` matmul per
window builds every key and value of every block, already interleaved, instead of embedding 2K
tokens to width D and projecting them twice. :meth:`AnyCarNet.forward_reference` computes the
same net the plain way (the reference the tests compare to). Attention runs through
``scaled_dot_product_attention`` (``is_causal`` for the queries), batch first, one thread.

    >>> record = pretrain("fleet", "anycar", profile="quick", seed=0)               # doctest: +SKIP
    >>> record = finetune_dir("anycar", new_trajs[:3], "anycar-new", seed=0)       # doctest: +SKIP
    >>> model, meta = load_anycar("anycar-new")                                    # doctest: +SKIP
    >>> evaluate_model(model, test_trajs, scales, min_start=model.history)         # doctest: +SKIP
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kinofleet.dynamics import (
    BestWeights,
    evenly_spaced,
    flat_grad_buffer,
    load_weights,
    read_model_config,
    save_model_folder,
    split_trajectories,
    torch_seed,
    torch_threads,
    vehicle_seed,
)
from kinofleet.errors import KinofleetError
from kinofleet.transitions import ACTION_NAMES, TARGET_NAMES, Normalization, Transitions, state_names, window_starts

FORMAT = "kinofleet-anycar-model"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
ACTION_DIM = len(ACTION_NAMES)
TARGET_DIM = len(TARGET_NAMES)


# --- configuration ---------------------------------------------------------------------------
@dataclass(frozen=True)
class AnyCarConfig:
    """Architecture, pre-training and fine-tuning settings of AnyCar (docs/protocol.md §9); stored in every checkpoint."""

    # architecture (the public AnyCar settings, history and horizon scaled from 50 Hz to 20 Hz)
    history: int = 100  # K: history steps before a window (100 = 5 s at 20 Hz; AnyCar: 250 at 50 Hz)
    horizon: int = 16  # H: future actions / predicted targets per window (docs/protocol.md §8)
    extended: bool = False  # state kind: False = the paper's 4 features, True = adds v_lat (docs/protocol.md §3)
    width: int = 64  # D: token width
    heads: int = 4  # attention heads (self and cross)
    layers: int = 2  # decoder blocks
    mlp: int = 256  # hidden width of each block's MLP (GELU)
    dropout: float = 0.1  # residual branches (attention and MLP outputs), training only; not attention weights
    # pre-training on the union of the fleet
    steps: int = 5000  # gradient steps (the CPU budget, docs/decisions.md)
    batch_size: int = 128  # windows per step
    lr: float = 5e-4  # AdamW peak learning rate (AnyCar)
    warmup_steps: int = 500  # linear warm-up from 0 to lr (AnyCar)
    schedule: str = "cosine"  # after warm-up: "cosine" decay to 0 or "constant"
    weight_decay: float = 1e-4  # AdamW (AnyCar)
    eval_every: int = 500  # steps between validation evaluations (the best parameters are kept)
    val_fraction: float = 0.02  # seeded share of each vehicle's trajectories held out for validation
    val_windows: int = 2048  # at most this many validation windows (evenly spaced)
    # fine-tuning on a new vehicle (all parameters, half new / half rehearsal windows)
    finetune_lr: float = 5e-5  # AdamW, constant (AnyCar)
    finetune_steps: int = 2000  # maximum steps (the 400-trajectory setting still improves at 1000, decisions)
    finetune_epochs: float = 30.0  # and at most this many passes over the new training windows (3 trajectories: 600)
    finetune_batch_size: int = 64  # windows per step, rehearsal_share of them from the fleet
    rehearsal_share: float = 0.5  # share of each fine-tuning batch drawn from the pre-training fleet
    finetune_eval_every: int = 50  # steps between evaluations on the held-out new windows
    finetune_patience: int = 6  # evaluations without improvement before stopping
    finetune_split_trajectories: int = 10  # from this many new trajectories on, hold out whole trajectories
    finetune_val_trajectories: float = 0.1  # ... a seeded share of them (at least one)
    finetune_val_time: float = 0.2  # below it: the last share of each trajectory's windows (time split)
    finetune_val_windows: int = 2048  # at most this many held-out windows per evaluation

    def __post_init__(self) -> None:
        ints = ("history", "horizon", "width", "heads", "layers", "mlp", "steps", "batch_size", "eval_every",
                "val_windows", "finetune_steps", "finetune_batch_size", "finetune_eval_every",
                "finetune_patience", "finetune_split_trajectories", "finetune_val_windows")  # fmt: skip
        for name in ints:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise KinofleetError(f"AnyCar setting {name!r}: expected a positive integer, got {v!r}")
        if self.width % self.heads:
            raise KinofleetError(f"AnyCar setting 'width' ({self.width}) must be a multiple of 'heads' ({self.heads})")
        if not isinstance(self.extended, bool):
            raise KinofleetError(f"AnyCar setting 'extended': expected true or false, got {self.extended!r}")
        if self.schedule not in ("cosine", "constant"):
            raise KinofleetError(f"AnyCar setting 'schedule': expected 'cosine' or 'constant', got {self.schedule!r}")
        if isinstance(self.warmup_steps, bool) or not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise KinofleetError(f"AnyCar setting 'warmup_steps': expected an integer >= 0, got {self.warmup_steps!r}")
        for name in ("lr", "finetune_lr"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise KinofleetError(f"AnyCar setting {name!r}: expected a positive number, got {v!r}")
        for name in ("dropout", "weight_decay", "val_fraction", "rehearsal_share"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0 <= v < 1:
                raise KinofleetError(f"AnyCar setting {name!r}: expected a number in [0, 1), got {v!r}")
        if not isinstance(self.finetune_epochs, (int, float)) or not self.finetune_epochs > 0:
            raise KinofleetError(
                f"AnyCar setting 'finetune_epochs': expected a positive number, got {self.finetune_epochs!r}"
            )
        for name in ("finetune_val_trajectories", "finetune_val_time"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0 < v < 1:
                raise KinofleetError(f"AnyCar setting {name!r}: expected a number in (0, 1), got {v!r}")

    @property
    def state_dim(self) -> int:
        return len(state_names(self.extended))

    @property
    def token_dim(self) -> int:
        """Features of one history row ``[s_j, y_j, u_j]``."""
        return self.state_dim + TARGET_DIM + ACTION_DIM

    def replace(self, **changes) -> AnyCarConfig:
        return AnyCarConfig(**{**asdict(self), **changes})

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict, where: str = "AnyCar config") -> AnyCarConfig:
        if not isinstance(d, dict):
            raise KinofleetError(f"{where}: expected an object of AnyCar settings")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise KinofleetError(f"{where}: unknown AnyCar setting(s) {', '.join(unknown)}")
        try:
            return cls(**d)
        except KinofleetError as e:
            raise KinofleetError(f"{where}: {e}") from None


# "quick": the test suite's end-to-end run (8 vehicles x ~10 short trajectories): <= 40 s pre-training,
# <= 10 s fine-tuning. "paper": K = 5 s, the step count that fits 20 min on one core (docs/decisions.md).
PROFILES: dict[str, AnyCarConfig] = {
    "quick": AnyCarConfig(
        history=20, steps=300, batch_size=64, warmup_steps=50, eval_every=100, val_fraction=0.1, val_windows=512,
        finetune_steps=80, finetune_batch_size=64, finetune_eval_every=10, finetune_patience=3,
        finetune_val_windows=512,
    ),
    "paper": AnyCarConfig(),
}  # fmt: skip


def profile_config(profile: str) -> AnyCarConfig:
    try:
        return PROFILES[profile]
    except KeyError:
        raise KinofleetError(f"--profile: expected one of {', '.join(PROFILES)}, got {profile!r}") from None


# --- network ---------------------------------------------------------------------------------
def _heads(x: Tensor, heads: int) -> Tensor:
    """(B, T, D) -> (B, heads, T, D / heads)."""
    b, t, d = x.shape
    return x.view(b, t, heads, d // heads).transpose(1, 2)


def _merge(x: Tensor) -> Tensor:
    """(B, heads, T, d) -> (B, T, heads·d)."""
    b, h, t, d = x.shape
    return x.transpose(1, 2).reshape(b, t, h * d)


class DecoderBlock(nn.Module):
    """Pre-LN decoder block: causal self-attention over the queries, cross-attention to the history, MLP.

    ``cross_kv`` is this block's key/value projection of the history tokens; :class:`AnyCarNet`
    folds it into the token embeddings, so :meth:`forward` takes the keys and values ready-made.
    """

    def __init__(self, width: int, heads: int, mlp: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.p = heads, dropout
        self.norm_self = nn.LayerNorm(width)
        self.self_qkv = nn.Linear(width, 3 * width)
        self.self_out = nn.Linear(width, width)
        self.norm_cross = nn.LayerNorm(width)
        self.cross_q = nn.Linear(width, width)
        self.cross_kv = nn.Linear(width, 2 * width)
        self.cross_out = nn.Linear(width, width)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp), nn.GELU(), nn.Linear(mlp, width))

    def forward(self, x: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """x (B, H, D) queries; k, v (B, heads, 2K, D/heads) of the history -> (B, H, D)."""
        p = self.p if self.training else 0.0
        q_s, k_s, v_s = (_heads(t, self.heads) for t in self.self_qkv(self.norm_self(x)).chunk(3, dim=-1))
        a = F.scaled_dot_product_attention(q_s, k_s, v_s, is_causal=True)  # (B, h, H, d)
        x = x + F.dropout(self.self_out(_merge(a)), p, self.training)
        q_c = _heads(self.cross_q(self.norm_cross(x)), self.heads)  # (B, h, H, d)
        a = F.scaled_dot_product_attention(q_c, k, v)  # (B, h, H, d)
        x = x + F.dropout(self.cross_out(_merge(a)), p, self.training)
        return x + F.dropout(self.mlp(self.norm_mlp(x)), p, self.training)


class AnyCarNet(nn.Module):
    """The AnyCar Transformer in normalised units (docs/protocol.md §9).

    ``forward(hist_x (B, K, S+6), hist_u (B, K, A), fut_u (B, h, A)) -> (B, h, 6)`` for any
    ``h <= H`` (the self-attention is causal, so the first h predictions do not depend on later
    queries). ``forward_tokens`` takes the history as one (B, K, S+6+A) tensor of rows
    ``[s_j, y_j, u_j]`` (what the training store gathers).
    """

    def __init__(self, config: AnyCarConfig) -> None:
        super().__init__()
        self.config = config
        d, k = config.width, config.history
        self.embed_state = nn.Linear(config.state_dim + TARGET_DIM, d)  # state tokens [s_j, y_j]
        self.embed_action = nn.Linear(ACTION_DIM, d)  # history action tokens and the queries
        self.history_pos = nn.Parameter(torch.randn(2 * k, d) * 0.02)  # interleaved x_j, u_j positions
        self.query_pos = nn.Parameter(torch.randn(config.horizon, d) * 0.02)
        self.blocks = nn.ModuleList(
            DecoderBlock(d, config.heads, config.mlp, config.dropout) for _ in range(config.layers)
        )
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, TARGET_DIM)

    def history_kv(self, hist: Tensor) -> list[tuple[Tensor, Tensor]]:
        """History rows (B, K, S+6+A) -> per block (keys, values), each (B, heads, 2K, D/heads).

        Token ``2j`` is ``embed_state(x_j) + pos[2j]``, token ``2j+1`` is ``embed_action(u_j) +
        pos[2j+1]``; keys/values are ``cross_kv(token)``. All linear, so with the stacked
        projection ``W`` (L·2D, D) one block-diagonal weight maps a row to its two tokens'
        keys/values: a (B, K, 2·L·2D) result *is* the interleaved (B, 2K, L·2D), a free view.
        """
        cfg = self.config
        b, k, _ = hist.shape
        sx = cfg.state_dim + TARGET_DIM
        w = torch.cat([blk.cross_kv.weight for blk in self.blocks])  # (L·2D, D)
        c = torch.cat([blk.cross_kv.bias for blk in self.blocks])  # (L·2D,)
        wx = w @ self.embed_state.weight  # (L·2D, S+6)
        wu = w @ self.embed_action.weight  # (L·2D, A)
        n = w.shape[0]
        row_w = torch.cat(  # (S+6+A, 2·L·2D): a row -> its state token's keys/values, then its action token's
            [torch.cat([wx, wx.new_zeros(n, ACTION_DIM)], 1), torch.cat([wu.new_zeros(n, sx), wu], 1)]
        ).T
        tok_bias = torch.stack([self.embed_state.bias, self.embed_action.bias]).repeat(k, 1)  # (2K, D)
        pos_kv = F.linear(self.history_pos[: 2 * k] + tok_bias, w, c)  # (2K, L·2D)
        # one fused multiply-add writes every key and value once: (B, K, 2·L·2D) == (B, 2K, L·2D)
        kv = torch.baddbmm(pos_kv.view(1, k, 2 * n), hist, row_w.expand(b, -1, -1))
        kv = kv.view(b, 2 * k, len(self.blocks), 2, cfg.heads, cfg.width // cfg.heads)  # (B, 2K, L, 2, h, d)
        # unbind (its backward is a stack) rather than slicing (whose backward zero-fills the whole tensor)
        return [tuple(t.transpose(1, 2) for t in layer.unbind(2)) for layer in kv.unbind(2)]

    def decode(self, kv: list[tuple[Tensor, Tensor]], fut_u: Tensor) -> Tensor:
        """Keys/values of the history and future actions (B, h, A) -> (B, h, 6)."""
        h = fut_u.shape[1]
        x = self.embed_action(fut_u) + self.query_pos[:h]  # (B, h, D)
        for blk, (k, v) in zip(self.blocks, kv):
            x = blk(x, k, v)
        return self.out(self.norm(x))  # (B, h, 6)

    def forward_tokens(self, hist: Tensor, fut_u: Tensor) -> Tensor:
        """History rows (B, K, S+6+A), future actions (B, h, A) -> (B, h, 6), all normalised."""
        return self.decode(self.history_kv(hist), fut_u)

    def forward(self, hist_x: Tensor, hist_u: Tensor, fut_u: Tensor) -> Tensor:
        """hist_x (B, K, S+6), hist_u (B, K, A), fut_u (B, h, A) -> (B, h, 6), all normalised."""
        return self.forward_tokens(torch.cat([hist_x, hist_u], dim=-1), fut_u)

    def forward_reference(self, hist_x: Tensor, hist_u: Tensor, fut_u: Tensor) -> Tensor:
        """The same net computed the plain way: embed, interleave, add positions, project per block."""
        b, k, _ = hist_x.shape
        tokens = torch.stack([self.embed_state(hist_x), self.embed_action(hist_u)], dim=2)  # (B, K, 2, D)
        memory = tokens.reshape(b, 2 * k, -1) + self.history_pos[: 2 * k]  # (B, 2K, D): x_0, u_0, x_1, ...
        kv = [tuple(_heads(t, self.config.heads) for t in blk.cross_kv(memory).chunk(2, -1)) for blk in self.blocks]
        return self.decode(kv, fut_u)


# --- model in physical units -----------------------------------------------------------------
class AnyCarModel(nn.Module):
    """AnyCar network + the per-channel normalisation of its training data, in physical units (docs/protocol.md §9).

    ``predict`` maps the K transitions before a window and its future actions to the window's H
    targets; ``predict_windows`` predicts every window of :func:`kinofleet.transitions.make_windows`
    (what :func:`kinofleet.evaluate.evaluate_model` calls).

        >>> model = AnyCarModel(PROFILES["paper"], Normalization.fit(trajs))              # doctest: +SKIP
        >>> y = model.predict(s[:, :100], u[:, :100], y[:, :100], u[:, 100:116])        # doctest: +SKIP
        >>> pred = model.predict_windows(test_trajs, min_start=100)                     # (W, 16, 6)  doctest: +SKIP
    """

    def __init__(self, config: AnyCarConfig, normalization: Normalization) -> None:
        super().__init__()
        self.config = config
        self.normalization = normalization
        n = normalization
        if len(n.state_mean) != config.state_dim or len(n.action_mean) != ACTION_DIM or len(n.target_mean) != 6:
            raise KinofleetError(
                f"AnyCar normalisation has {len(n.state_mean)} state / {len(n.action_mean)} action / "
                f"{len(n.target_mean)} target features, the model {config.state_dim} / {ACTION_DIM} / 6"
            )
        self.net = AnyCarNet(config)
        f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        for name in n.__dataclass_fields__:
            self.register_buffer(name, f32(getattr(n, name)), persistent=False)
        row_mean = np.concatenate([n.state_mean, n.target_mean, n.action_mean])
        row_std = np.concatenate([n.state_std, n.target_std, n.action_std])
        self.register_buffer("row_mean", f32(row_mean), persistent=False)  # (S+6+A,)
        self.register_buffer("row_std", f32(row_std), persistent=False)

    @property
    def history(self) -> int:
        return self.config.history

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def normalized_rows(self, states: np.ndarray, actions: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Transitions -> normalised history rows ``[s, y, u]`` (..., S+6+A), float32."""
        rows = np.concatenate([states, targets, actions], axis=-1)
        n = self.normalization
        mean = np.concatenate([n.state_mean, n.target_mean, n.action_mean])
        std = np.concatenate([n.state_std, n.target_std, n.action_std])
        return ((rows - mean) / std).astype(np.float32)

    def predict(self, hist_states, hist_actions, hist_targets, future_actions) -> Tensor:
        """Targets (B, h, 6) of a window from its K history transitions and h <= H future actions.

        ``hist_states`` (B, K, S), ``hist_actions`` (B, K, A), ``hist_targets`` (B, K, 6): the
        transitions ``t-K .. t-1``; ``future_actions`` (B, h, A): ``u_t .. u_{t+h-1}``. Physical units.
        """
        f32 = lambda x: torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=torch.float32)  # noqa: E731
        s, u, y, fu = (f32(x) for x in (hist_states, hist_actions, hist_targets, future_actions))
        cfg = self.config
        if s.ndim != 3 or u.ndim != 3 or y.ndim != 3 or fu.ndim != 3:
            raise KinofleetError("AnyCar predict: every input must be (B, steps, features)")
        if not s.shape[1] == u.shape[1] == y.shape[1]:
            raise KinofleetError(
                f"AnyCar predict: history states, actions and targets have {s.shape[1]}, {u.shape[1]} and "
                f"{y.shape[1]} steps; they must be the same K = {cfg.history}"
            )
        if s.shape[1] != cfg.history:
            raise KinofleetError(f"history of {cfg.history} steps needed, got {s.shape[1]}")
        if s.shape[2] != cfg.state_dim or u.shape[2] != ACTION_DIM or y.shape[2] != 6 or fu.shape[2] != ACTION_DIM:
            raise KinofleetError(
                f"AnyCar predict: expected {cfg.state_dim} state, {ACTION_DIM} action and 6 target features, got "
                f"{s.shape[2]}, {u.shape[2]} (future {fu.shape[2]}) and {y.shape[2]}"
            )
        if not 1 <= fu.shape[1] <= cfg.horizon:
            raise KinofleetError(f"AnyCar predict: 1 to {cfg.horizon} future actions, got {fu.shape[1]}")
        if not s.shape[0] == u.shape[0] == y.shape[0] == fu.shape[0]:
            raise KinofleetError("AnyCar predict: the inputs have different batch sizes")
        hist = (torch.cat([s, y, u], dim=-1) - self.row_mean) / self.row_std  # (B, K, S+6+A)
        y_n = self.net.forward_tokens(hist, (fu - self.action_mean) / self.action_std)  # (B, h, 6)
        return y_n * self.target_std + self.target_mean

    forward = predict

    @torch.no_grad()
    def predict_windows(
        self, trajectories: Sequence[Transitions], *, horizon: int = 16, stride: int = 1, min_start: int | None = None,
        chunk: int = 1024,
    ) -> np.ndarray:  # fmt: skip
        """Predicted targets (W, h, 6) of every window of ``make_windows(trajectories, horizon, stride, min_start)``.

        In that exact order; ``min_start`` defaults to K (the first window with a full history)
        and a smaller one is an error — a window is never predicted from a padded history. Runs in
        eval mode (the mode is restored).
        """
        cfg = self.config
        min_start = cfg.history if min_start is None else int(min_start)
        if min_start < cfg.history:
            raise KinofleetError(f"history of {cfg.history} steps needed, window starts at {min_start}")
        if not 1 <= horizon <= cfg.horizon:
            raise KinofleetError(f"AnyCar predicts 1 to {cfg.horizon} steps, horizon {horizon} asked for")
        if stride < 1:
            raise KinofleetError(f"stride must be >= 1, got {stride}")
        store = HistoryWindowStore.build(self, trajectories, horizon, min_start=min_start, stride=stride, strict=False)
        was = self.training
        self.eval()
        try:
            out = []
            for i in range(0, len(store), chunk):
                hist, fu, _ = store.gather(torch.arange(i, min(i + chunk, len(store))))
                out.append(self.net.forward_tokens(hist, fu).double())  # (b, h, 6) normalised
        finally:
            self.train(was)
        if not out:
            return np.zeros((0, horizon, 6))
        y_n = torch.cat(out)
        return (y_n * self.target_std.double() + self.target_mean.double()).numpy()

    # -- checkpoints --
    def save(self, model_dir: str | Path, record: dict | None = None) -> Path:
        """Write ``model.safetensors`` then ``config.json`` (atomically) into ``model_dir``."""
        fields = {
            "config": self.config.to_json(),
            "state_kind": "extended" if self.config.extended else "paper",
            "state_names": list(state_names(self.config.extended)),
            "action_names": list(ACTION_NAMES),
            "target_names": list(TARGET_NAMES),
            "history": self.history,
            "horizon": self.horizon,
            "normalization": self.normalization.to_json(),
        }
        return save_model_folder(self, model_dir, FORMAT, FORMAT_VERSION, {**fields, **(record or {})})


def load_anycar(model_dir: str | Path) -> tuple[AnyCarModel, dict]:
    """``(model in eval mode, config.json contents)`` of a saved AnyCar folder; KinofleetError on anything malformed."""
    model_dir = Path(model_dir)
    path = model_dir / CONFIG_FILE
    meta = read_model_config(
        model_dir, FORMAT, FORMAT_VERSION, ("config", "normalization", "weights"), "an AnyCar model"
    )
    config = AnyCarConfig.from_json(meta["config"], where=f"{path}: field 'config'")
    try:
        norm = Normalization.from_json(meta["normalization"])
    except (KeyError, TypeError, ValueError) as e:
        raise KinofleetError(f"{path}: field 'normalization' is malformed ({e})") from None
    with torch.random.fork_rng(devices=[]):  # the initial weights are overwritten: leave the caller's RNG alone
        model = AnyCarModel(config, norm)
    load_weights(model, model_dir, meta)
    return model, meta


# --- data: windows with history, from flat tensors -------------------------------------------
@dataclass(frozen=True)
class HistoryWindowStore:
    """Windows (K history rows + H future rows) of a set of trajectories, as flat normalised tensors.

    Like :class:`kinofleet.dynamics.WindowStore`, transitions are stored once (N rows) and a batch
    of windows is gathered by index, so the 3,200 trajectories of a fleet take ~100 MB rather than
    the W × (K + H) rows of materialised windows.
    """

    rows: Tensor  # (N, S+6+A) normalised history rows [s_j, y_j, u_j]
    actions: Tensor  # (N, A) normalised actions (the queries)
    targets: Tensor  # (N, 6) normalised targets
    starts: Tensor  # (W,) int64: row of each window's first target (its history is the K rows before)
    history: int
    horizon: int

    @classmethod
    def build(
        cls, model: AnyCarModel, trajs: Sequence[Transitions], horizon: int, *, min_start: int | None = None,
        stride: int = 1, ranges: Sequence[tuple[int, int]] | None = None, strict: bool = True,
    ) -> HistoryWindowStore:  # fmt: skip
        """Windows of ``trajs`` in :func:`make_windows` order: starts every ``stride`` from
        ``min_start`` (default K), or per trajectory the starts ``lo <= t <= hi`` of ``ranges``.
        ``strict``: no window at all is an error."""
        k = model.history
        min_start = k if min_start is None else min_start
        state_dim = model.config.state_dim
        rows, starts = [], []
        offset = 0
        for i, tr in enumerate(trajs):
            if tr.states.ndim != 2 or tr.states.shape[1] != state_dim:
                kind = "extended" if model.config.extended else "paper"
                raise KinofleetError(
                    f"trajectory {i}: states have shape {tr.states.shape}, the model's {kind} state needs {state_dim} features"
                )
            n = len(tr)
            if ranges is None:
                st = window_starts(n, horizon, stride, min_start)
            else:
                lo, hi = ranges[i]
                st = np.arange(max(lo, k), min(hi, n - horizon) + 1, stride)
            starts.append(st + offset)
            rows.append(model.normalized_rows(tr.states, tr.actions, tr.targets))
            offset += n
        if strict and not any(len(s) for s in starts):
            raise KinofleetError(
                f"no trajectory has the {k + horizon + 2} logged steps one {horizon}-step window after {k} steps of history needs"
            )
        cat = torch.as_tensor(np.concatenate(rows) if rows else np.zeros((0, model.config.token_dim), np.float32))
        sd = state_dim
        return cls(
            rows=cat,
            actions=cat[:, sd + TARGET_DIM :].contiguous(),
            targets=cat[:, sd : sd + TARGET_DIM].contiguous(),
            starts=torch.as_tensor(np.concatenate(starts) if starts else np.zeros(0), dtype=torch.int64),
            history=k,
            horizon=horizon,
        )

    def __len__(self) -> int:
        return len(self.starts)

    def gather(self, windows: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Window indices (B,) -> history rows (B, K, S+6+A), future actions (B, H, A), targets (B, H, 6)."""
        first = self.starts[windows]  # (B,)
        hist = first[:, None] + torch.arange(-self.history, 0)  # (B, K)
        fut = first[:, None] + torch.arange(self.horizon)  # (B, H)
        return self.rows[hist], self.actions[fut], self.targets[fut]


# --- training --------------------------------------------------------------------------------
def _lr_factor(step: int, cfg: AnyCarConfig) -> float:
    """Learning-rate multiplier at (1-based) ``step``: linear warm-up, then constant or cosine to 0."""
    if cfg.warmup_steps and step <= cfg.warmup_steps:
        return step / cfg.warmup_steps
    if cfg.schedule == "constant":
        return 1.0
    span = max(1, cfg.steps - cfg.warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - cfg.warmup_steps) / span)))


def window_loss(model: AnyCarModel, hist: Tensor, fut_u: Tensor, targets: Tensor) -> Tensor:
    """MSE on normalised targets over the H steps and 6 dimensions (the training loss, docs/protocol.md §9)."""
    return (model.net.forward_tokens(hist, fut_u) - targets).pow(2).mean()


@torch.no_grad()
def store_loss(model: AnyCarModel, store: HistoryWindowStore, windows: Tensor, chunk: int = 1024) -> float:
    """Mean loss of ``model`` in eval mode over ``windows`` of ``store`` (mode restored)."""
    was = model.training
    model.eval()
    total = 0.0
    for i in range(0, len(windows), chunk):
        idx = windows[i : i + chunk]
        total += float(window_loss(model, *store.gather(idx))) * len(idx)
    model.train(was)
    return total / max(1, len(windows))


def _fleet_record(fleet, names: Sequence[str]) -> dict:
    return {
        "dataset": str(Path(fleet.root).resolve()),
        "vehicles": list(names),
        "sha256": {n: fleet.vehicle(n).sha256 for n in names},
    }


def pretrain(
    fleet_dir: str | Path,
    out_dir: str | Path,
    *,
    profile: str = "paper",
    seed: int,
    vehicles: Sequence[str] | None = None,
    progress: Callable[[int], None] | None = None,
    config: AnyCarConfig | None = None,
) -> dict:
    """Pre-train AnyCar on the union of ``vehicles`` (default all) of a fleet dataset and save it (docs/protocol.md §9).

    No vehicle identity: windows of all vehicles are drawn uniformly from one pool. A seeded
    ``val_fraction`` of each vehicle's trajectories is held out; every ``eval_every`` steps the
    loss on (at most ``val_windows``) held-out windows is recorded and the best parameters are
    kept. AdamW with warm-up then the ``schedule``; one torch thread; deterministic for a seed,
    the caller's global torch RNG untouched. ``progress(n)`` gets step counts. Returns the record.
    """
    from kinofleet.dataset import FleetDataset

    cfg = config if config is not None else profile_config(profile)
    t0 = time.perf_counter()
    fleet = FleetDataset.open(fleet_dir)
    names = list(fleet.names if vehicles is None else vehicles)
    if not names:
        raise KinofleetError("--vehicles: no vehicle to pre-train on")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise KinofleetError(f"--vehicles: {', '.join(dup)} given more than once")
    train_trajs, val_trajs, split = [], [], {}
    for name in names:
        fleet.vehicle(name)  # a KinofleetError naming the fleet for an unknown vehicle
        trajs = fleet.transitions(name, extended=cfg.extended)
        tr_idx, val_idx = split_trajectories(
            len(trajs), cfg.val_fraction, np.random.default_rng(vehicle_seed(seed, name))
        )
        if cfg.val_fraction == 0:
            tr_idx, val_idx = list(range(len(trajs))), []
        train_trajs += [trajs[i] for i in tr_idx]
        val_trajs += [trajs[i] for i in val_idx]
        split[name] = {"train": tr_idx, "val": val_idx}
    norm = Normalization.fit(train_trajs)
    gen = torch.Generator().manual_seed(torch_seed(seed, 1))
    with torch.random.fork_rng(devices=[]), torch_threads(1):
        torch.manual_seed(torch_seed(seed, 0))  # initial weights and dropout masks
        model = AnyCarModel(cfg, norm)
        store = HistoryWindowStore.build(model, train_trajs, cfg.horizon)
        val_store = HistoryWindowStore.build(model, val_trajs, cfg.horizon, strict=False) if val_trajs else None
        val_idx_t = evenly_spaced(len(val_store), cfg.val_windows) if val_store is not None and len(val_store) else None
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        grad = flat_grad_buffer(model)
        best = BestWeights()  # no patience: the schedule runs to its end
        curve: list[dict] = []
        running, n_run, reported, step = 0.0, 0, 0, 0
        t_train = time.perf_counter()
        for step in range(1, cfg.steps + 1):
            for g in opt.param_groups:
                g["lr"] = cfg.lr * _lr_factor(step, cfg)
            idx = torch.randint(len(store), (cfg.batch_size,), generator=gen)
            loss = window_loss(model, *store.gather(idx))
            grad.zero_()
            loss.backward()
            opt.step()
            running += float(loss.detach())
            n_run += 1
            if step % cfg.eval_every == 0 or step == cfg.steps:
                point = {"step": step, "train_loss": running / n_run, "lr": opt.param_groups[0]["lr"]}
                running, n_run = 0.0, 0
                if val_idx_t is not None:
                    point["val_loss"] = val = store_loss(model, val_store, val_idx_t)
                    best.update(step, val, model)
                point["elapsed_s"] = time.perf_counter() - t_train
                curve.append(point)
                if progress:
                    progress(step - reported)
                    reported = step
        train_s = time.perf_counter() - t_train
    kept = best.restore(model)
    model.eval()
    record = {
        "method": "anycar",
        "training": {
            "kind": "pretraining",
            "profile": profile if config is None else "custom",
            "seed": seed,
            "settings": cfg.to_json(),
            "steps_run": step,
            "best_step": best.step if kept else step,
            "best_val_loss": best.value if kept else None,
            "train_trajectories": len(train_trajs),
            "val_trajectories": len(val_trajs),
            "train_windows": len(store),
            "val_windows": 0 if val_idx_t is None else len(val_idx_t),
            "steps_per_s": step / train_s if train_s > 0 else None,
            "wall_s": time.perf_counter() - t0,
            "curve": curve,
        },
        "data": {**_fleet_record(fleet, names), "split": split},
        "metric_scales": {k: float(v) for k, v in zip(TARGET_NAMES, fleet.metric_scales)},
        "metric_scales_source": f"fleet {Path(fleet.root).resolve()}",
    }
    model.save(out_dir, record=record)
    return record


def finetune_split(
    trajs: Sequence[Transitions], cfg: AnyCarConfig, seed: int
) -> tuple[list[int], list[tuple[int, int]], list[tuple[int, int]], str]:
    """Hold-out of the new trajectories for early stopping (docs/decisions.md).

    From ``finetune_split_trajectories`` trajectories on, a seeded ``finetune_val_trajectories``
    share of whole trajectories is held out; with fewer (the 3-trajectory setting) each trajectory
    is split in time: its last ``finetune_val_time`` share of window starts is held out, and the
    training windows end before the first held-out target (no target in both). Returns the
    trajectory order used and the per-trajectory (lo, hi) start ranges for training and validation.
    """
    k, h = cfg.history, cfg.horizon
    n_traj = len(trajs)
    if n_traj >= cfg.finetune_split_trajectories:
        tr, val = split_trajectories(n_traj, cfg.finetune_val_trajectories, np.random.default_rng(torch_seed(seed, 7)))
        order = tr + val
        train_r = [(k, 1 << 40)] * len(tr) + [(1, 0)] * len(val)
        val_r = [(1, 0)] * len(tr) + [(k, 1 << 40)] * len(val)
        return order, train_r, val_r, f"trajectories: {len(val)} of {n_traj} held out"
    train_r, val_r = [], []
    for tr in trajs:
        last = len(tr) - h  # last window start
        n_win = last - k + 1
        cut = last - max(1, round(cfg.finetune_val_time * n_win)) + 1 if n_win >= 2 else last + 1
        val_r.append((cut, last))  # held-out windows start at cut .. last
        train_r.append((k, cut - h))  # training targets end before row cut
    share = cfg.finetune_val_time
    return list(range(n_traj)), train_r, val_r, f"time: last {share:.0%} of each trajectory's windows held out"


def finetune(
    model: AnyCarModel,
    trajectories: Sequence[Transitions],
    rehearsal: Sequence[Transitions],
    *,
    seed: int,
    progress: Callable[[int], None] | None = None,
    monitor: Callable[[int, AnyCarModel], None] | None = None,
) -> tuple[AnyCarModel, dict]:
    """Fine-tune every parameter of ``model`` on a new vehicle's ``trajectories`` with fleet rehearsal (docs/protocol.md §9).

    Each step's batch is ``1 - rehearsal_share`` windows of the new vehicle and ``rehearsal_share``
    windows of ``rehearsal`` (the pre-training fleet), one MSE over the union; AdamW at
    ``finetune_lr``, for at most ``finetune_steps`` steps and ``finetune_epochs`` passes over the
    new training windows. Every ``finetune_eval_every`` steps (and at step 0) the loss on the held-out
    new windows (:func:`finetune_split`) is measured; the best parameters are returned (never
    worse there than the pre-trained model) and training stops after ``finetune_patience``
    evaluations without improvement. ``monitor(step, model)`` is called after each evaluation (for
    tuning curves; it must leave the model as it found it). Works on a copy; returns ``(model, record)``.
    """
    cfg = model.config
    trajs = list(trajectories)
    if not trajs:
        raise KinofleetError("AnyCar fine-tuning: no new trajectories")
    t0 = time.perf_counter()
    order, train_r, val_r, split_kind = finetune_split(trajs, cfg, seed)
    ordered = [trajs[i] for i in order]
    model = copy.deepcopy(model)
    new_store = HistoryWindowStore.build(model, ordered, cfg.horizon, ranges=train_r, strict=False)
    val_store = HistoryWindowStore.build(model, ordered, cfg.horizon, ranges=val_r, strict=False)
    if len(new_store) == 0 or len(val_store) == 0:
        raise KinofleetError(
            f"AnyCar fine-tuning: the new trajectories give {len(new_store)} training and {len(val_store)} held-out "
            f"windows of {cfg.horizon} steps after {cfg.history} steps of history; both must be non-empty"
        )
    reh_store = HistoryWindowStore.build(model, rehearsal, cfg.horizon) if cfg.rehearsal_share > 0 else None
    val_idx = evenly_spaced(len(val_store), cfg.finetune_val_windows)
    n_reh = round(cfg.finetune_batch_size * cfg.rehearsal_share) if reh_store is not None else 0
    n_new = max(1, cfg.finetune_batch_size - n_reh)
    max_steps = min(cfg.finetune_steps, max(1, math.ceil(cfg.finetune_epochs * len(new_store) / n_new)))
    gen = torch.Generator().manual_seed(torch_seed(seed, 3))
    with torch.random.fork_rng(devices=[]), torch_threads(1):
        torch.manual_seed(torch_seed(seed, 2))  # dropout masks
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.finetune_lr, weight_decay=cfg.weight_decay)
        grad = flat_grad_buffer(model)
        start_loss = store_loss(model, val_store, val_idx)
        best = BestWeights(patience=cfg.finetune_patience)
        best.update(0, start_loss, model, force=True)  # the pre-trained model is the one to beat
        curve = [{"step": 0, "val_loss": start_loss}]
        if monitor:
            monitor(0, model)
        model.train()
        running, n_run, reported, step = 0.0, 0, 0, 0
        for step in range(1, max_steps + 1):
            parts = [new_store.gather(torch.randint(len(new_store), (n_new,), generator=gen))]
            if n_reh:
                parts.append(reh_store.gather(torch.randint(len(reh_store), (n_reh,), generator=gen)))
            batch = [torch.cat(t) for t in zip(*parts)] if len(parts) > 1 else list(parts[0])
            loss = window_loss(model, *batch)
            grad.zero_()
            loss.backward()
            opt.step()
            running += float(loss.detach())
            n_run += 1
            if step % cfg.finetune_eval_every == 0 or step == max_steps:
                val = store_loss(model, val_store, val_idx)
                curve.append({"step": step, "train_loss": running / n_run, "val_loss": val})
                running, n_run = 0.0, 0
                best.update(step, val, model)
                if monitor:
                    monitor(step, model)
                if progress:
                    progress(step - reported)
                    reported = step
                if best.exhausted:
                    break
    best.restore(model)
    model.eval()
    record = {
        "kind": "finetuning",
        "seed": seed,
        "settings": {k: v for k, v in cfg.to_json().items() if k.startswith(("finetune_", "rehearsal"))},
        "split": split_kind,
        "new_trajectories": len(trajs),
        "train_windows": len(new_store),
        "val_windows": len(val_idx),
        "rehearsal_windows": 0 if reh_store is None else len(reh_store),
        "batch": {"new": n_new, "rehearsal": n_reh},
        "max_steps": max_steps,
        "steps_run": step,
        "best_step": best.step,
        "val_loss_start": start_loss,
        "best_val_loss": best.value,
        "wall_s": time.perf_counter() - t0,
        "curve": curve,
    }
    return model, record


def finetune_dir(
    model_dir: str | Path,
    trajectories: Sequence[Transitions],
    out_dir: str | Path,
    *,
    seed: int,
    progress: Callable[[int], None] | None = None,
    data: dict | None = None,
    settings: dict | None = None,
    monitor: Callable[[int, AnyCarModel], None] | None = None,
) -> dict:
    """Fine-tune a :func:`pretrain` folder on a new vehicle's ``trajectories`` and save it to ``out_dir``.

    The rehearsal data is the pre-training fleet (its training trajectories), reopened from the
    dataset recorded in the model: a missing dataset or vehicle, or a vehicle whose sha256 changed
    since pre-training, is a :class:`KinofleetError`. ``data`` (e.g. the new vehicle's dataset,
    name and trajectory indices) is stored as the record's ``data``. ``settings`` overrides the
    fine-tuning settings (``finetune_*``, ``rehearsal_share``) stored with the pre-trained model.
    Returns the record.
    """
    from kinofleet.dataset import FleetDataset

    t0 = time.perf_counter()
    model_dir = Path(model_dir)
    model, meta = load_anycar(model_dir)
    where = model_dir / CONFIG_FILE
    if settings:
        bad = sorted(k for k in settings if not k.startswith(("finetune_", "rehearsal_")))
        if bad:
            raise KinofleetError(f"AnyCar fine-tuning settings: {', '.join(bad)} are not fine-tuning settings")
        model.config = AnyCarConfig.from_json({**model.config.to_json(), **settings}, where="fine-tuning settings")
    training = meta.get("training")
    if not isinstance(training, dict) or training.get("kind") != "pretraining" or "finetuning" in meta:
        raise KinofleetError(f"{where}: not a pre-trained AnyCar model (field 'training.kind' must be 'pretraining')")
    fleet_rec = meta.get("data")
    if (
        not isinstance(fleet_rec, dict)
        or not isinstance(fleet_rec.get("dataset"), str)
        or not isinstance(fleet_rec.get("vehicles"), list)
        or not isinstance(fleet_rec.get("sha256"), dict)
    ):
        raise KinofleetError(f"{where}: field 'data' must record the pre-training 'dataset', 'vehicles' and 'sha256'")
    root = Path(fleet_rec["dataset"])
    if not (root / "fleet.json").is_file():
        raise KinofleetError(
            f"{where}: the pre-training fleet {root} is missing; AnyCar fine-tuning rehearses its trajectories"
        )
    fleet = FleetDataset.open(root)
    split = fleet_rec.get("split") or {}
    rehearsal: list[Transitions] = []
    for name in fleet_rec["vehicles"]:
        if name not in fleet.names:
            raise KinofleetError(f"{root / 'fleet.json'}: vehicle {name!r} of the pre-training is missing")
        if fleet.vehicle(name).sha256 != fleet_rec["sha256"].get(name):
            raise KinofleetError(
                f"{root / 'fleet.json'}: vehicle {name!r} changed since pre-training (sha256 "
                f"{fleet.vehicle(name).sha256} != {fleet_rec['sha256'].get(name)}); rehearsal needs the same data"
            )
        idx = (split.get(name) or {}).get("train")
        rehearsal += fleet.transitions(name, idx, extended=model.config.extended)
    tuned, ft = finetune(model, trajectories, rehearsal, seed=seed, progress=progress, monitor=monitor)
    ft["wall_s_with_loading"] = time.perf_counter() - t0
    record = {
        "method": "anycar",
        "finetuning": ft,
        "pretraining": {"model": str(model_dir.resolve()), "training": training, "data": fleet_rec},
        "rehearsal": {k: fleet_rec[k] for k in ("dataset", "vehicles", "sha256")},
        "data": data,
        "metric_scales": meta.get("metric_scales"),
        "metric_scales_source": meta.get("metric_scales_source"),
    }
    tuned.save(out_dir, record=record)
    return record
