"""Representation analysis: CKA similarity between layers and t-SNE views of latents."""

from .cka import cka_heatmap, feature_maps, layerwise_cka, linear_cka
from .tsne import tsne_figure, tsne_pair

__all__ = [
    "cka_heatmap",
    "feature_maps",
    "layerwise_cka",
    "linear_cka",
    "tsne_figure",
    "tsne_pair",
]
