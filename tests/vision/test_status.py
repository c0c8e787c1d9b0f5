"""status: the status rule and its confidence (``decide``), and the per-place inlier floors
(``localized_floor``), on hand-made evidence and calibrations."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from app.vision import confidence
from app.vision.status import LEGACY_LOCALIZED_MIN_INLIERS, decide, localized_floor

# --- decide -----------------------------------------------------------------------

CALIBRATION = {
    # p = sigmoid(log1p(best_inliers) - 3)
    "verified": {"mean": [0.0] * 8, "scale": [1.0] * 8, "weights": [1, 0, 0, 0, 0, 0, 0, 0], "bias": -3.0},
    # p = sigmoid(10 * top_similarity - 5)
    "unverified": {"mean": [0.0] * 8, "scale": [1.0] * 8, "weights": [0, 0, 0, 0, 10, 0, 0, 0], "bias": -5.0},
}


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + np.exp(-z))


@pytest.mark.parametrize(
    "evidence,verified,expected_status,expected_p",
    [
        (confidence.Evidence(best_inliers=5), True, "not_found", _sigmoid(np.log(6) - 3)),  # below min_inliers
        (confidence.Evidence(best_inliers=11), True, "not_found", _sigmoid(np.log(12) - 3)),
        (confidence.Evidence(best_inliers=20), True, "uncertain", _sigmoid(np.log(21) - 3)),  # p = 0.51
        (confidence.Evidence(best_inliers=50), True, "localized", _sigmoid(np.log(51) - 3)),  # p = 0.72
        (confidence.Evidence(top_similarity=0.2), False, "not_found", _sigmoid(-3)),  # p = 0.047 < 0.1
        (confidence.Evidence(top_similarity=0.5), False, "uncertain", 0.5),
        (confidence.Evidence(top_similarity=0.9), False, "localized", _sigmoid(4)),
    ],
)
def test_decide_thresholds(evidence, verified, expected_status, expected_p):
    status, p = decide(evidence, verified, True, CALIBRATION, min_inliers=12, localized_at=0.7, not_found_below=0.1)
    assert status == expected_status
    assert p == pytest.approx(expected_p, rel=1e-9)


def test_decide_at_exact_threshold_is_localized():
    evidence = confidence.Evidence(top_similarity=0.5)  # p = 0.5 exactly
    assert decide(evidence, False, True, CALIBRATION, 12, 0.5, 0.1)[0] == "localized"
    evidence = confidence.Evidence(best_inliers=12)
    assert decide(evidence, True, True, CALIBRATION, 12, 0.0, 0.1)[0] == "localized"


def test_decide_inlier_floor_turns_localized_into_uncertain():
    # verified: p = sigmoid(log(1 + inliers) - 3); 50 inliers give p = 0.72, above 0.7.
    evidence = confidence.Evidence(best_inliers=50)
    status, p = decide(evidence, True, True, CALIBRATION, 12, 0.7, 0.1)
    assert status == "localized"
    for floor, expected in ((50, "localized"), (51, "uncertain"), (0, "localized")):
        got = decide(evidence, True, True, CALIBRATION, 12, 0.7, 0.1, localized_min_inliers=floor)
        assert got == (expected, p)  # the confidence itself never moves
    # Below min_inliers is still not_found, and unverified answers have no inliers to floor.
    assert (
        decide(confidence.Evidence(best_inliers=11), True, True, CALIBRATION, 12, 0.7, 0.1, localized_min_inliers=40)[0]
        == "not_found"
    )
    assert (
        decide(
            confidence.Evidence(top_similarity=0.9), False, True, CALIBRATION, 12, 0.7, 0.1, localized_min_inliers=40
        )[0]
        == "localized"
    )


def test_localized_floor_per_place_from_look_alikes():
    look = {"look_alikes": {"lobby": [], "stairs": [10, 20, 30, 40], "lift": [50]}}
    assert localized_floor(look, "lobby", 22, 75) == 22.0  # never mistaken: the base
    # numpy's linear percentile: the 75th of 10, 20, 30, 40 is 32.5; one more is needed.
    assert localized_floor(look, "stairs", 22, 75) == pytest.approx(33.5)
    assert localized_floor(look, "stairs", 22, 0) == 22.0  # 10 + 1 is under the base
    assert localized_floor(look, "stairs", 22, 100) == 41.0
    assert localized_floor(look, "lift", 22, 75) == 51.0
    legacy = LEGACY_LOCALIZED_MIN_INLIERS
    # No probes, or a place the probes did not know (added later): the old global floor.
    for calibration, tag in ((look, "new-place"), ({}, "lobby"), (None, "lobby"), (look, None)):
        assert localized_floor(calibration, tag, 22, 75) == legacy
    assert localized_floor({}, "lobby", 40, 75) == 40.0
    # The floor of a place the probes did not cover is a setting of its own.
    assert localized_floor({}, "lobby", 22, 75, unprobed=25) == 25.0
    assert localized_floor(look, "new-place", 22, 75, unprobed=10) == 22.0
    assert localized_floor(look, "lift", 22, 75, unprobed=10) == 51.0  # a probed place ignores it
    assert localized_floor(look, "lift", 0, 75) == 0.0  # 0 turns every floor off


def test_decide_uses_the_floor_of_the_answered_place():
    # p = sigmoid(log(1 + 30) - 3) = 0.61 >= 0.5 with 30 inliers.
    calibration = {**CALIBRATION, "look_alikes": {"lobby": [], "stairs": [28, 40, 45, 60]}}
    evidence = confidence.Evidence(best_inliers=30)
    ask = functools.partial(decide, evidence, True, True, calibration, 12, 0.5, 0.1, localized_min_inliers=22)
    lobby, stairs = ask(tag="lobby"), ask(tag="stairs")
    assert lobby[0] == "localized" and stairs[0] == "uncertain"
    assert lobby[1] == stairs[1]  # the floor moves the status, never the confidence
    assert ask(tag="stairs", look_alike_percentile=0)[0] == "localized"  # the 0th percentile, 28, is under 30
    # A place the probes did not cover: the unprobed floor (34 by default, here 30).
    assert ask(tag="atrium")[0] == "uncertain"
    assert ask(tag="atrium", unprobed_min_inliers=30)[0] == "localized"


def test_unverified_answers_use_their_own_confidence_threshold():
    unverified = confidence.Evidence(top_similarity=0.6)  # p = sigmoid(1) = 0.73
    verified = confidence.Evidence(best_inliers=50)  # p = 0.72
    assert decide(unverified, False, True, CALIBRATION, 12, 0.7, 0.1)[0] == "localized"
    assert decide(unverified, False, True, CALIBRATION, 12, 0.7, 0.1, unverified_localized_at=0.8)[0] == "uncertain"
    assert decide(verified, True, True, CALIBRATION, 12, 0.7, 0.1, unverified_localized_at=0.8)[0] == "localized"


def test_decide_without_a_tag_and_with_default_models():
    assert decide(confidence.Evidence(best_inliers=500), True, False, CALIBRATION, 12, 0.7, 0.1) == (
        "not_found",
        0.0,
    )
    evidence = confidence.Evidence(best_inliers=40, second_inliers=3, vote_share=1.0)
    expected = confidence.predict(confidence.DEFAULT_CALIBRATION["verified"], confidence.feature_vector(evidence))[0]
    for calibration in ({}, None, {"unverified": CALIBRATION["unverified"]}):
        assert decide(evidence, True, True, calibration, 12, 0.7, 0.1)[1] == pytest.approx(expected)


def test_decide_falls_back_to_the_default_for_a_calibration_of_other_features():
    """An index calibrated by an older release (7 features) must still answer."""
    stale = {"verified": {"mean": [0.0] * 7, "scale": [1.0] * 7, "weights": [1.0] * 7, "bias": 0.0}}
    evidence = confidence.Evidence(best_inliers=80, second_inliers=5, vote_share=1.0, top_similarity=0.3)
    status, p = decide(evidence, True, True, stale, 12, 0.7, 0.1, tag="a")
    expected = confidence.predict(confidence.DEFAULT_CALIBRATION["verified"], confidence.feature_vector(evidence))[0]
    assert p == pytest.approx(expected)
    assert status in {"localized", "uncertain"}


# --- decide: place reliability and boundaries ------------------------------------------

RELIABILITY_CALIBRATION = {
    # p = sigmoid(4 * place_reliability - 2)
    "verified": {
        "mean": [0.0] * 8,
        "scale": [1.0] * 8,
        "weights": [0, 0, 0, 0, 0, 0, 0, 4.0],
        "bias": -2.0,
        "place_reliability": {"lobby": 0.9},
        "positive_rate": 0.25,
    },
}


def test_decide_reads_the_answered_places_reliability() -> None:
    """A place the map's own answers found reliable is more likely right; a place the
    calibration did not see (added later) gets the overall success rate."""
    evidence = confidence.Evidence(best_inliers=100)  # its own place_reliability (0.5) is replaced
    for tag, reliability in (("lobby", 0.9), ("atrium", 0.25)):
        p = decide(evidence, True, True, RELIABILITY_CALIBRATION, 12, 0.7, 0.1, tag=tag)[1]
        assert p == pytest.approx(_sigmoid(4 * reliability - 2), rel=1e-12), tag
    # The default model has no reliabilities: the evidence is read as it is.
    assert decide(evidence, True, True, {}, 12, 0.7, 0.1, tag="lobby")[1] == pytest.approx(
        confidence.predict(confidence.DEFAULT_CALIBRATION["verified"], confidence.feature_vector(evidence))[0]
    )


def test_decide_at_exactly_not_found_below_is_not_not_found() -> None:
    """``not_found`` is for confidences *under* ``not_found_below``."""
    evidence = confidence.Evidence(top_similarity=0.5)  # p = 0.5 exactly
    assert decide(evidence, False, True, CALIBRATION, 12, 0.7, 0.5)[0] == "uncertain"
