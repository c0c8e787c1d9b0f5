"""MapIndex.updated: the incremental index must equal, score for score, an index rebuilt
from scratch on the same vocabulary (brute force), for additions, deletions and both."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from app.vision import features, localizer, ranking, vocabulary
from app.vision.map_index import ImageEntry, MapIndex
from tests.utils import scenes

SIZE = (480, 360)
FEATURES = features.FeatureConfig(max_keypoints=300)


@functools.cache
def _entry(place: int, view: int) -> ImageEntry:
    f = features.extract(scenes.view(scenes.place_texture(900 + place, SIZE), 7000 + 10 * place + view)[0], FEATURES)
    return ImageEntry(
        1000 + 10 * place + view, f"place-{place}", f.keypoints, f.descriptors, walk=f"walk-{place}", order=view
    )


def _entries(places: range, views: range) -> list[ImageEntry]:
    return [_entry(p, v) for p in places for v in views]


@pytest.fixture(scope="module", params=["image", "tag"])
def base(request) -> MapIndex:
    """Places 0-2, two views each; vocabulary and tree learned here only; FAB-MAP
    places per image (the default) and per tag."""
    index = MapIndex.build(
        _entries(range(3), range(2)),
        vocabulary.VocabularyConfig(size=48, iterations=4),
        match_dims=128,
        fabmap_places=request.param,
    )
    index.calibration = {"verified": {"place_reliability": {"place-0": 0.9}}, "samples": 12}
    return index


def _queries() -> list[features.Features]:
    return [features.extract(scenes.view(scenes.place_texture(900 + p, SIZE), 8800 + p)[0], FEATURES) for p in range(4)]


def _assert_equivalent(incremental: MapIndex, reference: MapIndex) -> None:
    """Same images (by id) with the same tags, words, descriptors; the same cosine
    scores for every query and stored image; the same FAB-MAP posterior per tag."""
    assert sorted(incremental.image_ids.tolist()) == sorted(reference.image_ids.tolist())
    row_ref = reference.row_of()
    perm = np.array([row_ref[int(i)] for i in incremental.image_ids])
    for r, ref_row in enumerate(perm):
        assert incremental.tags[r] == reference.tags[ref_row]
        assert (incremental.walks[r], incremental.orders[r]) == (reference.walks[ref_row], reference.orders[ref_row])
        assert np.array_equal(incremental.words[r], reference.words[ref_row])
        assert np.array_equal(incremental.descriptors[r], reference.descriptors[ref_row])
        assert np.array_equal(incremental.keypoints[r], reference.keypoints[ref_row])
    np.testing.assert_allclose(incremental.inverted.idf, reference.inverted.idf, rtol=1e-6)
    word_lists = [ranking.encode(incremental, q.keypoints, q.descriptors).words for q in _queries()]
    word_lists += [w for w in reference.words]
    for words in word_lists:
        got = incremental.inverted.score(incremental.inverted.vectorize(words))
        want = reference.inverted.score(reference.inverted.vectorize(words))
        np.testing.assert_allclose(got, want[perm], rtol=1e-5, atol=1e-6)
    assert sorted(incremental.fabmap_tags) == sorted(reference.fabmap_tags)
    assert incremental.fabmap_places == reference.fabmap_places
    if incremental.fabmap_places == "image":  # place p is row p
        order = [*perm.tolist(), len(reference.fabmap_tags)]
    else:
        place_ref = {t: p for p, t in enumerate(reference.fabmap_tags)}
        order = [place_ref[t] for t in incremental.fabmap_tags] + [len(reference.fabmap_tags)]
    np.testing.assert_allclose(incremental.fabmap.tree.marginal, reference.fabmap.tree.marginal, rtol=1e-12)
    np.testing.assert_array_equal(incremental.fabmap.tree.parent, reference.fabmap.tree.parent)
    for words in word_lists:
        np.testing.assert_allclose(
            incremental.fabmap.posterior(words), reference.fabmap.posterior(words)[order], rtol=1e-5, atol=1e-9
        )
    # Localization answers the same: rank, verification and vote on identical arrays.
    for q in _queries():
        a = localizer.localize_view(incremental, ranking.encode(incremental, q.keypoints, q.descriptors))
        b = localizer.localize_view(reference, ranking.encode(reference, q.keypoints, q.descriptors))
        assert a.tag == b.tag and a.place_scores == pytest.approx(b.place_scores)


def test_adding_a_new_place_equals_a_rebuild_on_the_same_vocabulary(base):
    added = _entries(range(3), range(2, 3)) + _entries(range(3, 4), range(3))
    incremental, stats = base.updated(added)
    reference = base.rebuilt_on_vocabulary(_entries(range(3), range(2)) + added)
    _assert_equivalent(incremental, reference)
    assert stats.added_ids == [e.image_id for e in added] and stats.removed_ids == []
    assert stats.new_tags == ["place-3"] and set(stats.affected_tags) == {"place-0", "place-1", "place-2", "place-3"}
    assert stats.added_descriptors == sum(e.descriptors.shape[0] for e in added)
    assert 0 < stats.added_mean_distance < 2
    # Same vocabulary, projection and tree; calibration kept; base untouched.
    assert incremental.centroids is base.centroids and incremental.projection is base.projection
    assert incremental.calibration == base.calibration and incremental.calibration is not base.calibration
    assert incremental.config["vocabulary_size"] == base.config["vocabulary_size"]
    assert incremental.config["n_images"] == 6 + len(added) and base.size == 6
    assert base.fabmap.n_places == (6 if base.fabmap_places == "image" else 3)
    # The new place is found by the incremental index.
    q = _queries()[3]
    assert (
        localizer.localize_view(incremental, ranking.encode(incremental, q.keypoints, q.descriptors)).tag == "place-3"
    )


def test_removing_images_and_a_whole_place_equals_a_rebuild(base):
    removed = [_entry(0, 1).image_id, _entry(2, 0).image_id, _entry(2, 1).image_id]
    incremental, stats = base.updated([], removed + [424242])  # an id not in the index is ignored
    assert stats.removed_ids == sorted(removed) and stats.added_mean_distance is None
    assert "place-2" not in incremental.tags and "place-2" not in incremental.fabmap_tags
    reference = base.rebuilt_on_vocabulary([_entry(0, 0), _entry(1, 0), _entry(1, 1)])
    _assert_equivalent(incremental, reference)


def test_chained_updates_with_adds_and_removes_equal_a_rebuild(base):
    step1, _ = base.updated(_entries(range(3, 4), range(2)), [_entry(1, 0).image_id])
    step2, stats = step1.updated([_entry(1, 2), _entry(3, 2)], [_entry(3, 0).image_id])
    final = [
        _entry(0, 0),
        _entry(0, 1),
        _entry(1, 1),
        _entry(2, 0),
        _entry(2, 1),
        _entry(3, 1),
        _entry(1, 2),
        _entry(3, 2),
    ]
    _assert_equivalent(step2, base.rebuilt_on_vocabulary(final))
    assert stats.new_tags == []  # place-3 came in step 1


def test_without_marginal_refresh_the_tree_is_kept(base):
    incremental, _ = base.updated(_entries(range(3, 4), range(2)), refresh_marginals=False)
    np.testing.assert_array_equal(incremental.fabmap.tree.marginal, base.fabmap.tree.marginal)
    _assert_equivalent(
        incremental,
        base.rebuilt_on_vocabulary(
            _entries(range(3), range(2)) + _entries(range(3, 4), range(2)), refresh_marginals=False
        ),
    )
    assert incremental.config["fabmap"]["marginals"] == "kept"


def test_an_image_already_in_the_index_is_refused(base):
    with pytest.raises(ValueError, match="already in the index"):
        base.updated([_entry(0, 0)])


def test_from_bytes_drops_missing_images_like_an_update(base):
    images = {e.image_id: (e.keypoints, e.descriptors) for e in _entries(range(3), range(2))}
    centroids = MapIndex.centroids_from_bytes(base.centroids_bytes())
    gone = _entry(1, 1).image_id
    del images[gone]
    with pytest.raises(ValueError, match="no stored features"):
        MapIndex.from_bytes(base.to_bytes(), centroids, images)
    loaded = MapIndex.from_bytes(base.to_bytes(), centroids, images, drop_missing=True)
    assert gone not in loaded.image_ids.tolist()
    assert MapIndex.stored_image_ids(base.to_bytes()).tolist() == base.image_ids.tolist()
    expected, _ = base.updated([], [gone])
    _assert_equivalent(loaded, expected)


def test_build_records_the_training_quantization_distance(base):
    q = base.config["quantization"]
    assert 0 < q["train_mean_distance"] < 2 and q["n_descriptors"] == base.config["n_descriptors"]
