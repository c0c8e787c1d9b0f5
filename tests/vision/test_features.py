"""features: SIFT extraction, resizing into the analysis band, RootSIFT and blobs."""

from __future__ import annotations

from dataclasses import asdict

import cv2
import numpy as np
import pytest

from app.vision import features
from tests.utils import scenes


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return scenes.place_texture(21)


@pytest.mark.parametrize("upright", [True, False])
@pytest.mark.parametrize("max_keypoints", [50, 2000])
def test_extract_shapes_dtypes_and_cap(texture, upright, max_keypoints):
    config = features.FeatureConfig(max_keypoints=max_keypoints, upright=upright)
    feats = features.extract(texture, config)
    n = len(feats)
    assert 0 < n <= max_keypoints
    assert feats.keypoints.shape == (n, 2) and feats.keypoints.dtype == np.float32
    assert feats.descriptors.shape == (n, 128) and feats.descriptors.dtype == np.uint8
    assert feats.image_size == (640, 480)
    assert np.all(feats.keypoints >= 0)
    assert np.all(feats.keypoints[:, 0] < 640) and np.all(feats.keypoints[:, 1] < 480)
    if max_keypoints == 50 and not upright:
        assert n == 50  # a rich texture fills the cap
    if max_keypoints == 50 and upright:
        # The cap is SIFT's nfeatures, applied before duplicates are folded: upright
        # keeps the distinct locations among SIFT's 50 strongest.
        sift = cv2.SIFT_create(50, 3, 0.04, 10.0, 1.6, cv2.CV_8U)
        assert n == len(features._upright(sift.detect(texture, None)))


@pytest.mark.parametrize("upright", [True, False])
def test_extract_keeps_the_strongest_keypoints_first(texture, upright):
    """Verification caps the keypoints it matches by taking the first ones."""
    feats = features.extract(texture, features.FeatureConfig(upright=upright))
    sift = cv2.SIFT_create(2000, 3, 0.04, 10.0, 1.6, cv2.CV_8U)
    response = {}
    for kp in sift.detect(texture, None):
        key = (round(kp.pt[0], 2), round(kp.pt[1], 2))
        response[key] = max(response.get(key, 0.0), kp.response)
    ordered = [response[(round(float(x), 2), round(float(y), 2))] for x, y in feats.keypoints]
    assert len(ordered) > 100
    assert all(a >= b for a, b in zip(ordered, ordered[1:]))


@pytest.mark.parametrize("upright", [True, False])
@pytest.mark.parametrize("max_keypoints", [60, 2000])
def test_each_keypoint_has_the_octave_sift_found_it_in(texture, upright, max_keypoints):
    feats = features.extract(texture, features.FeatureConfig(upright=upright, max_keypoints=max_keypoints))
    assert feats.octaves is not None and feats.octaves.dtype == np.int8 and feats.octaves.shape == (len(feats),)
    sift = cv2.SIFT_create(max_keypoints, 3, 0.04, 10.0, 1.6, cv2.CV_8U)
    found = {}
    for kp in sift.detect(texture, None):
        low = kp.octave & 0xFF
        found[(round(kp.pt[0], 2), round(kp.pt[1], 2))] = low - 256 if low > 127 else low
    assert [found[(round(float(x), 2), round(float(y), 2))] for x, y in feats.keypoints] == feats.octaves.tolist()
    assert -1 in feats.octaves and 0 in feats.octaves  # the upsampled octave and the image's own
    relabelled = features.extract(
        texture, features.FeatureConfig(upright=True, describe_from_octave=0, max_keypoints=max_keypoints)
    )
    assert (
        relabelled.octaves.tolist()
        == features.extract(texture, features.FeatureConfig(upright=True, max_keypoints=max_keypoints)).octaves.tolist()
    )


def test_grid_features_have_no_octaves():
    tiny = scenes.place_texture(3, (160, 120))
    feats = features.extract(tiny)
    assert len(feats) > 0 and feats.octaves is None


@pytest.mark.parametrize("upright", [True, False])
def test_blank_image_gives_empty_features_with_shapes(upright):
    feats = features.extract(np.full((480, 640), 128, np.uint8), features.FeatureConfig(upright=upright))
    assert len(feats) == 0
    assert feats.keypoints.shape == (0, 2) and feats.keypoints.dtype == np.float32
    assert feats.descriptors.shape == (0, 128) and feats.descriptors.dtype == np.uint8
    assert feats.image_size == (640, 480)


@pytest.mark.parametrize("bad", [np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10), np.float32)])
def test_extract_rejects_non_gray_uint8(bad):
    with pytest.raises(ValueError):
        features.extract(bad)


def test_upright_keeps_one_keypoint_per_location_with_angle_zero(texture):
    sift = cv2.SIFT_create(0, 3, 0.04, 10.0, 1.6, cv2.CV_8U)
    detected = sift.detect(texture, None)

    def key(kp):
        return (round(kp.pt[0], 1), round(kp.pt[1], 1), round(kp.size, 1))

    distinct = {key(kp) for kp in detected}
    assert len(distinct) < len(detected)  # SIFT does emit several orientations per location
    kept = features._upright(detected)
    assert len(kept) == len(distinct)
    assert len({key(kp) for kp in kept}) == len(kept)
    assert all(kp.angle == 0.0 for kp in kept)
    responses = [kp.response for kp in kept]
    assert responses == sorted(responses, reverse=True)
    # Of each group of duplicates, the strongest survives.
    strongest: dict = {}
    for kp in detected:
        strongest[key(kp)] = max(strongest.get(key(kp), -np.inf), kp.response)
    assert all(kp.response == strongest[key(kp)] for kp in kept)


def test_upright_extract_has_fewer_and_unique_locations(texture):
    upright = features.extract(texture, features.FeatureConfig(max_keypoints=0, upright=True))
    rotated = features.extract(texture, features.FeatureConfig(max_keypoints=0, upright=False))
    assert len(upright) < len(rotated)
    locations = np.round(rotated.keypoints, 1)
    assert len(np.unique(locations, axis=0)) < len(rotated)  # duplicates without upright
    # Upright: locations equal the distinct (x, y) of the rotation-invariant run
    # (the same detector; only the duplicates differ), up to keypoints with two sizes.
    upright_locations = np.unique(np.round(upright.keypoints, 1), axis=0)
    assert len(upright_locations) >= 0.97 * len(upright)


def test_prepare_upscales_small_and_downsizes_big():
    config = features.FeatureConfig(long_side=640, min_long_side=480)
    small = np.zeros((120, 160), np.uint8)
    assert features.prepare(small, config).shape == (360, 480)
    big = np.zeros((960, 1280), np.uint8)
    assert features.prepare(big, config).shape == (480, 640)
    tall = np.zeros((2000, 500), np.uint8)
    assert features.prepare(tall, config).shape == (640, 160)
    inside = np.zeros((400, 520), np.uint8)
    assert features.prepare(inside, config) is inside
    assert features.prepare(np.zeros((480, 640), np.uint8), config).shape == (480, 640)


def test_extract_reports_the_analysed_size():
    small = scenes.place_texture(22, (160, 120))
    feats = features.extract(small)
    assert feats.image_size == (480, 360)
    assert len(feats) > 0
    assert feats.keypoints[:, 0].max() < 480 and feats.keypoints[:, 1].max() < 360


def test_root_sift_by_hand(texture):
    raw = features.extract(texture).descriptors
    rs = features.root_sift(raw)
    assert rs.shape == raw.shape and rs.dtype == np.float32 and rs.flags["C_CONTIGUOUS"]
    x = raw.astype(np.float64)
    expected = np.sqrt(x / x.sum(axis=1, keepdims=True))
    np.testing.assert_allclose(rs, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rs, axis=1), 1.0, atol=1e-5)


def test_root_sift_of_a_hand_row_and_no_mutation():
    row = np.zeros((1, 128), np.float32)
    row[0, :4] = [1, 4, 0, 11]  # L1 = 16
    before = row.copy()
    out = features.root_sift(row)
    np.testing.assert_allclose(out[0, :4], [0.25, 0.5, 0.0, np.sqrt(11 / 16)], atol=1e-7)
    assert np.all(out[0, 4:] == 0)
    assert np.array_equal(row, before)


def test_root_sift_empty():
    out = features.root_sift(np.zeros((0, 128), np.uint8))
    assert out.shape == (0, 128) and out.dtype == np.float32


def test_blobs_round_trip(texture):
    feats = features.extract(texture, features.FeatureConfig(max_keypoints=300))
    kp_blob, desc_blob = features.to_blobs(feats)
    assert len(kp_blob) == len(feats) * 2 * 4 and len(desc_blob) == len(feats) * 128
    kp, desc = features.from_blobs(kp_blob, desc_blob)
    assert kp.dtype == np.float32 and desc.dtype == np.uint8
    assert np.array_equal(kp, feats.keypoints) and np.array_equal(desc, feats.descriptors)


def test_blobs_round_trip_empty():
    empty = features.Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8), (10, 10))
    kp, desc = features.from_blobs(*features.to_blobs(empty))
    assert kp.shape == (0, 2) and desc.shape == (0, 128)


def test_from_blobs_with_mismatched_lengths_raises(texture):
    feats = features.extract(texture, features.FeatureConfig(max_keypoints=100))
    kp_blob, desc_blob = features.to_blobs(feats)
    with pytest.raises(ValueError):
        features.from_blobs(kp_blob, desc_blob[:-128])
    with pytest.raises(ValueError):
        features.from_blobs(kp_blob[:-8], desc_blob)
    with pytest.raises(ValueError):  # not a whole number of descriptors
        features.from_blobs(kp_blob, desc_blob[:-1])


def _octave(kp: cv2.KeyPoint) -> int:
    low = kp.octave & 0xFF
    return low - 256 if low >= 128 else low


def test_describing_from_octave_zero_keeps_the_keypoints_and_what_the_descriptors_say(texture):
    exact = features.extract(texture, features.FeatureConfig(describe_from_octave=-1))
    fast = features.extract(texture, features.FeatureConfig(describe_from_octave=0))
    np.testing.assert_array_equal(fast.keypoints, exact.keypoints)
    # -1 is OpenCV's own description of the upright keypoints.
    sift = cv2.SIFT_create(2000, 3, 0.04, 10.0, 1.6, cv2.CV_8U)
    kept = features._upright(sift.detect(features.prepare(texture), None))
    fine = np.array([_octave(kp) == -1 for kp in kept])
    _, by_hand = sift.compute(features.prepare(texture), kept)
    np.testing.assert_array_equal(exact.descriptors, by_hand[: len(exact)])
    assert 0.3 < fine.mean() < 0.9  # many keypoints come from the upsampled octave
    cosine = np.sum(features.root_sift(fast.descriptors) * features.root_sift(exact.descriptors), axis=1)
    assert not np.array_equal(fast.descriptors, exact.descriptors)
    assert np.median(cosine[fine[: len(cosine)]]) > 0.9
    assert np.median(cosine[~fine[: len(cosine)]]) > 0.95


def test_octave_relabelling_touches_only_the_upsampled_octave(texture):
    sift = cv2.SIFT_create(0, 3, 0.04, 10.0, 1.6, cv2.CV_8U)
    kept = features._upright(sift.detect(texture, None))
    before = [(_octave(kp), kp.octave) for kp in kept]
    features._describe_upsampled_from_octave_zero(kept)
    for (octave, packed), kp in zip(before, kept, strict=True):
        assert kp.octave == (0 if octave == -1 else packed)


def test_only_octaves_minus_one_and_zero_are_accepted():
    with pytest.raises(ValueError, match="describe_from_octave"):
        features.FeatureConfig(describe_from_octave=1)


def test_a_stored_config_reads_back_with_legacy_values_for_later_fields():
    assert features.config_from_record(asdict(features.FeatureConfig())) == features.FeatureConfig()
    legacy = {k: v for k, v in asdict(features.FeatureConfig(long_side=480)).items() if k != "describe_from_octave"}
    assert features.config_from_record(legacy) == features.FeatureConfig(long_side=480, describe_from_octave=-1)
    assert features.config_from_record({"long_side": 800, "from_the_future": 1}) == features.FeatureConfig(
        long_side=800, describe_from_octave=-1, grid_step=0
    )


def test_a_config_stored_before_the_grid_describes_tiny_images_at_detections():
    before = {k: v for k, v in asdict(features.FeatureConfig()).items() if k not in ("grid_step", "grid_size")}
    config = features.config_from_record(before)
    assert (config.grid_step, config.grid_size) == (0, 16)
    assert not features.described_on_grid(160, 120, config)


def _grid_by_hand(width: int, height: int, step: int, size: int) -> np.ndarray:
    points = [
        (x, y) for d in (size, 2 * size) for y in range(d, height - d + 1, step) for x in range(d, width - d + 1, step)
    ]
    return np.array(points, np.float32)


def test_a_tiny_image_is_described_on_the_grid():
    tiny = scenes.place_texture(31, (160, 120))
    config = features.FeatureConfig(grid_step=24, grid_size=16)
    feats = features.extract(tiny, config)
    assert feats.image_size == (480, 360)
    # 19 x 14 points of size 16 and 18 x 13 of size 32 on the 480 x 360 upscaled image
    assert len(feats) == 19 * 14 + 18 * 13
    np.testing.assert_array_equal(feats.keypoints, _grid_by_hand(480, 360, 24, 16))
    assert feats.descriptors.shape == (len(feats), 128) and feats.descriptors.dtype == np.uint8
    # the descriptors are SIFT's own at those points, upright
    image = features.prepare(tiny, config)
    sift = cv2.SIFT_create(
        config.max_keypoints, 3, config.contrast_threshold, config.edge_threshold, config.sigma, cv2.CV_8U
    )
    by_hand = [
        cv2.KeyPoint(float(x), float(y), float(d), 0.0)
        for d in (16, 32)
        for y in range(d, 360 - d + 1, 24)
        for x in range(d, 480 - d + 1, 24)
    ]
    _, expected = sift.compute(image, by_hand)
    np.testing.assert_array_equal(feats.descriptors, expected)


@pytest.mark.parametrize("upright", [True, False])
def test_images_inside_the_band_ignore_the_grid(texture, upright):
    with_grid = features.extract(texture, features.FeatureConfig(upright=upright, grid_step=24))
    without = features.extract(texture, features.FeatureConfig(upright=upright, grid_step=0))
    np.testing.assert_array_equal(with_grid.keypoints, without.keypoints)
    np.testing.assert_array_equal(with_grid.descriptors, without.descriptors)


def test_grid_step_zero_describes_tiny_images_at_detections():
    tiny = scenes.place_texture(31, (160, 120))
    feats = features.extract(tiny, features.FeatureConfig(grid_step=0))
    assert 0 < len(feats) and not np.array_equal(feats.keypoints[:5], _grid_by_hand(480, 360, 24, 16)[:5])
    assert features.described_on_grid(479, 100) and not features.described_on_grid(480, 100)


@pytest.mark.parametrize("size", [(640, 480), (1280, 960), (320, 240)])
def test_on_grid_describes_any_image_on_the_grid_at_the_tiny_frames_scale(size):
    image = cv2.resize(scenes.place_texture(31, (160, 120)), size, interpolation=cv2.INTER_CUBIC)
    config = features.FeatureConfig(grid_step=24, grid_size=16)
    feats = features.extract(image, config, on_grid=True)
    assert feats.image_size == (480, 360)
    np.testing.assert_array_equal(feats.keypoints, _grid_by_hand(480, 360, 24, 16))
    resized = cv2.resize(image, (480, 360), interpolation=cv2.INTER_AREA if size[0] > 480 else cv2.INTER_CUBIC)
    sift = cv2.SIFT_create(
        config.max_keypoints, 3, config.contrast_threshold, config.edge_threshold, config.sigma, cv2.CV_8U
    )
    _, expected = sift.compute(
        resized,
        [
            cv2.KeyPoint(float(x), float(y), float(d), 0.0)
            for d in (16, 32)
            for y in range(d, 360 - d + 1, 24)
            for x in range(d, 480 - d + 1, 24)
        ],
    )
    np.testing.assert_array_equal(feats.descriptors, expected)


def test_on_grid_false_describes_a_tiny_image_at_detections():
    tiny = scenes.place_texture(31, (160, 120))
    forced = features.extract(tiny, features.FeatureConfig(grid_step=24), on_grid=False)
    detections = features.extract(tiny, features.FeatureConfig(grid_step=0))
    np.testing.assert_array_equal(forced.keypoints, detections.keypoints)
    np.testing.assert_array_equal(forced.descriptors, detections.descriptors)
    # and None still decides by the image's size
    by_size = features.extract(tiny, features.FeatureConfig(grid_step=24), on_grid=None)
    np.testing.assert_array_equal(by_size.keypoints, _grid_by_hand(480, 360, 24, 16))


def test_on_grid_without_a_grid_step_is_refused(texture):
    with pytest.raises(ValueError, match="grid_step"):
        features.extract(texture, features.FeatureConfig(grid_step=0), on_grid=True)


def test_blank_patches_of_a_tiny_image_keep_no_grid_points():
    assert len(features.extract(np.full((120, 160), 10, np.uint8))) == 0
    half = scenes.place_texture(31, (160, 120)).copy()
    half[:, 80:] = 128  # the right half blank, in the upscaled frame x >= 240
    feats = features.extract(half)
    assert 0 < len(feats) < 500 and feats.descriptors.sum(axis=1).min() > 0
    # SIFT's window reaches beyond a keypoint's size, so points near the seam still see
    # texture; deep in the blank half the full grid has points and the kept one none.
    assert _grid_by_hand(480, 360, 24, 16)[:, 0].max() >= 440 and feats.keypoints[:, 0].max() < 400


def test_a_grid_too_coarse_for_the_image_gives_empty_features():
    feats = features.extract(scenes.place_texture(31, (160, 120)), features.FeatureConfig(grid_step=24, grid_size=200))
    assert len(feats) == 0 and feats.descriptors.shape == (0, 128)


@pytest.mark.parametrize("step, size", [(-1, 16), (24, 0)])
def test_bad_grid_settings_are_refused(step, size):
    with pytest.raises(ValueError, match="grid_(step|size)"):
        features.FeatureConfig(grid_step=step, grid_size=size)
