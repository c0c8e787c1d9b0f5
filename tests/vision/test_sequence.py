"""sequence: the Viterbi pass over hand-made views, checked against paths enumerated by
hand and by brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.vision import confidence, sequence
from app.vision.localizer import ViewResult

# --- sequences: hand-made views ---------------------------------------------------


def view(scores: dict[str, float], tag: str | None = None, verified: bool = True) -> ViewResult:
    best = max(scores, key=scores.get) if scores and tag is None else tag
    return ViewResult(
        best, dict(scores), [], confidence.Evidence(top_similarity=0.5, second_similarity=0.1), verified, {}, {}
    )


def ab_bc(a: str, b: str) -> bool:
    return {a, b} in ({"A", "B"}, {"B", "C"})


def all_adjacent(a: str, b: str) -> bool:
    return True


SEQUENCE = [view({"A": 30.0, "B": 1.0}), view({"C": 20.0}), view({"C": 20.0})]


@pytest.mark.parametrize(
    "adjacent,expected_path,expected_total",
    [
        # No adjacency: one place for all views. AAA = 30, BBB = 1, CCC = 40.
        (None, ["C", "C", "C"], 40.0),
        # A-B and B-C only: A cannot sit next to C, but A,B,C chains: 30 + 0 + 20 = 50
        # beats CCC = 40 and B,C,C = 41.
        (ab_bc, ["A", "B", "C"], 50.0),
        # Everything adjacent: A,C,C = 70.
        (all_adjacent, ["A", "C", "C"], 70.0),
    ],
)
def test_combine_sequence_by_hand(adjacent, expected_path, expected_total):
    result = sequence.combine_sequence(SEQUENCE, adjacent)
    assert result.view_tags == expected_path
    assert result.tag == expected_path[0]
    assert result.evidence.views == 3
    assert result.evidence.best_inliers == pytest.approx(expected_total / 3)


def test_combine_sequence_two_strong_previous_views_outvote_a_weak_current():
    views = [view({"A": 10.0, "B": 8.0}), view({"B": 20.0}), view({"B": 20.0})]
    result = sequence.combine_sequence(views, None)
    assert result.view_tags == ["B", "B", "B"]
    assert result.tag == "B"
    assert result.agreeing_views == 2  # the current view itself said A
    assert result.evidence.vote_share == pytest.approx(2 / 3)
    assert result.evidence.best_inliers == pytest.approx(48 / 3)
    assert result.evidence.second_inliers == pytest.approx(10 / 3)  # best total ending at A
    # A adjacent to B: the current view may stay at A, the walk came from B.
    adjacent = sequence.combine_sequence(views, lambda a, b: True)
    assert adjacent.view_tags == ["A", "B", "B"] and adjacent.agreeing_views == 3


def _brute_force_path(views, tags, adjacent):
    best, best_path = -np.inf, None
    for path in itertools.product(tags, repeat=len(views)):
        if any(a != b and not (adjacent and adjacent(a, b)) for a, b in zip(path, path[1:])):
            continue
        total = sum(v.place_scores.get(t, 0.0) for v, t in zip(views, path))
        if total > best:
            best, best_path = total, list(path)
    return best_path, best


@pytest.mark.parametrize("seed", range(6))
def test_combine_sequence_equals_brute_force_viterbi(seed):
    rng = np.random.default_rng(seed)
    tags = ["A", "B", "C", "D"]
    edges = {frozenset(p) for p in itertools.combinations(tags, 2) if rng.random() < 0.4}

    def adjacent(a, b):
        return frozenset((a, b)) in edges

    views = []
    for _ in range(int(rng.integers(1, 5))):
        present = [t for t in tags if rng.random() < 0.7] or ["A"]
        views.append(view({t: float(rng.uniform(1, 100)) for t in present}))
    seen = sorted({t for v in views for t in v.place_scores})
    expected_path, expected_total = _brute_force_path(views, seen, adjacent)
    result = sequence.combine_sequence(views, adjacent)
    assert result.view_tags == expected_path
    assert result.evidence.best_inliers == pytest.approx(expected_total / len(views))
    # Each tag's score: the best total of the paths that put the current view there.
    for tag in seen:
        best = max(
            (
                sum(v.place_scores.get(t, 0.0) for v, t in zip(views, path))
                for path in itertools.product(seen, repeat=len(views))
                if path[0] == tag and not any(a != b and not adjacent(a, b) for a, b in zip(path, path[1:]))
            ),
            default=0.0,
        )
        assert result.tag_scores.get(tag, 0.0) == pytest.approx(best), tag
    assert max(result.tag_scores, key=result.tag_scores.get) == result.tag


def test_combine_sequence_unverified_uses_similarity_evidence():
    views = [view({"A": 0.9}, verified=False), view({"A": 0.7}, verified=False)]
    result = sequence.combine_sequence(views, None)
    assert result.tag == "A"
    assert result.evidence.best_inliers == 0.0
    assert result.evidence.top_similarity == pytest.approx(0.8)


@pytest.mark.parametrize("earlier", [1, 4])
def test_a_current_view_that_saw_nothing_stays_where_the_earlier_views_are(earlier):
    # A-B-C in a row; the current photo is blank, the earlier ones show B (with a little of
    # A and C). A current view at A, B or C followed by B scores the same, and A used to win
    # because it sorts first.
    views = [view({})] + [view({"B": 50.0, "A": 1.0, "C": 1.0}) for _ in range(earlier)]
    result = sequence.combine_sequence(views, ab_bc)
    assert result.tag == "B" and result.view_tags == ["B"] * (earlier + 1)
    assert result.evidence.best_inliers == pytest.approx(50.0 * earlier / (earlier + 1), rel=1e-12)


def test_combine_sequence_with_nothing_seen():
    empty = ViewResult(None, {}, [], confidence.Evidence(), True, {}, {})
    result = sequence.combine_sequence([empty, empty], None)
    assert result.tag is None and result.view_tags == [None, None] and result.agreeing_views == 0
