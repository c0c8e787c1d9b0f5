"""Visual vocabulary: flat k-means over RootSIFT descriptors, and quantization.

Descriptors are (N, 128) float32 RootSIFT; centroids are (k, 128) float32.

Training is Lloyd's k-means on one seeded subsample of at most
``size * max_points_per_centroid`` descriptors, drawn once. Each iteration is one
exact faiss search of the sample against the current centroids (the whole cost:
a GEMM of sample x k x 128) and a numpy centroid update, so progress can be
reported after every iteration without faiss re-sampling and re-initialising on
each call. Empty clusters are split off large ones as faiss does.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass

import faiss
import numpy as np

__all__ = ["VocabularyConfig", "PRESETS", "choose_size", "train", "Quantizer"]

# Relative perturbation when an empty cluster takes half of a large one (faiss's value).
_SPLIT_EPS = 1.0 / 1024.0


@dataclass(frozen=True)
class VocabularyConfig:
    """k-means settings.

    ``size``: number of words k. ``iterations``: Lloyd iterations.
    ``max_points_per_centroid``: k-means runs on a seeded random subsample of at
    most k times this many descriptors; with ``iterations`` it bounds training
    time (cost ~ size**2 * max_points_per_centroid * iterations * 128).
    ``hnsw``: quantize with an HNSW graph instead of exact search.

    The defaults (8 iterations on at most 16 descriptors per word) cost 8 x 160k
    x 10k x 128 x 2 = 3.3 TFLOP for k=10000, against 16 TFLOP for the previous
    10 iterations at 64 per word: 1M RootSIFT train in 51 s on one faiss thread
    with the machine loaded (bench/kmeans.py). On ie-tower-dev (stride split, 5k
    words) their place top-1 is within the spread between two seeds of the same
    config (ranking 0.714 and 0.748, verified 0.891 and 0.883, against 0.752 and
    0.898 for the previous settings).
    """

    size: int = 5000
    iterations: int = 8
    max_points_per_centroid: int = 16
    seed: int = 1234
    hnsw: bool = False

    def __post_init__(self) -> None:
        if self.size < 0:
            raise ValueError(f"size must be >= 0, got {self.size}")
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        if self.max_points_per_centroid < 1:
            raise ValueError(f"max_points_per_centroid must be >= 1, got {self.max_points_per_centroid}")

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, VocabularyConfig] = {
    "default": VocabularyConfig(),
    # The full k-means of the thesis: about 4.6 min for 1M descriptors at k=10000 here.
    "thesis": VocabularyConfig(size=10000, iterations=20, max_points_per_centroid=256),
    "fast": VocabularyConfig(size=2000, iterations=8, max_points_per_centroid=16),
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


def _subsample(x: np.ndarray, n_max: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``n_max`` rows of ``x``, drawn without replacement, in a new contiguous array."""
    if x.shape[0] <= n_max:
        return x
    rows = np.sort(rng.choice(x.shape[0], n_max, replace=False))
    return np.ascontiguousarray(x[rows])


def _update_centroids(x: np.ndarray, labels: np.ndarray, centroids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Means of the (n, d) rows per label; empty clusters split a large one."""
    k, dim = centroids.shape
    counts = np.bincount(labels, minlength=k).astype(np.int64)
    order = np.argsort(labels, kind="stable")
    occupied = np.flatnonzero(counts)
    starts = np.concatenate(([0], np.cumsum(counts[occupied])[:-1]))
    updated = centroids.copy()
    updated[occupied] = np.add.reduceat(x[order], starts, axis=0) / counts[occupied, None]
    empty = np.flatnonzero(counts == 0)
    if empty.size:
        sign = np.where(np.arange(dim) % 2 == 0, 1.0, -1.0).astype(np.float32)
        for j in empty:
            weights = np.maximum(counts - 1, 0).astype(np.float64)
            if weights.sum() <= 0:
                break
            big = int(rng.choice(k, p=weights / weights.sum()))
            base = updated[big].copy()
            updated[j] = base * (1 + _SPLIT_EPS * sign)
            updated[big] = base * (1 - _SPLIT_EPS * sign)
            counts[j] = counts[big] // 2
            counts[big] -= counts[j]
    return updated


def train(
    descriptors: np.ndarray,
    config: VocabularyConfig,
    progress: Callable[[float], None] | None = None,
) -> np.ndarray:
    """k-means over (N, 128) float32 descriptors; returns (k, 128) float32 centroids.

    ``k`` is ``min(config.size, N)``; N = 0 gives a (0, 128) array. ``progress`` is
    called after each iteration with values in 0..1, the last call with 1.0.
    Deterministic for a given ``config.seed``.
    """
    x = _as_faiss_input(descriptors)
    dim = x.shape[1] if x.ndim == 2 else 128
    k = min(config.size, x.shape[0]) if x.ndim == 2 else 0
    if k <= 0:
        if progress is not None:
            progress(1.0)
        return np.zeros((0, dim), np.float32)
    rng = np.random.default_rng(config.seed)
    sample = _subsample(x, k * config.max_points_per_centroid, rng)
    centroids = np.ascontiguousarray(sample[rng.choice(sample.shape[0], k, replace=False)])
    index = faiss.IndexFlatL2(dim)
    for iteration in range(config.iterations):
        index.reset()
        index.add(centroids)
        _, labels = index.search(sample, 1)
        centroids = _update_centroids(sample, labels[:, 0], centroids, rng)
        if progress is not None:
            progress((iteration + 1) / config.iterations)
    if progress is not None and config.iterations == 0:
        progress(1.0)
    return np.ascontiguousarray(centroids, dtype=np.float32)


class Quantizer:
    """Nearest-centroid assignment of descriptors to visual words.

    Exact (``IndexFlatL2``) by default. ``hnsw=True`` uses an HNSW graph over the
    centroids (``m`` neighbours, ``ef_search``); the issue allows it only where it
    agrees with exact assignment on 99% or more of descriptors.

    ``assign(..., ef_search=n)`` searches an HNSW graph over the same centroids at
    beam width ``n`` whatever ``hnsw`` says. The graph is built by ``build_graph`` or
    on the first such call (about 0.45 s for ie-tower-dev's 10,000 words, on one thread)
    and kept. Localization uses it: a photo's ~500 descriptors cost 15 ms of CPU through
    exact search and 8 ms at ``n`` = 16, with 99.77 % of them given the same word
    (docs/decisions/0014-hnsw-words-for-photos.md). The map's own images keep exact assignment.
    """

    def __init__(self, centroids: np.ndarray, hnsw: bool = False, m: int = 32, ef_search: int = 64) -> None:
        self.centroids = _as_faiss_input(centroids)
        self.size = int(self.centroids.shape[0])
        self._dim = int(self.centroids.shape[1]) if self.centroids.ndim == 2 else 128
        self._m = m
        self._graph: faiss.IndexHNSWFlat | None = None
        index: faiss.Index
        if hnsw:
            index = self._graph = self._hnsw_graph()
            self._graph.hnsw.efSearch = ef_search
        else:
            index = faiss.IndexFlatL2(self._dim)
            if self.size:
                index.add(self.centroids)
        self._index = index
        self._graph_lock = threading.Lock()

    def _hnsw_graph(self) -> faiss.IndexHNSWFlat:
        graph = faiss.IndexHNSWFlat(self._dim, self._m)
        if self.size:
            # faiss inserts a batch's vectors from several threads, in an order that depends
            # on their timing. One thread makes every build of these words the same graph,
            # so replicas and restarts give a photo the same words. OpenMP's thread count is
            # per calling thread: other threads' searches keep theirs.
            threads = faiss.omp_get_max_threads()
            faiss.omp_set_num_threads(1)
            try:
                graph.add(self.centroids)
            finally:
                faiss.omp_set_num_threads(threads)
        return graph

    def build_graph(self) -> None:
        """Build the HNSW graph ``assign(..., ef_search=n)`` searches, if it is not built yet."""
        self._approximate()

    def _approximate(self) -> faiss.IndexHNSWFlat:
        if self._graph is None:
            with self._graph_lock:  # concurrent first requests build it once
                if self._graph is None:
                    self._graph = self._hnsw_graph()
        return self._graph

    def assign(self, descriptors: np.ndarray, ef_search: int = 0) -> np.ndarray:
        """(N, 128) float32 -> (N,) int32 word ids, aligned with the rows.

        ``ef_search`` > 0: through the HNSW graph at that beam width (see the class
        docstring); 0: the quantizer's own search. Empty in, empty out. A row faiss
        could not assign (HNSW can return ``-1``) keeps ``-1``; ``bow`` drops those
        when it counts words.
        """
        if ef_search < 0:
            raise ValueError(f"ef_search must be >= 0, got {ef_search}")
        x = _as_faiss_input(descriptors)
        if x.ndim != 2 or x.shape[0] == 0 or self.size == 0:
            return np.zeros((0,), np.int32)
        if ef_search:
            # Per-call parameters: threads asking at different widths never race on the graph.
            params = faiss.SearchParametersHNSW()
            params.efSearch = ef_search
            _, labels = self._approximate().search(x, 1, params=params)
        else:
            _, labels = self._index.search(x, 1)
        return labels[:, 0].astype(np.int32)
