"""Compiled inner loops (numba) for the few places where numpy needs several passes.

Compiled on first use and cached on disk; ``warm_up`` compiles them ahead of the
first request.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["segment_top2", "warm_up"]


@njit(parallel=True, cache=True, fastmath=True)
def segment_top2(similarity: np.ndarray, starts: np.ndarray, ends: np.ndarray):  # pragma: no cover - compiled
    """For each row of an (n, M) float32 similarity matrix and each column segment
    ``[starts[s], ends[s])``: the best column (relative to the segment start, int32),
    the best and the second-best similarity (float32). All outputs are (n, S).
    A segment with one column has second-best -3.0 (below any cosine)."""
    n = similarity.shape[0]
    segments = starts.shape[0]
    best_index = np.empty((n, segments), np.int32)
    best = np.empty((n, segments), np.float32)
    second = np.empty((n, segments), np.float32)
    for i in prange(n):
        for s in range(segments):
            v1 = np.float32(-3.0)
            v2 = np.float32(-3.0)
            ix = starts[s]
            for j in range(starts[s], ends[s]):
                v = similarity[i, j]
                if v > v1:
                    v2 = v1
                    v1 = v
                    ix = j
                elif v > v2:
                    v2 = v
            best_index[i, s] = ix - starts[s]
            best[i, s] = v1
            second[i, s] = v2
    return best_index, best, second


def warm_up() -> None:
    """Compile (or load from cache) every kernel once."""
    sim = np.zeros((2, 4), np.float32)
    segment_top2(sim, np.array([0, 2], np.int64), np.array([2, 4], np.int64))
