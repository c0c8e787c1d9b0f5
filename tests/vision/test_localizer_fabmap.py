"""localizer with scorer="fabmap": ranking by the FAB-MAP posterior, the homography
test after it, and FAB-MAP's decision rule; checked against the model's own numbers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.vision import localizer, sequence, status
from tests.vision.test_localizer import _query_features, query_of, small_map


@pytest.fixture(scope="module")
def index():
    return small_map()[0]


@pytest.fixture(scope="module")
def place2(index):
    return query_of(index, _query_features("place-2"))


@pytest.fixture(scope="module")
def unrelated(index):
    return query_of(index, _query_features("unrelated"))


def test_candidates_follow_the_posterior_then_tfidf(index, place2):
    result = localizer.localize_view(index, place2, (), scorer="fabmap")
    posterior = index.fabmap.posterior_leaving_out(place2.words, index.fabmap_tags)
    by_tag: dict[str, float] = {}
    for label, p in zip(index.fabmap_tags, posterior[:-1]):  # one place per image: a tag sums them
        by_tag[label] = by_tag.get(label, 0.0) + float(p)
    order = sorted(by_tag, key=lambda t: -by_tag[t])
    scores = index.inverted.score(place2.vector)
    expected = [
        r for tag in order for r in sorted((r for r, t in enumerate(index.tags) if t == tag), key=lambda r: -scores[r])
    ]
    assert [m.row for m in result.matches] == expected[: len(result.matches)]
    assert result.tag == order[0] == "place-2"
    assert index.fabmap_places == "image" and len(index.fabmap_tags) == index.size
    assert result.fabmap["probability"] == pytest.approx(by_tag["place-2"])
    assert result.fabmap["new_place"] == pytest.approx(float(posterior[-1]))
    assert result.place_scores["place-2"] == pytest.approx(result.fabmap["probability"])


def test_homography_after_fabmap_keeps_verified_images_of_the_place(index, place2):
    config = localizer.LocalizerConfig()
    result = localizer.localize_view(index, place2, ("homography", "graph"), config, scorer="fabmap")
    assert result.verified and result.tag == "place-2"
    assert result.tests["graph"] == {"skipped": "not used with the fabmap scorer"}
    assert all(m.inliers >= config.min_inliers for m in result.matches)
    assert {m.tag for m in result.matches} == {"place-2"}
    assert result.evidence.best_inliers == max(m.inliers for m in result.matches)
    # Only verified places keep a score: the sequence test reads them.
    assert set(result.place_scores) == {"place-2"}
    assert result.place_scores["place-2"] == pytest.approx(result.fabmap["probability"])


def test_a_sequence_under_the_homography_test_follows_verified_places_only(index, place2, unrelated):
    """Views that verified nothing carry no place: the path stays where the verified view is,
    not at a place FAB-MAP ranked high but no view verified."""
    tests = ("homography",)
    seen = localizer.localize_view(index, place2, tests, scorer="fabmap")
    blank = localizer.localize_view(index, unrelated, tests, scorer="fabmap")
    assert blank.place_scores == {}
    combined = sequence.combine_sequence([blank, seen, blank], None)
    assert combined.view_tags == ["place-2"] * 3


def test_an_unrelated_view_has_no_verified_place(index, unrelated):
    result = localizer.localize_view(index, unrelated, ("homography",), scorer="fabmap")
    assert result.tag is None and result.matches == [] and result.place_scores == {}
    assert status.fabmap_decide(result.fabmap["probability"], result.tag is not None, 0.9) == ("not_found", 0.0)


@pytest.mark.parametrize(
    "probability,has_tag,expected",
    [
        (0.95, True, ("localized", 0.95)),
        (0.9, True, ("localized", 0.9)),
        (0.89, True, ("not_found", 0.89)),
        (0.99, False, ("not_found", 0.0)),
    ],
)
def test_fabmap_decide_by_hand(probability, has_tag, expected):
    assert status.fabmap_decide(probability, has_tag, 0.9) == expected


def test_an_index_without_fabmap_refuses_the_scorer(index, place2):
    plain = dataclasses.replace(index, fabmap=None, fabmap_tags=[])
    with pytest.raises(ValueError, match="no FAB-MAP model"):
        localizer.localize_view(plain, place2, (), scorer="fabmap")
    with pytest.raises(ValueError, match="unknown scorer"):
        localizer.localize_view(index, place2, (), scorer="bm25")


def test_leaving_out_the_best_places_samples_by_hand(index, place2):
    model = index.fabmap
    known = model.log_likelihoods(place2.words)
    best = index.fabmap_tags[int(np.argmax(known))]
    samples = model._samples.loglik(*model._active(place2.words))
    keep = np.array([label != best for label in model.sample_labels])
    assert keep.sum() == len(model.sample_labels) - 3  # the 3 images of the best image's place
    log_new = np.logaddexp.reduce(samples[keep]) - np.log(keep.sum())
    prior = np.log(0.9 / known.size)
    joint = np.append(known + prior, log_new + np.log(0.1))
    expected = np.exp(joint - np.logaddexp.reduce(joint))
    np.testing.assert_allclose(model.posterior_leaving_out(place2.words, index.fabmap_tags), expected, rtol=1e-9)


def test_verified_images_of_a_place_come_best_verified_first(index, place2) -> None:
    """After FAB-MAP's place order, a place's images are listed by their inliers."""
    config = localizer.LocalizerConfig(min_inliers=1)
    result = localizer.localize_view(index, place2, ("homography",), config, scorer="fabmap")
    by_tag: dict[str, list[int]] = {}
    for m in result.matches:
        by_tag.setdefault(m.tag, []).append(m.inliers)
    assert any(len(v) > 1 and len(set(v)) > 1 for v in by_tag.values())  # the case under test happens
    for inliers in by_tag.values():
        assert inliers == sorted(inliers, reverse=True)
