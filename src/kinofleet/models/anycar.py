"""AnyCar: a universal history-conditioned dynamics Transformer (paper §V-B, docs/protocol.md §9; Xiao et al. 2025).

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
  attention weights.

The key/value projections of both blocks are folded into the history embeddings (the tokens are
linear in the inputs): one ``(K, S+6+A) @ (S+6+A, 2·L·2D)`` matmul per window builds every key and
value, already interleaved; :meth:`AnyCarNet.forward_reference` computes the same net the plain
way (the tests compare the two). Attention runs through ``scaled_dot_product_attention``
(``is_causal`` for the queries), batch first, one thread. Why (dropout, folding): docs/decisions.md,
'AnyCar (docs/protocol.md §9)' and 'Model modules: notes moved from their docstrings (issue 21)'.

Pre-training and fine-tuning are :mod:`kinofleet.baselines.anycar`.

    >>> model, meta = load_anycar("anycar-new")                                    # doctest: +SKIP
    >>> evaluate_model(model, test_trajs, scales, min_start=model.history)         # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kinofleet.data.files import CONFIG_FILE, load_weights, read_model_config, save_model_folder
from kinofleet.data.transitions import (
    ACTION_NAMES,
    TARGET_NAMES,
    Normalization,
    Transitions,
    state_names,
    window_starts,
)
from kinofleet.errors import KinofleetError
from kinofleet.models.predictors import HISTORY_FIELDS, WINDOW, History, InputSpec, Predictor

FORMAT = "kinofleet-anycar-model"
FORMAT_VERSION = 1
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
    targets; ``predict_windows`` predicts every window of :func:`kinofleet.data.transitions.make_windows`
    (what :func:`kinofleet.fleet.evaluate.evaluate_model` calls).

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

    def predictor(self) -> Predictor:
        """This model behind the controller's and the export's rollout interface: one window per call."""
        return WindowPredictor(self, extended=bool(self.config.extended), history=int(self.history))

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


# --- behind the predictor interface (kinofleet.models.predictors) ---------------------------------
class _Window(nn.Module):
    """``(history_states, history_actions, history_targets, actions) -> targets`` of AnyCar, for export."""

    def __init__(self, model: AnyCarModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, history_states: Tensor, history_actions: Tensor, history_targets: Tensor, actions: Tensor):
        m = self.model
        hist = (torch.cat([history_states, history_targets, history_actions], dim=-1) - m.row_mean) / m.row_std
        y_n = m.net.forward_tokens(hist, (actions - m.action_mean) / m.action_std)  # (B, h, 6)
        return y_n * m.target_std + m.target_mean


class WindowPredictor(Predictor):
    """AnyCar: the K transitions before and up to H future actions give every target in one pass."""

    kind = WINDOW
    history_fields = HISTORY_FIELDS

    @property
    def max_steps(self) -> int | None:
        return int(self.model.horizon)

    @torch.no_grad()
    def rollout(self, state0: Tensor, actions: Tensor, history: History | None = None) -> Tensor:
        self.check_history(history)
        if actions.shape[1] > self.model.horizon:
            raise KinofleetError(f"AnyCar predicts at most {self.model.horizon} steps, {actions.shape[1]} asked for")
        h = history.expand(len(actions))
        return self.model.predict(h.states, h.actions, h.targets, actions)

    def export_module(self):
        k, s, a = self.history, self.state_dim, len(ACTION_NAMES)
        inputs = [
            InputSpec("history_states", ("batch", k, s), state_names(self.extended)),
            InputSpec("history_actions", ("batch", k, a), ACTION_NAMES),
            InputSpec("history_targets", ("batch", k, 6), TARGET_NAMES),
            InputSpec("actions", ("batch", "steps", a), ACTION_NAMES),
        ]
        return _Window(self.model).eval(), inputs, InputSpec("targets", ("batch", "steps", 6), TARGET_NAMES)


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

    Like :class:`kinofleet.data.windows.WindowStore`, transitions are stored once (N rows) and a batch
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
