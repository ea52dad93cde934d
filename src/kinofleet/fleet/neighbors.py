"""Mobility-neighbour identification in the latent space (paper §III-C, docs/protocol.md §5).

1. A centroid per training vehicle: the mean of its trajectories' embeddings.
2. PCA fitted on all training trajectory embeddings, keeping the fewest components that explain
   at least 90 % of the variance; centroids are projected onto those components. The PCA is
   *uncentred* (an SVD of the raw embeddings, so "variance" is the second moment about zero; why:
   docs/decisions.md, 'Mobility representation (issue 3)' and 'Fleet modules: notes moved from
   their docstrings (issue 21)').
3. The pairwise cosine distances ``d_ij`` (i < j) between training centroids give the adaptive
   threshold ``eps = mean(d) + 2·std(d)`` (population std).
4. The new vehicle's centroid (from its few trajectories) is compared with every training
   centroid; those within ``eps`` are neighbours, weighted ``w_i ∝ 1/d_i²`` (a neighbour at zero
   distance takes all the weight, shared with any other at zero); sorted by weight, the top
   neighbours are kept until their cumulative weight reaches 0.9, and the kept weights are
   renormalised to sum to one. No neighbour within ``eps``: **out of distribution**.

    >>> space = LatentSpace.fit(["a", "b", "c"], [za, zb, zc])    # doctest: +SKIP
    >>> result = space.identify(z_new)                            # doctest: +SKIP
    >>> [(n.name, round(n.weight, 2)) for n in result.neighbors]  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from kinofleet.data.vehicle import CONFIG_RANGES, in_nominal_ranges, validate_configuration
from kinofleet.errors import KinofleetError

VARIANCE_KEPT = 0.9
CUMULATIVE_WEIGHT = 0.9
ZERO_DISTANCE = 1e-9


def cosine_distance_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) cosine distances ``1 - cos(a_i, b_j)`` in [0, 2]."""
    an = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    bn = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return np.clip(1.0 - an @ bn.T, 0.0, 2.0)


def pca_fit(
    x: np.ndarray, variance: float = VARIANCE_KEPT, center: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of (n, D) rows: mean (D,), the fewest components (k, D) explaining >= ``variance``, and
    the explained-variance ratio of every component (min(n, D),). ``center=False`` is the uncentred
    variant (SVD of the raw rows; the "mean" returned is zero), used for neighbour distances."""
    mean = x.mean(0) if center else np.zeros(x.shape[1])
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    var = s**2
    ratio = var / var.sum() if var.sum() > 0 else np.ones_like(var) / len(var)
    k = int(np.searchsorted(np.cumsum(ratio), variance - 1e-12) + 1)
    return mean, vt[: min(k, len(vt))], ratio


def adaptive_threshold(centroids: np.ndarray) -> tuple[float, np.ndarray]:
    """``eps = mean + 2·std`` of the pairwise cosine distances between centroids (i < j)."""
    if len(centroids) < 2:
        raise KinofleetError(f"neighbour identification needs at least two training vehicles, got {len(centroids)}")
    d = cosine_distance_matrix(centroids, centroids)
    pairs = d[np.triu_indices(len(centroids), k=1)]
    return float(pairs.mean() + 2 * pairs.std()), d


def inverse_square_weights(distances: np.ndarray) -> np.ndarray:
    """Normalised ``1/d²`` weights; neighbours at (numerically) zero distance share all the weight."""
    d = np.asarray(distances, dtype=float)
    zero = d <= ZERO_DISTANCE
    if zero.any():
        return zero / zero.sum()
    w = 1.0 / d**2
    return w / w.sum()


def select_cumulative(weights: np.ndarray, level: float = CUMULATIVE_WEIGHT) -> np.ndarray:
    """Indices of the highest weights, in descending order, until their sum first reaches ``level``."""
    order = np.argsort(-np.asarray(weights), kind="stable")
    csum = np.cumsum(np.asarray(weights)[order])
    n = int(np.searchsorted(csum, level - 1e-12) + 1)
    return order[: min(n, len(order))]


@dataclass(frozen=True)
class Neighbor:
    name: str
    distance: float  # cosine distance between centroids in PCA space
    weight: float


@dataclass(frozen=True)
class NeighborResult:
    """The verdict for one new vehicle (docs/protocol.md §5)."""

    neighbors: list[Neighbor]  # selected, highest weight first, weights summing to 1
    threshold: float
    pca_dim: int
    out_of_distribution: bool
    distances: dict[str, float]  # to every training centroid
    candidates: list[Neighbor] = field(default_factory=list)  # all within eps, weights before selection
    mode: str = "conditional"
    vehicle: str | None = None
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "vehicle": self.vehicle,
            "threshold": self.threshold,
            "neighbors": [asdict(n) for n in self.neighbors],
            "out_of_distribution": self.out_of_distribution,
            "pca_dim": self.pca_dim,
            "mode": self.mode,
            "distances": self.distances,
            "candidates": [asdict(n) for n in self.candidates],
            "warnings": self.warnings,
        }


@dataclass(frozen=True)
class LatentSpace:
    """The fleet's latent structure in one encoder mode: PCA, centroids and threshold."""

    names: list[str]
    pca_mean: np.ndarray  # (D,)
    pca_components: np.ndarray  # (k, D)
    explained_variance_ratio: np.ndarray
    centroids: np.ndarray  # (V, k), in PCA space
    threshold: float
    pairwise: np.ndarray  # (V, V) cosine distances between centroids

    @classmethod
    def fit(cls, names: Sequence[str], embeddings: Sequence[np.ndarray]) -> LatentSpace:
        """``embeddings[i]`` (n_i, D): trajectory embeddings of training vehicle ``names[i]``."""
        if len(names) < 2:
            raise KinofleetError(f"neighbour identification needs at least two training vehicles, got {len(names)}")
        mean, comps, ratio = pca_fit(np.concatenate(embeddings), center=False)
        centroids = np.stack([(z.mean(0) - mean) @ comps.T for z in embeddings])  # (V, k)
        eps, pairwise = adaptive_threshold(centroids)
        return cls(list(names), mean, comps, ratio, centroids, eps, pairwise)

    @property
    def pca_dim(self) -> int:
        return len(self.pca_components)

    def project(self, z: np.ndarray) -> np.ndarray:
        return (z - self.pca_mean) @ self.pca_components.T  # (n, k)

    def identify(self, z_new: np.ndarray, **kwargs) -> NeighborResult:
        """Neighbours of the vehicle whose trajectory embeddings are ``z_new`` (n, D)."""
        c = self.project(z_new.mean(0, keepdims=True))  # (1, k)
        d = cosine_distance_matrix(c, self.centroids)[0]  # (V,)
        distances = {n: float(x) for n, x in zip(self.names, d)}
        inside = np.flatnonzero(d <= self.threshold)
        if len(inside) == 0:
            return NeighborResult([], self.threshold, self.pca_dim, True, distances, **kwargs)
        w = inverse_square_weights(d[inside])
        candidates = [Neighbor(self.names[i], float(d[i]), float(wi)) for i, wi in zip(inside, w)]
        keep = select_cumulative(w)
        wk = w[keep] / w[keep].sum()
        chosen = [Neighbor(self.names[inside[j]], float(d[inside[j]]), float(wj)) for j, wj in zip(keep, wk)]
        candidates.sort(key=lambda n: -n.weight)
        return NeighborResult(chosen, self.threshold, self.pca_dim, False, distances, candidates, **kwargs)

    def to_json(self) -> dict:
        return {
            "names": self.names,
            "pca_mean": self.pca_mean.tolist(),
            "pca_components": self.pca_components.tolist(),
            "explained_variance_ratio": self.explained_variance_ratio.tolist(),
            "pca_dim": self.pca_dim,
            "centroids": self.centroids.tolist(),
            "threshold": self.threshold,
            "pairwise_distances": self.pairwise.tolist(),
        }

    @classmethod
    def from_json(cls, d: dict) -> LatentSpace:
        arr = lambda k: np.asarray(d[k], dtype=float)  # noqa: E731
        return cls(
            list(d["names"]),
            arr("pca_mean"),
            arr("pca_components").reshape(-1, len(d["pca_mean"])),
            arr("explained_variance_ratio"),
            arr("centroids").reshape(len(d["names"]), -1),
            float(d["threshold"]),
            arr("pairwise_distances"),
        )


def identify(kb, transitions, configuration=None, unconditional: bool = False, vehicle: str | None = None):
    """Neighbours of a new vehicle from its trajectories (list of Transitions) and configuration.

    ``kb`` is a :class:`kinofleet.fleet.knowledge_base.KnowledgeBase`. The conditional mode is used when
    the encoder is conditional, a configuration is given and ``unconditional`` is False; the
    unconditional mode (null embedding, compared with the fleet's unconditional centroids)
    otherwise; a ``simple`` encoder has only its one mode.
    """
    configuration = validate_configuration(configuration, "new vehicle configuration")
    embedder = kb.embedder
    if embedder.variant == "simple":
        mode = "simple"
    elif configuration is None or unconditional:
        mode = "unconditional"
    else:
        mode = "conditional"
    warnings = []
    if mode == "conditional" and not in_nominal_ranges(configuration):
        ranges = ", ".join(f"{k} in [{lo:g}, {hi:g}]" for k, (lo, hi) in CONFIG_RANGES.items())
        warnings.append(
            f"configuration {list(configuration)} is outside the encoder's ranges ({ranges}): the encoder extrapolates"
        )
    where = f"new vehicle {vehicle!r}, trajectory" if vehicle else "new trajectory"
    z = embedder.embed(transitions, configuration, unconditional=mode != "conditional", where=where)
    return kb.latent(mode).identify(z, mode=mode, vehicle=vehicle, warnings=warnings)
