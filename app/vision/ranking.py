"""Stage 1, ranking: a photo's words and its tf-idf vector, and the map's images ranked
by cosine similarity over the inverted file.

Arrays in, dataclasses out: no database, no HTTP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.vision import bow, features
from app.vision.map_index import MapIndex

__all__ = ["QueryFeatures", "encode", "top_rows", "majority_tag"]


@dataclass
class QueryFeatures:
    """One photo ready to localize: (n, 2) float32 keypoints, (n,) int32 words,
    (n, d) float32 projected descriptors, and its tf-idf vector."""

    keypoints: np.ndarray
    words: np.ndarray
    descriptors: np.ndarray
    vector: bow.SparseVector

    @property
    def n_keypoints(self) -> int:
        return int(self.keypoints.shape[0])


def encode(index: MapIndex, keypoints: np.ndarray, raw_descriptors: np.ndarray, ef_search: int = 0) -> QueryFeatures:
    """Raw SIFT (n, 128) uint8 and (n, 2) keypoints -> ``QueryFeatures`` for ``index``.
    ``ef_search`` > 0 assigns words through the vocabulary's HNSW graph at that width
    (``vocabulary.Quantizer.assign``); 0 searches exactly."""
    rootsift = features.root_sift(raw_descriptors)
    words = index.quantizer.assign(rootsift, ef_search)
    return QueryFeatures(
        np.ascontiguousarray(keypoints, np.float32),
        words,
        index.projection.apply(rootsift),
        index.inverted.vectorize(words),
    )


def top_rows(scores: np.ndarray, k: int, exclude: set[int] | None = None) -> np.ndarray:
    """Rows of the k best positive scores, best first; rows in ``exclude`` skipped."""
    valid = scores > 0
    n_valid = int(valid.sum())
    if n_valid == 0 or k <= 0:
        return np.zeros(0, np.int64)
    take = min(n_valid, k + (len(exclude) if exclude else 0))
    candidates = np.argpartition(-scores, take - 1)[:take] if take < scores.shape[0] else np.arange(scores.shape[0])
    candidates = candidates[valid[candidates]]
    candidates = candidates[np.argsort(-scores[candidates], kind="stable")]
    if exclude:
        candidates = np.array([r for r in candidates if int(r) not in exclude], np.int64)
    return candidates[:k]


def majority_tag(index: MapIndex, rows: list[int], similarity: dict[int, float]) -> str | None:
    if not rows:
        return None
    votes: dict[str, float] = {}
    for r in rows:
        # Ties between equally frequent tags go to the more similar images.
        votes[index.tags[r]] = votes.get(index.tags[r], 0.0) + 1.0 + 1e-3 * similarity.get(r, 0.0)
    return max(votes, key=votes.__getitem__)
