"""map_index: building, and the blob round trip with features handed back per image."""

from __future__ import annotations

import dataclasses
import io
import json

import numpy as np
import pytest

from app.vision import features, localizer, verify, vocabulary
from app.vision.fabmap import FabMapConfig
from app.vision.map_index import FORMAT_VERSION, ImageEntry, MapIndex, quantization_distances
from tests.utils import scenes
from tests.utils.codes import older_int8_codes
from tests.vision.test_localizer import SIZE, _query_features, chain, query_of, small_map


@pytest.fixture(scope="module")
def built():
    return small_map()


@pytest.fixture(scope="module")
def projected():
    """A tiny map with a real (PCA) projection: 2 places x 2 views, few keypoints."""
    config = features.FeatureConfig(max_keypoints=150)
    entries, feats = [], {}
    for place in range(2):
        texture = scenes.place_texture(600 + place, SIZE)
        for v in range(2):
            f = features.extract(scenes.view(texture, 6000 + 10 * place + v)[0], config)
            image_id = 7 + 2 * place + v
            feats[image_id] = f
            entries.append(ImageEntry(image_id, f"room-{place}", f.keypoints, f.descriptors, walk=f"w{place}", order=v))
    stages: list[tuple[str, float]] = []
    index = MapIndex.build(
        entries,
        vocabulary.VocabularyConfig(size=16, iterations=3),
        match_dims=32,
        progress=lambda s, f: stages.append((s, f)),
        extra_config={"note": "tiny"},
    )
    return index, feats, stages


def _images(feats: dict[int, features.Features]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {image_id: features.from_blobs(*features.to_blobs(f)) for image_id, f in feats.items()}


def _round_trip(index: MapIndex, feats) -> MapIndex:
    centroids = MapIndex.centroids_from_bytes(index.centroids_bytes())
    return MapIndex.from_bytes(index.to_bytes(), centroids, _images(feats))


def _assert_same(a: MapIndex, b: MapIndex) -> None:
    assert np.array_equal(a.image_ids, b.image_ids) and b.image_ids.dtype == np.int64
    assert a.tags == b.tags and a.walks == b.walks and a.orders == b.orders
    assert a.config == b.config and a.calibration == b.calibration
    assert np.array_equal(a.centroids, b.centroids)
    assert all(np.array_equal(x, y) and y.dtype == np.int32 for x, y in zip(a.words, b.words, strict=True))
    assert all(np.array_equal(x, y) for x, y in zip(a.keypoints, b.keypoints, strict=True))
    assert all(np.array_equal(x, y) for x, y in zip(a.descriptors, b.descriptors, strict=True))
    assert np.array_equal(a.projection.basis, b.projection.basis)
    assert np.array_equal(a.inverted.idf, b.inverted.idf)
    rng = np.random.default_rng(0)
    for _ in range(5):
        words = rng.integers(0, a.inverted.vocabulary_size, 80)
        assert np.array_equal(
            a.inverted.score(a.inverted.vectorize(words)), b.inverted.score(b.inverted.vectorize(words))
        )
    for row in range(a.size):
        assert np.array_equal(
            a.inverted.score(a.inverted.image_vector(row)), b.inverted.score(b.inverted.image_vector(row))
        )


def test_build_records_its_recipe(projected):
    index, feats, stages = projected
    assert index.size == 4 and index.tags == ["room-0", "room-0", "room-1", "room-1"]
    assert index.walks == ["w0", "w0", "w1", "w1"] and index.orders == [0, 1, 0, 1]
    assert index.row_of() == {7: 0, 8: 1, 9: 2, 10: 3}
    n_descriptors = sum(len(f) for f in feats.values())
    assert index.config == {
        "format_version": FORMAT_VERSION,
        "vocabulary": vocabulary.VocabularyConfig(size=16, iterations=3).to_dict(),
        "bow": {"sqrt_tf": True},
        "n_images": 4,
        "n_descriptors": n_descriptors,
        "vocabulary_size": 16,
        "match_dims": 32,
        "fabmap": {
            **FabMapConfig().to_dict(),
            "places": "image",
            "tree_total_mi": round(index.fabmap.tree.total_mi, 6),
        },
        "quantization": {
            "train_mean_distance": index.config["quantization"]["train_mean_distance"],
            "n_descriptors": n_descriptors,
        },
        "note": "tiny",
    }
    assert 0 < index.config["quantization"]["train_mean_distance"] < 2
    # FAB-MAP: one place per image, labelled with its tag.
    assert index.fabmap_tags == index.tags and index.fabmap_places == "image"
    assert index.fabmap.place_members.tolist() == [1, 1, 1, 1] and index.fabmap.n_words == 16
    assert index.centroids.shape == (16, 128)
    assert all(d.shape == (len(f), 32) for d, f in zip(index.descriptors, feats.values()))
    # Words are the nearest centroid of each RootSIFT descriptor, by brute force.
    for words, f in zip(index.words, feats.values()):
        rs = features.root_sift(f.descriptors)
        d2 = ((rs[:, None, :] - index.centroids[None, :, :]) ** 2).sum(axis=2)
        nearest = d2.argmin(axis=1)
        sorted_d2 = np.sort(d2, axis=1)
        clear = sorted_d2[:, 1] - sorted_d2[:, 0] > 1e-5
        assert np.array_equal(words[clear], nearest[clear])
    assert {s for s, _ in stages} == {"kmeans", "assign", "index"}
    assert stages[-1] == ("index", 1.0)
    assert all(0.0 <= f <= 1.0 for _, f in stages)


def test_match_codes_are_the_packed_projection_of_rootsift_held_as_float32(projected):
    index, feats, _ = projected
    for codes, f in zip(index.descriptors, feats.values(), strict=True):
        expected = verify.pack_codes(index.projection.apply(features.root_sift(f.descriptors)))
        assert codes.dtype == np.float32 and np.array_equal(codes, expected.astype(np.float32))
        assert np.array_equal(verify.pack_codes(codes), expected)
        assert np.array_equal(verify.unpack_codes(codes), verify.unpack_codes(expected))


def _with_arrays(blob: bytes, **replaced: np.ndarray) -> bytes:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(replaced)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def test_a_stored_blob_loads_without_the_images_features(projected):
    index, feats, _ = projected
    blob = index.to_bytes()
    assert MapIndex.carries_matching(blob)
    centroids = MapIndex.centroids_from_bytes(index.centroids_bytes())
    from_blob = MapIndex.from_bytes(blob, centroids)
    _assert_same(index, from_blob)
    # The same arrays as recomputing them from the features.
    _assert_same(from_blob, _round_trip(index, feats))
    assert all(d.dtype == np.float32 for d in from_blob.descriptors)
    assert all(k.dtype == np.float32 for k in from_blob.keypoints)
    # Stored as float16 codes; saving the loaded index writes the very same codes.
    with (
        np.load(io.BytesIO(blob), allow_pickle=False) as z,
        np.load(io.BytesIO(from_blob.to_bytes()), allow_pickle=False) as again,
    ):
        assert z["match_codes"].dtype == np.float16
        assert again["match_codes"].dtype == np.float16
        assert np.array_equal(z["match_codes"], again["match_codes"])


def test_a_blob_with_older_int8_codes_still_loads(projected):
    index, _, _ = projected
    blob = index.to_bytes()
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        codes = older_int8_codes(z["match_codes"])
    older = MapIndex.from_bytes(
        _with_arrays(blob, match_codes=codes), MapIndex.centroids_from_bytes(index.centroids_bytes())
    )
    assert all(d.dtype == np.float32 for d in older.descriptors)
    assert np.array_equal(np.concatenate(older.descriptors), codes.astype(np.float32))
    assert [d.shape for d in older.descriptors] == [d.shape for d in index.descriptors]
    for mine, theirs in zip(index.descriptors, older.descriptors, strict=True):
        cosines = np.einsum("ij,ij->i", verify.unpack_codes(mine), verify.unpack_codes(theirs))
        assert cosines.size == 0 or cosines.min() > 1 - 1e-3


def test_a_format_1_blob_needs_the_features(projected):
    index, feats, _ = projected
    old = MapIndex.without_matching(index.to_bytes())
    assert not MapIndex.carries_matching(old)
    with pytest.raises(ValueError, match="format 1"):
        MapIndex.from_bytes(old, index.centroids)
    _assert_same(index, MapIndex.from_bytes(old, index.centroids, _images(feats)))


def test_stored_blob_with_a_deleted_image(projected):
    index, _, _ = projected
    blob, gone = index.to_bytes(), int(index.image_ids[1])
    present = [int(i) for i in index.image_ids if int(i) != gone]
    with pytest.raises(ValueError, match=f"image {gone} of the index no longer exists"):
        MapIndex.from_bytes(blob, index.centroids, present=present)
    dropped = MapIndex.from_bytes(blob, index.centroids, present=present, drop_missing=True)
    expected, _ = index.updated([], [gone])
    _assert_same(expected, dropped)


@pytest.mark.parametrize("damage", ["codes_dtype", "codes_rows", "codes_dims", "keypoints_rows", "lengths"])
def test_stored_blob_with_damaged_matching_arrays_raises(projected, damage):
    index, _, _ = projected
    blob = index.to_bytes()
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        codes, keypoints, lengths = z["match_codes"], z["keypoints"], z["word_lengths"]
    replaced = {
        "codes_dtype": {"match_codes": codes.astype(np.float32)},
        "codes_rows": {"match_codes": codes[:-1]},
        "codes_dims": {"match_codes": codes[:, :-1]},
        "keypoints_rows": {"keypoints": keypoints[1:]},
        "lengths": {"word_lengths": lengths + 1},
    }[damage]
    with pytest.raises(ValueError):
        MapIndex.from_bytes(_with_arrays(blob, **replaced), index.centroids)


def test_round_trip_gives_identical_scores_and_tags(built):
    index, feats = built
    index.calibration = {"verified": {"weights": [1.0] * 7}}  # carried through the blob
    try:
        again = _round_trip(index, feats)
        _assert_same(index, again)
    finally:
        index.calibration = {}


def test_round_trip_localizes_identically(built):
    index, feats = built
    again = _round_trip(index, feats)
    raw = _query_features("place-2")
    a = localizer.localize_view(index, query_of(index, raw), adjacent=chain)
    b = localizer.localize_view(again, query_of(again, raw), adjacent=chain)
    assert a.tag == b.tag == "place-2"
    assert [(m.row, m.tag, m.similarity, m.inliers) for m in a.matches] == [
        (m.row, m.tag, m.similarity, m.inliers) for m in b.matches
    ]


def test_round_trip_with_a_real_projection(projected):
    index, feats, _ = projected
    again = _round_trip(index, feats)
    _assert_same(index, again)
    assert again.projection.dims == 32


def test_round_trip_keeps_the_fabmap_model(projected):
    index, feats, _ = projected
    loaded = _round_trip(index, feats)
    assert loaded.fabmap_tags == index.fabmap_tags
    for words in index.words:
        np.testing.assert_array_equal(loaded.fabmap.posterior(words), index.fabmap.posterior(words))


def test_an_index_built_without_fabmap_has_none_and_round_trips(projected):
    index, feats, _ = projected
    index.fabmap, index.fabmap_tags = None, []
    loaded = _round_trip(index, feats)
    assert loaded.fabmap is None and loaded.fabmap_tags == []


def test_from_bytes_with_a_missing_image_raises(built):
    index, feats = built
    images = _images(feats)
    del images[int(index.image_ids[5])]
    with pytest.raises(ValueError, match="no stored features"):
        MapIndex.from_bytes(index.to_bytes(), index.centroids, images)


def test_from_bytes_with_mismatched_keypoint_count_raises(built):
    index, feats = built
    images = _images(feats)
    image_id = int(index.image_ids[3])
    kp, desc = images[image_id]
    images[image_id] = (kp[:-1], desc[:-1])
    with pytest.raises(ValueError, match="keypoints but"):
        MapIndex.from_bytes(index.to_bytes(), index.centroids, images)


def test_from_bytes_with_the_wrong_vocabulary_raises(built):
    index, feats = built
    with pytest.raises(ValueError, match="vocabulary"):
        MapIndex.from_bytes(index.to_bytes(), index.centroids[:-1], _images(feats))


@pytest.mark.parametrize("kind", ["empty", "random", "truncated", "text"])
def test_garbage_blob_raises_value_error(built, kind):
    index, feats = built
    blob = index.to_bytes()
    garbage = {
        "empty": b"",
        "random": np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes(),
        "truncated": blob[: len(blob) // 2],
        "text": b"not an index at all",
    }[kind]
    with pytest.raises(ValueError):
        MapIndex.from_bytes(garbage, index.centroids, _images(feats))


def _with_meta(blob: bytes, meta: dict) -> bytes:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def test_blob_with_a_missing_array_raises_value_error(built):
    index, feats = built
    with np.load(io.BytesIO(index.to_bytes()), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "inverted"}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with pytest.raises(ValueError):
        MapIndex.from_bytes(buffer.getvalue(), index.centroids, _images(feats))


def test_blob_with_incomplete_meta_raises_value_error(built):
    index, feats = built
    with pytest.raises(ValueError):
        MapIndex.from_bytes(_with_meta(index.to_bytes(), {"tags": index.tags}), index.centroids, _images(feats))


def test_centroids_bytes_round_trip(built):
    index, _ = built
    blob = index.centroids_bytes()
    assert len(blob) == index.centroids.shape[0] * 128 * 4
    again = MapIndex.centroids_from_bytes(blob)
    assert np.array_equal(again, index.centroids) and again.flags["WRITEABLE"]


def test_quantization_distances_by_brute_force() -> None:
    """The retrain advice compares mean quantization distances: word 0 is a word like any
    other, only ``-1`` (no word) is NaN."""
    rng = np.random.default_rng(14)
    descriptors = rng.normal(size=(6, 128)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    centroids = rng.normal(size=(3, 128)).astype(np.float32)
    words = np.array([0, 2, -1, 0, 1, 0], np.int32)
    got = quantization_distances(descriptors, centroids, words)
    assert got.dtype == np.float32 and got.shape == (6,)
    assert np.isnan(got[2]) and np.isfinite(np.delete(got, 2)).all()
    for i in (0, 1, 3, 4, 5):
        expected = np.sqrt(((descriptors[i].astype(np.float64) - centroids[words[i]]) ** 2).sum())
        assert got[i] == pytest.approx(expected, rel=1e-5)


def test_on_grid_of_an_index_without_the_record_needs_most_images_on_the_grid(projected: tuple) -> None:
    """An index trained before ``config["on_grid"]`` was recorded is on the grid when most
    of its images are: exactly half is not most (training's own rule is a strict
    majority), and a recorded value wins over the count."""
    index, _, _ = projected
    base = {k: v for k, v in index.config.items() if k != "on_grid"}
    assert index.size == 4
    on = {n: dataclasses.replace(index, config={**base, "grid_images": n}).on_grid for n in range(5)}
    assert on == {0: False, 1: False, 2: False, 3: True, 4: True}
    assert dataclasses.replace(index, config={**base, "grid_images": 4, "on_grid": False}).on_grid is False
    assert dataclasses.replace(index, config={**base, "grid_images": 0, "on_grid": True}).on_grid is True


def test_stored_blob_with_more_word_lengths_than_images_raises(projected: tuple) -> None:
    """A ``word_lengths`` array one entry longer than ``image_ids`` (the words still summing
    up) would shift every image's words, keypoints and codes: refuse it."""
    index, _, _ = projected
    blob = index.to_bytes()
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        lengths = z["word_lengths"]
    damaged = _with_arrays(blob, word_lengths=np.append(lengths, 0))
    with pytest.raises(ValueError, match="word lengths"):
        MapIndex.from_bytes(damaged, index.centroids)
