"""The model class of kinofleet's own method: a plain MLP on the extended state, optionally conditioned.

``f_θ(s_t, u_t, c) -> y_t`` with ``s_t = [roll, pitch, yaw_rate, v, v_lat]`` (docs/protocol.md §3),
``u_t = [steer_cmd, speed_cmd]`` and an optional fixed conditioning vector ``c`` (for a fleet-wide
model: the mobility latent of the vehicle's trajectories, paper §III-B). Two hidden layers with
GELU, no BatchNorm and no dropout; the same normalisation-outside-the-network, next-state map and
H-step rollout loss as :class:`kinofleet.models.kinodynamics.KinodynamicsModel` (docs/protocol.md §6), so
:mod:`kinofleet.fleet.evaluate` scores it unchanged. Why this class and not the paper's architecture:
docs/protocol.md §12 and docs/decisions.md, 'Two plain-MLP model classes (issue 13)' and 'Model
modules: notes moved from their docstrings (issue 21)'.

The model keeps the conditioning vector of the vehicle it models as a buffer (``condition``), so
``rollout(state0, actions)`` needs nothing else; training passes one vector per window instead.
A checkpoint folder holds ``model.safetensors`` and ``config.json`` (format, version, config,
normalisation, record), written by :func:`kinofleet.data.files.save_model_folder`.

    >>> model = PlainMLP(PlainMLPConfig(cond_dim=3), Normalization.fit(trajs))   # doctest: +SKIP
    >>> model.set_condition(z); y = model.rollout(state0, actions)                 # doctest: +SKIP
    >>> model.save("m"); PlainMLP.load("m")                                        # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from kinofleet.data.files import CONFIG_FILE, load_weights, read_model_config, save_model_folder
from kinofleet.data.transitions import TARGET_NAMES, Normalization, model_io_fields, next_state
from kinofleet.data.windows import HORIZON
from kinofleet.errors import KinofleetError

FORMAT = "kinofleet-plain-mlp-model"
# the buffers a rollout reads besides the parameters (the normalisation enters through the next-state map)
STACKED_BUFFERS = ("condition", "next_state_weight", "next_state_bias")
FORMAT_VERSION = 1


@dataclass(frozen=True)
class PlainMLPConfig:
    """Architecture of :class:`PlainMLP`; stored in every checkpoint."""

    state_dim: int = 5  # 5: extended state with v_lat (4: the paper's)
    action_dim: int = 2
    width: int = 128  # both hidden layers
    cond_dim: int = 0  # length of the conditioning vector (0: none)

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "width"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.state_dim not in (4, 5):
            raise ValueError(f"state_dim must be 4 (paper state) or 5 (extended), got {self.state_dim!r}")
        if isinstance(self.cond_dim, bool) or not isinstance(self.cond_dim, int) or self.cond_dim < 0:
            raise ValueError(f"cond_dim must be a non-negative integer, got {self.cond_dim!r}")

    @property
    def extended(self) -> bool:
        return self.state_dim == 5

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> PlainMLPConfig:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


class PlainMLP(nn.Module):
    """Plain MLP kinodynamics model in physical units: network + normalisation + rollout.

    ``forward(state (B, S), action (B, A)) -> target (B, 6)`` uses the stored condition.
    """

    def __init__(self, config: PlainMLPConfig, normalization: Normalization) -> None:
        super().__init__()
        self.config = config
        self.normalization = normalization
        n = normalization
        if len(n.state_mean) != config.state_dim or len(n.action_mean) != config.action_dim:
            raise ValueError(
                f"normalisation has {len(n.state_mean)} state / {len(n.action_mean)} action features, "
                f"the model {config.state_dim} / {config.action_dim}"
            )
        w = config.width
        self.fc1 = nn.Linear(config.state_dim + config.action_dim + config.cond_dim, w)
        self.fc2 = nn.Linear(w, w)
        self.out = nn.Linear(w, len(TARGET_NAMES))
        f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        for name in n.__dataclass_fields__:
            self.register_buffer(name, f32(getattr(n, name)), persistent=False)
        self.register_buffer("condition", torch.zeros(config.cond_dim))  # (C,), saved with the weights
        # next_state is affine in the target: in normalised units s_n = y_n @ W + b (as KinodynamicsModel)
        d = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
        m0 = next_state(torch.zeros(1, 6, dtype=torch.float64), extended=config.extended)[0]  # (S,)
        m = next_state(torch.eye(6, dtype=torch.float64), extended=config.extended) - m0  # (6, S)
        wmat = d(n.target_std)[:, None] * m / d(n.state_std)[None, :]
        bias = (d(n.target_mean) @ m + m0 - d(n.state_mean)) / d(n.state_std)
        self.register_buffer("next_state_weight", wmat.float(), persistent=False)  # (6, S)
        self.register_buffer("next_state_bias", bias.float(), persistent=False)  # (S,)

    def set_condition(self, c) -> None:
        """Store the conditioning vector (C,) of the vehicle this model is used for."""
        c = torch.as_tensor(np.asarray(c, dtype=np.float32)).reshape(-1)
        if c.numel() != self.config.cond_dim:
            raise KinofleetError(f"conditioning vector has {c.numel()} values, the model takes {self.config.cond_dim}")
        self.condition.copy_(c)

    def head_parameter_names(self) -> list[str]:
        """Names of the output layer's parameters (the part a ``head`` fine-tuning trains)."""
        return [f"out.{k}" for k, _ in self.out.named_parameters()]

    def head_parameters(self) -> list[nn.Parameter]:
        """The output layer's parameters (the part a ``head`` fine-tuning trains)."""
        return [self.get_parameter(k) for k in self.head_parameter_names()]

    def rollout_normalized(
        self, s0: Tensor, actions: Tensor, cond: Tensor | None = None, weights: dict[str, Tensor] | None = None
    ) -> Tensor:
        """s0 (B, S), actions (B, H, A), cond (B, C) or None (the stored one) -> targets (B, H, 6), normalised.

        ``weights``: M models of this class trained together (:class:`PlainMLPStack`), each parameter
        stacked (M, ...): then s0 (M, B, S), actions (M, B, H, A), cond (M, B, C) -> (M, B, H, 6), each
        member's rollout equal to its own model's (the same products, batched).
        """
        if weights is None:  # one model: a stack of one (what training runs, and as fast)
            c = None if cond is None else cond[None]
            return self.rollout_normalized(s0[None], actions[None], c, self.stacked_weights())[0]
        m, b, h, _ = actions.shape
        sd, cd = self.config.state_dim, self.config.cond_dim
        w1 = weights["fc1.weight"]  # (M, W, S + A + C)
        if cd:
            c = weights["condition"][:, None].expand(m, b, -1) if cond is None else cond  # (M, B, C)
            # the first layer's conditioning part is the same at every step: one product per rollout
            bias = torch.baddbmm(weights["fc1.bias"][:, None], c, w1[:, :, sd + self.config.action_dim :].mT)
        else:
            bias = weights["fc1.bias"][:, None].expand(m, b, -1)  # (M, B, W)
        # the action part of layer 1, all steps at once; unbound (not indexed per step), so the backward
        # stacks the steps' gradients once instead of filling a zero (M, B, H, W) tensor per step
        w_a = w1[:, :, sd : sd + self.config.action_dim].mT  # (M, A, W)
        act = torch.bmm(actions.reshape(m, b * h, -1), w_a).view(m, b, h, -1).unbind(2)  # H x (M, B, W)
        w_s, w2, w3 = w1[:, :, :sd].mT, weights["fc2.weight"].mT, weights["out.weight"].mT
        b2, b3 = weights["fc2.bias"][:, None], weights["out.bias"][:, None]  # (M, 1, W), (M, 1, 6)
        ns_weight, ns_bias = weights["next_state_weight"], weights["next_state_bias"][:, None]  # (M, 6, S), (M, 1, S)
        s, out = s0, []
        for k in range(h):
            x = F.gelu(torch.baddbmm(bias + act[k], s, w_s))  # (M, B, W)
            y = torch.baddbmm(b3, F.gelu(torch.baddbmm(b2, x, w2)), w3)  # (M, B, 6)
            out.append(y)
            s = torch.baddbmm(ns_bias, y, ns_weight)  # (M, B, S)
        return torch.stack(out, dim=2)  # (M, B, H, 6)

    def stacked_weights(self) -> dict[str, Tensor]:
        """This model as a stack of one: every parameter and the buffers the rollout reads, (1, ...)."""
        return {k: t[None] for k, t in (*self.named_parameters(), *((n, getattr(self, n)) for n in STACKED_BUFFERS))}

    def rollout(self, state0: Tensor, actions: Tensor) -> Tensor:
        """Physical units: (B, S), (B, H, A) -> (B, H, 6), with the stored condition. Without autograd
        (scoring, control) :meth:`rollout_inference`, equal to the training path within float rounding."""
        if not torch.is_grad_enabled():
            return self.rollout_inference(state0, actions)
        s_n = (state0 - self.state_mean) / self.state_std
        a_n = (actions - self.action_mean) / self.action_std
        return self.rollout_normalized(s_n, a_n) * self.target_std + self.target_mean

    def folded(self) -> dict[str, Tensor]:
        """The layers with the normalisations, the stored condition and the next-state map folded in
        (what :meth:`rollout_inference` and the exported step compute with): ``w_0, b_0`` layer 1 on
        ``[s, u]`` (physical state and action), ``w_in, b_in`` layer 1 on ``[y, u]`` (the previous
        physical target, through the next state it implies), ``w2, b2`` layer 2, ``w3, b3`` the
        output layer writing the physical target. Weights transposed for ``addmm(b, x, w)``."""
        sd, ad, cd = self.config.state_dim, self.config.action_dim, self.config.cond_dim
        w1 = self.fc1.weight
        bias = F.linear(self.condition, w1[:, sd + ad :], self.fc1.bias) if cd else self.fc1.bias  # (W,)
        w_s, w_a = w1[:, :sd].t(), w1[:, sd : sd + ad].t()  # (S, W), (A, W): normalised inputs
        t_mean, t_std = self.target_mean, self.target_std
        bias = bias - (self.action_mean / self.action_std) @ w_a  # physical actions in
        w_a = w_a / self.action_std[:, None]
        # a step after the first: s_n = ((y - m_y) / σ_y) W_next + b_next, y the previous physical target
        w_y = (self.next_state_weight / t_std[:, None]) @ w_s  # (6, W)
        b_y = (self.next_state_bias - (t_mean / t_std) @ self.next_state_weight) @ w_s  # (W,)
        return {
            "w_0": torch.cat([w_s / self.state_std[:, None], w_a]),  # (S + A, W): step 0 reads the given state
            "b_0": bias - (self.state_mean / self.state_std) @ w_s,
            "w_in": torch.cat([w_y, w_a]), "b_in": bias + b_y,  # (6 + A, W), (W,)
            "w2": self.fc2.weight.t(), "b2": self.fc2.bias,  # (W, W), (W,)
            "w3": self.out.weight.t() * t_std, "b3": self.out.bias * t_std + t_mean,  # physical targets out
        }  # fmt: skip

    def export_step(self) -> nn.Module:
        """One step ``(state, action) -> target`` in physical units for export (the ONNX step graph):
        the :meth:`folded` step 0 as constants, three products and two activations — not the
        training rollout of one step, whose graph normalises, concatenates and maps next states."""
        return FoldedStep({k: v.detach().clone() for k, v in self.folded().items()}).eval()

    def rollout_inference(self, state0: Tensor, actions: Tensor) -> Tensor:
        """:meth:`rollout` without autograd, laid out for speed: physical units in and out, and the
        normalisations, the condition and the next-state map folded into the layers' weights, so that
        a step is three products with their biases and two activations, as bare layers would be. Layer 1
        reads ``[y, u_k]``: the previous step's physical target through ``diag(1/σ_y) W_next W_sᵀ``
        (the next state it implies, in its place) and the physical action (step 0: ``[s_0, u_0]``);
        layer 3 writes the physical target in place (docs/decisions.md, "The plain MLP's inference layout")."""
        b, h, _ = actions.shape
        f = self.folded()
        w_0, b_0, w_in, b_in, w2, b2, w3, b3 = (f[k] for k in ("w_0", "b_0", "w_in", "b_in", "w2", "b2", "w3", "b3"))
        u = actions.transpose(0, 1)  # (H, B, A)
        out = torch.empty(h, b, len(TARGET_NAMES), dtype=state0.dtype)  # (H, B, 6)
        inp = torch.empty(b, len(TARGET_NAMES) + actions.shape[2], dtype=state0.dtype)  # (B, 6 + A): [y, u_k]
        x = F.gelu(torch.addmm(b_0, torch.cat([state0, u[0]], dim=1), w_0))  # (B, W)
        for k in range(h):
            if k:
                inp[:, : len(TARGET_NAMES)] = out[k - 1]
                inp[:, len(TARGET_NAMES) :] = u[k]
                x = F.gelu(torch.addmm(b_in, inp, w_in))  # (B, W)
            x = F.gelu(torch.addmm(b2, x, w2))  # (B, W)
            torch.addmm(b3, x, w3, out=out[k])  # (B, 6), physical
        return out.transpose(0, 1).contiguous()  # (B, H, 6)

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        return self.rollout(state, action[:, None])[:, 0]

    # -- checkpoints --
    def save(self, model_dir: str | Path, record: dict | None = None) -> Path:
        fields = {"model": self.config.to_json(), **model_io_fields(self.config.extended, self.normalization, HORIZON)}
        return save_model_folder(self, model_dir, FORMAT, FORMAT_VERSION, {**fields, **(record or {})})

    @classmethod
    def load(cls, model_dir: str | Path) -> PlainMLP:
        return load_plain_mlp(model_dir)[0]


class PlainMLPStack(nn.Module):
    """M plain MLPs of one architecture trained together: each parameter stacked (M, ...), one batched
    rollout for all (:meth:`PlainMLP.rollout_normalized` with ``weights``), each member's numbers those
    it would have alone. The members may differ in weights, condition and normalisation."""

    def __init__(self, models: Sequence[PlainMLP]) -> None:
        super().__init__()
        models = list(models)
        if not models or any(m.config != models[0].config for m in models):
            raise ValueError("a stack needs one or more plain MLPs of the same architecture")
        object.__setattr__(self, "template", models[0])  # its code runs the rollout; not a sub-module
        self.names = [k for k, _ in models[0].named_parameters()]
        self.stacked = nn.ParameterList(
            nn.Parameter(torch.stack([m.get_parameter(k).detach() for m in models])) for k in self.names
        )
        for n in STACKED_BUFFERS:
            self.register_buffer(n, torch.stack([getattr(m, n) for m in models]), persistent=False)

    def __len__(self) -> int:
        return len(self.stacked[0])

    def weights(self) -> dict[str, Tensor]:
        return {**dict(zip(self.names, self.stacked)), **{n: getattr(self, n) for n in STACKED_BUFFERS}}

    def parameters_of(self, names: Sequence[str]) -> list[nn.Parameter]:
        """The stacked parameters of the named ones (e.g. the output layer's)."""
        return [p for k, p in zip(self.names, self.stacked) if k in names]

    def rollout_normalized(self, s0: Tensor, actions: Tensor, cond: Tensor | None = None) -> Tensor:
        """(M, B, S), (M, B, H, A), (M, B, C) or None (each member's stored condition) -> (M, B, H, 6)."""
        return self.template.rollout_normalized(s0, actions, cond, self.weights())

    def load_into(self, models: Sequence[PlainMLP]) -> None:
        """Copy member i's weights into ``models[i]``."""
        with torch.no_grad():
            for i, m in enumerate(models):
                for k, p in zip(self.names, self.stacked):
                    m.get_parameter(k).copy_(p[i])


def load_plain_mlp(model_dir: str | Path) -> tuple[PlainMLP, dict]:
    """``(model in eval mode, config.json contents)`` of a saved :class:`PlainMLP` folder."""
    meta = read_model_config(
        model_dir, FORMAT, FORMAT_VERSION, ("model", "normalization", "weights"), "a plain-MLP model"
    )
    path = Path(model_dir) / CONFIG_FILE
    try:
        model = PlainMLP(PlainMLPConfig.from_json(meta["model"]), Normalization.from_json(meta["normalization"]))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise KinofleetError(f"{path}: fields 'model' and 'normalization' are malformed ({e})") from None
    load_weights(model, model_dir, meta)
    return model, meta


class FoldedStep(nn.Module):
    """:meth:`PlainMLP.export_step`'s module: the folded step 0, ``(B, S), (B, A) -> (B, 6)``."""

    def __init__(self, folded: dict[str, Tensor]) -> None:
        super().__init__()
        for k in ("w_0", "b_0", "w2", "b2", "w3", "b3"):
            self.register_buffer(k, folded[k])

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        x = F.gelu(torch.addmm(self.b_0, torch.cat([state, action], dim=1), self.w_0))  # (B, W)
        x = F.gelu(torch.addmm(self.b2, x, self.w2))  # (B, W)
        return torch.addmm(self.b3, x, self.w3)  # (B, 6), physical
