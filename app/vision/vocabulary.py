"""Visual vocabulary: flat k-means over RootSIFT descriptors, and quantization.

Training uses faiss k-means. Descriptors are (N, 128) float32 RootSIFT; centroids
are (k, 128) float32.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import faiss
import numpy as np

__all__ = ["VocabularyConfig", "PRESETS", "choose_size", "train", "Quantizer"]


@dataclass(frozen=True)
class VocabularyConfig:
    """k-means settings.

    ``size``: number of words k. ``iterations``: Lloyd iterations.
    ``max_points_per_centroid``: faiss subsamples the training set to at most
    k times this many descriptors, which bounds training time.
    ``hnsw``: quantize with an HNSW graph instead of exact search.
    """

    size: int = 5000
    iterations: int = 10
    max_points_per_centroid: int = 64
    seed: int = 1234
    hnsw: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, VocabularyConfig] = {
    "default": VocabularyConfig(),
    "thesis": VocabularyConfig(size=10000, iterations=20, max_points_per_centroid=256),
    "fast": VocabularyConfig(size=2000, iterations=8, max_points_per_centroid=32),
}


def choose_size(n_descriptors: int) -> int:
    """A vocabulary size for ``n_descriptors``: about one word per 60 descriptors,
    clamped to the thesis's 5,000 to 10,000 range once there is enough data, and
    never more words than descriptors allow k-means to fit (at least 8 per word)."""
    if n_descriptors <= 0:
        return 0
    size = int(np.clip(n_descriptors // 60, 5000, 10000))
    return int(max(1, min(size, n_descriptors // 8)))


def _as_faiss_input(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float32)


def train(
    descriptors: np.ndarray,
    config: VocabularyConfig,
    progress: Callable[[float], None] | None = None,
) -> np.ndarray:
    """k-means over (N, 128) float32 descriptors; returns (k, 128) float32 centroids.

    ``k`` is ``min(config.size, N)``. ``progress`` is called with values in 0..1.
    """
    x = _as_faiss_input(descriptors)
    k = min(config.size, x.shape[0])
    if k <= 0:
        return np.zeros((0, x.shape[1] if x.ndim == 2 else 128), np.float32)
    kmeans = faiss.Kmeans(
        x.shape[1],
        k,
        niter=1,
        seed=config.seed,
        max_points_per_centroid=config.max_points_per_centroid,
        spherical=False,
        verbose=False,
    )
    # One faiss iteration at a time, warm-started, so progress can be reported.
    centroids = None
    for iteration in range(config.iterations):
        if centroids is None:
            kmeans.train(x)
        else:
            kmeans.train(x, init_centroids=centroids)
        centroids = kmeans.centroids.copy()
        if progress is not None:
            progress((iteration + 1) / config.iterations)
    return np.ascontiguousarray(centroids, dtype=np.float32)


class Quantizer:
    """Nearest-centroid assignment of descriptors to visual words."""

    def __init__(self, centroids: np.ndarray, hnsw: bool = False) -> None:
        self.centroids = _as_faiss_input(centroids)
        self.size = int(self.centroids.shape[0])
        dim = int(self.centroids.shape[1]) if self.centroids.ndim == 2 else 128
        if hnsw:
            index = faiss.IndexHNSWFlat(dim, 32)
            index.hnsw.efSearch = 64
        else:
            index = faiss.IndexFlatL2(dim)
        if self.size:
            index.add(self.centroids)
        self._index = index

    def assign(self, descriptors: np.ndarray) -> np.ndarray:
        """(N, 128) float32 -> (N,) int32 word ids, aligned with the rows.

        Empty in, empty out. A row faiss could not assign (HNSW can return ``-1``)
        keeps ``-1``; ``bow`` drops those when it counts words.
        """
        x = _as_faiss_input(descriptors)
        if x.shape[0] == 0 or self.size == 0:
            return np.zeros((0,), np.int32)
        _, labels = self._index.search(x, 1)
        return labels[:, 0].astype(np.int32)
