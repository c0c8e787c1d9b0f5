"""Geometric verification: descriptor matching, then a RANSAC homography.

Correspondences come from Lowe's ratio test on RootSIFT descriptors, computed for
many candidate images in one matrix product. ``homography_inliers`` then counts the
correspondences consistent with one homography (``cv2.USAC_MAGSAC`` by default,
``cv2.RANSAC`` as the classic alternative).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = ["VerifyConfig", "ratio_matches", "batch_ratio_matches", "homography_inliers", "METHODS"]

METHODS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}


@dataclass(frozen=True)
class VerifyConfig:
    """``ratio``: Lowe's ratio on Euclidean distances. ``threshold``: reprojection
    error in pixels at analysis resolution. ``method``: a key of ``METHODS``."""

    ratio: float = 0.85
    method: str = "magsac"
    threshold: float = 4.0
    max_iterations: int = 2000
    confidence: float = 0.999

    def to_dict(self) -> dict:
        return asdict(self)


def _best_two(similarity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row of an (n, m) similarity matrix: best column, best and second similarity."""
    n, m = similarity.shape
    if m == 1:
        best = np.zeros(n, np.int64)
        return best, similarity[:, 0], np.full(n, -1.0, np.float32)
    top2 = np.argpartition(-similarity, 1, axis=1)[:, :2]
    rows = np.arange(n)
    s0, s1 = similarity[rows, top2[:, 0]], similarity[rows, top2[:, 1]]
    swap = s1 > s0
    best = np.where(swap, top2[:, 1], top2[:, 0])
    second = np.where(swap, s0, s1)
    return best, np.maximum(s0, s1), second


def _ratio_filter(best: np.ndarray, s_best: np.ndarray, s_second: np.ndarray, ratio: float) -> np.ndarray:
    # Unit vectors: squared distance = 2 - 2 * cosine.
    d_best = np.maximum(2.0 - 2.0 * s_best, 0.0)
    d_second = np.maximum(2.0 - 2.0 * s_second, 0.0)
    keep = d_best < (ratio * ratio) * d_second
    query_rows = np.nonzero(keep)[0]
    return np.stack([query_rows, best[keep]], axis=1).astype(np.int32)


def ratio_matches(query: np.ndarray, reference: np.ndarray, ratio: float = 0.85) -> np.ndarray:
    """Ratio-test matches between (n, 128) and (m, 128) unit float32 descriptors.

    Returns (k, 2) int32 pairs ``(query_row, reference_row)``; (0, 2) if either is empty.
    """
    if query.shape[0] == 0 or reference.shape[0] < 2:
        return np.zeros((0, 2), np.int32)
    similarity = query @ reference.T
    return _ratio_filter(*_best_two(similarity), ratio)


def batch_ratio_matches(query: np.ndarray, references: list[np.ndarray], ratio: float = 0.85) -> list[np.ndarray]:
    """``ratio_matches`` of one query against several images, with one matrix product.

    ``references``: list of (m_i, 128) unit float32. Returns one (k_i, 2) int32 array each.
    """
    if not references:
        return []
    if query.shape[0] == 0:
        return [np.zeros((0, 2), np.int32) for _ in references]
    stacked = np.concatenate(references, axis=0) if len(references) > 1 else references[0]
    similarity = query @ stacked.T
    out: list[np.ndarray] = []
    start = 0
    for ref in references:
        end = start + ref.shape[0]
        if ref.shape[0] < 2:
            out.append(np.zeros((0, 2), np.int32))
        else:
            out.append(_ratio_filter(*_best_two(similarity[:, start:end]), ratio))
        start = end
    return out


def homography_inliers(
    query_points: np.ndarray, reference_points: np.ndarray, config: VerifyConfig = VerifyConfig()
) -> tuple[int, np.ndarray | None]:
    """Inliers of the best homography mapping reference points onto query points.

    Both are (k, 2) float32 matched coordinates. Returns ``(inlier_count, H)``, with
    ``(0, None)`` below 4 correspondences or when no model is found.
    """
    if query_points.shape[0] < 4:
        return 0, None
    src = np.ascontiguousarray(reference_points, dtype=np.float32).reshape(-1, 1, 2)
    dst = np.ascontiguousarray(query_points, dtype=np.float32).reshape(-1, 1, 2)
    try:
        homography, mask = cv2.findHomography(
            src, dst, METHODS[config.method], config.threshold,
            maxIters=config.max_iterations, confidence=config.confidence,
        )
    except cv2.error:
        return 0, None
    if homography is None or mask is None:
        return 0, None
    return int(mask.sum()), homography
