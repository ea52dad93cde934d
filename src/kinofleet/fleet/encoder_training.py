"""Dual-path triplet training of the mobility encoder and trajectory embedding (paper §III-B, docs/protocol.md §4).

For each triplet an anchor and a positive trajectory come from one vehicle and a negative from
another; a window of L consecutive transitions is drawn from each. All 6·B sequences of a step —
the unconditional path (null embedding) and the conditional path (configuration, replaced by the
null embedding with probability 0.1) — go through the encoder in **one** batched call, and the
loss is ``L_u + L_c``, each a triplet margin loss (margin 4.0, Euclidean).

Validation **separation** (docs/protocol.md §4 asks to define it; docs/decisions.md, 'Mobility
representation (issue 3)'): the mean silhouette coefficient, with cosine distance (the distance
neighbour identification uses), of held-out trajectory embeddings grouped by vehicle; averaged
over the conditional and unconditional paths (the simple encoder has only the latter). It lies in [-1, 1]; 1 means every held-out trajectory is far nearer its own
vehicle's trajectories than any other's. Training stops early when it has not improved for
``patience`` evaluations, and the best weights are kept.

A trajectory's embedding is the mean of its encoder outputs over consecutive, non-overlapping
windows of L transitions covering it.

    >>> embedder, curves = train_encoder(train, val, PROFILES["quick"], seed=0)   # doctest: +SKIP
    >>> z = embedder.embed(trajs, configuration=(1.0, 0.75, 1.0))                 # (N, 16)  # doctest: +SKIP
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from kinofleet._version import __version__
from kinofleet.data.files import atomic_write_bytes, atomic_write_json
from kinofleet.data.transitions import Transitions
from kinofleet.data.vehicle import NOMINAL_CONFIGURATION
from kinofleet.errors import KinofleetError
from kinofleet.fleet.neighbors import cosine_distance_matrix
from kinofleet.models.encoder import MobilityEncoder, MobilityEncoderConfig
from kinofleet.training import Evaluation, FitSettings, Task, fit, torch_threads

ENCODER_FORMAT = "kinofleet-encoder"
ENCODER_FORMAT_VERSION = 1
# torch threads of the encoder's training and embedding: pinned, because a float reduction's result
# depends on how many threads share it (docs/decisions.md, "The encoder's thread count")
THREADS = 1


@dataclass(frozen=True)
class EncoderTrainingConfig:
    """Training budget of the encoder (a profile setting, docs/protocol.md §4)."""

    window: int = 32  # L, transitions per window
    triplets: int = 16  # triplets per step (the paper: 128)
    iterations: int = 600  # cap on training steps (the paper: 100k)
    eval_interval: int = 100  # steps between validation separations (the paper: 1000)
    patience: int = 10  # evaluations without improvement before stopping
    lr: float = 1e-4  # Adam
    margin: float = 4.0  # triplet margin δ

    def to_json(self) -> dict:
        return asdict(self)


# Profiles. `paper-gpu` is the paper's own budget; `paper` is the CPU budget chosen from the
# separation-vs-iterations curve in docs/encoder-budget.md; `quick` fits the quick reproduce run.
PROFILES: dict[str, EncoderTrainingConfig] = {
    "quick": EncoderTrainingConfig(window=32, triplets=16, iterations=600, eval_interval=100, lr=1e-3),
    "paper": EncoderTrainingConfig(window=32, triplets=16, iterations=12000, eval_interval=500),
    "paper-gpu": EncoderTrainingConfig(window=64, triplets=128, iterations=100_000, eval_interval=1000),
}


@dataclass(frozen=True)
class VehicleTrajectories:
    """Input of training and embedding: one vehicle's trajectories and configuration (or None)."""

    name: str
    trajectories: Sequence[Transitions]
    configuration: tuple[float, float, float] | None


def _config_tensor(configuration) -> tuple[torch.Tensor, bool]:
    known = configuration is not None
    return torch.tensor(configuration if known else NOMINAL_CONFIGURATION, dtype=torch.float32), known


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


class TrajectoryEmbedder:
    """The trained encoder with its token normalisation and window: trajectories -> embeddings.

    ``variant`` is ``conditional`` (AdaLN encoder; pass ``unconditional=True`` to use its null
    embedding) or ``simple`` (trained without conditioning).
    """

    def __init__(
        self,
        encoder: MobilityEncoder,
        token_mean: np.ndarray,
        token_std: np.ndarray,
        window: int,
        training: dict | None = None,
    ) -> None:
        self.encoder = encoder.eval()
        self.token_mean = np.asarray(token_mean, dtype=np.float32)
        self.token_std = np.asarray(token_std, dtype=np.float32)
        self.window = window
        self.training = training or {}

    @property
    def variant(self) -> str:
        return "conditional" if self.encoder.config.conditioning else "simple"

    def windows(self, trajs: Sequence[Transitions], where: str = "trajectory") -> tuple[torch.Tensor, np.ndarray]:
        """Normalised non-overlapping windows (W, L, 12) and, per window, its trajectory index."""
        L = self.window
        out, owner = [], []
        for i, tr in enumerate(trajs):
            n = len(tr) // L
            if n == 0:
                raise KinofleetError(
                    f"{where} {i}: {len(tr)} transitions, fewer than one encoder window of {L} "
                    f"({L + 2} logged steps at 20 Hz)"
                )
            tok = (tr.tokens()[: n * L].astype(np.float32) - self.token_mean) / self.token_std
            out.append(tok.reshape(n, L, -1))
            owner.append(np.full(n, i))
        return torch.from_numpy(np.concatenate(out)), np.concatenate(owner)

    @torch.no_grad()
    def embed(
        self,
        trajs: Sequence[Transitions],
        configuration: tuple[float, float, float] | None = None,
        unconditional: bool = False,
        batch: int = 4096,
        where: str = "trajectory",
    ) -> np.ndarray:
        """(N, d) embeddings of N trajectories: the mean over each trajectory's windows."""
        with torch_threads(THREADS):
            return self._embed(trajs, configuration, unconditional, batch, where)

    def _embed(self, trajs, configuration, unconditional: bool, batch: int, where: str) -> np.ndarray:
        win, owner = self.windows(trajs, where)
        cond = None
        if self.encoder.config.conditioning and configuration is not None and not unconditional:
            cond = torch.tensor(configuration, dtype=torch.float32).expand(len(win), 3)
        z = torch.cat(
            [
                self.encoder(win[i : i + batch], None if cond is None else cond[i : i + batch])
                for i in range(0, len(win), batch)
            ]
        ).numpy()  # (W, d)
        counts = np.bincount(owner, minlength=len(trajs))
        sums = np.zeros((len(trajs), z.shape[1]))
        np.add.at(sums, owner, z)
        return sums / counts[:, None]

    # -- persistence: safetensors weights + JSON config (never pickle) --
    def save(self, folder: Path) -> dict[str, str]:
        from safetensors.torch import save

        folder.mkdir(parents=True, exist_ok=True)
        state = {k: v.contiguous() for k, v in self.encoder.state_dict().items()}
        atomic_write_bytes(folder / "model.safetensors", save(state))
        atomic_write_json(
            folder / "config.json",
            {
                "format": ENCODER_FORMAT,
                "format_version": ENCODER_FORMAT_VERSION,
                "kinofleet_version": __version__,
                "variant": self.variant,
                "architecture": self.encoder.config.to_json(),
                "window": self.window,
                "token_mean": self.token_mean.tolist(),
                "token_std": self.token_std.tolist(),
                "training": self.training,
            },
        )
        return {"config": "config.json", "weights": "model.safetensors"}

    @classmethod
    def load(cls, folder: Path) -> TrajectoryEmbedder:
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        cfg_path = folder / "config.json"
        try:
            cfg = json.loads(cfg_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise KinofleetError(f"{cfg_path}: unreadable encoder config ({e})") from None
        if cfg.get("format") != ENCODER_FORMAT or cfg.get("format_version") != ENCODER_FORMAT_VERSION:
            raise KinofleetError(
                f"{cfg_path}: encoder format {cfg.get('format')!r} version {cfg.get('format_version')!r}; "
                f"this kinofleet reads {ENCODER_FORMAT!r} version {ENCODER_FORMAT_VERSION}"
            )
        field = "architecture"
        try:
            architecture = MobilityEncoderConfig.from_json(cfg["architecture"])
            encoder = MobilityEncoder(architecture)
            field = "token_mean"
            mean = np.asarray(cfg["token_mean"], dtype=np.float64)
            field = "token_std"
            std = np.asarray(cfg["token_std"], dtype=np.float64)
            field = "window"
            window = cfg["window"]
        except (KeyError, TypeError, ValueError, RuntimeError, AssertionError) as e:
            raise KinofleetError(f"{cfg_path}: field {field!r} is malformed ({_first_line(e)})") from None
        for name, v in (("token_mean", mean), ("token_std", std)):
            if (
                v.shape != (architecture.token_dim,)
                or not np.isfinite(v).all()
                or (name == "token_std" and (v <= 0).any())
            ):
                raise KinofleetError(
                    f"{cfg_path}: field {name!r} must be {architecture.token_dim} finite numbers"
                    + (", all positive" if name == "token_std" else "")
                )
        if not isinstance(window, int) or isinstance(window, bool) or not 1 <= window <= architecture.max_len:
            raise KinofleetError(
                f"{cfg_path}: field 'window' must be an integer in 1..{architecture.max_len}, got {window!r}"
            )
        weights = folder / "model.safetensors"
        try:
            state = load_file(str(weights))
            encoder.load_state_dict(state)
        except (OSError, SafetensorError, RuntimeError) as e:
            raise KinofleetError(f"{weights}: unreadable encoder weights ({_first_line(e)})") from None
        return cls(encoder, mean, std, window, cfg.get("training") or {})


# --- separation -----------------------------------------------------------------------------------
def silhouette(x: np.ndarray, labels: np.ndarray) -> float:
    """Mean silhouette coefficient with cosine distance (a sample alone in its cluster scores 0)."""
    d = cosine_distance_matrix(x, x)
    uniq = np.unique(labels)
    if len(uniq) < 2:
        raise ValueError("silhouette needs at least two clusters")
    s = np.zeros(len(x))
    for i in range(len(x)):
        same = labels == labels[i]
        n_same = same.sum() - 1
        if n_same == 0:
            continue
        a = d[i, same].sum() / n_same
        b = min(d[i, labels == c].mean() for c in uniq if c != labels[i])
        s[i] = (b - a) / max(a, b) if max(a, b) > 0 else 0.0
    return float(s.mean())


def separation(embedder: TrajectoryEmbedder, vehicles: Sequence[VehicleTrajectories]) -> dict[str, float]:
    """Validation separation: silhouettes of held-out trajectory embeddings by vehicle (see module doc)."""
    labels = np.concatenate([np.full(len(v.trajectories), i) for i, v in enumerate(vehicles)])
    out = {}
    paths = ("unconditional", "conditional") if embedder.variant == "conditional" else ("unconditional",)
    for path in paths:
        z = np.concatenate(
            [embedder.embed(v.trajectories, v.configuration, unconditional=path == "unconditional") for v in vehicles]
        )
        out[path] = silhouette(z, labels)
    out["separation"] = float(np.mean([out[p] for p in paths]))
    return out


# --- training -----------------------------------------------------------------------------------
def fit_token_normalization(vehicles: Sequence[VehicleTrajectories]) -> tuple[np.ndarray, np.ndarray]:
    tok = np.concatenate([t.tokens() for v in vehicles for t in v.trajectories])
    return tok.mean(0), np.maximum(tok.std(0), 1e-6)


class _TripletSampler:
    """Draws (anchor, positive, negative) windows with a seeded torch generator, all as index tensors."""

    def __init__(self, vehicles: Sequence[VehicleTrajectories], mean, std, window: int, gen: torch.Generator):
        self.L, self.gen = window, gen
        trajs = [t for v in vehicles for t in v.trajectories]
        lengths = torch.tensor([len(t) for t in trajs])
        if (lengths < window).any():
            raise KinofleetError(f"every training trajectory needs at least {window} transitions (one window)")
        tok = np.concatenate([t.tokens() for t in trajs]).astype(np.float32)
        self.tokens = torch.from_numpy((tok - np.float32(mean)) / np.float32(std))  # (sum N, 12)
        self.offset = torch.cumsum(torch.cat([torch.zeros(1, dtype=torch.long), lengths[:-1]]), 0)
        self.span = lengths - window + 1  # valid window starts per trajectory
        counts = torch.tensor([len(v.trajectories) for v in vehicles])
        self.n_traj = counts
        self.first = torch.cumsum(torch.cat([torch.zeros(1, dtype=torch.long), counts[:-1]]), 0)
        self.V = len(vehicles)
        cfgs = [_config_tensor(v.configuration) for v in vehicles]
        self.config = torch.stack([c for c, _ in cfgs])  # (V, 3)
        self.known = torch.tensor([k for _, k in cfgs])  # (V,)
        self.ar = torch.arange(window)

    def _rand_index(self, n: torch.Tensor) -> torch.Tensor:
        return (torch.rand(len(n), generator=self.gen) * n).long().clamp_max(n - 1)

    def _windows(self, traj: torch.Tensor) -> torch.Tensor:
        start = self._rand_index(self.span[traj])
        idx = (self.offset[traj] + start)[:, None] + self.ar  # (B, L)
        return self.tokens[idx]  # (B, L, 12)

    def sample(self, b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tokens (3B, L, 12) ordered [anchors; positives; negatives], their configs (3B, 3) and known (3B,)."""
        va = torch.randint(self.V, (b,), generator=self.gen)
        vn = (va + torch.randint(1, self.V, (b,), generator=self.gen)) % self.V
        na = self.n_traj[va]
        ta = self._rand_index(na)
        tp = torch.where(na > 1, (ta + 1 + self._rand_index((na - 1).clamp_min(1))) % na, ta)
        tn = self._rand_index(self.n_traj[vn])
        traj = torch.cat([self.first[va] + ta, self.first[va] + tp, self.first[vn] + tn])
        veh = torch.cat([va, va, vn])
        return self._windows(traj), self.config[veh], self.known[veh]


def dual_path_null_mask(known: torch.Tensor, null_prob: float, gen: torch.Generator) -> torch.Tensor:
    """Which of the 2·n sequences use the null embedding: all of the unconditional path (first n),
    and in the conditional path those drawn with probability ``null_prob`` or whose configuration
    is unknown."""
    drop = torch.rand(len(known), generator=gen) < null_prob
    return torch.cat([torch.ones(len(known), dtype=torch.bool), drop | ~known])


def _triplet(z: torch.Tensor, margin: float) -> torch.Tensor:
    a, p, n = z.chunk(3)  # each (B, d)
    return F.triplet_margin_loss(a, p, n, margin=margin)


def train_encoder(
    train: Sequence[VehicleTrajectories],
    val: Sequence[VehicleTrajectories],
    cfg: EncoderTrainingConfig,
    *,
    seed: int = 0,
    architecture: MobilityEncoderConfig | None = None,
    progress: Callable[[dict], None] | None = None,
) -> tuple[TrajectoryEmbedder, list[dict]]:
    """Dual-path triplet training with early stopping on validation separation.

    ``progress(record)`` is called after every step with ``{"iteration", "loss"}`` and, at
    evaluations, ``"separation"``. Returns the embedder with the best weights and the curves.
    """
    if len(train) < 2:
        raise KinofleetError(f"the encoder needs at least two training vehicles, got {len(train)}")
    architecture = architecture or MobilityEncoderConfig()
    mean, std = fit_token_normalization(train)
    b = cfg.triplets
    t0 = time.perf_counter()

    def build(gen: torch.Generator) -> Task:
        encoder = MobilityEncoder(architecture)  # initial weights from the seeded RNG
        embedder = TrajectoryEmbedder(encoder, mean, std, cfg.window)
        sampler = _TripletSampler(train, mean, std, cfg.window, gen)

        def loss() -> torch.Tensor:
            encoder.train()
            tokens, config, known = sampler.sample(b)  # (3B, L, 12), (3B, 3), (3B,)
            if not architecture.conditioning:
                return _triplet(encoder(tokens), cfg.margin)
            use_null = dual_path_null_mask(known, architecture.null_prob, gen)  # (6B,)
            z = encoder(tokens.repeat(2, 1, 1), config.repeat(2, 1), use_null)  # (6B, d): one call, both paths
            return _triplet(z[: 3 * b], cfg.margin) + _triplet(z[3 * b :], cfg.margin)

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            encoder.eval()
            sep = separation(embedder, val)
            point = {"iteration": step, "loss": float(np.mean(losses)), **sep, "elapsed_s": time.perf_counter() - t0}
            return Evaluation(point, sep["separation"])

        return Task(encoder, torch.optim.Adam(encoder.parameters(), lr=cfg.lr), evaluate, loss=loss,
                    finish=lambda: embedder)  # fmt: skip

    def on_step(step: int, loss: float, point: dict | None) -> None:
        progress(point if point is not None else {"iteration": step, "loss": loss})

    settings = FitSettings(
        steps=cfg.iterations, eval_every=cfg.eval_interval, seed=seed, batch_seed=seed, threads=THREADS,
        patience=cfg.patience, maximize=True, min_delta=1e-4,
    )  # fmt: skip
    fitted = fit(build, settings, on_step=on_step if progress else None)
    embedder, best, kept, curves = fitted.finished, fitted.best, fitted.kept, fitted.curve
    embedder.encoder.eval()
    embedder.training = {
        **cfg.to_json(),
        "seed": seed,
        "iterations_run": curves[-1]["iteration"],
        # the kept weights' evaluation (a later one within min_delta of it is not an improvement)
        "best_iteration": best.step if kept else curves[-1]["iteration"],
        "separation": best.value if kept else curves[-1]["separation"],
        "iterations_per_s": curves[-1]["iteration"] / max(curves[-1]["elapsed_s"], 1e-9),
    }
    return embedder, curves
