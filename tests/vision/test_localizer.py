"""localizer: a small synthetic map of 4 places x 3 views, queried with new views.

Truth: the place a query view was generated from; brute-force recomputation of the
votes from the index's own scores; Viterbi paths enumerated by hand.
"""

from __future__ import annotations

import dataclasses
import functools
import types

import numpy as np
import pytest

from app.vision import bow, confidence, features, graph_test, localizer, ranking, vocabulary
from app.vision.calibration import (
    CalibrationSampling,
    calibration_samples,
    fit_with_reliability,
    look_alike_inliers,
    neighbourhood,
    probe_answers,
    probe_confusions,
    reliability_features,
    self_calibrate,
    walk_probes,
)
from app.vision.localizer import LocalizerConfig, ViewResult
from app.vision.map_index import ImageEntry, MapIndex
from app.vision.status import decide, localized_floor
from tests.utils import scenes

N_PLACES, VIEWS_PER_PLACE = 4, 3
SIZE = (480, 360)  # inside the analysis band, so keypoints stay in texture pixels
FEATURES = features.FeatureConfig(max_keypoints=400)


def texture_of(place: int) -> np.ndarray:
    return scenes.place_texture(500 + place, SIZE)


def extract_view(texture: np.ndarray, seed: int) -> features.Features:
    return features.extract(scenes.view(texture, seed)[0], FEATURES)


@functools.cache
def small_map(match_dims: int = 128) -> tuple[MapIndex, dict[int, features.Features]]:
    """The map and the features of each image, by image id (built once per session).

    ``match_dims=128`` keeps the projection the identity, which skips an SVD that is
    slow on a loaded machine; ``MatchProjection`` has its own tests.
    """
    entries, feats = [], {}
    for place in range(N_PLACES):
        texture = texture_of(place)
        for v in range(VIEWS_PER_PLACE):
            image_id = 100 + place * 10 + v
            f = extract_view(texture, 5000 + 10 * place + v)
            feats[image_id] = f
            entries.append(ImageEntry(image_id, f"place-{place}", f.keypoints, f.descriptors))
    index = MapIndex.build(entries, vocabulary.VocabularyConfig(size=64, iterations=5), match_dims=match_dims)
    return index, feats


def query_of(index: MapIndex, feats: features.Features) -> ranking.QueryFeatures:
    return ranking.encode(index, feats.keypoints, feats.descriptors)


@functools.cache
def _query_features(kind: str) -> features.Features:
    if kind == "place-2":
        return extract_view(texture_of(2), 9999)
    return extract_view(scenes.place_texture(777, SIZE), 1)  # a place not in the map


def chain(a: str, b: str) -> bool:
    """place-i is adjacent to place-(i +- 1)."""
    return abs(int(a.rsplit("-", 1)[1]) - int(b.rsplit("-", 1)[1])) == 1


@pytest.fixture(scope="module")
def index() -> MapIndex:
    return small_map()[0]


@pytest.fixture(scope="module")
def place2(index) -> ranking.QueryFeatures:
    return query_of(index, _query_features("place-2"))


@pytest.fixture(scope="module")
def unrelated(index) -> ranking.QueryFeatures:
    return query_of(index, _query_features("unrelated"))


def rows_of(index: MapIndex, tag: str) -> set[int]:
    return {r for r, t in enumerate(index.tags) if t == tag}


def test_map_shape(index):
    assert index.size == N_PLACES * VIEWS_PER_PLACE
    assert index.inverted.n_images == index.size and index.inverted.vocabulary_size == 64
    assert all(
        w.shape[0] == k.shape[0] == d.shape[0] for w, k, d in zip(index.words, index.keypoints, index.descriptors)
    )


def test_encode_matches_the_index(index, place2):
    raw = _query_features("place-2")
    rootsift = features.root_sift(raw.descriptors)
    assert place2.n_keypoints == len(raw)
    assert np.array_equal(place2.words, index.quantizer.assign(rootsift))
    np.testing.assert_allclose(place2.descriptors, index.projection.apply(rootsift))
    np.testing.assert_allclose(
        index.inverted.score(place2.vector), index.inverted.score(index.inverted.vectorize(place2.words))
    )


VERIFY_ALL = LocalizerConfig(early_exit_inliers=0)
TESTS_FULL = ("homography", "query_expansion", "graph")


def test_homography_localizes_a_new_view(index, place2):
    result = localizer.localize_view(index, place2, ("homography",), VERIFY_ALL)
    assert result.tag == "place-2"
    assert result.verified
    assert result.evidence.best_inliers >= 12
    assert result.evidence.best_inliers > 3 * result.evidence.second_inliers
    assert {m.tag for m in result.matches} == {"place-2"}  # only images passing min_inliers
    assert all(m.inliers is not None and m.inliers >= 12 for m in result.matches)
    inliers = [m.inliers for m in result.matches]
    assert inliers == sorted(inliers, reverse=True)
    report = result.tests["homography"]
    assert report["checked"] == index.size and report["kept"] == VIEWS_PER_PLACE
    assert report["rejected"] == report["checked"] - report["kept"]
    assert next(iter(result.place_scores)) == "place-2"
    assert set(result.timings_ms) >= {"rank", "homography", "decide"}


def test_ranking_and_majority_vote_without_homography(index, place2):
    result = localizer.localize_view(index, place2, ())
    assert result.tag == "place-2"
    assert not result.verified
    assert all(m.inliers is None for m in result.matches)
    # The ranking equals the index's scores, sorted, positive only.
    scores = index.inverted.score(place2.vector)
    expected = [int(r) for r in np.argsort(-scores, kind="stable") if scores[r] > 0]
    assert [m.row for m in result.matches] == expected
    np.testing.assert_allclose([m.similarity for m in result.matches], scores[expected], rtol=1e-6)
    # Majority of the top vote_top tags, by hand.
    top = [index.tags[r] for r in expected[: LocalizerConfig().vote_top]]
    assert max(set(top), key=top.count) == "place-2"
    assert result.evidence.best_inliers == 0.0
    assert result.evidence.top_similarity == pytest.approx(max(scores[r] for r in rows_of(index, "place-2")))


def test_unrelated_texture_is_not_found(index, unrelated):
    result = localizer.localize_view(index, unrelated, ("homography",))
    assert result.evidence.best_inliers < 12
    status, p = decide(
        result.evidence,
        result.verified,
        result.tag is not None,
        {},
        min_inliers=12,
        localized_at=0.7,
        not_found_below=0.2,
    )
    assert status == "not_found"
    assert 0.0 <= p <= 1.0


def test_full_pipeline_localizes(index, place2):
    result = localizer.localize_view(index, place2, localizer.TESTS, adjacent=chain)
    assert result.tag == "place-2"
    assert set(result.tests) == {"homography", "query_expansion", "graph"}
    status, p = decide(result.evidence, True, True, {}, 12, 0.7, 0.2)
    assert status == "localized" and p >= 0.7


@pytest.mark.parametrize("tests", [("homography",), (), ("homography", "query_expansion", "graph"), ("graph",)])
def test_exclude_hides_rows(index, place2, tests):
    hidden = rows_of(index, "place-2") | {0}
    for expansion in ("average", "recursive"):
        config = LocalizerConfig(expansion=expansion)
        result = localizer.localize_view(index, place2, tests + ("query_expansion",), config, chain, exclude=hidden)
        assert not {m.row for m in result.matches} & hidden
        assert result.tag != "place-2"
        if "homography" in tests:
            assert result.tests["homography"]["checked"] == index.size - len(hidden)
            assert result.evidence.best_inliers < 12


def test_exclude_one_image_still_finds_the_place(index, place2):
    best = localizer.localize_view(index, place2, ("homography",)).matches[0].row
    result = localizer.localize_view(index, place2, ("homography",), exclude={best})
    assert result.tag == "place-2"
    assert best not in {m.row for m in result.matches}
    assert len(result.matches) == VIEWS_PER_PLACE - 1


@pytest.mark.parametrize("expansion", ["average", "recursive"])
@pytest.mark.parametrize("with_homography", [True, False])
def test_query_expansion_keeps_the_right_answer(index, place2, expansion, with_homography):
    tests = ("homography", "query_expansion") if with_homography else ("query_expansion",)
    result = localizer.localize_view(index, place2, tests, LocalizerConfig(expansion=expansion, early_exit_inliers=0))
    assert result.tag == "place-2"
    report = result.tests["query_expansion"]
    assert "skipped" not in report
    assert report["mode"] == expansion
    assert report["seeds"] >= 1
    assert len({m.row for m in result.matches}) == len(result.matches)  # no row twice


def _dense(vector, size: int = 64) -> np.ndarray:
    out = np.zeros(size)
    np.add.at(out, vector.words, vector.weights)
    return out


@pytest.mark.parametrize("top_k", [1, 3, 5])
def test_average_expansion_by_hand(index, place2, top_k):
    """Ranking only: re-query with the normalised sum of the query and its top
    ``expansion_top`` images; new rows of that ranking join, up to ``expansion_extra``."""
    config = LocalizerConfig(top_k=top_k, expansion="average", expansion_top=2, expansion_extra=2)
    result = localizer.localize_view(index, place2, ("query_expansion",), config)
    scores = index.inverted.score(place2.vector)
    ranked = [int(r) for r in np.argsort(-scores, kind="stable")[:top_k]]
    expanded = _dense(place2.vector) + sum(_dense(index.inverted.image_vector(r)) for r in ranked[:2])
    expanded /= np.linalg.norm(expanded)
    database = np.stack([_dense(index.inverted.image_vector(r)) for r in range(index.size)])
    expanded_scores = database @ expanded
    fresh = [int(r) for r in np.argsort(-expanded_scores, kind="stable")[:top_k] if int(r) not in ranked][:2]
    assert result.tests["query_expansion"] == {
        "mode": "average",
        "seeds": min(2, top_k),
        "added": len(fresh),
        "rejected": 0,
    }
    assert {m.row for m in result.matches} == set(ranked) | set(fresh)
    assert result.tag == "place-2"


def test_recursive_expansion_rejects_a_candidate_in_the_bug_scenario(index, unrelated):
    """The precondition of the next test, asserted on its own so it cannot hide."""
    config = LocalizerConfig(top_k=2, verify_top_n=2, expansion="recursive", expansion_top=1)
    result = localizer.localize_view(index, unrelated, ("homography", "query_expansion"), config)
    assert result.tests["query_expansion"]["rejected"] >= 1
    # Without homography the rejection is honoured: only the recurring rows remain.
    plain = localizer.localize_view(index, unrelated, ("query_expansion",), config)
    assert (
        len(plain.matches) == 2 - plain.tests["query_expansion"]["rejected"] + plain.tests["query_expansion"]["added"]
    )


def test_recursive_expansion_rejections_are_honoured_with_homography(index, unrelated):
    # top_k=2, one seed: the other candidate recurs only if it is in the seed's top 2.
    config = LocalizerConfig(top_k=2, verify_top_n=2, expansion="recursive", expansion_top=1)
    plain = localizer.localize_view(index, unrelated, ("homography",), config)
    result = localizer.localize_view(index, unrelated, ("homography", "query_expansion"), config)
    report = result.tests["query_expansion"]
    assert report["rejected"] >= 1  # the case under test happens
    assert len(result.matches) <= len(plain.matches) - report["rejected"] + report["added"]


def test_graph_test_by_hand(index, place2):
    config = LocalizerConfig(graph_min_share=0.3, neighbour_support=0.25)
    result = localizer.localize_view(index, place2, ("graph",), config, adjacent=chain)
    scores = index.inverted.score(place2.vector)
    votes: dict[str, float] = {}
    for r in range(index.size):
        if scores[r] > 0:
            votes[index.tags[r]] = votes.get(index.tags[r], 0.0) + float(scores[r])
    supported = {t: v + 0.25 * sum(u for s, u in votes.items() if chain(t, s)) for t, v in votes.items()}
    total = sum(supported.values())
    kept = {t for t, v in supported.items() if v / total >= 0.3} | {max(supported, key=supported.get)}
    report = result.tests["graph"]
    assert report["winner"] == "place-2" == result.tag
    assert report["kept_tags"] == sorted(kept)
    assert report["rejected_tags"] == sorted(set(votes) - kept)
    assert report["rejected_tags"]  # the case under test happens
    assert report["rejected_images"] == sum(1 for r in range(index.size) if scores[r] > 0 and index.tags[r] not in kept)
    assert {m.tag for m in result.matches} == kept
    assert result.evidence.vote_share == pytest.approx(supported["place-2"] / sum(supported[t] for t in kept), rel=1e-5)


def test_graph_test_with_homography_keeps_the_place(index, place2):
    result = localizer.localize_view(index, place2, ("homography", "graph"), adjacent=chain)
    assert result.tag == "place-2"
    assert result.tests["graph"]["winner"] == "place-2"
    assert result.tests["graph"]["rejected_images"] == 0


def test_graph_answer_by_hand():
    # B's one image verifies best; A's two weaker ones sum to more votes.
    kept_by_inliers = ["B", "A", "A"]
    votes = {"A": 30.0**2 + 28.0**2, "B": 40.0**2}
    assert graph_test.graph_answer(kept_by_inliers, votes, "votes") == "A"
    assert graph_test.graph_answer(kept_by_inliers, votes, "best_image") == "B"
    assert graph_test.graph_answer([], {"A": 1.0}, "best_image") == "A"


@pytest.mark.parametrize("winner", localizer.GRAPH_WINNERS)
def test_graph_winner_answers_a_kept_tag(index, place2, winner):
    config = LocalizerConfig(graph_winner=winner)
    result = localizer.localize_view(index, place2, ("homography", "graph"), config, adjacent=chain)
    assert result.tag == "place-2" == result.tests["graph"]["winner"]
    assert result.tag in result.tests["graph"]["kept_tags"]


def _as_grid_map(index: MapIndex) -> MapIndex:
    """The same map, recorded as if every image had been described on the dense grid."""
    return dataclasses.replace(index, config={**index.config, "grid_images": index.size})


def test_a_grid_map_orders_verified_images_by_similarity(index, place2):
    by_inliers = localizer.localize_view(index, place2, ("homography",))
    grid = _as_grid_map(index)
    assert index.grid_share == 0.0 and grid.grid_share == 1.0
    by_similarity = localizer.localize_view(grid, place2, ("homography",))
    inliers_of = {m.row: m.inliers for m in by_inliers.matches}
    # the same images pass, with the same inliers, in the order of their tf-idf scores
    assert {m.row: m.inliers for m in by_similarity.matches} == inliers_of
    scores = index.inverted.score(place2.vector)
    assert [m.row for m in by_similarity.matches] == sorted(inliers_of, key=lambda r: -scores[r])
    assert [m.inliers for m in by_inliers.matches] == sorted(inliers_of.values(), reverse=True)
    assert by_similarity.tag == "place-2"


def test_verified_order_can_be_forced_either_way(index, place2):
    grid = _as_grid_map(index)
    forced = localizer.localize_view(index, place2, ("homography",), LocalizerConfig(verified_order="similarity"))
    auto = localizer.localize_view(grid, place2, ("homography",))
    assert [m.row for m in forced.matches] == [m.row for m in auto.matches]
    kept = localizer.localize_view(grid, place2, ("homography",), LocalizerConfig(verified_order="inliers"))
    plain = localizer.localize_view(index, place2, ("homography",))
    assert [m.row for m in kept.matches] == [m.row for m in plain.matches]
    with pytest.raises(ValueError, match="verified_order"):
        LocalizerConfig(verified_order="loudest")


def test_a_grid_map_weighs_votes_by_similarity_alone(index, place2):
    """The vote share, by hand: similarity on a grid map, inliers ** power x similarity
    otherwise; a low ``min_inliers`` lets other places' images into the vote."""
    config = LocalizerConfig(min_inliers=1)
    scores = index.inverted.score(place2.vector)

    def share(result: ViewResult, weight) -> float:
        votes = [(m.tag, weight(m)) for m in result.matches]
        return sum(w for t, w in votes if t == result.tag) / sum(w for _, w in votes)

    plain = localizer.localize_view(index, place2, ("homography",), config)
    grid = localizer.localize_view(_as_grid_map(index), place2, ("homography",), config)
    assert len({m.tag for m in grid.matches}) > 1
    by_inliers = share(plain, lambda m: float(m.inliers) ** config.inlier_power * float(scores[m.row]))
    by_similarity = share(grid, lambda m: float(scores[m.row]))
    assert plain.evidence.vote_share == pytest.approx(by_inliers)
    assert grid.evidence.vote_share == pytest.approx(by_similarity)
    assert by_similarity < by_inliers - 0.05


def test_early_exit_stops_at_a_strong_image_among_the_top(index, place2):
    full = localizer.localize_view(index, place2, TESTS_FULL, VERIFY_ALL, chain)
    strongest = max(m.inliers for m in full.matches)
    early = localizer.localize_view(
        index, place2, TESTS_FULL, LocalizerConfig(early_exit_top=2, early_exit_inliers=strongest // 4), chain
    )
    assert early.tests["homography"]["early_exit"] is True
    assert early.tests["homography"]["checked"] == 2
    assert "skipped" in early.tests["query_expansion"] and early.tests["query_expansion"]["added"] == 0
    assert "query_expansion" not in early.timings_ms
    assert early.tag == full.tag == "place-2"
    # the two best-ranked images, verified as the full test verifies them
    ranked = np.argsort(-index.inverted.score(place2.vector), kind="stable")[:2]
    full_inliers = {m.row: m.inliers for m in full.matches}
    for m in early.matches:
        assert m.row in set(ranked.tolist())
        assert m.inliers == full_inliers[m.row]


def test_early_exit_below_its_threshold_verifies_everything(index, place2):
    full = localizer.localize_view(index, place2, TESTS_FULL, VERIFY_ALL, chain)
    unmet = localizer.localize_view(
        index, place2, TESTS_FULL, LocalizerConfig(early_exit_top=2, early_exit_inliers=10**6), chain
    )
    assert unmet.tests["homography"]["early_exit"] is False
    assert unmet.tests["homography"]["checked"] == full.tests["homography"]["checked"] == index.size
    assert "skipped" not in unmet.tests["query_expansion"]
    assert (unmet.tag, unmet.evidence) == (full.tag, full.evidence)
    assert [(m.row, m.inliers) for m in unmet.matches] == [(m.row, m.inliers) for m in full.matches]


def test_early_exit_is_not_taken_on_a_grid_map(index, place2):
    """On a grid map inliers do not choose the answer, so a strong one cannot end the test."""
    grid = _as_grid_map(index)
    result = localizer.localize_view(
        grid, place2, ("homography",), LocalizerConfig(early_exit_top=2, early_exit_inliers=1)
    )
    assert result.tests["homography"]["early_exit"] is False
    assert result.tests["homography"]["checked"] == index.size


@pytest.mark.parametrize("changes", [{"early_exit_top": 0}, {"early_exit_inliers": -1}])
def test_bad_early_exit_settings_are_refused(changes):
    with pytest.raises(ValueError, match="early_exit"):
        LocalizerConfig(**changes)


def test_unknown_graph_winner_is_refused():
    with pytest.raises(ValueError, match="graph_winner"):
        LocalizerConfig(graph_winner="loudest")


def test_unknown_expansion_is_refused() -> None:
    # A typo used to run the average expansion while the report named the typo as the mode.
    with pytest.raises(ValueError, match="expansion must be one of \\('average', 'recursive'\\), not 'recursve'"):
        LocalizerConfig(expansion="recursve")
    assert {LocalizerConfig(expansion=e).expansion for e in localizer.EXPANSIONS} == {"average", "recursive"}


def test_look_alikes_name_the_place_a_hidden_walk_is_mistaken_for():
    """Place 4 is a second copy of place 0's scene, filmed in another walk. Hiding either
    walk makes its views answer the other place, with many inliers; a walk of a unique
    place is mistaken for nothing with as much evidence."""
    twin_entries = []
    texture = texture_of(0)
    for v in range(VIEWS_PER_PLACE):
        f = extract_view(texture, 7000 + v)
        twin_entries.append(ImageEntry(900 + v, "place-4", f.keypoints, f.descriptors, "walk-4", v))
    base_entries = []
    for place in range(N_PLACES):
        for v in range(VIEWS_PER_PLACE):
            f = extract_view(texture_of(place), 5000 + 10 * place + v)
            base_entries.append(
                ImageEntry(100 + place * 10 + v, f"place-{place}", f.keypoints, f.descriptors, f"walk-{place}", v)
            )
    twinned = MapIndex.build(
        base_entries + twin_entries, vocabulary.VocabularyConfig(size=64, iterations=5), match_dims=128
    )
    probes = walk_probes(twinned, 2)
    assert sorted(w for w, _ in probes) == [f"walk-{p}" for p in range(5)]
    assert all(len(rows) == 2 for _, rows in probes)  # the first and the last frame of each walk
    answers = probe_answers(twinned, None, LocalizerConfig(), probes)
    look = look_alike_inliers(twinned, answers)
    assert set(look) == set(twinned.tags)
    assert all(counts == sorted(counts) for counts in look.values())
    # Each twin answered for both probes of the other, with many inliers.
    assert sum(n >= 40 for n in look["place-0"]) == 2 and sum(n >= 40 for n in look["place-4"]) == 2
    unique = [n for tag in ("place-1", "place-2", "place-3") for n in look[tag]]
    assert max(unique, default=0) < 20
    calibration = {"look_alikes": look}
    assert localized_floor(calibration, "place-4", 22, 75) > 40
    assert localized_floor(calibration, "place-2", 22, 75) == 22.0
    # self_calibrate records them; with one walk there is nothing to hide, and no record.
    fitted = self_calibrate(twinned, None, sampling=CalibrationSampling(samples=4, sequences=0, walk_probes=2))
    assert fitted["look_alikes"] == look
    # And which place each wrong answer showed, read from the answer's side: the twins, both ways.
    assert len(answers) == sum(len(rows) for _, rows in probes)
    confusions = probe_confusions(answers)
    assert confusions["place-0"]["place-4"] == 2 and confusions["place-4"]["place-0"] == 2
    assert fitted["probe_confusions"] == confusions
    wrong = [a for a in answers if a.named is not None and a.named != a.tag]
    assert sum(sum(shown.values()) for shown in confusions.values()) == len(wrong)
    single = dataclasses.replace(twinned, walks=["one"] * twinned.size)
    assert "look_alikes" not in self_calibrate(
        single, None, sampling=CalibrationSampling(samples=4, sequences=0, walk_probes=2)
    )


# --- self-calibration -------------------------------------------------------------


def test_self_calibrate_runs_on_the_small_map(index):
    calls: list[float] = []
    sampling = CalibrationSampling(samples=6, sequences=5)
    result = self_calibrate(index, chain, sampling=sampling, progress=calls.append)
    assert isinstance(result, dict)
    assert result["samples"] <= 2 * 6
    assert set(result) <= {
        "samples",
        "sampling",
        "answered",
        "right",
        "verified",
        "unverified",
        "look_alikes",
        "probe_confusions",
    }
    assert result["sampling"] == {
        "samples": 6,
        "sequences": 5,
        "seed": 0,
        "neighbour_frames": 0,
        "unseen_share": CalibrationSampling().unseen_share,
        "walk_probes": CalibrationSampling().walk_probes,
    }
    for kind in ("verified", "unverified"):
        if kind in result:
            assert len(result[kind]["weights"]) == len(confidence.FEATURE_NAMES)
    assert calls and all(0.0 <= c <= 1.0 for c in calls)


def test_self_calibrate_fits_the_samples_calibration_samples_draws(index):
    sampling = CalibrationSampling(samples=24, sequences=5)
    verified, unverified = calibration_samples(index, chain, sampling=sampling)
    result = self_calibrate(index, chain, sampling=sampling)
    kept = {"verified": verified, "unverified": unverified}
    assert len(kept["verified"]) + len(kept["unverified"]) == result["samples"] > 0
    for evidence, tag, right in kept["verified"] + kept["unverified"]:
        assert isinstance(evidence, confidence.Evidence) and tag in index.tags and isinstance(right, bool)
    # The same draw fits the same models, and the samples are what they were fitted on (this
    # small map has too few for a model, so both kinds fall back to the default).
    assert self_calibrate(index, chain, sampling=sampling) == result
    for kind in ("verified", "unverified"):
        refitted = fit_with_reliability(kept[kind])
        assert refitted == result.get(kind, {})
        assert result["answered"][kind] == len(kept[kind])
        assert result["right"][kind] == sum(right for _, _, right in kept[kind])
    assert result["right"]["verified"] > 0


def test_a_map_with_one_image_of_each_place_has_no_right_self_calibration_answer(index):
    """Each image its own place: the image asked is hidden, and its place with it, so no
    answer can be right (the same map with its real places gets some right)."""
    import dataclasses

    sampling = CalibrationSampling(samples=24, sequences=0)
    alone = dataclasses.replace(index, tags=[f"place-{r}" for r in range(index.size)])
    result = self_calibrate(alone, chain, sampling=sampling)
    assert result["answered"]["verified"] == index.size
    assert result["right"] == {"verified": 0, "unverified": 0}
    assert self_calibrate(index, chain, sampling=sampling)["right"]["verified"] > 0
    assert "verified" not in result and "unverified" not in result


def test_reliability_features_take_extra_features_appended():
    """A bench that tries a feature appends its column to ``reliability_features``' rows and
    fits them itself, as ``fit_with_reliability`` fits the plain rows."""
    rng = np.random.default_rng(3)
    samples = []
    for i in range(60):
        evidence = confidence.Evidence(
            best_inliers=float(rng.integers(12, 80)),
            second_inliers=float(rng.integers(0, 12)),
            vote_share=float(rng.random()),
            top_similarity=float(rng.random()),
        )
        samples.append((evidence, f"place-{i % 3}", bool(rng.random() < 0.5)))
    plain = fit_with_reliability(samples)
    assert len(plain["weights"]) == len(confidence.FEATURE_NAMES)
    rows, reliability = reliability_features(samples)
    labels = np.array([right for _, _, right in samples])
    assert rows.shape == (60, len(confidence.FEATURE_NAMES)) and reliability == plain["place_reliability"]
    assert confidence.fit(rows, labels)["weights"] == plain["weights"]
    # An extra feature that tells the answers apart (here the label itself) takes the
    # largest weight; the plain features are noise here.
    extended = confidence.fit(np.hstack([rows, labels[:, None].astype(np.float64)]), labels)
    assert len(extended["weights"]) == len(confidence.FEATURE_NAMES) + 1
    assert abs(extended["weights"][-1]) == max(abs(w) for w in extended["weights"]) > 0


def test_self_calibrate_with_walks_and_tiny_maps(index):
    # Too small to draw from: no model, and no answers on record (the building says to map more).
    tiny = self_calibrate(_tiny(index, 3), None)
    assert (tiny["samples"], tiny["answered"], tiny["right"]) == (
        0,
        {"verified": 0, "unverified": 0},
        {"verified": 0, "unverified": 0},
    )
    assert "verified" not in tiny and "look_alikes" not in tiny
    walked = _tiny(index, index.size)
    walked.walks = [f"walk-{t}" for t in walked.tags]
    walked.orders = [r % VIEWS_PER_PLACE for r in range(walked.size)]
    result = self_calibrate(walked, chain, sampling=CalibrationSampling(samples=4, sequences=3))
    assert isinstance(result, dict) and "samples" in result


def _tiny(index: MapIndex, n: int) -> MapIndex:
    import dataclasses

    return dataclasses.replace(
        index,
        image_ids=index.image_ids[:n],
        tags=list(index.tags[:n]),
        walks=list(index.walks[:n]),
        orders=list(index.orders[:n]),
    )


# --- ranking, verification and voting: boundaries and guards -------------------------


def _relabelled(index: MapIndex, tag_of_row: dict[int, str], other: str) -> MapIndex:
    """The same images (the same ranking), with the tags given by row and ``other`` elsewhere."""
    return dataclasses.replace(index, tags=[tag_of_row.get(r, other) for r in range(index.size)])


def _rarest_word(index: MapIndex) -> int:
    """The word held by the fewest images (but by one at least)."""
    return min(
        range(index.inverted.vocabulary_size),
        key=lambda w: sum(w in set(ws.tolist()) for ws in index.words) or index.size + 1,
    )


def test_excluded_rows_do_not_shorten_the_ranking(index: MapIndex, place2: ranking.QueryFeatures) -> None:
    """Self-calibration hides the asked image and its neighbours: the ranking must still
    hold ``top_k`` images, the best of those not hidden (here the 3rd to 5th best)."""
    scores = index.inverted.score(place2.vector)
    order = [int(r) for r in np.argsort(-scores, kind="stable")]
    hidden = set(order[:2])
    result = localizer.localize_view(index, place2, (), LocalizerConfig(top_k=3), exclude=hidden)
    assert [m.row for m in result.matches] == order[2:5]


def test_images_sharing_no_word_with_the_query_are_not_candidates(
    index: MapIndex, place2: ranking.QueryFeatures
) -> None:
    """A query of one visual word: only the images holding that word score above 0, and
    only they may be ranked (a 0 score is no evidence, and each candidate costs a homography)."""
    word = _rarest_word(index)
    holders = {r for r, ws in enumerate(index.words) if word in set(ws.tolist())}
    assert 0 < len(holders) < index.size  # the case under test happens
    query = dataclasses.replace(place2, vector=index.inverted.vectorize(np.array([word], np.int32)))
    result = localizer.localize_view(index, query, ())
    assert {m.row for m in result.matches} == holders
    assert all(m.similarity > 0 for m in result.matches)


def test_an_image_with_exactly_min_inliers_passes(index: MapIndex, place2: ranking.QueryFeatures) -> None:
    """``min_inliers`` is the least an image needs, as in ``decide`` (12 inliers pass 12)."""
    loose = localizer.localize_view(
        index, place2, ("homography",), LocalizerConfig(min_inliers=1, early_exit_inliers=0)
    )
    weakest = min(m.inliers for m in loose.matches if m.tag == "place-2")
    strict = localizer.localize_view(
        index, place2, ("homography",), LocalizerConfig(min_inliers=weakest, early_exit_inliers=0)
    )
    assert weakest in [m.inliers for m in strict.matches]
    assert strict.tests["homography"]["kept"] == sum(1 for m in loose.matches if m.inliers >= weakest)


def test_place_scores_are_each_places_best_image(index: MapIndex, place2: ranking.QueryFeatures) -> None:
    """The candidates and the sequence test read a place's best image, not a sum that
    would favour a place with many weak look-alike images."""
    config = LocalizerConfig(min_inliers=1, early_exit_inliers=0)
    verified = localizer.localize_view(index, place2, ("homography",), config)
    assert any(sum(m.tag == t for m in verified.matches) > 1 for t in verified.place_scores)
    for tag, score in verified.place_scores.items():
        assert score == max(m.inliers for m in verified.matches if m.tag == tag)
    ranked = localizer.localize_view(index, place2, ())
    for tag, score in ranked.place_scores.items():
        assert score == pytest.approx(max(m.similarity for m in ranked.matches if m.tag == tag))


def test_majority_vote_counts_the_top_vote_top_and_breaks_ties_by_similarity(
    index: MapIndex, place2: ranking.QueryFeatures
) -> None:
    """Ranking only (the thesis's baseline), on relabelled copies of the map."""
    order = [int(r) for r in np.argsort(-index.inverted.score(place2.vector), kind="stable")]
    # X holds the three best images, Y the other nine: X has 3 of the top 5.
    three_best = _relabelled(index, {r: "X" for r in order[:3]}, "Y")
    assert localizer.localize_view(three_best, place2, ()).tag == "X"
    # The top 4 read A, B, B, A: two each, and B's images are the more similar
    # (the 2nd and 3rd best against the 1st and 4th, by the scores).
    scores = index.inverted.score(place2.vector)
    assert scores[order[1]] + scores[order[2]] > scores[order[0]] + scores[order[3]]
    tied = _relabelled(index, {order[0]: "A", order[1]: "B", order[2]: "B", order[3]: "A"}, "C")
    assert localizer.localize_view(tied, place2, (), LocalizerConfig(vote_top=4)).tag == "B"


def test_the_graph_test_without_homography_answers_the_vote_winner(
    index: MapIndex, place2: ranking.QueryFeatures
) -> None:
    """With no verified image there is no "best verified image": ``best_image`` answers
    the vote winner (here Y's many images against X's single best-ranked one)."""
    order = [int(r) for r in np.argsort(-index.inverted.score(place2.vector), kind="stable")]
    one_best = _relabelled(index, {order[0]: "X"}, "Y")
    result = localizer.localize_view(one_best, place2, ("graph",), LocalizerConfig(graph_winner="best_image"))
    assert "X" in result.tests["graph"]["kept_tags"]  # the best image survived the vote
    assert result.tag == result.tests["graph"]["winner"] == "Y"


def test_the_graph_test_keeps_the_winner_whatever_its_share(index: MapIndex, place2: ranking.QueryFeatures) -> None:
    """A ``graph_min_share`` no place reaches must not reject every place (and then fail)."""
    result = localizer.localize_view(index, place2, ("graph",), LocalizerConfig(graph_min_share=0.99))
    assert result.tag == "place-2"
    assert result.tests["graph"]["kept_tags"] == ["place-2"]
    assert result.evidence.vote_share == pytest.approx(1.0)


def test_the_graph_test_keeps_a_place_at_exactly_the_minimum_share() -> None:
    """``graph_min_share`` or more keeps a place: B holds 1 of 10 votes, exactly the
    default 0.1 (1/10 rounds to the same double), and a hair less is rejected."""
    rows_by_tag = types.SimpleNamespace(tags=["A", "A", "B"])
    config = LocalizerConfig()
    assert config.graph_min_share == 0.1
    for b_votes, kept, kept_rows in ((1.0, ["A", "B"], [0, 1, 2]), (0.999, ["A"], [0, 1])):
        report: dict[str, dict] = {}
        supported, rows = graph_test.graph_test(rows_by_tag, {"A": 9.0, "B": b_votes}, [0, 1, 2], config, None, report)
        assert report["graph"]["kept_tags"] == kept == sorted(supported)
        assert rows == kept_rows


def test_early_exit_at_exactly_its_threshold(index: MapIndex, place2: ranking.QueryFeatures) -> None:
    """``early_exit_inliers`` or more ends the test (docs/decisions/0018-early-exit.md's "40 or more")."""
    top2 = [int(r) for r in np.argsort(-index.inverted.score(place2.vector), kind="stable")[:2]]
    full = localizer.localize_view(index, place2, ("homography",), VERIFY_ALL)
    strongest = max(m.inliers for m in full.matches if m.row in top2)
    early = localizer.localize_view(
        index, place2, ("homography",), LocalizerConfig(early_exit_top=2, early_exit_inliers=strongest)
    )
    assert early.tests["homography"]["early_exit"] is True
    assert early.tests["homography"]["checked"] == 2


def test_no_early_exit_when_the_first_batch_is_everything_verified(
    index: MapIndex, place2: ranking.QueryFeatures
) -> None:
    """With ``verify_top_n`` no more than ``early_exit_top`` nothing is left to skip: it is
    not an early exit, and query expansion still runs (``verify_top_n=2``, say)."""
    config = LocalizerConfig(verify_top_n=2, early_exit_top=2, early_exit_inliers=1)
    result = localizer.localize_view(index, place2, TESTS_FULL, config, chain)
    assert result.tests["homography"]["early_exit"] is False
    assert "skipped" not in result.tests["query_expansion"]


def test_fit_with_reliability_leaves_each_sample_out_of_its_own_reliability() -> None:
    """By hand: tag A has 9 right of 12, B 3 of 12, overall 0.5, prior 5 pseudo-answers.
    Left out, a right A sample reads (8 + 2.5) / 16 and a wrong one (9 + 2.5) / 16 (B:
    4.5 / 16 and 5.5 / 16); without leaving out, the feature would carry the label."""
    rng = np.random.default_rng(11)
    samples = []
    for tag, n_right in (("A", 9), ("B", 3)):
        for i in range(12):
            evidence = confidence.Evidence(best_inliers=float(rng.integers(12, 80)), vote_share=float(rng.random()))
            samples.append((evidence, tag, i < n_right))
    model = fit_with_reliability(samples)
    expected = np.array([10.5] * 9 + [11.5] * 3 + [4.5] * 3 + [5.5] * 9) / 16
    assert model["mean"][7] == pytest.approx(expected.mean(), rel=1e-12)
    assert model["scale"][7] == pytest.approx(expected.std(), rel=1e-12)
    assert model["place_reliability"] == {"A": round(11.5 / 17, 4), "B": round(5.5 / 17, 4)}


# --- self-calibration: what a sample hides ------------------------------------------------


def test_neighbourhood_hides_walk_neighbours_within_the_frames(index: MapIndex) -> None:
    walked = dataclasses.replace(index, walks=["w"] * index.size, orders=list(range(index.size)))
    assert neighbourhood(walked, 5, 0) == {5}
    assert neighbourhood(walked, 5, 1) == {4, 5, 6}
    assert neighbourhood(walked, 5, 2) == {3, 4, 5, 6, 7}
    assert neighbourhood(walked, 5, None) == set(range(index.size))


def test_self_calibration_unseen_share_hides_whole_walks(index: MapIndex) -> None:
    """Each place filmed by its own walk: when every sample hides its walk (``unseen_share``
    1) the place is gone and no answer is right; when none does (0), some are."""
    walked = dataclasses.replace(
        index, walks=[f"walk-{t}" for t in index.tags], orders=[r % VIEWS_PER_PLACE for r in range(index.size)]
    )

    def right(share: float) -> int:
        sampling = CalibrationSampling(samples=4, sequences=0, unseen_share=share, walk_probes=0)
        return self_calibrate(walked, chain, sampling=sampling)["right"]["verified"]

    assert right(1.0) == 0
    assert right(0.0) > 0


def test_a_photo_sharing_no_word_with_the_map_answers_nothing(index: MapIndex, place2: ranking.QueryFeatures) -> None:
    """A blank photo (no keypoints, an empty vector): no candidate, so no answer, and each
    test says why it did not run instead of failing on an empty vote."""
    blank = dataclasses.replace(place2, vector=bow.SparseVector.empty())
    for tests in (("query_expansion", "graph"), TESTS_FULL):
        result = localizer.localize_view(index, blank, tests, VERIFY_ALL, chain)
        assert result.tag is None and result.matches == [] and result.place_scores == {}
        assert result.tests["query_expansion"]["skipped"] == "no verified image to expand from"
        assert result.tests["graph"] == {"skipped": "no verified image to vote"}


def test_average_expansion_adds_at_most_expansion_extra(index: MapIndex, place2: ranking.QueryFeatures) -> None:
    """A query of one word ranks only the few images holding it; the expanded query (the
    mean with those images) reaches others, of which ``expansion_extra`` join, no more."""
    word = _rarest_word(index)
    query = dataclasses.replace(place2, vector=index.inverted.vectorize(np.array([word], np.int32)))
    unlimited = localizer.localize_view(
        index, query, ("query_expansion",), LocalizerConfig(top_k=6, expansion_extra=10)
    )
    assert unlimited.tests["query_expansion"]["added"] >= 2  # the case under test happens
    capped = localizer.localize_view(index, query, ("query_expansion",), LocalizerConfig(top_k=6, expansion_extra=1))
    assert capped.tests["query_expansion"]["added"] == 1
    assert len(capped.matches) == len(unlimited.matches) - unlimited.tests["query_expansion"]["added"] + 1


def test_verified_images_with_equal_inliers_go_by_similarity(index: MapIndex, unrelated: ranking.QueryFeatures) -> None:
    """The first verified image names the place: of equal inliers, the more similar wins."""
    result = localizer.localize_view(
        index, unrelated, ("homography",), LocalizerConfig(min_inliers=1, early_exit_inliers=0)
    )
    keys = [(m.inliers, m.similarity) for m in result.matches]
    assert len({n for n, _ in keys}) < len(keys)  # ties happen
    assert keys == sorted(keys, key=lambda k: (-k[0], -k[1]))


def test_self_calibration_draws_sequences_from_a_walk_of_eleven_frames(index: MapIndex) -> None:
    """A sequence is a frame and the frames 5 and 10 before it: 11 frames are enough."""
    walked = dataclasses.replace(index, walks=["long"] * 11 + ["short"], orders=list(range(11)) + [0])
    sampling = CalibrationSampling(samples=0, sequences=2, walk_probes=0)
    assert self_calibrate(walked, chain, sampling=sampling)["answered"]["verified"] == 2
