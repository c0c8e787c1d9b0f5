"""Local features: SIFT keypoints and descriptors, and RootSIFT.

Descriptors are kept as raw SIFT in uint8 (128 bytes a keypoint, what OpenCV
computes with ``descriptorType=CV_8U``) and turned into RootSIFT (Arandjelovic and
Zisserman 2012) in float32 whenever they are compared or quantized.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "FeatureConfig",
    "LONG_SIDE_RANGE",
    "MAX_KEYPOINTS",
    "Features",
    "LEGACY_FIELDS",
    "config_from_record",
    "described_on_grid",
    "extract",
    "root_sift",
    "prepare",
    "to_blobs",
    "from_blobs",
]


@dataclass(frozen=True)
class FeatureConfig:
    """SIFT settings.

    ``long_side``: images are analysed with their long side at most this many pixels.
    ``min_long_side``: smaller images (tiny fisheye frames) are upscaled to this,
    because SIFT finds very few keypoints in a 160x120 frame.
    ``max_keypoints``: keep at most this many, strongest first (0 = no limit).
    ``upright``: describe every keypoint at angle 0, once per location. Phone photos
    of walls and corridors are upright; dropping rotation invariance measured
    +3.7 points ranking top-1 and +1.2 points verified top-1 on ie-tower-dev
    (stride split, 5k words), with about 15% fewer keypoints.
    ``describe_from_octave`` (upright only): -1 (the default) describes every keypoint in
    the octave it was found in (OpenCV's way); 0 describes the keypoints that SIFT found
    in its 2x upsampled first octave (over half of them) from octave 0's first layer, at
    the same position and size, so the description pass builds no upsampled pyramid. On
    ie-tower-dev at 640 px, 0 took 41 against 61 ms of CPU a frame with the same place
    top-1 at 5k words (71.4 % ranking, 88.0 % verified;
    docs/decisions/0013), but ``wayfinder eval`` (stride split, every default)
    measured a loss: 88.7 against 90.2 % place top-1 and 89.5 against 90.6 % floor top-1
    with one photo, and 78.9 against 81.2 % localized with every test. So -1 stays.
    ``grid_step``, ``grid_size``: an image smaller than ``min_long_side`` (a tiny fisheye
    frame, never a phone photo) is described on a dense grid instead of at SIFT's
    detections: upright descriptors every ``grid_step`` pixels of the upscaled image, of
    sizes ``grid_size`` and twice that (0 = detections for every image), less the points
    whose patch has no gradient at all (a blank frame keeps none). Upscaled 160x120
    Corridor frames carry about 220 detections, and most of them sit on the same few
    edges; the grid describes the plain walls and floor too, and the bag of such words
    tells one spot of a corridor from the next. Corridor R@1 from ranking alone (the
    evaluation's baseline row) rose from 64.9 to 90.1 %; see
    docs/decisions/0031-dense-grid-for-tiny-frames.md.
    """

    long_side: int = 640
    min_long_side: int = 480
    max_keypoints: int = 2000
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    upright: bool = True
    describe_from_octave: int = -1
    grid_step: int = 24
    grid_size: int = 16

    def __post_init__(self) -> None:
        # A recipe can come from outside (an imported archive's index): every field is
        # checked, so a bad one is refused here and not in SIFT on every later photo.
        _in_range("long_side", self.long_side, int, *LONG_SIDE_RANGE)
        # Upscaling past the analysis size (or the stock target, when that is smaller) only costs time.
        _in_range("min_long_side", self.min_long_side, int, LONG_SIDE_RANGE[0], max(self.long_side, 480))
        _in_range("max_keypoints", self.max_keypoints, int, 0, MAX_KEYPOINTS)
        _in_range("contrast_threshold", self.contrast_threshold, float, 0.005, 0.5)
        _in_range("edge_threshold", self.edge_threshold, float, 1.0, 100.0)
        _in_range("sigma", self.sigma, float, 0.5, 4.0)
        if not isinstance(self.upright, bool):
            raise ValueError(f"upright must be true or false, not {self.upright!r}")
        if self.describe_from_octave not in (-1, 0) or isinstance(self.describe_from_octave, bool):
            raise ValueError(f"describe_from_octave must be -1 or 0, not {self.describe_from_octave!r}")
        # A step under 16 px puts thousands of points on a frame (8 px: several seconds a photo).
        if self.grid_step != 0 or isinstance(self.grid_step, bool):
            _in_range("grid_step", self.grid_step, int, 16, 256)
        _in_range("grid_size", self.grid_size, int, 1, 1024)


#: Bounds of ``FeatureConfig.long_side``.
LONG_SIDE_RANGE = (64, 4096)
#: Upper bound of a keypoint cap (``FeatureConfig.max_keypoints``, ``Settings.query_max_keypoints``).
MAX_KEYPOINTS = 100_000


def _in_range(name: str, value: object, kind: type, low: float, high: float) -> None:
    """``ValueError`` naming ``name`` unless ``value`` is a ``kind`` (an int for a float
    too, never a bool) within [low, high]."""
    kinds = (int, float) if kind is float else (int,)
    if isinstance(value, bool) or not isinstance(value, kinds) or not low <= value <= high:
        what = "an integer" if kind is int else "a number"
        raise ValueError(f"{name} must be {what} from {low} to {high}, not {value!r}")


#: Fields added to ``FeatureConfig`` after features were first stored, with the value
#: that a stored config without them was made with.
LEGACY_FIELDS: dict[str, object] = {"describe_from_octave": -1, "grid_step": 0, "grid_size": 16}


def config_from_record(record: dict) -> FeatureConfig:
    """The ``FeatureConfig`` a stored config dict describes (``asdict`` of one, as images
    and indexes record it). Unknown keys are ignored; a missing field added later takes
    its ``LEGACY_FIELDS`` value, because the features were made before it existed."""
    fields = FeatureConfig.__dataclass_fields__
    values = {k: v for k, v in record.items() if k in fields}
    for name, legacy in LEGACY_FIELDS.items():
        values.setdefault(name, legacy)
    return FeatureConfig(**values)


@dataclass
class Features:
    """Keypoints of one image, strongest (largest SIFT response) first.

    ``keypoints``: (N, 2) float32 x, y in the pixel frame of the analysed image,
    divided by ``scale`` to give coordinates at analysis resolution 1.0.
    ``descriptors``: (N, 128) uint8 raw SIFT.
    ``image_size``: (width, height) of the analysed image.
    ``octaves``: (N,) int8, the SIFT octave each keypoint was detected in (-1 is the 2x
    upsampled first octave, the finest scale), or None when described on the dense grid.
    Not stored: photo quality reads it (``quality.fine_detail``).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]
    octaves: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def prepare(gray: np.ndarray, config: FeatureConfig = FeatureConfig(), on_grid: bool = False) -> np.ndarray:
    """Resize an (H, W) uint8 image so its long side is within the configured band, or,
    for the dense grid (``on_grid``), is ``min_long_side``: the size a tiny frame is
    upscaled to, so that every grid-described image is described at one scale."""
    height, width = gray.shape[:2]
    long_side = max(height, width)
    target = long_side
    if on_grid:
        target = config.min_long_side
    elif long_side > config.long_side:
        target = config.long_side
    elif long_side < config.min_long_side:
        target = config.min_long_side
    if target == long_side:
        return gray
    scale = target / long_side
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
    return cv2.resize(gray, size, interpolation=interpolation)


def described_on_grid(width: int, height: int, config: FeatureConfig = FeatureConfig()) -> bool:
    """Whether an image of this original size is described on the dense grid."""
    return config.grid_step > 0 and max(width, height) < config.min_long_side


def extract(gray: np.ndarray, config: FeatureConfig = FeatureConfig(), on_grid: bool | None = None) -> Features:
    """SIFT on an (H, W) uint8 grayscale image: at its detections, or on a dense grid.

    ``on_grid``: None decides by the image's own size (``described_on_grid``: tiny
    frames go on the grid). True or False describes it as a map's images were, whatever
    its size (a photo asked of a map); True needs ``config.grid_step > 0``.

    Returns ``Features`` with (N, 2) float32 keypoints, (N, 128) uint8 descriptors and,
    at detections, (N,) int8 octaves; N may be 0 for a blank image.
    """
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError("extract expects an (H, W) uint8 image")
    if on_grid is None:
        on_grid = described_on_grid(gray.shape[1], gray.shape[0], config)
    elif on_grid and config.grid_step <= 0:
        raise ValueError("on_grid=True needs a FeatureConfig with grid_step > 0")
    image = prepare(gray, config, on_grid)
    # Positional: the overload that takes descriptorType has no keyword form.
    sift = cv2.SIFT.create(
        config.max_keypoints, 3, config.contrast_threshold, config.edge_threshold, config.sigma, cv2.CV_8U
    )
    height, width = image.shape[:2]
    octaves: np.ndarray | None = None
    if on_grid:
        grid = _grid(width, height, config.grid_step, config.grid_size)
        keypoints, descriptors = sift.compute(image, grid) if grid else ((), None)
        if descriptors is not None:
            # A patch without any gradient describes nothing (its descriptor is all
            # zeros): a blank frame keeps no keypoints, as at detections.
            textured = np.flatnonzero(descriptors.astype(np.int64).sum(axis=1) > 0)
            keypoints, descriptors = [keypoints[i] for i in textured.tolist()], descriptors[textured]
    elif config.upright:
        keypoints = _upright(sift.detect(image, None))
        # Read before the re-labelling below: the octave the keypoint was found in.
        octaves = _octaves(keypoints)
        if config.describe_from_octave == 0:
            _describe_upsampled_from_octave_zero(keypoints)
        keypoints, descriptors = sift.compute(image, keypoints) if keypoints else ((), None)
        if len(keypoints) != len(octaves):  # had compute dropped some, the octaves would not line up
            octaves = None
    else:
        keypoints, descriptors = sift.detectAndCompute(image, None)
        octaves = _octaves(keypoints)
    if descriptors is None or not keypoints:
        return Features(
            np.zeros((0, 2), np.float32),
            np.zeros((0, 128), np.uint8),
            (width, height),
            None if on_grid else np.zeros(0, np.int8),
        )
    coords = np.array([kp.pt for kp in keypoints], dtype=np.float32).reshape(-1, 2)
    descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8)
    if not config.upright and not on_grid:
        assert octaves is not None  # read with these detections above
        strongest_first = np.argsort([-kp.response for kp in keypoints], kind="stable")
        coords, descriptors = coords[strongest_first], np.ascontiguousarray(descriptors[strongest_first])
        octaves = octaves[strongest_first]
    if config.max_keypoints and len(coords) > config.max_keypoints:
        coords, descriptors = coords[: config.max_keypoints], descriptors[: config.max_keypoints]
        octaves = None if octaves is None else octaves[: config.max_keypoints]
    return Features(coords, descriptors, (width, height), octaves)


def _grid(width: int, height: int, step: int, size: int) -> list:
    """Upright keypoints every ``step`` pixels at sizes ``size`` and ``2 * size``, each
    kept a size away from the border so that its whole patch is inside the image."""
    keypoints = []
    for diameter in (size, 2 * size):
        for y in range(diameter, height - diameter + 1, step):
            for x in range(diameter, width - diameter + 1, step):
                keypoints.append(cv2.KeyPoint(float(x), float(y), float(diameter), 0.0, 0.0))
    return keypoints


def _upright(keypoints: Sequence[cv2.KeyPoint]) -> list[cv2.KeyPoint]:
    """Strongest first, one keypoint per (location, size), with the angle set to 0.

    SIFT emits several orientations for one location; upright they would be copies.
    """
    seen: set[tuple[float, float, float]] = set()
    kept = []
    for kp in sorted(keypoints, key=lambda k: -k.response):
        key = (round(kp.pt[0], 1), round(kp.pt[1], 1), round(kp.size, 1))
        if key in seen:
            continue
        seen.add(key)
        kp.angle = 0.0
        kept.append(kp)
    return kept


def _octaves(keypoints: Sequence[cv2.KeyPoint]) -> np.ndarray:
    """(N,) int8 octaves of OpenCV SIFT keypoints: the low byte of ``octave``, signed."""
    return np.array([kp.octave & 0xFF for kp in keypoints], dtype=np.uint8).view(np.int8)


def _describe_upsampled_from_octave_zero(keypoints: list) -> None:
    """Re-label keypoints of the upsampled octave (-1) as octave 0, layer 0, in place.

    ``compute`` builds its pyramid from the lowest octave among the keypoints it is given
    and reads each descriptor from the keypoint's (octave, layer) image at the keypoint's
    own position and size; with no octave -1 left it never upsamples the image, which
    was two thirds of the description pass.
    """
    for kp in keypoints:
        if kp.octave & 0xFF == 0xFF:  # the low byte holds the octave; -1 is 255
            kp.octave = 0


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise, then square-root, giving unit L2 norm.

    (N, 128) uint8 or float -> (N, 128) contiguous float32. Empty in, empty out.
    """
    if descriptors.shape[0] == 0:
        return np.zeros((0, 128), np.float32)
    x = descriptors.astype(np.float32)
    x /= np.maximum(x.sum(axis=1, keepdims=True), 1e-7)
    np.sqrt(x, out=x)
    return np.ascontiguousarray(x)


def to_blobs(feats: Features) -> tuple[bytes, bytes]:
    """Serialise to (keypoints bytes: float32 N*2, descriptors bytes: uint8 N*128)."""
    return (
        np.ascontiguousarray(feats.keypoints, np.float32).tobytes(),
        np.ascontiguousarray(feats.descriptors, np.uint8).tobytes(),
    )


def from_blobs(keypoints: bytes, descriptors: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``to_blobs``: (N, 2) float32 keypoints and (N, 128) uint8 descriptors."""
    kp = np.frombuffer(keypoints, np.float32).reshape(-1, 2)
    desc = np.frombuffer(descriptors, np.uint8).reshape(-1, 128)
    if kp.shape[0] != desc.shape[0]:
        raise ValueError(f"{kp.shape[0]} keypoints but {desc.shape[0]} descriptors")
    return kp, desc
