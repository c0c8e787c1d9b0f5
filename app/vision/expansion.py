"""Stage 3, query expansion: ``average`` (Chum et al. 2007: re-query with the mean of the
query and its best verified results) or ``recursive`` (the thesis: re-query with each of
the top results and keep what recurs).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from app.vision import bow
from app.vision.map_index import MapIndex
from app.vision.ranking import QueryFeatures, top_rows

if TYPE_CHECKING:
    from app.vision.localizer import LocalizerConfig, Verifier

__all__ = ["expand"]


def _mean_vector(vectors: Iterable[bow.SparseVector]) -> bow.SparseVector:
    words = np.concatenate([v.words for v in vectors])
    weights = np.concatenate([v.weights for v in vectors])
    if words.size == 0:
        return bow.SparseVector.empty()
    unique, inverse = np.unique(words, return_inverse=True)
    summed = np.bincount(inverse, weights=weights).astype(np.float32)
    norm = float(np.linalg.norm(summed))
    return bow.SparseVector(unique.astype(np.int32), summed / norm if norm else summed)


def expand(
    index: MapIndex,
    query: QueryFeatures,
    config: LocalizerConfig,
    candidates: list[int],
    similarity: dict[int, float],
    scores: np.ndarray,
    verifier: Verifier | None,
    exclude: set[int] | None,
    report: dict[str, dict],
) -> list[int]:
    seeds = candidates[: config.expansion_top]
    if config.expansion == "recursive":
        # The thesis: query again with each top result; keep what recurs.
        counts: dict[int, int] = {r: 1 for r in candidates[: config.top_k]}
        for seed in seeds:
            seed_scores = index.inverted.score(_image_vector(index, seed))
            for r in top_rows(seed_scores, config.top_k, exclude):
                counts[int(r)] = counts.get(int(r), 0) + 1
                similarity.setdefault(int(r), float(scores[r]))
        recurring = [r for r, c in counts.items() if c >= 2]
        new = [r for r in recurring if r not in set(candidates)]
        if verifier is not None:
            verifier.check(new[: config.expansion_extra])
        kept = [r for r in candidates if counts.get(r, 0) >= 2] + [r for r in new[: config.expansion_extra]]
        report["query_expansion"] = {
            "mode": "recursive",
            "seeds": len(seeds),
            "added": len(new[: config.expansion_extra]),
            "rejected": len(candidates) - len([r for r in candidates if counts.get(r, 0) >= 2]),
        }
        return kept if verifier is not None else sorted(kept, key=lambda r: -similarity.get(r, 0.0))
    expanded = _mean_vector([query.vector] + [_image_vector(index, r) for r in seeds])
    expanded_scores = index.inverted.score(expanded)
    fresh = [int(r) for r in top_rows(expanded_scores, config.top_k, exclude) if int(r) not in similarity]
    fresh = fresh[: config.expansion_extra]
    for r in fresh:
        similarity[r] = float(scores[r])
    if verifier is not None:
        verifier.check(fresh)
    report["query_expansion"] = {"mode": "average", "seeds": len(seeds), "added": len(fresh), "rejected": 0}
    if verifier is not None:
        return candidates + fresh
    merged = {r: max(similarity.get(r, 0.0), float(expanded_scores[r])) for r in candidates + fresh}
    return sorted(merged, key=lambda r: -merged[r])


def _image_vector(index: MapIndex, row: int) -> bow.SparseVector:
    return index.inverted.image_vector(row)
