"""Confidence: a logistic model turning match evidence into P(answer is right).

The model is fitted per building at training time on self-localization of the
mapped images (see ``app.vision.calibration.self_calibrate``), so a 0.9 means about
nine in ten right on that building. Two models exist because the evidence differs:
``verified`` (the homography test ran, inlier counts are known) and ``unverified``
(ranking similarities only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Evidence", "FEATURE_NAMES", "MIN_FIT_SAMPLES", "feature_vector", "fit", "predict", "DEFAULT_CALIBRATION"]

#: ``fit`` needs at least this many samples, and both right and wrong ones among them.
MIN_FIT_SAMPLES = 20

FEATURE_NAMES = (
    "log_best_inliers",
    "log_second_inliers",
    "inlier_margin",
    "vote_share",
    "top_similarity",
    "similarity_margin",
    "log_views",
    "place_reliability",
)


@dataclass
class Evidence:
    """What one answer rests on. Inlier counts are 0 when the homography test is off.

    ``best_inliers``: the winning place's best image. ``second_inliers``: the best
    image of any other place. ``vote_share``: the winner's share of the place votes.
    ``top_similarity``/``second_similarity``: best tf-idf cosine of the winner and of
    any other place. ``views``: photos combined (1 for a single photo).
    """

    best_inliers: float = 0.0
    second_inliers: float = 0.0
    vote_share: float = 0.0
    top_similarity: float = 0.0
    second_similarity: float = 0.0
    views: int = 1
    place_reliability: float = 0.5


def feature_vector(e: Evidence) -> np.ndarray:
    """(8,) float64 features in ``FEATURE_NAMES`` order."""
    return np.array(
        [
            np.log1p(e.best_inliers),
            np.log1p(e.second_inliers),
            (e.best_inliers - e.second_inliers) / (e.best_inliers + e.second_inliers + 10.0),
            e.vote_share,
            e.top_similarity,
            e.top_similarity - e.second_similarity,
            np.log(max(1, e.views)),
            e.place_reliability,
        ],
        np.float64,
    )


def fit(features: np.ndarray, correct: np.ndarray, l2: float = 1.0, iterations: int = 50) -> dict:
    """L2-regularised logistic regression by Newton's method.

    ``features``: (N, F) float64; ``correct``: (N,) bool. Features are standardised
    first; the result stores mean, scale, weights and bias as plain lists, so it can
    be saved as JSON with the index. Needs both classes present; otherwise returns
    ``{}`` (meaning: use the default).
    """
    x = np.asarray(features, np.float64)
    y = np.asarray(correct, np.float64)
    if x.shape[0] < MIN_FIT_SAMPLES or y.min() == y.max():
        return {}
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    z = np.hstack([(x - mean) / scale, np.ones((x.shape[0], 1))])
    w = np.zeros(z.shape[1])
    penalty = np.full(z.shape[1], l2)
    penalty[-1] = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(z @ w, -30, 30)))
        gradient = z.T @ (p - y) + penalty * w
        hessian = (z * (p * (1 - p))[:, None]).T @ z + np.diag(penalty) + 1e-9 * np.eye(z.shape[1])
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return {
        "mean": mean.tolist(),
        "scale": scale.tolist(),
        "weights": w[:-1].tolist(),
        "bias": float(w[-1]),
        "n": int(x.shape[0]),
        "positive_rate": float(y.mean()),
    }


def predict(model: dict, features: np.ndarray) -> np.ndarray:
    """(N, F) features -> (N,) float64 probabilities in [0, 1]."""
    x = np.atleast_2d(np.asarray(features, np.float64))
    z = (x - np.asarray(model["mean"])) / np.asarray(model["scale"])
    logits = z @ np.asarray(model["weights"]) + model["bias"]
    return 1.0 / (1.0 + np.exp(-np.clip(logits, -30, 30)))


# Used until a building has enough mapped images to fit its own model (tests with a
# handful of synthetic images, say): a conservative hand-set curve on inlier counts
# and margin. Buildings trained on real data replace it with their fitted model.
DEFAULT_CALIBRATION: dict = {
    "verified": {
        "mean": [0.0] * len(FEATURE_NAMES),
        "scale": [1.0] * len(FEATURE_NAMES),
        "weights": [1.2, -0.8, 3.0, 1.0, 0.0, 0.0, 0.3, 0.0],
        "bias": -4.0,
        "n": 0,
    },
    "unverified": {
        "mean": [0.0] * len(FEATURE_NAMES),
        "scale": [1.0] * len(FEATURE_NAMES),
        "weights": [0.0, 0.0, 0.0, 2.0, 4.0, 8.0, 0.3, 0.0],
        "bias": -3.0,
        "n": 0,
    },
}
