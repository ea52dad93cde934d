"""The paper's latent-space figure (Fig. 3, paper §V-D): fleet trajectory embeddings and centroids in the
first two principal components, a new vehicle highlighted and linked to its mobility neighbours.

    >>> plot_latent(kb, "latent.png", new_z=z_new, result=result, new_name="new1")   # doctest: +SKIP
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from kinofleet.data.files import atomic_write_bytes
from kinofleet.errors import KinofleetError
from kinofleet.fleet.neighbors import identify


def plot_latent(kb, out: str | Path, *, mode: str = "conditional", new_z=None, result=None, new_name: str = "new"):
    """Write a PNG of the latent space of ``kb`` in ``mode``; returns the output path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    space = kb.latent(mode)
    emb = kb.embeddings()
    z = space.project(emb[mode].astype(np.float64))  # (N, k)
    owner = emb["vehicle"]
    pc = lambda a: a[:, :2] if a.shape[1] >= 2 else np.c_[a, np.zeros(len(a))]  # noqa: E731
    fig, ax = plt.subplots(figsize=(7, 6), dpi=120)
    cmap = plt.get_cmap("tab10" if len(space.names) <= 10 else "tab20")
    for i, name in enumerate(space.names):
        pts = pc(z[owner == i])
        ax.scatter(pts[:, 0], pts[:, 1], s=8, alpha=0.35, color=cmap(i % cmap.N))
        c = pc(space.centroids[i : i + 1])[0]
        ax.scatter(*c, s=120, marker="o", edgecolor="black", color=cmap(i % cmap.N), label=name, zorder=3)
    if new_z is not None:
        pts = pc(space.project(np.asarray(new_z, dtype=np.float64)))
        c_new = pc(space.project(np.asarray(new_z, dtype=np.float64).mean(0, keepdims=True)))[0]
        ax.scatter(pts[:, 0], pts[:, 1], s=30, marker="x", color="black")
        ax.scatter(*c_new, s=300, marker="*", color="gold", edgecolor="black", zorder=4, label=f"{new_name} (new)")
        if result is not None:
            for n in result.neighbors:
                c = pc(space.centroids[space.names.index(n.name) : space.names.index(n.name) + 1])[0]
                ax.plot([c_new[0], c[0]], [c_new[1], c[1]], "k--", lw=1)
                ax.annotate(f"w={n.weight:.2f}", ((c_new[0] + c[0]) / 2, (c_new[1] + c[1]) / 2), fontsize=8)
    ratio = space.explained_variance_ratio
    ax.set_xlabel(f"PC1 ({100 * ratio[0]:.0f} % of variance)")
    ax.set_ylabel(f"PC2 ({100 * ratio[1]:.0f} %)" if len(ratio) > 1 else "PC2")
    title = f"Mobility latent space ({mode} encoder, {space.pca_dim} PCs kept)"
    if result is not None and result.out_of_distribution:
        title += f"\n{new_name}: out of distribution"
    ax.set_title(title)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return save_figure(fig, out)


def plot_kb_latent(kb, out: str | Path, *, unconditional: bool = False, new=None) -> Path:
    """The latent figure of a knowledge base, with a new vehicle linked to its neighbours if ``new`` is given.

    ``new`` = ``(vehicle entry, its transitions)``; the space is the simple encoder's for a simple
    knowledge base, else the conditional one (the unconditional with ``unconditional``).
    """
    mode = "simple" if kb.embedder.variant == "simple" else ("unconditional" if unconditional else "conditional")
    kwargs = {}
    if new is not None:
        entry, trans = new
        res = identify(kb, trans, entry.spec.configuration, unconditional, vehicle=entry.name)
        mode = res.mode
        z = kb.embedder.embed(trans, entry.spec.configuration, unconditional=mode != "conditional")
        kwargs = {"new_z": z, "result": res, "new_name": entry.name}
    return plot_latent(kb, out, mode=mode, **kwargs)


def save_figure(fig, out: str | Path) -> Path:
    """Write a matplotlib figure to ``out`` as PNG through a temporary file, close it, return the path."""
    import matplotlib.pyplot as plt

    out = Path(out)
    try:
        if out.is_dir():
            raise KinofleetError(f"{out}: is a folder; expected the path of a PNG file to write")
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())
    return out
