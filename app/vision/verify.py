"""Geometric verification: descriptor matching, then a RANSAC homography.

Correspondences come from Lowe's ratio test between the query and each candidate
image, on RootSIFT projected by PCA to ``MatchProjection.dims`` dimensions (64
matched full 128-d accuracy on ie-tower-dev at half the cost). A map keeps its
projected descriptors as float16 match codes (``pack_codes``), half of float32's
bytes, so an index loads from one stored array instead of re-projecting every image.
In memory the codes are widened to float32 once, when the index is built or loaded
(``widened_codes``), because converting float16 on every photo was most of the cost of
unpacking the candidates' codes.
(int8 codes, a quarter, measured worse: Corridor Recall@1 67.6 -> 63.1 % and more
confident wrong answers on ie-tower-dev's held-out walks; older int8 blobs still load.)
Each candidate is matched with its own matrix product, small enough to stay in cache;
``homography_inliers`` then counts the correspondences consistent with one homography
(``cv2.USAC_MAGSAC`` by default, ``cv2.RANSAC`` as the classic alternative). The
candidates can be verified on several threads (``VerifyConfig.workers``): the matrix
products and OpenCV release the GIL, and one photo's verification otherwise leaves the
second core idle.
"""

from __future__ import annotations

import io
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = [
    "VerifyConfig",
    "MatchProjection",
    "ratio_matches",
    "CODE_DTYPE",
    "CODE_DTYPES",
    "pack_codes",
    "unpack_codes",
    "widened_codes",
    "batch_ratio_matches",
    "homography_inliers",
    "verify_candidates",
    "METHODS",
]

METHODS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}
# Match codes are written as float16; int8 ones (each row scaled to a peak of 127) were
# written by earlier versions and are still read.
CODE_DTYPE = np.dtype(np.float16)
CODE_DTYPES = (CODE_DTYPE, np.dtype(np.int8))


@dataclass(frozen=True)
class VerifyConfig:
    """``ratio``: Lowe's ratio on Euclidean distances. ``threshold``: reprojection
    error in pixels at analysis resolution. ``method``: a key of ``METHODS``.
    ``query_points`` / ``reference_points``: match at most this many keypoints of the
    query / of each candidate (0 = all). ``features.extract`` keeps keypoints strongest
    first, so a cap keeps the strongest; matching cost is proportional to both. On the
    ie-tower-dev stride split, 500 and 1000 cut the answer's p95 from 248 to 108 ms for
    the same place top-1 (docs/decisions/0003-verification-keypoint-caps.md).
    ``workers``: threads that verify the candidates at once (how, not what: the inlier
    counts are the same for any value)."""

    ratio: float = 0.85
    method: str = "magsac"
    threshold: float = 4.0
    max_iterations: int = 1000
    confidence: float = 0.999
    query_points: int = 500
    reference_points: int = 1000
    workers: int = 1

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, not {self.workers!r}")
        if self.query_points < 0 or self.reference_points < 0:
            raise ValueError(
                f"query_points and reference_points must be at least 0, not {self.query_points!r} and "
                f"{self.reference_points!r}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class MatchProjection:
    """PCA of RootSIFT for matching: (128,) float32 mean, (128, dims) float32 basis."""

    mean: np.ndarray
    basis: np.ndarray

    @property
    def dims(self) -> int:
        return int(self.basis.shape[1])

    @classmethod
    def fit(cls, descriptors: np.ndarray, dims: int = 64, max_samples: int = 200_000, seed: int = 0) -> MatchProjection:
        """Fit on (N, 128) float32 RootSIFT. With fewer than ``dims`` samples, or
        ``dims >= 128``, the projection is the identity (no reduction)."""
        x = np.asarray(descriptors, np.float32)
        if dims >= x.shape[1] or x.shape[0] < max(dims, 2):
            return cls(np.zeros(128, np.float32), np.eye(128, dtype=np.float32))
        if x.shape[0] > max_samples:
            x = x[np.random.default_rng(seed).choice(x.shape[0], max_samples, replace=False)]
        mean = x.mean(axis=0, dtype=np.float64)
        # Eigenvectors of the 128x128 covariance: the same basis as an SVD of the
        # samples, at a fraction of the cost.
        centred = x - mean.astype(np.float32)
        covariance = (centred.T.astype(np.float64) @ centred.astype(np.float64)) / max(1, x.shape[0] - 1)
        eigenvalues, eigenvectors = np.linalg.eigh(covariance)
        basis = eigenvectors[:, np.argsort(eigenvalues)[::-1][:dims]]
        return cls(mean.astype(np.float32), np.ascontiguousarray(basis, dtype=np.float32))

    def apply(self, descriptors: np.ndarray) -> np.ndarray:
        """(N, 128) float32 RootSIFT -> (N, dims) float32, unit rows. Empty in, empty out."""
        if descriptors.shape[0] == 0:
            return np.zeros((0, self.dims), np.float32)
        y = (np.asarray(descriptors, np.float32) - self.mean) @ self.basis
        y /= np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-7)
        return np.ascontiguousarray(y, dtype=np.float32)

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        np.savez(buffer, mean=self.mean, basis=self.basis)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, blob: bytes) -> MatchProjection:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            return cls(z["mean"].astype(np.float32), np.ascontiguousarray(z["basis"], np.float32))


def pack_codes(descriptors: np.ndarray) -> np.ndarray:
    """(n, d) float32 unit rows -> (n, d) float16 match codes. Only directions matter
    (``unpack_codes`` renormalises). Empty in, empty out."""
    return np.ascontiguousarray(np.asarray(descriptors, np.float32), dtype=CODE_DTYPE)


def unpack_codes(codes: np.ndarray) -> np.ndarray:
    """(n, d) float16 (or older int8) match codes, or ``widened_codes`` of them ->
    (n, d) float32 unit rows. Empty in, empty out."""
    x = np.asarray(codes).astype(np.float32)
    if x.shape[0] == 0:
        return x
    x /= np.maximum(np.sqrt(np.einsum("ij,ij->i", x, x))[:, None], 1e-7)
    return x


def widened_codes(codes: np.ndarray) -> np.ndarray:
    """(n, d) float16 (or older int8) match codes -> (n, d) float32 holding the very same
    values, not renormalised: what a ``MapIndex`` keeps in memory. ``unpack_codes`` of
    them equals ``unpack_codes`` of the codes bit for bit, and ``pack_codes`` of float16
    ones gives those codes back. Empty in, empty out."""
    return np.ascontiguousarray(codes, dtype=np.float32)


def _ratio_keep(best: np.ndarray, second: np.ndarray, ratio: float) -> np.ndarray:
    # Unit vectors: squared distance = 2 - 2 * cosine.
    d_best = np.maximum(2.0 - 2.0 * best, 0.0)
    d_second = np.maximum(2.0 - 2.0 * second, 0.0)
    return d_best < (ratio * ratio) * d_second


def batch_ratio_matches(
    query: np.ndarray, references: list[np.ndarray], ratio: float = 0.85, codes: bool = False
) -> list[np.ndarray]:
    """Ratio-test matches of one query against several images.

    ``query``: (n, d) unit float32; ``references``: list of (m_i, d) unit float32,
    or of (m_i, d) match codes (``pack_codes``), unpacked one image at a time. With
    ``codes`` every reference is read as match codes, float32 ones too (``widened_codes``,
    as a ``MapIndex`` keeps them).
    Returns one (k_i, 2) int32 array of ``(query_row, reference_row)`` per reference;
    a reference with fewer than 2 descriptors gets no matches.
    """
    empty = np.zeros((0, 2), np.int32)
    if query.shape[0] == 0:
        return [empty for _ in references]
    query = np.ascontiguousarray(query, dtype=np.float32)
    rows = np.arange(query.shape[0])
    out: list[np.ndarray] = []
    for reference in references:
        if reference.shape[0] < 2:
            out.append(empty)
            continue
        if codes or reference.dtype in CODE_DTYPES:
            reference = unpack_codes(reference)
        # One image's (n, m_i) block stays in the core's cache (500 x 1000 float32 is
        # 2 MB); one product over every candidate wrote a 50 MB matrix and then read it
        # back, and measured 35 ms against 20 ms for this loop on ie-tower-dev.
        similarity = query @ reference.T
        best_index = np.argmax(similarity, axis=1)
        best = similarity[rows, best_index]
        similarity[rows, best_index] = -3.0  # below any cosine
        second = similarity.max(axis=1)
        kept = np.nonzero(_ratio_keep(best, second, ratio))[0]
        out.append(np.stack([kept, best_index[kept]], axis=1).astype(np.int32))
    return out


def ratio_matches(query: np.ndarray, reference: np.ndarray, ratio: float = 0.85) -> np.ndarray:
    """Ratio-test matches between (n, d) and (m, d) unit float32 descriptors:
    (k, 2) int32 ``(query_row, reference_row)``; (0, 2) if either side is too small."""
    return batch_ratio_matches(query, [reference], ratio)[0]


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
            src,
            dst,
            METHODS[config.method],
            config.threshold,
            maxIters=config.max_iterations,
            confidence=config.confidence,
        )
    except cv2.error:
        return 0, None
    if homography is None or mask is None:
        return 0, None
    return int(mask.sum()), homography


def verify_candidates(
    query_keypoints: np.ndarray,
    query_descriptors: np.ndarray,
    candidate_keypoints: list[np.ndarray],
    candidate_descriptors: list[np.ndarray],
    config: VerifyConfig = VerifyConfig(),
    codes: bool = False,
) -> np.ndarray:
    """Homography inlier count of the query against each candidate: (C,) int32.

    ``query_keypoints`` (n, 2) float32 and ``query_descriptors`` (n, d) unit float32
    (already projected); candidates likewise, one array each (descriptors may be
    match codes; ``codes`` as in ``batch_ratio_matches``). With ``config.workers`` above
    1 the candidates are shared among that many threads.
    """
    if config.query_points:
        query_keypoints = query_keypoints[: config.query_points]
        query_descriptors = query_descriptors[: config.query_points]
    if config.reference_points:
        candidate_descriptors = [d[: config.reference_points] for d in candidate_descriptors]
    threads = min(config.workers, len(candidate_keypoints))
    if threads <= 1:
        return _verify_each(
            query_keypoints, query_descriptors, candidate_keypoints, candidate_descriptors, config, codes
        )
    inliers = np.zeros(len(candidate_keypoints), np.int32)
    # Every ``threads``-th candidate to each thread: the best-ranked candidates have the
    # most matches and the longest RANSAC, so interleaving shares the work evenly.
    with ThreadPoolExecutor(max_workers=threads - 1) as pool:
        others = [
            pool.submit(
                _verify_each,
                query_keypoints,
                query_descriptors,
                candidate_keypoints[k::threads],
                candidate_descriptors[k::threads],
                config,
                codes,
            )
            for k in range(1, threads)
        ]
        inliers[0::threads] = _verify_each(
            query_keypoints,
            query_descriptors,
            candidate_keypoints[0::threads],
            candidate_descriptors[0::threads],
            config,
            codes,
        )
        for k, future in enumerate(others, start=1):
            inliers[k::threads] = future.result()
    return inliers


def _verify_each(
    query_keypoints: np.ndarray,
    query_descriptors: np.ndarray,
    candidate_keypoints: list[np.ndarray],
    candidate_descriptors: list[np.ndarray],
    config: VerifyConfig,
    codes: bool,
) -> np.ndarray:
    """``verify_candidates`` on this thread, the caps already applied: (C,) int32."""
    matches = batch_ratio_matches(query_descriptors, candidate_descriptors, config.ratio, codes)
    inliers = np.zeros(len(candidate_keypoints), np.int32)
    for c, (pairs, keypoints) in enumerate(zip(matches, candidate_keypoints)):
        if pairs.shape[0] >= 4:
            inliers[c] = homography_inliers(query_keypoints[pairs[:, 0]], keypoints[pairs[:, 1]], config)[0]
    return inliers
