"""t-SNE views of two encoders' latents on the same inputs, coloured by shared clusters.

As in the paper's Figure 1: KMeans on model A's latents gives one cluster label per input, and
both t-SNE plots are coloured by those labels, so a colour marks the same inputs in both. If B
organises the inputs like A, the colours stay grouped in B's plot too. ``agreement`` puts a
number on it: the adjusted Rand index between KMeans run on A and KMeans run on B.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchrl_stitch.figures import save_figure  # noqa: E402

from .cka import to_matrix  # noqa: E402


# scikit-learn is imported where a figure is computed: importing it costs a second of every
# process that reads this package (each stitch stage among them)
def _kmeans_labels(z: np.ndarray, n_clusters: int, seed: int) -> np.ndarray:
    from sklearn.cluster import KMeans

    return KMeans(n_clusters=n_clusters, random_state=seed, n_init=10).fit_predict(z)


def _tsne(z: np.ndarray, seed: int, perplexity: float) -> np.ndarray:
    from sklearn.manifold import TSNE

    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(
        z
    )


def tsne_pair(
    z_a: torch.Tensor | np.ndarray,
    z_b: torch.Tensor | np.ndarray,
    n_clusters: int = 6,
    seed: int = 0,
    perplexity: float = 30.0,
) -> dict:
    """t-SNE embeddings of the latents of models A and B on the same n inputs (each (n, ...),
    flattened), with cluster labels from KMeans on A shared by both. The perplexity is clipped
    to n - 1. Returns ``embedding_a`` and ``embedding_b`` (n, 2), ``labels`` (n,) and
    ``agreement``, the adjusted Rand index between KMeans labels of A and of B."""
    a, b = to_matrix(z_a, "z_a"), to_matrix(z_b, "z_b")
    n = a.shape[0]
    if b.shape[0] != n:
        raise ValueError(
            f"z_a and z_b must hold the same number of samples, got {n} and {b.shape[0]}"
        )
    if not 2 <= n_clusters <= n:
        raise ValueError(
            f"n_clusters must be between 2 and the number of samples ({n}), got {n_clusters}"
        )
    if perplexity <= 0:
        raise ValueError(f"perplexity must be positive, got {perplexity}")
    perplexity = min(float(perplexity), n - 1.0)
    from sklearn.metrics import adjusted_rand_score

    labels = _kmeans_labels(a, n_clusters, seed)
    return {
        "embedding_a": _tsne(a, seed, perplexity),
        "embedding_b": _tsne(b, seed, perplexity),
        "labels": labels.astype(np.int64),
        "agreement": float(adjusted_rand_score(labels, _kmeans_labels(b, n_clusters, seed))),
    }


def tsne_figure(
    path: str | Path,
    result: dict,
    title_a: str = "model A",
    title_b: str = "model B",
    title: str = "",
) -> Path:
    """PNG of a ``tsne_pair`` result: A's and B's embeddings side by side, coloured by the
    shared cluster labels."""
    labels = np.asarray(result["labels"])
    cmap = plt.get_cmap("tab10" if labels.max() < 10 else "tab20")
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 4.0))
    for ax, key, name in ((axes[0], "embedding_a", title_a), (axes[1], "embedding_b", title_b)):
        embedding = np.asarray(result[key])
        ax.scatter(
            embedding[:, 0], embedding[:, 1], c=labels, cmap=cmap, vmin=0, vmax=cmap.N - 1, s=8
        )
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(name, fontsize=9)
    fig.suptitle(
        f"{title}  (cluster agreement ARI = {result['agreement']:.2f})".strip(), fontsize=10
    )
    return save_figure(fig, path, dpi=90)
