"""History MLP: a plain MLP kinodynamics model over a short history, optionally conditioned on the vehicle
(beyond the paper: docs/protocol.md §12; the paper's model is :mod:`kinofleet.models.kinodynamics`, §IV-C).

``f_θ(s_{t-K..t}, u_{t-K..t}, c) -> y_t``: the current state and action, the K transitions before
them (K = 0: a plain MLP of ``(s_t, u_t)``) and an optional conditioning vector ``c`` (a vehicle's
configuration and/or its mobility latent, for one fleet-wide model conditioned on the vehicle) go
through ``depth`` layers ``Linear -> GELU`` (no BatchNorm, no dropout) and a linear output of the six
normalised targets. Input layout, fixed: ``[s_{t-K}, …, s_t, u_{t-K}, …, u_t, c]`` (chronological).

:class:`HistoryMLP` wraps the network with the normalisation of its training data (states, actions,
targets and the conditioning vector) and the autoregressive rollout of docs/protocol.md §3: each
predicted target becomes the next state through :func:`kinofleet.data.transitions.next_state`, and the
history shifts by the model's own predictions (state) and the given actions.

History and a trajectory's start (no padding): a window starting at row t needs rows ``t-K .. t-1``
of the *same* trajectory, so windows start at ``t >= K`` (training) or at the evaluator's
``min_start >= K`` (scoring; :meth:`HistoryMLP.predict_windows` refuses a smaller one, as AnyCar does).
Nothing is ever padded and no window reaches into another trajectory (:func:`history_window_rows`).

    >>> cfg = HistoryMLPConfig(state_dim=5, hidden=(256, 256), history=4)        # doctest: +SKIP
    >>> result = train_history_mlp(train, val, seed=0, model_config=cfg)          # doctest: +SKIP
    >>> result.model.save("models/mlp"); model, meta = load_history_mlp("models/mlp")  # doctest: +SKIP
    >>> evaluate_model(model, test, scales, min_start=100)                        # doctest: +SKIP
    >>> tuned, rec = finetune_history_mlp(model, few, val_few, seed=0)            # doctest: +SKIP
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kinofleet.data.files import load_weights, read_model_config, save_model_folder
from kinofleet.data.transitions import (
    ACTION_NAMES,
    TARGET_NAMES,
    Normalization,
    Transitions,
    next_state,
    state_names,
    window_starts,
)
from kinofleet.errors import KinofleetError
from kinofleet.models.predictors import TARGET_SPEC, History, InputSpec, PlainPredictor, Predictor, step_inputs

FORMAT = "kinofleet-mlp-model"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
HORIZON = 16
TARGET_DIM = len(TARGET_NAMES)


def _count(v, low: int = 1) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


@dataclass(frozen=True)
class HistoryMLPConfig:
    """Architecture of :class:`HistoryMLPNet`; stored in every checkpoint."""

    state_dim: int = 5  # S: 4 = the paper's state, 5 = extended (adds v_lat, docs/protocol.md §3)
    action_dim: int = 2  # A: steer_cmd, speed_cmd
    hidden: tuple[int, ...] = (256, 256)  # widths of the Linear+GELU layers (depth = len)
    history: int = 0  # K: past transitions (s, u) before the current one in the input (0: plain MLP)
    condition_dim: int = 0  # C: length of the conditioning vector (0: none)
    condition_names: tuple[str, ...] = ()  # what the C numbers are (e.g. alpha_m, mu_f, alpha_s)

    def __post_init__(self) -> None:
        if self.state_dim not in (4, 5) or isinstance(self.state_dim, bool):
            raise KinofleetError(f"state_dim must be 4 (paper state) or 5 (extended), got {self.state_dim!r}")
        if not _count(self.action_dim):
            raise KinofleetError(f"action_dim must be a positive integer, got {self.action_dim!r}")
        if not (isinstance(self.hidden, tuple) and len(self.hidden) >= 1 and all(_count(w) for w in self.hidden)):
            raise KinofleetError(f"hidden must be one or more positive integers, got {self.hidden!r}")
        for name in ("history", "condition_dim"):
            if not _count(getattr(self, name), 0):
                raise KinofleetError(f"{name} must be an integer >= 0, got {getattr(self, name)!r}")
        names = self.condition_names
        if not (isinstance(names, tuple) and all(isinstance(n, str) for n in names)):
            raise KinofleetError(f"condition_names must be a list of strings, got {names!r}")
        if names and len(names) != self.condition_dim:
            raise KinofleetError(f"condition_names has {len(names)} names for condition_dim {self.condition_dim}")

    @property
    def extended(self) -> bool:
        return self.state_dim == 5

    @property
    def state_kind(self) -> str:
        return "extended" if self.extended else "paper"

    @property
    def input_dim(self) -> int:
        """(K+1)·(S+A) + C."""
        return (self.history + 1) * (self.state_dim + self.action_dim) + self.condition_dim

    def replace(self, **changes) -> HistoryMLPConfig:
        return HistoryMLPConfig(**{**asdict(self), **changes})

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict) -> HistoryMLPConfig:
        if not isinstance(d, dict):
            raise KinofleetError("expected an object of model settings")
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise KinofleetError(f"unknown model setting(s) {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


class HistoryMLPNet(nn.Module):
    """``depth`` × (Linear -> GELU) -> Linear(6), in normalised units: (B, (K+1)(S+A)+C) -> (B, 6)."""

    def __init__(self, config: HistoryMLPConfig) -> None:
        super().__init__()
        self.config = config
        widths = (config.input_dim, *config.hidden)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.out = nn.Linear(widths[-1], TARGET_DIM)

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layers:
            x = F.gelu(layer(x))
        return self.out(x)

    def tail(self, h1: Tensor) -> Tensor:
        """The network after its first layer's pre-activation: (B, hidden[0]) -> (B, 6)."""
        x = F.gelu(h1)
        for layer in self.layers[1:]:
            x = F.gelu(layer(x))
        return self.out(x)


def _f32(x) -> Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=torch.float32)


class HistoryMLP(nn.Module):
    """A :class:`HistoryMLPNet` in physical units: normalisation, history, conditioning and rollout.

    ``condition`` is the vehicle the model is bound to (C,) — used whenever a call gives none (the
    evaluator's calls); :meth:`with_condition` binds another vehicle. With K = 0, ``forward(state,
    action)`` and ``rollout(state0, actions)`` are the evaluator's plain interface; with K > 0 the
    history is needed: :meth:`rollout` takes it and :meth:`predict_windows` reads it from the data.

        >>> model = HistoryMLP(HistoryMLPConfig(history=2), Normalization.fit(trajs))       # doctest: +SKIP
        >>> y = model.rollout(s0, actions, history_states=hs, history_actions=hu)        # doctest: +SKIP
        >>> pred = model.predict_windows(test_trajs, min_start=100)  # (W, 16, 6)        # doctest: +SKIP
    """

    def __init__(
        self,
        config: HistoryMLPConfig,
        normalization: Normalization,
        condition_normalization: tuple[np.ndarray, np.ndarray] | None = None,
        condition: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.normalization = n = normalization
        if len(n.state_mean) != config.state_dim or len(n.action_mean) != config.action_dim:
            raise KinofleetError(
                f"normalisation has {len(n.state_mean)} state / {len(n.action_mean)} action features, "
                f"the model {config.state_dim} / {config.action_dim}"
            )
        c = config.condition_dim
        if c == 0:
            condition_normalization, condition = None, None
        elif condition_normalization is None:
            condition_normalization = (np.zeros(c), np.ones(c))
        if condition_normalization is not None:
            cm, cs = (np.asarray(v, dtype=np.float64) for v in condition_normalization)
            if cm.shape != (c,) or cs.shape != (c,) or not (np.isfinite(cm).all() and (cs > 0).all()):
                raise KinofleetError(f"condition normalisation must be {c} means and {c} positive stds")
            condition_normalization = (cm, cs)
        self.condition_normalization = condition_normalization
        self.net = HistoryMLPNet(config)
        for name in n.__dataclass_fields__:
            self.register_buffer(name, _f32(getattr(n, name)), persistent=False)
        cm, cs = condition_normalization if condition_normalization is not None else (np.zeros(0), np.ones(0))
        self.register_buffer("condition_mean", _f32(cm), persistent=False)
        self.register_buffer("condition_std", _f32(cs), persistent=False)
        self.condition: np.ndarray | None = None
        self.register_buffer("condition_n", torch.zeros(c), persistent=False)
        if condition is not None:
            self._bind(condition)
        # next_state is linear in the target: s = y @ M + m0; in normalised units s_n = y_n @ W + b.
        eye = torch.eye(6, dtype=torch.float64)
        m0 = next_state(torch.zeros(1, 6, dtype=torch.float64), extended=config.extended)[0]  # (S,)
        m = next_state(eye, extended=config.extended) - m0  # (6, S)
        d = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
        w = d(n.target_std)[:, None] * m / d(n.state_std)[None, :]
        b = (d(n.target_mean) @ m + m0 - d(n.state_mean)) / d(n.state_std)
        self.register_buffer("next_state_weight", w.float(), persistent=False)  # (6, S)
        self.register_buffer("next_state_bias", b.float(), persistent=False)  # (S,)

    # -- conditioning --
    def _bind(self, condition) -> None:
        c = np.asarray(condition, dtype=np.float64).reshape(-1)
        if c.shape != (self.config.condition_dim,) or not np.isfinite(c).all():
            raise KinofleetError(f"condition must be {self.config.condition_dim} finite numbers, got {condition!r}")
        self.condition = c
        self.condition_n.copy_(self.normalize_condition(_f32(c)))

    def with_condition(self, condition) -> HistoryMLP:
        """A copy of the model bound to the vehicle ``condition`` (C,)."""
        if self.config.condition_dim == 0:
            raise KinofleetError("this model takes no conditioning vector (condition_dim 0)")
        other = copy.deepcopy(self)
        other._bind(condition)
        return other

    def normalize_condition(self, c: Tensor) -> Tensor:
        return (c - self.condition_mean) / self.condition_std

    def _condition_n(self, condition, batch: int) -> Tensor | None:
        """Normalised conditioning (B, C) from ``condition`` ((C,) or (B, C), physical) or the bound vehicle."""
        if self.config.condition_dim == 0:
            if condition is not None:
                raise KinofleetError("this model takes no conditioning vector (condition_dim 0)")
            return None
        if condition is None:
            if self.condition is None:
                raise KinofleetError("this conditioned model needs a condition: bind one with with_condition()")
            return self.condition_n.expand(batch, -1)
        return self.normalize_condition(_f32(condition)).expand(batch, -1)

    # -- properties --
    @property
    def history(self) -> int:
        return self.config.history

    def predictor(self) -> Predictor:
        """This model behind the controller's and the export's rollout interface (a history step when K > 0)."""
        cls = HistoryStepPredictor if self.history > 0 else PlainPredictor
        return cls(self, extended=self.config.extended, history=int(self.history))

    @property
    def horizon(self) -> int:
        return HORIZON

    # -- prediction, normalised units --
    def step_normalized(self, states: Tensor, actions: Tensor, condition: Tensor | None) -> Tensor:
        """One step, the plain way: states (B, K+1, S) and actions (B, K+1, A), rows t-K..t, condition (B, C) -> (B, 6)."""
        parts = [states.flatten(1), actions.flatten(1)]
        if condition is not None:
            parts.append(condition)
        return self.net(torch.cat(parts, dim=1))

    def rollout_normalized(
        self, states: Tensor, past_actions: Tensor, actions: Tensor, condition: Tensor | None = None
    ) -> Tensor:
        """Autoregressive rollout in normalised units -> (B, H, 6).

        ``states`` (B, K+1, S): rows t-K..t (the last is the window's initial state);
        ``past_actions`` (B, K, A): rows t-K..t-1; ``actions`` (B, H, A): rows t..t+H-1; ``condition``
        (B, C) or None. The first layer is linear in its input, so its action and condition parts are
        computed for all H steps at once; each step adds the state part of the shifted state history.
        """
        cfg = self.config
        k, s_dim, a_dim = cfg.history, cfg.state_dim, cfg.action_dim
        b, h, _ = actions.shape
        first = self.net.layers[0]
        w_s = first.weight[:, : (k + 1) * s_dim]  # (h1, (K+1)S)
        w_u = first.weight[:, (k + 1) * s_dim : (k + 1) * (s_dim + a_dim)]  # (h1, (K+1)A)
        u_all = torch.cat([past_actions, actions], dim=1)  # (B, K+H, A)
        u_win = u_all.unfold(1, k + 1, 1).transpose(2, 3).reshape(b, h, (k + 1) * a_dim)  # (B, H, (K+1)A)
        pre = F.linear(u_win, w_u, first.bias)  # (B, H, h1)
        if condition is not None:
            pre = pre + F.linear(condition, first.weight[:, (k + 1) * (s_dim + a_dim) :])[:, None]  # (B, 1, h1)
        pre = pre.unbind(1)  # H x (B, h1): unbound, so the backward stacks once (no zero-fill per step)
        hist = list(states.unbind(1))  # K+1 tensors (B, S)
        out = []
        for step in range(h):
            s_win = torch.cat(hist[-(k + 1) :], dim=1) if k else hist[-1]  # (B, (K+1)S)
            y = self.net.tail(torch.addmm(pre[step], s_win, w_s.T))  # (B, 6)
            out.append(y)
            hist.append(torch.addmm(self.next_state_bias, y, self.next_state_weight))  # (B, S): next state
        return torch.stack(out, dim=1)  # (B, H, 6)

    # -- prediction, physical units --
    def _history_inputs(self, state0: Tensor, history_states, history_actions) -> tuple[Tensor, Tensor]:
        k, b = self.history, state0.shape[0]
        if k == 0:
            return state0[:, None], state0.new_zeros(b, 0, self.config.action_dim)
        if history_states is None or history_actions is None:
            raise KinofleetError(
                f"this model needs the {k} transitions before a window (history_states, history_actions); "
                "score it with evaluate_model (it reads them from the data) and a min_start >= K"
            )
        hs, hu = _f32(history_states), _f32(history_actions)
        if hs.shape != (b, k, self.config.state_dim) or hu.shape != (b, k, self.config.action_dim):
            raise KinofleetError(
                f"history must be states (B, {k}, {self.config.state_dim}) and actions (B, {k}, "
                f"{self.config.action_dim}), got {tuple(hs.shape)} and {tuple(hu.shape)}"
            )
        return torch.cat([hs, state0[:, None]], dim=1), hu

    def rollout(
        self, state0: Tensor, actions: Tensor, *, history_states=None, history_actions=None, condition=None
    ) -> Tensor:
        """Rollout in physical units: state0 (B, S), actions (B, H, A), history (B, K, S) / (B, K, A)
        of rows t-K..t-1, condition (C,) or (B, C) (default: the bound vehicle) -> (B, H, 6)."""
        state0, actions = _f32(state0), _f32(actions)
        states, past = self._history_inputs(state0, history_states, history_actions)
        y_n = self.rollout_normalized(
            (states - self.state_mean) / self.state_std,
            (past - self.action_mean) / self.action_std,
            (actions - self.action_mean) / self.action_std,
            self._condition_n(condition, state0.shape[0]),
        )
        return y_n * self.target_std + self.target_mean

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        """One step in physical units (K = 0 only): (B, S), (B, A) -> (B, 6)."""
        return self.rollout(state, action[:, None])[:, 0]

    @torch.no_grad()
    def predict_windows(
        self, trajectories: Sequence[Transitions], *, horizon: int = HORIZON, stride: int = 1,
        min_start: int | None = None, chunk: int = 4096,
    ) -> np.ndarray:  # fmt: skip
        """Predicted targets (W, H, 6) of every window of ``make_windows(trajectories, horizon, stride,
        min_start)``, in that order, the history read from the data before each window.

        ``min_start`` defaults to K; a smaller one is an error (a window is never predicted from a
        padded history). Eval mode (restored afterwards).
        """
        k = self.history
        min_start = k if min_start is None else int(min_start)
        if min_start < k:
            raise KinofleetError(f"history of {k} steps needed, window starts at {min_start}")
        store = HistoryStore.build(self, trajectories, horizon, stride=stride, min_start=min_start, strict=False)
        was = self.training
        self.eval()
        try:
            out = []
            for i in range(0, len(store), chunk):
                states, past, acts, _, cond = store.gather(torch.arange(i, min(i + chunk, len(store))))
                out.append(self.rollout_normalized(states, past, acts, cond).double())
        finally:
            self.train(was)
        if not out:
            return np.zeros((0, horizon, TARGET_DIM))
        return (torch.cat(out) * self.target_std.double() + self.target_mean.double()).numpy()

    # -- checkpoints --
    def save(self, model_dir: str | Path, record: dict | None = None) -> Path:
        """Write ``model.safetensors`` then ``config.json`` (atomically) into ``model_dir``."""
        cn = self.condition_normalization
        fields_ = {
            "model": self.config.to_json(),
            "state_kind": self.config.state_kind,
            "state_names": list(state_names(self.config.extended)),
            "action_names": list(ACTION_NAMES),
            "target_names": list(TARGET_NAMES),
            "history": self.history,
            "horizon": HORIZON,
            "normalization": self.normalization.to_json(),
            "condition_normalization": None if cn is None else {"mean": cn[0].tolist(), "std": cn[1].tolist()},
            "condition": None if self.condition is None else self.condition.tolist(),
        }
        return save_model_folder(self, model_dir, FORMAT, FORMAT_VERSION, {**fields_, **(record or {})})


# --- behind the predictor interface (kinofleet.models.predictors) ---------------------------------
class _HistoryStep(nn.Module):
    """``(state, action, history_states, history_actions) -> target`` of a :class:`HistoryMLP`, for export."""

    def __init__(self, model: HistoryMLP) -> None:
        super().__init__()
        self.model = model

    def forward(self, state: Tensor, action: Tensor, history_states: Tensor, history_actions: Tensor) -> Tensor:
        m = self.model
        states = torch.cat([history_states, state[:, None]], dim=1)  # (B, K+1, S): rows t-K..t
        acts = torch.cat([history_actions, action[:, None]], dim=1)  # (B, K+1, A)
        cond = m.condition_n.expand(state.shape[0], -1) if m.config.condition_dim else None
        y_n = m.step_normalized((states - m.state_mean) / m.state_std, (acts - m.action_mean) / m.action_std, cond)
        return y_n * m.target_std + m.target_mean  # (B, 6)


class HistoryStepPredictor(Predictor):
    """A :class:`HistoryMLP` with K > 0: its own rollout, given the K states and actions before."""

    history_fields = ("states", "actions")

    @torch.no_grad()
    def rollout(self, state0: Tensor, actions: Tensor, history: History | None = None) -> Tensor:
        self.check_history(history)
        h = history.expand(len(state0))
        return self.model.rollout(state0, actions, history_states=h.states, history_actions=h.actions)

    def export_module(self):
        k, s, a = self.history, self.state_dim, len(ACTION_NAMES)
        inputs = step_inputs(s, self.extended) + [
            InputSpec("history_states", ("batch", k, s), state_names(self.extended)),
            InputSpec("history_actions", ("batch", k, a), ACTION_NAMES),
        ]
        return _HistoryStep(self.model).eval(), inputs, TARGET_SPEC


def load_history_mlp(model_dir: str | Path) -> tuple[HistoryMLP, dict]:
    """``(model in eval mode, config.json contents)`` of a saved folder; KinofleetError on anything malformed."""
    model_dir = Path(model_dir)
    path = model_dir / CONFIG_FILE
    meta = read_model_config(
        model_dir, FORMAT, FORMAT_VERSION, ("model", "normalization", "state_kind", "weights"), "an MLP model"
    )
    what = "field 'model' is malformed"
    try:
        config = HistoryMLPConfig.from_json(meta["model"])
        what = "field 'normalization' is malformed"
        norm = Normalization.from_json(meta["normalization"])
        what = "field 'condition_normalization' is malformed"
        cn = meta.get("condition_normalization")
        cn = None if cn is None else (np.asarray(cn["mean"], float), np.asarray(cn["std"], float))
        what = "fields 'model', 'normalization', 'condition_normalization' and 'condition' do not fit together"
        with torch.random.fork_rng(devices=[]):  # initial weights are overwritten: leave the caller's RNG alone
            model = HistoryMLP(config, norm, cn, meta.get("condition"))
    except (KinofleetError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise KinofleetError(f"{path}: {what} ({e})") from None
    if meta["state_kind"] != config.state_kind:
        raise KinofleetError(
            f"{path}: state_kind {meta['state_kind']!r} contradicts model.state_dim {config.state_dim}"
        )
    load_weights(model, model_dir, meta)
    return model, meta


# --- data: windows with history -----------------------------------------------------------------
def history_window_rows(
    lengths: Sequence[int], history: int, horizon: int = HORIZON, *, stride: int = 1, min_start: int | None = None
) -> list[np.ndarray]:
    """Per trajectory, the start rows t of its windows: ``t >= max(min_start, K)`` and ``t + H <= n``.

    Rows ``t-K .. t+H-1`` then all lie inside the trajectory; with ``min_start`` the order and starts
    are those of :func:`kinofleet.data.transitions.make_windows`. ``min_start`` defaults to K.
    """
    if not _count(history, 0):
        raise KinofleetError(f"history must be an integer >= 0, got {history!r}")
    lo = history if min_start is None else max(int(min_start), history)
    return [window_starts(int(n), horizon, stride, lo) for n in lengths]


@dataclass(frozen=True)
class HistoryStore:
    """Windows with their K history rows, as flat normalised tensors (N rows) plus window starts.

    Every trajectory's rows are stored once, one after another; a window of start ``t`` gathers rows
    ``t-K .. t+H-1`` of its own trajectory (starts from :func:`history_window_rows`), and the
    conditioning vector of that trajectory.
    """

    states: Tensor  # (N, S) normalised
    actions: Tensor  # (N, A) normalised
    targets: Tensor  # (N, 6) normalised
    conditions: Tensor | None  # (N, C) normalised conditioning of each row's trajectory, or None
    starts: Tensor  # (W,) int64: flat row of each window's first target
    window_traj: Tensor  # (W,) int64: index of each window's trajectory in the given list
    history: int
    horizon: int

    @classmethod
    def build(
        cls, model: HistoryMLP, trajs: Sequence[Transitions], horizon: int = HORIZON, *, stride: int = 1,
        min_start: int | None = None, conditions: Sequence | None = None, strict: bool = True,
    ) -> HistoryStore:  # fmt: skip
        """Windows of ``trajs``; ``conditions``: one physical vector (C,) per trajectory (default:
        the model's bound vehicle for all). ``strict``: no window at all is an error."""
        cfg = model.config
        n = model.normalization
        k = cfg.history
        if conditions is not None and len(conditions) != len(trajs):
            raise KinofleetError(f"{len(conditions)} conditioning vectors for {len(trajs)} trajectories")
        starts = history_window_rows([len(t) for t in trajs], k, horizon, stride=stride, min_start=min_start)
        s, a, y, c, flat, owner = [], [], [], [], [], []
        row = 0
        for i, (tr, st) in enumerate(zip(trajs, starts)):
            if tr.states.ndim != 2 or tr.states.shape[1] != cfg.state_dim:
                raise KinofleetError(
                    f"trajectory {i}: states have shape {tr.states.shape}, the model's {cfg.state_kind} state "
                    f"needs {cfg.state_dim} features"
                )
            s.append((tr.states - n.state_mean) / n.state_std)
            a.append((tr.actions - n.action_mean) / n.action_std)
            y.append((tr.targets - n.target_mean) / n.target_std)
            if cfg.condition_dim:
                vec = model.condition if conditions is None else np.asarray(conditions[i], dtype=np.float64)
                if vec is None or np.shape(vec) != (cfg.condition_dim,):
                    raise KinofleetError(
                        f"trajectory {i}: a conditioning vector of {cfg.condition_dim} numbers is needed"
                    )
                cm, cs = model.condition_normalization
                c.append(np.repeat(((vec - cm) / cs)[None], len(tr), axis=0))
            flat.append(st + row)
            owner.append(np.full(len(st), i))
            row += len(tr)
        if strict and not any(len(x) for x in flat):
            raise KinofleetError(
                f"no trajectory has the {k + horizon + 2} logged steps one {horizon}-step window"
                + (f" after {k} steps of history" if k else "")
                + " needs"
            )
        cat = lambda x, d: torch.as_tensor(np.concatenate(x) if x else np.zeros((0, d)), dtype=torch.float32)  # noqa: E731
        i64 = lambda x: torch.as_tensor(np.concatenate(x) if x else np.zeros(0), dtype=torch.int64)  # noqa: E731
        return cls(
            cat(s, cfg.state_dim), cat(a, cfg.action_dim), cat(y, TARGET_DIM),
            cat(c, cfg.condition_dim) if cfg.condition_dim else None,
            i64(flat), i64(owner), k, horizon,
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.starts)

    def gather(self, windows: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
        """Window indices (B,) -> states (B, K+1, S), past actions (B, K, A), actions (B, H, A),
        targets (B, H, 6), conditions (B, C) or None; all normalised."""
        first = self.starts[windows]  # (B,)
        past = first[:, None] + torch.arange(-self.history, 1)  # (B, K+1): rows t-K..t
        fut = first[:, None] + torch.arange(self.horizon)  # (B, H)
        cond = None if self.conditions is None else self.conditions[first]
        return self.states[past], self.actions[past[:, :-1]], self.actions[fut], self.targets[fut], cond


def concat_stores(stores: Sequence[HistoryStore]) -> HistoryStore:
    """One store of several (e.g. the union of a fleet's vehicles), rows and starts offset."""
    offs = np.cumsum([0] + [len(s.states) for s in stores[:-1]])
    conds = [s.conditions for s in stores]
    return HistoryStore(
        torch.cat([s.states for s in stores]), torch.cat([s.actions for s in stores]),
        torch.cat([s.targets for s in stores]), None if conds[0] is None else torch.cat(conds),
        torch.cat([s.starts + int(o) for s, o in zip(stores, offs)]), torch.cat([s.window_traj for s in stores]),
        stores[0].history, stores[0].horizon,
    )  # fmt: skip


def window_losses(model: HistoryMLP, batch: tuple) -> Tensor:
    """Per-window H-step rollout MSE on normalised targets (mean over H and the 6 targets): (B,)."""
    states, past, acts, targets, cond = batch
    return (model.rollout_normalized(states, past, acts, cond) - targets).pow(2).mean(dim=(1, 2))


@torch.no_grad()
def store_loss(model: HistoryMLP, store: HistoryStore, windows: Tensor, chunk: int = 4096) -> float:
    """Mean rollout loss of ``model`` in eval mode over ``windows`` of ``store`` (mode restored)."""
    was = model.training
    model.eval()
    total = 0.0
    for i in range(0, len(windows), chunk):
        total += float(window_losses(model, store.gather(windows[i : i + chunk])).sum())
    model.train(was)
    return total / max(1, len(windows))
