"""Key-frame selection on GIST descriptors (the MICA system, Nguyen et al. 2014).

The first frame is a key frame; a later frame becomes one when the Euclidean
distance between its GIST and the last key frame's exceeds a threshold (0.25 on
unit-length GIST, ``app.vision.gist``). Comparing with the last *key* frame rather
than the previous frame matters: a slow pan changes little between neighbours but
accumulates, and is still cut into key frames, while a camera standing still adds
none however long it stands.

The same selection runs on descriptors already computed (``select_keyframes``) or
streams over frames (``select_keyframe_frames``): the decoded stills of an upload
(``app.vision.decode``) or the sampled frames of a video (``app.vision.video``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from app.errors import InvalidInput
from app.vision.gist import GistConfig, descriptor_size, gist

__all__ = ["KeyframeConfig", "KeyframeSelector", "select_keyframes", "select_keyframe_frames"]


@dataclass(frozen=True)
class KeyframeConfig:
    """``threshold``: GIST distance to the last key frame that makes a new one (the
    paper's 0.25, on unit-length descriptors). ``sample_fps``: frames a second taken
    from a video before selection; 2 at walking pace (about 1.3 m/s) is one look
    every ~0.65 m, ample because the test is against the last key frame, not the
    previous sample, so a denser sampling only moves each cut a little earlier."""

    threshold: float = 0.25
    sample_fps: float = 2.0

    def __post_init__(self) -> None:
        # GIST is unit length, so no two descriptors are more than 2 apart.
        if not 0.0 <= self.threshold <= 2.0:
            raise ValueError(f"threshold must be from 0 to 2, not {self.threshold!r}")
        if not 0.0 < self.sample_fps <= 60.0:
            raise ValueError(f"sample_fps must be over 0 and at most 60, not {self.sample_fps!r}")


def _check_threshold(threshold: float) -> float:
    threshold = float(threshold)
    if not math.isfinite(threshold) or threshold < 0.0:
        raise InvalidInput(f"key-frame threshold must be a finite number >= 0, got {threshold}")
    return threshold


class KeyframeSelector:
    """Online selection: feed descriptors one at a time, in order.

    ``offer(descriptor: (D,) float32) -> bool`` says whether that frame is a key
    frame; ``indices`` is the (k,) int64 array of the key frames so far.
    """

    def __init__(self, threshold: float = KeyframeConfig.threshold) -> None:
        self.threshold = _check_threshold(threshold)
        self._last: np.ndarray | None = None
        self._count = 0
        self._kept: list[int] = []

    def offer(self, descriptor: np.ndarray) -> bool:
        vector = np.asarray(descriptor, np.float32).reshape(-1)
        if not np.all(np.isfinite(vector)):
            raise InvalidInput(f"descriptor {self._count} has NaN or infinite values")
        if self._last is not None and vector.shape != self._last.shape:
            raise InvalidInput(f"descriptor {self._count} has {vector.size} values, expected {self._last.size}")
        index = self._count
        self._count += 1
        # float64 for the distance: float32 rounding could flip frames sitting on the threshold.
        keep = self._last is None or float(np.linalg.norm(vector.astype(np.float64) - self._last)) > self.threshold
        if keep:
            self._last = vector.astype(np.float64)
            self._kept.append(index)
        return keep

    @property
    def indices(self) -> np.ndarray:
        return np.asarray(self._kept, np.int64)


def select_keyframes(descriptors: np.ndarray, threshold: float = KeyframeConfig.threshold) -> np.ndarray:
    """Key frames of an ordered sequence: (n, D) float descriptors -> (k,) int64 indices.

    Index 0 is always kept (for n > 0); frame i is kept when its distance to the
    last kept frame is strictly greater than ``threshold``. (0, D) gives (0,).
    Raises ``InvalidInput`` for a non-2-D array, NaN/inf values or a bad threshold.
    """
    threshold = _check_threshold(threshold)
    array = np.asarray(descriptors)
    if array.ndim != 2:
        raise InvalidInput(f"descriptors must be an (n, D) array, got shape {array.shape}")
    selector = KeyframeSelector(threshold)
    for row in array:
        selector.offer(row)
    return selector.indices


def select_keyframe_frames(
    frames: Iterable[np.ndarray],
    config: KeyframeConfig = KeyframeConfig(),
    gist_config: GistConfig = GistConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Key frames of ordered images, streaming (one frame in memory at a time).

    ``frames``: (H, W) gray or (H, W, 3) BGR uint8 images in order, e.g. decoded
    stills or ``frame for _, frame in video.sample_frames(...)``.
    Returns ((k,) int64 indices into ``frames``, (k, D) float32 GIST of those frames).
    An empty iterable gives ((0,), (0, D)). Bad images raise ``InvalidImage``.
    """
    selector = KeyframeSelector(config.threshold)
    kept: list[np.ndarray] = []
    for frame in frames:
        descriptor = gist(frame, gist_config)
        if selector.offer(descriptor):
            kept.append(descriptor)
    if not kept:
        return np.zeros(0, np.int64), np.zeros((0, descriptor_size(gist_config)), np.float32)
    return selector.indices, np.stack(kept)
