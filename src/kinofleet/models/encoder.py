"""Mobility encoder: a Transformer over transition tokens with AdaLN conditioning (paper §III-B, §IV-B).

Each window of L transition tokens ``x_t = [s_t, u_t, y_t]`` (12 numbers, docs/protocol.md §3) is projected to
width d = 16, prepended with a learnable CLS token and given sinusoidal positions, then passes 4
post-LN Transformer blocks. Only the last block is an :class:`AdaLNBlock`: the configuration
embedding ``e_c`` (MLP 3→8→16, Tanh, on min-max normalised c) produces
``[Δβ1, Δγ1, Δβ2, Δγ2] = 0.5 · Φ(e_c)`` that modulates the inputs of attention and feed-forward::

    H~ = H ⊙ (1 + Δγ1) + Δβ1;   H ← LN(H + Attn(H~))
    H~ = H ⊙ (1 + Δγ2) + Δβ2;   H ← LN(H + FFN(H~))

Φ is zero-initialised, so the block starts as a plain block. A learnable null embedding stands in
for an unknown configuration (the unconditional path); during training it replaces ``e_c`` with
probability 0.1. The embedding is the CLS output.

    >>> import torch
    >>> enc = MobilityEncoder(MobilityEncoderConfig())
    >>> tokens = torch.zeros(5, 32, 12)                     # (B, L, 12), normalised tokens
    >>> config = torch.tensor([[1.0, 0.75, 1.0]] * 5)       # (B, 3), raw configuration
    >>> enc(tokens, config).shape                           # conditional path
    torch.Size([5, 16])
    >>> enc(tokens, None).shape                             # unconditional (null embedding)
    torch.Size([5, 16])
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from kinofleet.data.vehicle import CONFIG_RANGES

VARIANTS = ("conditional", "unconditional", "simple")


@dataclass(frozen=True)
class MobilityEncoderConfig:
    """Architecture of the mobility encoder (docs/protocol.md §4)."""

    token_dim: int = 12  # [s_t (4), u_t (2), y_t (6)]
    width: int = 16  # d
    depth: int = 4  # Transformer blocks
    heads: int = 4
    ffn_mult: int = 4  # feed-forward hidden width = ffn_mult * d
    config_hidden: int = 8  # configuration MLP 3 -> 8 -> d
    adaln_scale: float = 0.5  # scale of the AdaLN modulation
    null_prob: float = 0.1  # probability of replacing e_c by the null embedding in training
    conditioning: bool = True  # False: the "simple" encoder of Table IV (no AdaLN, no configuration)
    max_len: int = 1024  # longest window the positional table covers

    def __post_init__(self) -> None:
        for name in ("token_dim", "width", "depth", "heads", "ffn_mult", "config_hidden", "max_len"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.width % self.heads or self.width % 2:
            raise ValueError(f"width {self.width} must be even and divisible by heads {self.heads}")
        if not isinstance(self.null_prob, int | float) or not 0.0 <= self.null_prob < 1.0:
            raise ValueError(f"null_prob must be a number in [0, 1), got {self.null_prob!r}")
        if not isinstance(self.adaln_scale, int | float) or isinstance(self.adaln_scale, bool):
            raise ValueError(f"adaln_scale must be a number, got {self.adaln_scale!r}")
        if not isinstance(self.conditioning, bool):
            raise ValueError(f"conditioning must be true or false, got {self.conditioning!r}")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> MobilityEncoderConfig:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def sinusoidal_positions(n: int, d: int) -> torch.Tensor:
    """(n, d) sinusoidal positional embedding (Vaswani et al. 2017)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(n, d)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq)
    return pe


class ConfigEmbedding(nn.Module):
    """g_ξ: min-max normalised configuration -> e_c, a two-layer MLP {3, 8, d} with Tanh (§IV-B)."""

    def __init__(self, hidden: int, width: int) -> None:
        super().__init__()
        lo = torch.tensor([r[0] for r in CONFIG_RANGES.values()])
        hi = torch.tensor([r[1] for r in CONFIG_RANGES.values()])
        self.register_buffer("lo", lo)
        self.register_buffer("span", hi - lo)
        self.net = nn.Sequential(nn.Linear(3, hidden), nn.Tanh(), nn.Linear(hidden, width), nn.Tanh())

    def forward(self, config: torch.Tensor) -> torch.Tensor:
        return self.net((config - self.lo) / self.span)  # (B, 3) -> (B, d)


class TransformerBlock(nn.Module):
    """Post-LN Transformer block; ``mod`` (B, 4, d) = [Δβ1, Δγ1, Δβ2, Δγ2] modulates its inputs."""

    def __init__(self, width: int, heads: int, ffn_mult: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.ln1 = nn.LayerNorm(width)
        self.ffn = nn.Sequential(nn.Linear(width, ffn_mult * width), nn.GELU(), nn.Linear(ffn_mult * width, width))
        self.ln2 = nn.LayerNorm(width)

    def attention(self, h: torch.Tensor) -> torch.Tensor:
        b, n, d = h.shape
        q, k, v = self.qkv(h).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)  # (B, nh, n, hs)
        a = F.scaled_dot_product_attention(q, k, v)  # (B, nh, n, hs), fused
        return self.out(a.transpose(1, 2).reshape(b, n, d))

    def forward(self, h: torch.Tensor, mod: torch.Tensor | None = None) -> torch.Tensor:
        if mod is None:
            h = self.ln1(h + self.attention(h))
            return self.ln2(h + self.ffn(h))
        b1, g1, b2, g2 = mod[:, :, None, :].unbind(1)  # each (B, 1, d)
        h = self.ln1(h + self.attention(h * (1 + g1) + b1))
        return self.ln2(h + self.ffn(h * (1 + g2) + b2))


class AdaLNBlock(TransformerBlock):
    """The final block: :class:`TransformerBlock` modulated by ``scale · Φ(e_c)``, Φ zero-initialised."""

    def __init__(self, width: int, heads: int, ffn_mult: int, scale: float) -> None:
        super().__init__(width, heads, ffn_mult)
        self.scale = scale
        self.modulation = nn.Linear(width, 4 * width)  # Φ
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, h: torch.Tensor, e_c: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        mod = self.scale * self.modulation(e_c).view(len(e_c), 4, -1)  # (B, 4, d)
        return super().forward(h, mod)


class MobilityEncoder(nn.Module):
    """e_ψ(τ, c): normalised token windows (B, L, 12) and configurations (B, 3) -> embeddings (B, d)."""

    def __init__(self, config: MobilityEncoderConfig) -> None:
        super().__init__()
        self.config = config
        d = config.width
        self.proj = nn.Linear(config.token_dim, d)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        nn.init.normal_(self.cls, std=0.02)
        self.register_buffer("pe", sinusoidal_positions(config.max_len + 1, d), persistent=False)
        n_plain = config.depth - 1 if config.conditioning else config.depth
        self.blocks = nn.ModuleList(TransformerBlock(d, config.heads, config.ffn_mult) for _ in range(n_plain))
        if config.conditioning:
            self.final = AdaLNBlock(d, config.heads, config.ffn_mult, config.adaln_scale)
            self.config_embedding = ConfigEmbedding(config.config_hidden, d)
            self.null_embedding = nn.Parameter(torch.zeros(d))  # e_∅
            nn.init.normal_(self.null_embedding, std=0.02)

    def condition(self, config: torch.Tensor | None, use_null: torch.Tensor | None, batch: int) -> torch.Tensor:
        """e_c per sequence (B, d): the configuration embedding, or e_∅ where ``use_null`` (or no config)."""
        null = self.null_embedding.expand(batch, -1)
        if config is None:
            return null
        e_c = self.config_embedding(config)
        if use_null is None:
            return e_c
        return torch.where(use_null[:, None], null, e_c)

    def forward(
        self, tokens: torch.Tensor, config: torch.Tensor | None = None, use_null: torch.Tensor | None = None
    ) -> torch.Tensor:
        b, n, _ = tokens.shape
        h = torch.cat([self.cls.expand(b, -1, -1), self.proj(tokens)], dim=1)  # (B, L+1, d)
        h = h + self.pe[: n + 1]
        for block in self.blocks:
            h = block(h)
        if self.config.conditioning:
            h = self.final(h, self.condition(config, use_null, b))
        return h[:, 0]  # (B, d): the CLS output
