"""Metrics against answers worked out by hand."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.evaluation.metrics import (
    METRIC_KEYS,
    Answer,
    bootstrap_intervals,
    distinct,
    distractor_summary,
    expected_calibration_error,
    floor_top1,
    latency_percentiles,
    place_top_k,
    pr_auc,
    pr_curve,
    precision_above,
    precision_when_localized,
    recall_at_k,
    reliability,
    share_localized,
    status_shares,
    summarize,
    top_confusions,
    wrong_localized_share,
)


def answer(tag: str, status: str, predicted: str | None, confidence: float, **kw) -> Answer:
    kw.setdefault("accepted", frozenset({tag}))
    return Answer(question_tag=tag, status=status, predicted_tag=predicted, confidence=confidence, **kw)


@pytest.fixture
def four() -> list[Answer]:
    """A: localized right at 0.9; B: localized wrong (said C) at 0.8; C: uncertain right at
    0.4; D: not found at 0.1, though D heads its candidate list."""
    return [
        answer("A", "localized", "A", 0.9, ranked_tags=("A", "B")),
        answer("B", "localized", "C", 0.8, ranked_tags=("C", "C", "B")),
        answer("C", "uncertain", "C", 0.4),
        answer("D", "not_found", None, 0.1, ranked_tags=("D",)),
    ]


def test_status_figures(four: list[Answer]) -> None:
    assert status_shares(four) == {"localized": 0.5, "uncertain": 0.25, "not_found": 0.25}
    assert precision_when_localized(four) == 0.5
    assert share_localized(four) == 0.5
    assert wrong_localized_share(four) == 0.25
    assert precision_when_localized([four[2]]) is None
    assert share_localized([]) is None


def test_place_top_k(four: list[Answer]) -> None:
    # Top-1 counts the ranking for a not-found answer too: A, C and D hit, B does not.
    assert place_top_k(four, 1) == 0.75
    # B's distinct places are [C, B]: a hit at top-2.
    assert place_top_k(four, 2) == 1.0


def test_top_k_counts_distinct_places() -> None:
    many = answer("Y", "localized", "X", 0.5, ranked_tags=("X",) * 6 + ("Y",))
    assert many.top_places() == ["X", "Y"]
    assert place_top_k([many], 1) == 0.0
    assert place_top_k([many], 2) == 1.0
    assert place_top_k([many], 5) == 1.0  # five images of X must not fill the top 5
    assert distinct(["a", None, "b", "a", "c", "b"]) == ["a", "b", "c"]


def test_recall_at_k_is_image_level() -> None:
    a = answer(
        "c005",
        "localized",
        "c000",
        0.5,
        accepted=frozenset({"c003", "c004", "c005", "c006", "c007"}),
        ranked_image_tags=("c000", "c000", "c004"),
    )
    b = answer("c010", "localized", "c010", 0.5, accepted=frozenset({"c010"}), ranked_image_tags=("c010",))
    assert recall_at_k([a, b], 1) == 0.5
    assert recall_at_k([a, b], 2) == 0.5  # duplicates count at image level
    assert recall_at_k([a, b], 3) == 1.0


def test_floor_top1() -> None:
    floors = {"f1/a": 1, "f1/b": 1, "f2/a": 2}
    answers = [
        answer("f1/a", "localized", "f1/b", 0.5).with_floors(floors),  # wrong place, right floor
        answer("f1/a", "localized", "f2/a", 0.5).with_floors(floors),  # wrong floor
        answer("f2/a", "not_found", None, 0.0).with_floors(floors),  # no place: wrong
        answer("x", "localized", "f2/a", 0.5),  # no true floor: not counted
    ]
    assert answers[0].predicted_floor == 1 and answers[2].predicted_floor is None
    assert floor_top1(answers) == pytest.approx(1 / 3)
    assert floor_top1(answers[3:]) is None


def test_pr_curve_by_hand(four: list[Answer]) -> None:
    curve = pr_curve(four)
    # Only answers naming a place enter: 0.9 right, 0.8 wrong, 0.4 right; 4 questions.
    np.testing.assert_allclose(curve.thresholds, [0.9, 0.8, 0.4])
    np.testing.assert_allclose(curve.precision, [1.0, 0.5, 2 / 3])
    np.testing.assert_allclose(curve.recall, [0.25, 0.25, 0.5])
    assert curve.n_questions == 4
    # AP: 0.25 * 1 + 0 * 0.5 + 0.25 * 2/3.
    assert pr_auc(four) == pytest.approx(0.25 + 0.25 * 2 / 3)
    assert pr_auc(curve) == pr_auc(four)


def test_pr_curve_ties_and_edges() -> None:
    tied = [answer("A", "localized", "A", 0.7), answer("B", "localized", "A", 0.7)]
    curve = pr_curve(tied)
    assert curve.thresholds.tolist() == [0.7]
    assert curve.precision.tolist() == [0.5] and curve.recall.tolist() == [0.5]
    assert pr_auc([]) is None
    assert pr_auc([answer("A", "not_found", None, 0.0)]) == 0.0
    perfect = [answer(t, "localized", t, c) for t, c in [("A", 0.9), ("B", 0.8), ("C", 0.7)]]
    assert pr_auc(perfect) == pytest.approx(1.0)


def test_pr_curve_recall_is_monotone() -> None:
    rng = np.random.default_rng(0)
    answers = []
    for i in range(500):
        right = rng.random() < 0.7
        named = rng.random() < 0.9
        answers.append(
            answer(
                f"t{i % 7}",
                "localized",
                (f"t{i % 7}" if right else "x") if named else None,
                float(np.round(rng.random(), 2)),
            )
        )
    curve = pr_curve(answers)
    assert np.all(np.diff(curve.recall) >= 0)
    assert np.all(np.diff(curve.thresholds) < 0)
    assert np.all((curve.precision >= 0) & (curve.precision <= 1))
    assert curve.recall[-1] == pytest.approx(sum(a.correct for a in answers) / len(answers))
    assert 0.0 <= pr_auc(curve) <= curve.recall[-1]


def test_reliability_and_ece_by_hand(four: list[Answer]) -> None:
    bins = reliability(four, bins=10)
    assert [b["count"] for b in bins] == [0, 1, 0, 0, 1, 0, 0, 0, 1, 1]
    assert bins[8] == {"lower": 0.8, "upper": 0.9, "count": 1, "mean_confidence": 0.8, "accuracy": 0.0}
    assert bins[0]["accuracy"] is None
    # (|0 - 0.1| + |1 - 0.4| + |0 - 0.8| + |1 - 0.9|) / 4
    assert expected_calibration_error(four) == pytest.approx(0.4)
    assert expected_calibration_error(bins) == pytest.approx(0.4)
    # Two bins: {0.1 wrong, 0.4 right} -> |0.5 - 0.25|; {0.8 wrong, 0.9 right} -> |0.5 - 0.85|.
    assert expected_calibration_error(four, bins=2) == pytest.approx(0.5 * 0.25 + 0.5 * 0.35)
    assert expected_calibration_error([]) is None


def test_confidence_one_falls_in_the_last_bin() -> None:
    bins = reliability([answer("A", "localized", "A", 1.0)], bins=4)
    assert bins[-1]["count"] == 1 and bins[-1]["upper"] == 1.0


@pytest.mark.parametrize("bins", [4, 10, 100])
def test_a_confidence_on_a_bin_edge_falls_in_the_bin_it_opens(bins: int) -> None:
    """Every edge as an answer's confidence: the bin whose ``lower`` it equals holds it (the
    last bin holds 1.0 too), also where k / bins * bins rounds under k (0.29, 0.57, 0.58
    at 100 bins)."""
    table = reliability([answer("A", "localized", "A", k / bins) for k in range(bins + 1)], bins)
    assert [b["count"] for b in table] == [1] * (bins - 1) + [2]
    assert all(b["mean_confidence"] == b["lower"] for b in table[:-1])


def test_ece_of_calibrated_sets_is_about_zero() -> None:
    exact = [answer("A", "localized", "A" if i < 7 else "B", 0.75) for i in range(10)]
    exact += [answer("A", "uncertain", "A" if i < 2 else "B", 0.25) for i in range(10)]
    # Bin means 0.75 and 0.25 against accuracies 0.7 and 0.2: off by 0.05 in each bin.
    assert expected_calibration_error(exact) == pytest.approx(0.05)
    toy = [answer("A", "localized", "A" if i < 7 else "B", 0.7) for i in range(10)]
    toy += [answer("A", "uncertain", "A" if i < 2 else "B", 0.2) for i in range(10)]
    assert expected_calibration_error(toy) == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(1)
    confidence = rng.random(20000)
    sampled = [answer("A", "localized", "A" if rng.random() < c else "B", float(c)) for c in confidence]
    assert expected_calibration_error(sampled) < 0.02


def test_precision_above() -> None:
    answers = [
        answer("A", "localized", "A", 0.95),
        answer("B", "localized", "A", 0.9),
        answer("C", "uncertain", "C", 0.5),
    ]
    assert precision_above(answers, 0.9) == {"threshold": 0.9, "count": 2, "share": 2 / 3, "precision": 0.5}
    assert precision_above(answers, 0.99)["precision"] is None


def test_top_confusions() -> None:
    answers = (
        [answer("f10/hall", "localized", "f11/hall", 0.5)] * 3
        + [answer("f9/hall", "uncertain", "f10/hall", 0.5)] * 2
        + [answer("f3/hall", "localized", "f4/hall", 0.5)] * 2
        + [answer("f10/hall", "localized", "f10/hall", 0.5)] * 5  # right: not a confusion
        + [answer("f2/hall", "not_found", None, 0.0)]  # no place at all: skipped
    )
    assert top_confusions(answers) == [
        {"true": "f10/hall", "predicted": "f11/hall", "count": 3},
        {"true": "f3/hall", "predicted": "f4/hall", "count": 2},
        {"true": "f9/hall", "predicted": "f10/hall", "count": 2},
    ]
    assert len(top_confusions(answers, n=1)) == 1


def test_latency_percentiles() -> None:
    answers = [
        answer("A", "localized", "A", 0.5, latency_ms={"rank": 4.0, "verify": 6.0}),  # total 10
        answer("A", "localized", "A", 0.5, latency_ms={"rank": 5.0, "verify": 15.0}),  # total 20
        answer("A", "localized", "A", 0.5, latency_ms={"rank": 6.0, "total": 30.0}),
        answer("A", "localized", "A", 0.5, latency_ms={"rank": 7.0, "verify": 33.0}),  # total 40
        answer("A", "localized", "A", 0.5),  # untimed
    ]
    stages = latency_percentiles(answers)
    assert stages["total"] == {"p50": 25.0, "p95": pytest.approx(38.5)}
    assert stages["rank"]["p50"] == 5.5
    assert stages["verify"]["p50"] == 15.0
    assert latency_percentiles(answers[4:]) == {}


def test_distractors() -> None:
    outside = [
        answer("elsewhere", "not_found", None, 0.0, accepted=frozenset()),
        answer("elsewhere", "not_found", None, 0.0, accepted=frozenset()),
        answer("elsewhere", "uncertain", "A", 0.3, accepted=frozenset()),
        answer("elsewhere", "localized", "A", 0.9, accepted=frozenset()),
    ]
    assert all(a.is_distractor and not a.correct for a in outside)
    assert distractor_summary(outside) == {
        "count": 4,
        "share_not_found": 0.5,
        "share_uncertain": 0.25,
        "share_localized": 0.25,
    }
    assert distractor_summary([answer("A", "localized", "A", 0.9)]) is None


def test_summarize(four: list[Answer]) -> None:
    timed = [Answer(**{**a.__dict__, "latency_ms": {"total": 10.0 * (i + 1)}}) for i, a in enumerate(four)]
    outside = answer("elsewhere", "not_found", None, 0.0, accepted=frozenset(), latency_ms={"total": 50.0})
    summary = summarize([*timed, outside])
    metrics = summary["metrics"]
    # No floors and no image rankings: those keys do not apply.
    assert set(metrics) == set(METRIC_KEYS) - {"floor_top1", "recall_at_1", "recall_at_5", "recall_at_10"}
    assert list(metrics) == [k for k in METRIC_KEYS if k in metrics]
    assert metrics["place_top1"] == 0.75 and metrics["place_top5"] == 1.0
    assert metrics["precision_when_localized"] == 0.5 and metrics["wrong_localized_share"] == 0.25
    assert metrics["ece"] == pytest.approx(0.4)
    assert metrics["pr_auc"] == pytest.approx(0.25 + 0.25 * 2 / 3)
    assert metrics["latency_ms_p50"] == 30.0  # latency counts the distractor too
    assert summary["counts"] == {"questions": 4, "distractors": 1}
    assert summary["distractors"]["share_not_found"] == 1.0
    assert summary["status_shares"]["localized"] == 0.5
    assert len(summary["calibration"]["bins"]) == 10
    assert summary["confusions"] == [{"true": "B", "predicted": "C", "count": 1}]
    assert summarize([])["metrics"] == {}


def test_summarize_includes_floor_and_recall_when_known() -> None:
    a = answer("f1/a", "localized", "f1/a", 0.9, true_floor=1, predicted_floor=1, ranked_image_tags=("f1/a",))
    assert {"floor_top1", "recall_at_1", "recall_at_5", "recall_at_10"} <= set(summarize([a])["metrics"])
    # precision_when_localized does not apply when nothing is localized, so it is left out.
    b = answer("f1/a", "uncertain", "f1/a", 0.5)
    assert "precision_when_localized" not in summarize([b])["metrics"]


def test_answer_validation() -> None:
    with pytest.raises(ValueError, match="status"):
        answer("A", "maybe", "A", 0.5)
    with pytest.raises(ValueError, match="confidence"):
        answer("A", "localized", "A", 1.2)
    with pytest.raises(ValueError, match="confidence"):
        answer("A", "localized", "A", float("nan"))
    a = answer("A", "localized", "A", 0.5, accepted={"A"}, ranked_tags=["A"])
    assert isinstance(a.accepted, frozenset) and a.ranked_tags == ("A",)


def test_the_prediction_heads_the_top_places_even_when_ranked_lower() -> None:
    # The localizer may answer a place that is not its first candidate (the sequence vote and
    # the verification can reorder them); top-1 and the confusions must judge the answer given.
    a = answer("B", "localized", "B", 0.6, ranked_tags=("A", "B"))
    assert a.top_places() == ["B", "A"] and a.top_place == "B"
    assert place_top_k([a], 1) == 1.0
    wrong = answer("C", "localized", "D", 0.6, ranked_tags=("C", "D"))
    assert top_confusions([wrong]) == [{"true": "C", "predicted": "D", "count": 1}]


def test_with_floors_fills_only_missing_floors() -> None:
    # Floors the caller already knows (the manifest's, the server's) must not be replaced by the map.
    floors = {"f1/a": 1, "f2/a": 2}
    kept = answer("f1/a", "localized", "f2/a", 0.5, true_floor=3, predicted_floor=4).with_floors(floors)
    assert (kept.true_floor, kept.predicted_floor) == (3, 4)
    filled = answer("f1/a", "localized", "f2/a", 0.5).with_floors(floors)
    assert (filled.true_floor, filled.predicted_floor) == (1, 2)


def test_wrong_localized_share_counts_the_wrong_ones() -> None:
    # Three right and one wrong localized answer, one uncertain: 1/5 are dangerous, not 3/5.
    answers = [answer("A", "localized", "A", 0.9)] * 3 + [
        answer("B", "localized", "A", 0.9),
        answer("C", "uncertain", "D", 0.4),
    ]
    assert wrong_localized_share(answers) == pytest.approx(0.2)
    assert precision_when_localized(answers) == pytest.approx(0.75)


def test_summarize_reports_floor_and_recall_when_only_some_answers_have_them() -> None:
    # One question with a floor and an image ranking, one without: the figures still apply,
    # over every in-map question (the one without counts as a miss).
    with_both = answer("f1/a", "localized", "f1/a", 0.9, true_floor=1, predicted_floor=1, ranked_image_tags=("f1/a",))
    without = answer("f1/b", "localized", "f1/b", 0.9)
    metrics = summarize([with_both, without])["metrics"]
    assert metrics["floor_top1"] == 1.0
    assert metrics["recall_at_1"] == 0.5


def test_summarize_keeps_figures_that_are_zero() -> None:
    # A run where everything is wrong must show place_top1 = 0 and precision = 0, not hide them
    # as if they did not apply; a run with no wrong localized answer must show 0 dangerous.
    wrong = summarize([answer("A", "localized", "B", 0.9), answer("C", "localized", "D", 0.8)])["metrics"]
    assert wrong["place_top1"] == 0.0 and wrong["precision_when_localized"] == 0.0 and wrong["pr_auc"] == 0.0
    right = summarize([answer("A", "localized", "A", 0.9)])["metrics"]
    assert right["wrong_localized_share"] == 0.0


def _exact_quantiles(groups: list[list[Answer]], figure, level: float) -> tuple[float, float]:
    """The central ``level`` interval of ``figure`` over every draw of len(groups) groups with
    replacement, enumerated (each equally likely): the inverse of its distribution function."""
    values = sorted(
        figure([a for k in draw for a in groups[k]])
        for draw in itertools.product(range(len(groups)), repeat=len(groups))
    )
    tail = (1.0 - level) / 2.0

    def inverse(q: float) -> float:
        return values[min(int(np.ceil(q * len(values))) - 1, len(values) - 1)] if q > 0 else values[0]

    return inverse(tail), inverse(1.0 - tail)


def test_bootstrap_intervals_match_the_enumeration_of_every_draw() -> None:
    # Three journeys: localized at 0 of 2, 1 of 2 and 2 of 2 observations.
    groups = [
        [answer("A", "uncertain", "A", 0.5), answer("A", "not_found", None, 0.1)],
        [answer("B", "localized", "B", 0.9), answer("B", "uncertain", "B", 0.6)],
        [answer("C", "localized", "C", 0.95), answer("C", "localized", "D", 0.7)],
    ]
    low, high = _exact_quantiles(groups, share_localized, 0.9)
    got = bootstrap_intervals(groups, {"share_localized": share_localized}, rounds=4000, level=0.9, seed=3)
    # The 27 draws give 1/6, 1/3, 1/2, 2/3, 5/6 and the ends 0 and 1 once each (1/27 < 5 %).
    assert (low, high) == (pytest.approx(1 / 6), pytest.approx(5 / 6))
    assert got["share_localized"] == [pytest.approx(low), pytest.approx(high)]


def test_bootstrap_intervals_of_identical_journeys_are_the_figure_itself() -> None:
    journey = [
        answer("A", "localized", "A", 0.9),
        answer("B", "localized", "C", 0.8),
        answer("C", "uncertain", "C", 0.4),
    ]
    got = bootstrap_intervals([journey] * 5, rounds=50)
    assert got["share_localized"] == [pytest.approx(2 / 3), pytest.approx(2 / 3)]
    assert got["wrong_localized_share"] == [pytest.approx(1 / 3), pytest.approx(1 / 3)]
    ece = expected_calibration_error(journey)
    assert got["ece"] == [pytest.approx(ece), pytest.approx(ece)]
    # Nothing at a confidence of 0.9 or more but the right answer: precision 1 in every draw.
    assert got["precision_at_90"] == [1.0, 1.0]


def test_bootstrap_intervals_are_seeded_and_refuse_a_bad_level() -> None:
    groups = [
        [answer("A", "localized", "A", 0.9)],
        [answer("B", "uncertain", "C", 0.3)],
        [answer("C", "not_found", None, 0.1)],
    ]
    assert bootstrap_intervals(groups, seed=1) == bootstrap_intervals(groups, seed=1)
    assert bootstrap_intervals([]) == {}
    # A figure no draw defines has no interval.
    assert bootstrap_intervals(groups, {"never": lambda answers: None})["never"] is None
    with pytest.raises(ValueError):
        bootstrap_intervals(groups, level=1.0)
