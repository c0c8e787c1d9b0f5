"""Photo quality: whether a photo is too dark, too blurred or too bare to localize.

A blind user cannot see that the finger is over the lens or that the phone moved. When a
photo is not placed, the answer says which of these it was, so that the next photo can
be better rather than the same. Five measures of the analysed grayscale image:

- ``brightness``: its mean grey level, 0..255;
- ``contrast``: the standard deviation of its grey levels (a bare wall has little; blur
  keeps most of a scene's);
- ``blur``: the no-reference blur effect of Crété-Roffet et al. (2007), 0 (sharp) to 1
  (flat): blur the image along each axis and measure how much of its neighbour-to-
  neighbour variation survives; a blurred image loses little more. The larger of the two
  axes is kept, so motion blur along either one counts;
- ``keypoints``: the SIFT keypoints described (few on a bare wall, floor or ceiling);
- ``fine_detail``: the share of those keypoints that SIFT found at its finest scale (its
  2x upsampled first octave). Blur wipes out the finest scale first: a sharp photo has
  over half its keypoints there, one blurred by 4 px almost none. It tells a blurred
  photo from a sharp smooth scene, which the blur effect alone confuses.

The default thresholds were checked with ``experiments/photo_quality.py`` on ie-tower-dev: none
of its 1528 images is dark, 20 bare walls have too little detail and 5 soft or smeared
frames are blurred, and none of Corridor's 222 frames is dark or blurred. The darkened or
blurred copies that the localizer rarely places are flagged (docs/decisions/0034-photo-quality-thresholds.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["QualityConfig", "PhotoQuality", "ADVICE", "brightness", "contrast", "blur_effect", "fine_detail", "assess"]


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds: a photo darker than ``min_brightness``, blurrier than ``max_blur`` or
    with less ``fine_detail`` than ``min_fine_detail`` (when it has ``min_keypoints`` to
    measure it on), or with less contrast than ``min_contrast`` or fewer than
    ``min_keypoints`` keypoints has that problem. ``blur_window``: the length in pixels of
    the box filter of the blur measure."""

    min_brightness: float = 40.0
    min_contrast: float = 8.0
    max_blur: float = 0.65  # 0.70 at first; docs/decisions/0034
    min_fine_detail: float = 0.15
    min_keypoints: int = 30
    blur_window: int = 9


@dataclass(frozen=True)
class PhotoQuality:
    """The measures of one photo and its problem, if any, the most fundamental one:
    ``dark`` (blur and keypoints are then the sensor noise's), ``little_detail`` for a
    featureless view (a flat one would also measure as blurred), ``blurred``, and
    ``little_detail`` again for a sharp view with too few keypoints. ``fine_detail`` is
    None where it was not measured."""

    brightness: float
    contrast: float
    blur: float
    keypoints: int
    fine_detail: float | None
    problems: tuple[str, ...]


#: What to say, for text-to-speech, when a photo with that problem was not placed.
ADVICE = {
    "dark": "The photo is too dark. Check that nothing covers the camera, and take another.",
    "blurred": "The photo is blurred. Hold the phone still for a moment, and take another.",
    "little_detail": "The photo shows too little detail. Point the camera along the corridor, "
    "not at a wall or the floor, and take another.",
}


def brightness(gray: np.ndarray) -> float:
    """Mean grey level of an (H, W) uint8 image, 0..255 (0 for an empty one)."""
    return float(cv2.mean(gray)[0]) if gray.size else 0.0


def contrast(gray: np.ndarray) -> float:
    """Standard deviation of the grey levels of an (H, W) uint8 image (0 for an empty one)."""
    return float(cv2.meanStdDev(gray)[1][0, 0]) if gray.size else 0.0


def blur_effect(gray: np.ndarray, window: int = 9) -> float:
    """Crété-Roffet blur effect of an (H, W) uint8 image: 0 sharp .. 1 flat.

    For each axis: ``d`` = absolute differences of neighbours in the image, ``e`` = the
    same after a ``window``-long box filter along that axis (mirrored at the edges, odd
    ``window`` centred); the blur is ``1 - sum(max(0, d - e)) / sum(d)``. An image with no
    variation along an axis counts as flat (1) there, as does an axis of 1 pixel.
    """
    if gray.ndim != 2:
        raise ValueError("blur_effect expects an (H, W) image")
    image = gray.astype(np.float32)
    worst = 0.0
    # OpenCV's box filter and element-wise calls rather than numpy's: every localize
    # request pays for this, 0.97 ms of CPU on a 640 x 360 photo against 1.34 ms (40
    # ie-tower-dev frames, in a process set up as the server is).
    for axis, size in ((0, (1, window)), (1, (window, 1))):
        if image.shape[axis] < 2:
            worst = max(worst, 1.0)
            continue
        smoothed = cv2.blur(image, size, borderType=cv2.BORDER_REFLECT)
        ahead, behind = (
            ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))
            if axis == 0
            else ((slice(None), slice(1, None)), (slice(None), slice(None, -1)))
        )
        variation = cv2.absdiff(image[ahead], image[behind])
        kept = cv2.absdiff(smoothed[ahead], smoothed[behind])
        total = cv2.sumElems(variation)[0]
        # sum(max(0, d - e)) as (sum(d) - sum(e) + sum(|d - e|)) / 2: no clipping pass.
        lost = (total - cv2.sumElems(kept)[0] + cv2.sumElems(cv2.absdiff(variation, kept))[0]) / 2
        worst = max(worst, 1.0 - lost / total if total > 0 else 1.0)
    return worst


def fine_detail(octaves: np.ndarray | None) -> float | None:
    """Share of keypoints at SIFT's finest scale: ``octaves`` (N,) int8 as in
    ``features.Features`` (-1 is the finest). None without octaves or keypoints."""
    if octaves is None or octaves.size == 0:
        return None
    return float(np.count_nonzero(octaves == -1)) / octaves.size


def assess(
    gray: np.ndarray, keypoints: int, config: QualityConfig = QualityConfig(), fine: float | None = None
) -> PhotoQuality:
    """The quality of an (H, W) uint8 image that had ``keypoints`` keypoints described,
    ``fine`` of them at the finest scale (``fine_detail``; None: not measured, as for a
    photo upscaled to be described, whose finest scale is the interpolation's)."""
    level, spread = brightness(gray), contrast(gray)
    blur = blur_effect(gray, config.blur_window)
    soft = fine is not None and keypoints >= config.min_keypoints and fine < config.min_fine_detail
    if level < config.min_brightness:
        problems: tuple[str, ...] = ("dark",)
    elif spread < config.min_contrast:
        problems = ("little_detail",)
    elif blur >= config.max_blur or soft:
        problems = ("blurred",)
    elif keypoints < config.min_keypoints:
        problems = ("little_detail",)
    else:
        problems = ()
    return PhotoQuality(
        round(level, 1),
        round(spread, 1),
        round(blur, 3),
        int(keypoints),
        None if fine is None else round(fine, 3),
        problems,
    )
