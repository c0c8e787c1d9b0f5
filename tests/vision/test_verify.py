"""verify: ratio-test matching against brute force, homographies against known warps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.vision import features, verify
from tests.utils import scenes
from tests.utils.codes import older_int8_codes


def _unit(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _brute_ratio(query: np.ndarray, reference: np.ndarray, ratio: float) -> tuple[set, set]:
    """(certain matches, borderline query rows) by squared Euclidean distance in float64."""
    if reference.shape[0] < 2 or query.shape[0] == 0:
        return set(), set()
    q, r = query.astype(np.float64), reference.astype(np.float64)
    d2 = ((q[:, None, :] - r[None, :, :]) ** 2).sum(axis=2)
    order = np.argsort(d2, axis=1)
    d1 = d2[np.arange(len(q)), order[:, 0]]
    dn = d2[np.arange(len(q)), order[:, 1]]
    margin = d1 - ratio * ratio * dn
    matches = {(i, int(order[i, 0])) for i in range(len(q)) if margin[i] < -1e-4}
    borderline = {i for i in range(len(q)) if abs(margin[i]) <= 1e-4}
    return matches, borderline


@pytest.mark.parametrize("ratio", [0.85, 0.95])
@pytest.mark.parametrize("d", [8, 64])
def test_batch_ratio_matches_equals_brute_force(d, ratio):
    rng = np.random.default_rng(d)
    query = _unit(rng, 80, d)
    # Some references are noisy copies of query rows, so both matches and rejections occur.
    references = []
    for m in (0, 1, 2, 5, 40, 120):
        ref = _unit(rng, m, d)
        if m >= 5:
            picks = rng.choice(80, m // 2, replace=False)
            noisy = query[picks] + rng.normal(0, 0.15, (m // 2, d)).astype(np.float32)
            ref[: m // 2] = noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
        references.append(ref)
    got = verify.batch_ratio_matches(query, references, ratio)
    assert len(got) == len(references)
    total = 0
    for ref, pairs in zip(references, got):
        assert pairs.dtype == np.int32 and pairs.ndim == 2 and pairs.shape[1] == 2
        expected, borderline = _brute_ratio(query, ref, ratio)
        found = {(int(a), int(b)) for a, b in pairs if int(a) not in borderline}
        assert found == expected
        assert len(pairs[:, 0]) == len(set(pairs[:, 0].tolist()))  # one match per query row
        total += len(expected)
        # Matching alone equals matching in the batch.
        alone = verify.ratio_matches(query, ref, ratio)
        assert np.array_equal(alone, pairs)
    assert total > 20


def test_references_with_fewer_than_two_descriptors_get_no_matches():
    rng = np.random.default_rng(1)
    query = _unit(rng, 10, 16)
    got = verify.batch_ratio_matches(query, [_unit(rng, 0, 16), query[:1].copy(), _unit(rng, 0, 16)])
    assert [p.shape for p in got] == [(0, 2)] * 3
    assert verify.batch_ratio_matches(query, []) == []


def test_empty_query_gives_empty_matches():
    rng = np.random.default_rng(2)
    got = verify.batch_ratio_matches(np.zeros((0, 16), np.float32), [_unit(rng, 5, 16), _unit(rng, 0, 16)])
    assert [p.shape for p in got] == [(0, 2), (0, 2)]
    assert all(p.dtype == np.int32 for p in got)


def test_exact_copy_matches_itself():
    rng = np.random.default_rng(3)
    ref = _unit(rng, 50, 32)
    pairs = verify.ratio_matches(ref, ref)
    assert pairs.shape == (50, 2)
    assert np.array_equal(pairs[:, 0], pairs[:, 1])


# --- geometry on synthetic views -------------------------------------------------


@pytest.fixture(scope="module")
def place():
    texture = scenes.place_texture(31)
    image, homography = scenes.view(texture, seed=310)
    return texture, features.extract(texture), features.extract(image), homography


def _match(query_feats, reference_feats, ratio=0.85):
    q = features.root_sift(query_feats.descriptors)
    r = features.root_sift(reference_feats.descriptors)
    pairs = verify.ratio_matches(q, r, ratio)
    return query_feats.keypoints[pairs[:, 0]], reference_feats.keypoints[pairs[:, 1]]


def _transfer(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(points.reshape(-1, 1, 2).astype(np.float64), h).reshape(-1, 2)


@pytest.mark.parametrize("method", sorted(verify.METHODS))
def test_homography_of_a_synthetic_view_recovers_the_true_warp(place, method):
    texture, texture_feats, view_feats, true_h = place
    query_points, reference_points = _match(view_feats, texture_feats)
    count, estimated = verify.homography_inliers(query_points, reference_points, verify.VerifyConfig(method=method))
    assert count >= 60
    assert estimated is not None and estimated.shape == (3, 3)
    height, width = texture.shape
    grid = np.stack(np.meshgrid(np.linspace(50, width - 50, 8), np.linspace(50, height - 50, 6)), -1).reshape(-1, 2)
    error = np.linalg.norm(_transfer(estimated, grid) - _transfer(true_h, grid), axis=1)
    assert error.max() < 3.0
    # The true homography agrees with the inlier count, too (within the threshold).
    residual = np.linalg.norm(_transfer(true_h, reference_points) - query_points, axis=1)
    assert int((residual < 4.0).sum()) >= 0.8 * count


def test_unrelated_texture_gives_few_inliers(place):
    _, texture_feats, _, _ = place
    other = features.extract(scenes.view(scenes.place_texture(32), seed=320)[0])
    count, _ = verify.homography_inliers(*_match(other, texture_feats))
    assert count < 15


def test_homography_needs_four_points():
    points = np.float32([[0, 0], [10, 0], [0, 10]])
    assert verify.homography_inliers(points, points) == (0, None)
    assert verify.homography_inliers(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)) == (0, None)


def test_homography_of_exact_hand_points():
    rng = np.random.default_rng(4)
    true_h = scenes.random_homography(5, (640, 480), 0.05)
    reference = rng.uniform(0, 640, (60, 2)).astype(np.float32)
    query = _transfer(true_h, reference).astype(np.float32)
    query[:15] = rng.uniform(0, 640, (15, 2))  # 15 gross outliers
    count, estimated = verify.homography_inliers(query, reference, verify.VerifyConfig(method="ransac"))
    assert count == 45
    np.testing.assert_allclose(_transfer(estimated, reference[15:]), query[15:], atol=0.05)


def test_verify_candidates_ranks_the_same_place_first(place):
    texture, texture_feats, view_feats, _ = place
    other_feats = features.extract(scenes.place_texture(33))
    projection = verify.MatchProjection.fit(
        features.root_sift(np.concatenate([texture_feats.descriptors, other_feats.descriptors])), dims=64
    )
    q = projection.apply(features.root_sift(view_feats.descriptors))
    candidates = [other_feats, texture_feats, other_feats]
    counts = verify.verify_candidates(
        view_feats.keypoints,
        q,
        [c.keypoints for c in candidates],
        [projection.apply(features.root_sift(c.descriptors)) for c in candidates],
    )
    assert counts.dtype == np.int32 and counts.shape == (3,)
    assert int(np.argmax(counts)) == 1
    assert counts[1] >= 40 and counts[0] < 15 and counts[2] < 15


@pytest.mark.parametrize("workers", [2, 3, 8])
def test_verify_candidates_on_threads_equals_one_candidate_at_a_time(place, workers):
    """Shared among threads, every candidate keeps its own count, in its own position."""
    texture, texture_feats, view_feats, _ = place
    others = [features.extract(scenes.place_texture(seed)) for seed in (33, 34, 35)]
    projection = verify.MatchProjection.fit(features.root_sift(texture_feats.descriptors), dims=64)
    q = projection.apply(features.root_sift(view_feats.descriptors))
    # The place at several positions, so a misplaced count would show.
    candidates = [others[0], texture_feats, others[1], others[2], texture_feats, others[0], texture_feats]
    keypoints = [c.keypoints for c in candidates]
    descriptors = [projection.apply(features.root_sift(c.descriptors)) for c in candidates]
    one_by_one = [
        int(verify.verify_candidates(view_feats.keypoints, q, [k], [d])[0]) for k, d in zip(keypoints, descriptors)
    ]
    threaded = verify.verify_candidates(
        view_feats.keypoints, q, keypoints, descriptors, verify.VerifyConfig(workers=workers)
    )
    assert threaded.dtype == np.int32 and threaded.tolist() == one_by_one
    assert [n >= 40 for n in one_by_one] == [c is texture_feats for c in candidates]
    assert verify.verify_candidates(view_feats.keypoints, q, [], [], verify.VerifyConfig(workers=workers)).shape == (0,)


def test_verify_config_needs_a_worker():
    with pytest.raises(ValueError, match="workers"):
        verify.VerifyConfig(workers=0)


def test_point_caps_match_only_the_first_keypoints(place):
    """A cap equals verifying the sliced arrays without one; caps beyond the sizes change nothing."""
    texture, texture_feats, view_feats, _ = place
    projection = verify.MatchProjection.fit(features.root_sift(texture_feats.descriptors), dims=64)
    q = projection.apply(features.root_sift(view_feats.descriptors))
    r = projection.apply(features.root_sift(texture_feats.descriptors))
    uncapped = verify.VerifyConfig(query_points=0, reference_points=0)
    n_query, n_reference = q.shape[0] // 2, r.shape[0] // 3
    capped = verify.verify_candidates(
        view_feats.keypoints,
        q,
        [texture_feats.keypoints],
        [r],
        verify.VerifyConfig(query_points=n_query, reference_points=n_reference),
    )
    sliced = verify.verify_candidates(
        view_feats.keypoints[:n_query], q[:n_query], [texture_feats.keypoints], [r[:n_reference]], uncapped
    )
    assert capped.tolist() == sliced.tolist() and 0 < capped[0]
    full = verify.verify_candidates(view_feats.keypoints, q, [texture_feats.keypoints], [r], uncapped)
    generous = verify.VerifyConfig(query_points=q.shape[0] + 1, reference_points=r.shape[0] + 1)
    assert (
        verify.verify_candidates(view_feats.keypoints, q, [texture_feats.keypoints], [r], generous).tolist()
        == full.tolist()
    )
    assert capped[0] < full[0]


def test_verify_candidates_with_no_candidates_or_empty_query():
    assert verify.verify_candidates(np.zeros((0, 2), np.float32), np.zeros((0, 64), np.float32), [], []).shape == (0,)
    rng = np.random.default_rng(6)
    counts = verify.verify_candidates(
        np.zeros((0, 2), np.float32),
        np.zeros((0, 64), np.float32),
        [rng.uniform(0, 100, (10, 2)).astype(np.float32)],
        [_unit(rng, 10, 64)],
    )
    assert counts.tolist() == [0]


# --- MatchProjection --------------------------------------------------------------


def test_projection_fit_apply_gives_unit_rows_with_dims_columns():
    rng = np.random.default_rng(7)
    x = np.abs(rng.normal(size=(500, 128))).astype(np.float32)
    x = np.sqrt(x / x.sum(axis=1, keepdims=True))
    projection = verify.MatchProjection.fit(x, dims=32)
    assert projection.dims == 32
    assert projection.mean.shape == (128,) and projection.basis.shape == (128, 32)
    np.testing.assert_allclose(projection.basis.T @ projection.basis, np.eye(32), atol=1e-4)
    y = projection.apply(x)
    assert y.shape == (500, 32) and y.dtype == np.float32 and y.flags["C_CONTIGUOUS"]
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(projection.mean, x.mean(axis=0), atol=1e-6)
    # The first component carries the most variance of any direction in the basis.
    variances = ((x - projection.mean) @ projection.basis).var(axis=0)
    assert np.all(np.diff(variances) <= 1e-6)
    assert projection.apply(np.zeros((0, 128), np.float32)).shape == (0, 32)


@pytest.mark.parametrize("n,dims", [(10, 64), (1, 64), (0, 64), (500, 128), (500, 200)])
def test_projection_is_identity_when_too_few_samples_or_no_reduction(n, dims):
    rng = np.random.default_rng(8)
    x = _unit(rng, n, 128)
    projection = verify.MatchProjection.fit(x, dims=dims)
    assert projection.dims == 128
    assert np.array_equal(projection.basis, np.eye(128, dtype=np.float32))
    assert np.array_equal(projection.mean, np.zeros(128, np.float32))
    probe = _unit(rng, 20, 128)
    np.testing.assert_allclose(projection.apply(probe), probe, atol=1e-6)


def test_projection_subsamples_with_a_seed():
    rng = np.random.default_rng(9)
    x = _unit(rng, 300, 128)
    a = verify.MatchProjection.fit(x, dims=16, max_samples=100, seed=1)
    b = verify.MatchProjection.fit(x, dims=16, max_samples=100, seed=1)
    assert np.array_equal(a.basis, b.basis) and np.array_equal(a.mean, b.mean)


def test_projection_bytes_round_trip():
    rng = np.random.default_rng(10)
    projection = verify.MatchProjection.fit(_unit(rng, 400, 128), dims=48)
    again = verify.MatchProjection.from_bytes(projection.to_bytes())
    assert again.dims == 48
    assert np.array_equal(again.mean, projection.mean) and np.array_equal(again.basis, projection.basis)
    probe = _unit(rng, 10, 128)
    assert np.array_equal(again.apply(probe), projection.apply(probe))


@pytest.mark.parametrize("d", [8, 64, 128])
def test_match_codes_keep_directions(d):
    x = _unit(np.random.default_rng(d), 500, d)
    codes = verify.pack_codes(x)
    assert codes.dtype == np.float16 and codes.shape == x.shape
    back = verify.unpack_codes(codes)
    assert back.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-5)
    # float16 keeps 11 significant bits: each component within 2**-11 of its value.
    np.testing.assert_allclose(back, x, atol=2e-3)
    assert np.einsum("ij,ij->i", back, x).min() > 1 - 1e-5


def test_older_int8_codes_still_unpack_to_their_directions():
    """Codes written as int8 (each row scaled to a peak of 127) by earlier versions."""
    x = _unit(np.random.default_rng(3), 200, 64)
    codes = older_int8_codes(x)
    assert (np.abs(codes.astype(np.int16)).max(axis=1) == 127).all()
    back = verify.unpack_codes(codes)
    assert back.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-5)
    assert np.einsum("ij,ij->i", back, x).min() > 1 - 1e-3
    query = _unit(np.random.default_rng(4), 30, 64)
    from_int8 = verify.batch_ratio_matches(query, [codes], 0.85)[0]
    assert np.array_equal(from_int8, verify.batch_ratio_matches(query, [back], 0.85)[0])


def test_match_codes_of_nothing_are_empty():
    assert verify.pack_codes(np.zeros((0, 64), np.float32)).shape == (0, 64)
    assert verify.unpack_codes(np.zeros((0, 64), np.float16)).shape == (0, 64)
    assert verify.unpack_codes(np.zeros((0, 64), np.int8)).shape == (0, 64)


def test_ratio_matches_against_codes_equal_matches_against_their_unpacked_rows():
    rng = np.random.default_rng(5)
    query = _unit(rng, 60, 32)
    references = [_unit(rng, m, 32) for m in (40, 1, 0, 75)]
    codes = [verify.pack_codes(r) for r in references]
    from_codes = verify.batch_ratio_matches(query, codes, 0.85)
    unpacked = verify.batch_ratio_matches(query, [verify.unpack_codes(c) for c in codes], 0.85)
    assert len(from_codes) == 4
    assert all(np.array_equal(a, b) for a, b in zip(from_codes, unpacked, strict=True))
    assert from_codes[1].shape == (0, 2) and from_codes[2].shape == (0, 2)


def test_widened_codes_hold_the_codes_values_and_match_as_the_codes_do():
    """A MapIndex keeps float16 codes widened to float32; read as codes they give the
    same rows and matches bit for bit, and they pack back to the same codes."""
    rng = np.random.default_rng(6)
    query = _unit(rng, 60, 32)
    codes = [verify.pack_codes(_unit(rng, m, 32)) for m in (40, 1, 0, 75)]
    widened = [verify.widened_codes(c) for c in codes]
    assert all(w.dtype == np.float32 and w.flags.c_contiguous for w in widened)
    assert all(np.array_equal(verify.pack_codes(w), c) for w, c in zip(widened, codes, strict=True))
    assert all(np.array_equal(verify.unpack_codes(w), verify.unpack_codes(c)) for w, c in zip(widened, codes))
    from_codes = verify.batch_ratio_matches(query, codes, 0.85)
    from_widened = verify.batch_ratio_matches(query, widened, 0.85, codes=True)
    assert all(np.array_equal(a, b) for a, b in zip(from_codes, from_widened, strict=True))
    assert sum(m.shape[0] for m in from_codes) > 0
    assert verify.widened_codes(np.zeros((0, 32), np.float16)).shape == (0, 32)


def test_a_tie_between_two_identical_reference_rows_is_no_match() -> None:
    """Lowe's test keeps a match only when the best neighbour is clearly nearer than the
    second: a query row equal to two identical reference rows (distance 0 to both) is
    ambiguous and must be dropped, while a unique row still matches. Basis vectors keep
    the cosines exact, so the tie is a true 0 against 0."""
    eye = np.eye(8, dtype=np.float32)
    reference = np.stack([eye[0], eye[0], eye[1], eye[2]])
    query = np.stack([eye[0], eye[1]])
    assert verify.ratio_matches(query, reference, 0.85).tolist() == [[1, 2]]
    # With every ratio, including one just below 1.
    assert verify.ratio_matches(query, reference, 0.999).tolist() == [[1, 2]]


def test_widened_older_int8_codes_match_as_the_int8_codes_do() -> None:
    """An index loaded from an older int8 blob holds those codes widened to float32 (values
    up to 127, not unit rows) and the localizer matches them with ``codes=True``: they must
    be renormalised like the int8 codes themselves, or every distance clips to 0 and the
    whole map verifies nothing."""
    rng = np.random.default_rng(12)
    query = _unit(rng, 40, 64)
    noisy = query[:30] + rng.normal(0, 0.15, (30, 64)).astype(np.float32)
    reference = np.concatenate([noisy / np.linalg.norm(noisy, axis=1, keepdims=True), _unit(rng, 50, 64)])
    codes = older_int8_codes(reference)
    widened = verify.widened_codes(codes)
    assert widened.dtype == np.float32 and np.abs(widened).max() == 127
    from_codes = verify.batch_ratio_matches(query, [codes], 0.85)[0]
    from_widened = verify.batch_ratio_matches(query, [widened], 0.85, codes=True)[0]
    assert from_codes.shape[0] >= 20
    assert np.array_equal(from_widened, from_codes)


@pytest.mark.parametrize("method", sorted(verify.METHODS))
def test_four_exact_correspondences_are_enough_to_verify(method: str) -> None:
    """Four correspondences determine a homography (the documented minimum): a candidate
    with exactly four ratio-test matches gets its four inliers, not 0."""
    rng = np.random.default_rng(13)
    true_h = scenes.random_homography(5, (640, 480), 0.05)
    reference_points = np.float32([[100, 100], [500, 120], [480, 400], [120, 380]])
    query_points = _transfer(true_h, reference_points).astype(np.float32)
    descriptors = _unit(rng, 4, 16)  # distinct rows: each matches only its copy
    counts = verify.verify_candidates(
        query_points, descriptors, [reference_points], [descriptors], verify.VerifyConfig(method=method)
    )
    assert counts.tolist() == [4]


def test_lowes_default_ratio_keeps_a_match_at_084_and_drops_one_at_086() -> None:
    """The default ratio is 0.85 on distances (not squared ones), for the functions and the
    configuration alike. Each query row's best reference is at ``r`` times the distance of
    its second, an orthogonal row (distance sqrt(2)); cosines are set so by hand."""
    eye = np.eye(8, dtype=np.float32)

    def at_ratio(r: float, axis: int) -> np.ndarray:
        cosine = 1.0 - r * r  # |q - b|^2 = 2 - 2 cos = r^2 * 2
        return cosine * eye[axis] + np.sqrt(1.0 - cosine * cosine) * eye[axis + 4]

    query = np.stack([eye[0], eye[1]])
    reference = np.stack([at_ratio(0.84, 0), at_ratio(0.86, 1), eye[2], eye[3]]).astype(np.float32)
    assert verify.ratio_matches(query, reference).tolist() == [[0, 0]]
    assert [p.tolist() for p in verify.batch_ratio_matches(query, [reference])] == [[[0, 0]]]
    assert verify.ratio_matches(query, reference, 0.87).tolist() == [[0, 0], [1, 1]]
    assert verify.VerifyConfig().ratio == 0.85
