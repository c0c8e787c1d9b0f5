"""keyframes: the selection rule on hand-built descriptors, and on a synthetic walk.

Truth: a 1-D example worked by hand, a brute-force transcription of the rule, and
a synthetic walk (a pan across a wide seeded texture with stretches where the
camera stands still) whose moving and still frames we know.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import InvalidImage, InvalidInput
from app.vision import gist, keyframes
from tests.utils import scenes


def synthetic_walk(seed: int = 11, width: int = 320, height: int = 240) -> tuple[list[np.ndarray], np.ndarray]:
    """A walk of (height, width) gray frames and a (n,) bool array: True where the camera moves.

    Segments: still 15 frames, pan 30 frames at 6 px a frame, still 20, pan 30, still 15.
    Every frame gets its own sensor noise, so still frames are not identical.
    """
    segments = [(15, 0), (30, 6), (20, 0), (30, 6), (15, 0)]
    panorama = scenes.place_texture(seed, (width + 6 * 60 + 8, height))
    rng = np.random.default_rng(seed)
    frames, moving, x = [], [], 0
    for count, speed in segments:
        for _ in range(count):
            x += speed
            crop = panorama[:, x : x + width].astype(np.float32)
            frames.append(np.clip(crop + rng.normal(0, 3, crop.shape), 0, 255).astype(np.uint8))
            moving.append(speed > 0)
    return frames, np.array(moving)


def _brute(descriptors: np.ndarray, threshold: float) -> list[int]:
    kept = [0] if len(descriptors) else []
    for i in range(1, len(descriptors)):
        if np.sqrt(((descriptors[i].astype(np.float64) - descriptors[kept[-1]]) ** 2).sum()) > threshold:
            kept.append(i)
    return kept


def test_hand_computed_example():
    # 1-D positions 0, .1, .2, .3, .5, .55, .6, 1.0 at threshold 0.25:
    # key 0 (0); .1 .2 within .25; .3 is .3 > .25 -> key 3; .5 is .2, .55 is .25 (not
    # strictly greater), .6 is .3 -> key 6; 1.0 is .4 -> key 7.
    positions = np.array([0.0, 0.1, 0.2, 0.3, 0.5, 0.55, 0.6, 1.0])
    descriptors = np.zeros((8, 512), np.float32)
    descriptors[:, 0] = positions
    # Exact binary fractions would be kinder; these exercise the float64 distance.
    kept = keyframes.select_keyframes(descriptors, 0.25)
    assert kept.dtype == np.int64
    assert kept.tolist() == [0, 3, 6, 7]


def test_two_dimensional_example_compares_with_the_last_key_frame_not_the_previous():
    # Steps of 0.15 along a line: no step exceeds 0.25, but the drift from the last
    # key frame does every second step.
    descriptors = np.zeros((7, 2), np.float32)
    descriptors[:, 0] = 0.15 * np.arange(7)
    assert keyframes.select_keyframes(descriptors, 0.25).tolist() == [0, 2, 4, 6]


def test_matches_brute_force_on_random_walks():
    rng = np.random.default_rng(4)
    for _ in range(5):
        steps = rng.normal(0, 0.05, (200, 16)).astype(np.float32)
        descriptors = np.cumsum(steps, axis=0)
        for threshold in (0.0, 0.1, 0.25, 0.6):
            assert keyframes.select_keyframes(descriptors, threshold).tolist() == _brute(descriptors, threshold)


def test_empty_and_single():
    assert keyframes.select_keyframes(np.zeros((0, 512), np.float32)).shape == (0,)
    assert keyframes.select_keyframes(np.ones((1, 512), np.float32)).tolist() == [0]
    indices, descriptors = keyframes.select_keyframe_frames([])
    assert indices.shape == (0,) and descriptors.shape == (0, 512)


@pytest.mark.parametrize("threshold", [-0.1, float("nan"), float("inf")])
def test_bad_threshold_raises(threshold):
    with pytest.raises(InvalidInput):
        keyframes.select_keyframes(np.zeros((3, 4), np.float32), threshold)


def test_bad_descriptors_raise():
    with pytest.raises(InvalidInput):
        keyframes.select_keyframes(np.zeros(5, np.float32))
    bad = np.zeros((3, 4), np.float32)
    bad[1, 2] = np.nan
    with pytest.raises(InvalidInput):
        keyframes.select_keyframes(bad)


def test_config_defaults():
    config = keyframes.KeyframeConfig()
    assert config.threshold == 0.25 and config.sample_fps > 0
    with pytest.raises(AttributeError):
        config.threshold = 0.5  # frozen
    assert config.sample_fps == 2.0
    with pytest.raises(ValueError, match="threshold"):
        keyframes.KeyframeConfig(threshold=2.5)
    with pytest.raises(ValueError, match="sample_fps"):
        keyframes.KeyframeConfig(sample_fps=0.0)


def test_walk_keeps_few_frames_while_standing_still():
    frames, moving = synthetic_walk()
    descriptors = gist.gist_batch(frames)
    kept = keyframes.select_keyframes(descriptors, 0.25)
    flags = np.zeros(len(frames), bool)
    flags[kept] = True
    # Still frames are sensor noise apart, far below the threshold...
    still_steps = np.linalg.norm(np.diff(descriptors, axis=0), axis=1)[~moving[1:] & ~moving[:-1]]
    assert still_steps.max() < 0.05
    # ...so the only still key frame is the very first frame (a still stretch right
    # after a pan can keep one more if the pan ended just short of a cut).
    assert flags[0] and flags[~moving].sum() <= 3
    # The pans (180 px each, 56 % of the frame width) are cut several times.
    moving_rate = flags[moving].mean()
    still_rate = flags[~moving].mean()
    assert flags[moving].sum() >= 4 and moving_rate > 4 * still_rate
    # The streaming form selects the same frames and returns their descriptors.
    indices, kept_descriptors = keyframes.select_keyframe_frames(iter(frames))
    assert indices.tolist() == kept.tolist()
    np.testing.assert_array_equal(kept_descriptors, descriptors[kept])


def test_walk_from_decoded_stills():
    # The stills path: JPEG bytes -> decode.decode_gray -> the same selection.
    from app.vision import decode

    frames, _ = synthetic_walk()
    stills = [decode.decode_gray(scenes.encode_jpeg(f, 92)) for f in frames]
    indices, _ = keyframes.select_keyframe_frames(stills)
    direct = keyframes.select_keyframes(gist.gist_batch(frames))
    assert 0 < len(indices) < len(frames) // 4
    # JPEG at quality 92 moves descriptors by far less than the threshold; allow one cut to shift.
    assert abs(len(indices) - len(direct)) <= 1


def test_bad_frame_in_stream_raises_invalid_image():
    with pytest.raises(InvalidImage):
        keyframes.select_keyframe_frames([np.zeros((10, 10), np.float64)])


def test_selector_refuses_a_descriptor_of_another_length():
    # A 1-value descriptor would broadcast against the last key frame and be compared
    # silently; a stream of mixed descriptor sizes is bad input, not a key-frame decision.
    selector = keyframes.KeyframeSelector(0.25)
    assert selector.offer(np.zeros(4, np.float32))
    for wrong in (np.zeros(1, np.float32), np.zeros(3, np.float32)):
        with pytest.raises(InvalidInput):
            selector.offer(wrong)
    assert selector.indices.tolist() == [0]
