"""quality: brightness, contrast, the blur effect, the fine detail and the problem each
photo is given.

Truth: a loop-by-loop reading of Crété-Roffet et al.'s formula on seeded images, and
synthetic scenes darkened, blurred or emptied by amounts we choose.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.vision import features, quality
from tests.utils import scenes


def _reflected(values: list[float], i: int) -> float:
    """``values[i]`` with OpenCV's BORDER_REFLECT outside (fedcba|abcdef|fedcba)."""
    n = len(values)
    while i < 0 or i >= n:
        i = -i - 1 if i < 0 else 2 * n - i - 1
    return values[i]


def _blur_by_loops(image: np.ndarray, window: int) -> float:
    worst = 0.0
    for axis in (0, 1):
        lines = image.T if axis == 0 else image  # each line runs along the axis
        lost = total = 0.0
        for line in lines.astype(float).tolist():
            half = window // 2
            smoothed = [
                sum(_reflected(line, i + k) for k in range(-half, window - half)) / window for i in range(len(line))
            ]
            for i in range(1, len(line)):
                variation = abs(line[i] - line[i - 1])
                kept = abs(smoothed[i] - smoothed[i - 1])
                total += variation
                lost += max(0.0, variation - kept)
        worst = max(worst, 1.0 - lost / total if total > 0 else 1.0)
    return worst


@pytest.mark.parametrize("seed,shape", [(0, (23, 31)), (1, (40, 17)), (2, (9, 64))])
def test_blur_effect_is_the_papers_formula(seed, shape):
    image = np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)
    image = cv2.GaussianBlur(image, (0, 0), 1.0 + seed)  # not white noise: some structure to keep
    assert quality.blur_effect(image, 9) == pytest.approx(_blur_by_loops(image, 9), abs=1e-5)
    assert quality.blur_effect(image, 5) == pytest.approx(_blur_by_loops(image, 5), abs=1e-5)


def test_blur_grows_with_gaussian_and_with_motion_blur():
    scene = scenes.place_texture(4, (640, 480))
    gaussian = [
        quality.blur_effect(cv2.GaussianBlur(scene, (0, 0), s)) if s else quality.blur_effect(scene)
        for s in (0, 1, 2, 4, 8)
    ]
    assert gaussian[:4] == sorted(gaussian[:4]) and gaussian[3] - gaussian[0] > 0.3
    # Past that it saturates: what variation is left is the grey levels' rounding, which
    # the box filter also removes.
    assert min(gaussian[3:]) >= quality.QualityConfig().max_blur
    for length in (9, 33):
        horizontal = np.zeros((length, length), np.float32)
        horizontal[length // 2, :] = 1.0 / length
        moved = cv2.filter2D(scene, -1, horizontal)
        assert quality.blur_effect(moved) > quality.blur_effect(scene) + 0.1
        # Along the other axis alone it would hardly show: the larger axis is what counts.
        assert quality.blur_effect(moved) == pytest.approx(quality.blur_effect(moved.T.copy()), abs=1e-6)


def test_an_image_without_variation_is_flat():
    assert quality.blur_effect(np.full((48, 64), 77, np.uint8)) == 1.0
    assert quality.blur_effect(np.arange(64, dtype=np.uint8).reshape(1, 64)) == 1.0  # one row: no vertical pairs
    with pytest.raises(ValueError):
        quality.blur_effect(np.zeros((4, 4, 3), np.uint8))


def test_brightness_and_contrast_are_the_grey_levels_mean_and_spread():
    image = np.array([[0, 10], [20, 30]], np.uint8)
    assert quality.brightness(image) == 15.0
    assert quality.contrast(image) == pytest.approx(np.std([0, 10, 20, 30]))
    empty = np.zeros((0, 0), np.uint8)
    assert quality.brightness(empty) == 0.0 and quality.contrast(empty) == 0.0


def _darkened(image: np.ndarray, factor: float, seed: int = 0) -> np.ndarray:
    noisy = image.astype(np.float32) * factor + np.random.default_rng(seed).normal(0, 2.0, image.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def test_each_photo_is_given_its_most_fundamental_problem():
    scene = scenes.place_texture(5, (640, 480))
    config = quality.QualityConfig()
    assert quality.assess(scene, 400, config).problems == ()
    # Dark wins over everything it causes: few keypoints, a low contrast.
    assert quality.assess(_darkened(scene, 0.1), 3, config).problems == ("dark",)
    assert quality.assess(_darkened(scene, 0.6), 400, config).problems == ()
    assert quality.assess(cv2.GaussianBlur(scene, (0, 0), 8), 60, config).problems == ("blurred",)
    # A bare wall: flat, so it would also measure as blurred, but the advice is where to point.
    wall = _darkened(np.full((480, 640), 150, np.uint8), 1.0)
    assert quality.assess(wall, 0, config).problems == ("little_detail",)
    assert quality.assess(scene, config.min_keypoints - 1, config).problems == ("little_detail",)
    assert quality.assess(scene, config.min_keypoints, config).problems == ()
    measured = quality.assess(scene, 400, config)
    assert measured.brightness == round(float(scene.mean()), 1) and measured.keypoints == 400
    assert set(quality.ADVICE) == {"dark", "blurred", "little_detail"}


def test_fine_detail_is_the_share_of_keypoints_in_the_finest_octave():
    assert quality.fine_detail(np.array([-1, 0, -1, 2, 1], np.int8)) == pytest.approx(0.4)
    assert quality.fine_detail(np.array([0, 1], np.int8)) == 0.0
    assert quality.fine_detail(np.zeros(0, np.int8)) is None and quality.fine_detail(None) is None


def test_a_photo_with_little_fine_detail_is_blurred_when_there_is_enough_to_measure():
    scene = scenes.place_texture(5, (640, 480))
    config = quality.QualityConfig()
    assert quality.blur_effect(scene) < config.max_blur
    assert quality.assess(scene, 400, config, fine=config.min_fine_detail).problems == ()
    soft = quality.assess(scene, 400, config, fine=config.min_fine_detail - 0.01)
    assert soft.problems == ("blurred",) and soft.fine_detail == round(config.min_fine_detail - 0.01, 3)
    # Too few keypoints to tell: the problem is then the detail, not the blur.
    assert quality.assess(scene, config.min_keypoints - 1, config, fine=0.0).problems == ("little_detail",)
    assert quality.assess(scene, 400, config, fine=None).fine_detail is None
    # Dark still comes first.
    assert quality.assess(_darkened(scene, 0.1), 400, config, fine=0.0).problems == ("dark",)


def test_blur_leaves_fewer_keypoints_at_the_finest_scale():
    scene = scenes.place_texture(8, (640, 480))
    shares = []
    for sigma in (0, 1.5, 4):
        image = cv2.GaussianBlur(scene, (0, 0), sigma) if sigma else scene
        shares.append(quality.fine_detail(features.extract(image, features.FeatureConfig(max_keypoints=700)).octaves))
    assert shares[0] > shares[1] > shares[2]
    assert shares[0] >= quality.QualityConfig().min_fine_detail > shares[2]


def test_the_thresholds_are_the_configs():
    scene = scenes.place_texture(6, (320, 240))
    level = quality.brightness(scene)
    assert quality.assess(scene, 400, quality.QualityConfig(min_brightness=level + 1)).problems == ("dark",)
    assert quality.assess(scene, 400, quality.QualityConfig(min_brightness=level - 1)).problems == ()
    blur = quality.blur_effect(scene)
    assert quality.assess(scene, 400, quality.QualityConfig(max_blur=blur)).problems == ("blurred",)
    assert quality.assess(scene, 400, quality.QualityConfig(max_blur=blur + 0.01)).problems == ()


def test_the_threshold_boundaries_are_as_documented() -> None:
    """At exactly ``min_keypoints`` there is enough to measure the fine detail, so a photo
    with none is blurred; a photo exactly at ``min_brightness`` is not dark ("darker than")."""
    scene = scenes.place_texture(5, (640, 480))
    config = quality.QualityConfig()
    assert quality.assess(scene, config.min_keypoints, config, fine=0.0).problems == ("blurred",)
    level = quality.brightness(scene)
    assert quality.assess(scene, 400, quality.QualityConfig(min_brightness=level)).problems == ()


def test_a_photo_blurred_just_past_the_default_threshold_is_blurred() -> None:
    """docs/decisions/0034: the first threshold of 0.70 let a photo at a blur of 0.658
    through as not found with no advice, so it became 0.65. A frame blurred to about
    0.657 must be flagged by default; a sharper one (about 0.61) must not."""
    scene = scenes.place_texture(5, (640, 480))
    soft = cv2.GaussianBlur(scene, (0, 0), 2.0)
    assert 0.65 <= quality.blur_effect(soft) < 0.70
    assert quality.assess(soft, 400).problems == ("blurred",)
    sharper = cv2.GaussianBlur(scene, (0, 0), 1.75)
    assert 0.60 < quality.blur_effect(sharper) < 0.65
    assert quality.assess(sharper, 400).problems == ()
