"""confidence: logistic calibration against data drawn from a known logistic model."""

from __future__ import annotations

import numpy as np
import pytest

from app.vision import confidence

TRUE_WEIGHTS = np.array([1.5, -2.0, 0.0, 0.8])
TRUE_BIAS = 0.3


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


def _draw(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4)) * np.array([1.0, 0.5, 2.0, 1.0]) + np.array([0.0, 1.0, -3.0, 2.0])
    p = _sigmoid(x @ TRUE_WEIGHTS + TRUE_BIAS)
    y = rng.random(n) < p
    return x, y, p


def _ece(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    edges = np.linspace(0, 1, bins + 1)
    which = np.clip(np.digitize(p, edges) - 1, 0, bins - 1)
    total = 0.0
    for b in range(bins):
        mask = which == b
        if mask.any():
            total += mask.mean() * abs(y[mask].mean() - p[mask].mean())
    return total


@pytest.fixture(scope="module")
def fitted():
    x, y, p = _draw(0, 5000)
    return confidence.fit(x, y), x, y, p


def test_fit_recovers_the_generating_model(fitted):
    model, x, _, _ = fitted
    assert set(model) >= {"mean", "scale", "weights", "bias", "n", "positive_rate"}
    assert model["n"] == 5000
    np.testing.assert_allclose(model["mean"], x.mean(axis=0))
    np.testing.assert_allclose(model["scale"], x.std(axis=0))
    # Back from standardised space to the raw features.
    raw_weights = np.array(model["weights"]) / np.array(model["scale"])
    raw_bias = model["bias"] - float(np.sum(raw_weights * np.array(model["mean"])))
    np.testing.assert_allclose(raw_weights, TRUE_WEIGHTS, atol=0.15)
    assert raw_bias == pytest.approx(TRUE_BIAS, abs=0.3)


def test_predictions_are_calibrated(fitted):
    model, _, _, _ = fitted
    x, y, p_true = _draw(1, 5000)  # fresh samples from the same model
    p = confidence.predict(model, x)
    assert p.shape == (5000,) and p.dtype == np.float64
    assert _ece(p, y) < 0.05
    assert np.abs(p - p_true).mean() < 0.03
    edges = np.linspace(0, 1, 6)
    for lo, hi in zip(edges[:-1], edges[1:]):
        mask = (p >= lo) & (p < hi)
        if mask.sum() >= 300:
            assert abs(y[mask].mean() - p[mask].mean()) < 0.06


def test_fit_is_json_friendly(fitted):
    import json

    model = fitted[0]
    again = json.loads(json.dumps(model))
    x = _draw(2, 10)[0]
    assert np.array_equal(confidence.predict(again, x), confidence.predict(model, x))


def test_constant_feature_does_not_break_fit():
    x, y, _ = _draw(3, 500)
    x[:, 2] = 7.0
    model = confidence.fit(x, y)
    assert model["scale"][2] == 1.0
    assert np.all(np.isfinite(confidence.predict(model, x)))


def test_fit_needs_both_classes_and_twenty_samples():
    x, y, _ = _draw(4, 100)
    assert confidence.fit(x, np.ones(100, bool)) == {}
    assert confidence.fit(x, np.zeros(100, bool)) == {}
    mixed = np.arange(19) % 2 == 0
    assert confidence.fit(x[:19], mixed) == {}
    assert confidence.fit(x[:20], np.arange(20) % 2 == 0) != {}


def test_predict_is_in_unit_interval_even_for_extremes(fitted):
    model = fitted[0]
    extremes = np.array([[1e6, -1e6, 0, 1e6], [-1e6, 1e6, 0, -1e6], [0, 0, 0, 0]], np.float64)
    p = confidence.predict(model, extremes)
    assert np.all((p >= 0) & (p <= 1))
    assert p[0] > 0.999 and p[1] < 0.001
    one = confidence.predict(model, np.zeros(4))
    assert one.shape == (1,)


def test_predict_by_hand():
    model = {"mean": [1.0, 2.0], "scale": [2.0, 4.0], "weights": [0.5, -1.0], "bias": 0.25}
    x = np.array([[3.0, 6.0]])  # z = [1, 1] -> logit 0.5 - 1 + 0.25 = -0.25
    assert confidence.predict(model, x)[0] == pytest.approx(_sigmoid(-0.25))


def test_feature_vector_by_hand():
    e = confidence.Evidence(
        best_inliers=20,
        second_inliers=5,
        vote_share=0.6,
        top_similarity=0.5,
        second_similarity=0.2,
        views=3,
        place_reliability=0.7,
    )
    v = confidence.feature_vector(e)
    assert v.dtype == np.float64 and v.shape == (len(confidence.FEATURE_NAMES),)
    expected = [np.log(21), np.log(6), 15 / 35, 0.6, 0.5, 0.3, np.log(3), 0.7]
    np.testing.assert_allclose(v, expected, rtol=1e-12)
    assert confidence.FEATURE_NAMES == (
        "log_best_inliers",
        "log_second_inliers",
        "inlier_margin",
        "vote_share",
        "top_similarity",
        "similarity_margin",
        "log_views",
        "place_reliability",
    )


def test_feature_vector_of_empty_evidence():
    v = confidence.feature_vector(confidence.Evidence(views=0))
    assert np.array_equal(v, np.array([0, 0, 0, 0, 0, 0, 0, 0.5]))


def test_default_calibration_shapes():
    for kind in ("verified", "unverified"):
        model = confidence.DEFAULT_CALIBRATION[kind]
        assert len(model["weights"]) == len(model["mean"]) == len(model["scale"]) == len(confidence.FEATURE_NAMES)
    strong = confidence.feature_vector(confidence.Evidence(best_inliers=80, second_inliers=5, vote_share=1.0))
    weak = confidence.feature_vector(confidence.Evidence(best_inliers=12, second_inliers=11, vote_share=0.5))
    model = confidence.DEFAULT_CALIBRATION["verified"]
    assert confidence.predict(model, strong)[0] > confidence.predict(model, weak)[0]


def test_fitted_model_is_calibrated_in_the_large() -> None:
    """The bias is not regularised: at the optimum the mean predicted probability on the
    training data equals the share of right answers (the score equation of the intercept),
    even on few samples, where a shrunk bias would pull it toward 0.5."""
    x, y, _ = _draw(5, 40)
    assert 0 < y.mean() < 1
    model = confidence.fit(x, y)
    assert model["positive_rate"] == pytest.approx(y.mean())
    assert confidence.predict(model, x).mean() == pytest.approx(y.mean(), abs=1e-6)


def test_default_verified_calibration_by_hand() -> None:
    """The hand-set curve a building uses until it has its own model: a second place with
    many inliers (a look-alike) must lower the confidence, not raise it."""
    model = confidence.DEFAULT_CALIBRATION["verified"]
    e = confidence.Evidence(best_inliers=40, second_inliers=3, vote_share=1.0)
    logit = 1.2 * np.log(41) - 0.8 * np.log(4) + 3.0 * 37 / 53 + 1.0 - 4.0
    assert confidence.predict(model, confidence.feature_vector(e))[0] == pytest.approx(_sigmoid(logit), rel=1e-12)
    ps = [
        confidence.predict(
            model, confidence.feature_vector(confidence.Evidence(best_inliers=40, second_inliers=s, vote_share=1.0))
        )[0]
        for s in (0, 10, 20, 30)
    ]
    assert ps == sorted(ps, reverse=True) and ps[0] > ps[-1]
