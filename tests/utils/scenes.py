"""Synthetic, seeded test images: textured "places", perspective views and sequences.

Each place is a random texture of blobs, rectangles and lines with enough corners
for SIFT. A view of a place is a random mild homography of it, so tests know the
true geometry. Nothing here reads files.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from bench.textures import place_texture

__all__ = [
    "place_texture",
    "view",
    "random_homography",
    "encode_jpeg",
    "encode_png",
    "sequence",
    "with_exif_orientation",
]


def random_homography(seed: int, size: tuple[int, int], strength: float = 0.06) -> np.ndarray:
    """A (3, 3) float64 homography moving each corner by up to ``strength`` of the size."""
    rng = np.random.default_rng(seed)
    width, height = size
    corners = np.float32([[0, 0], [width, 0], [width, height], [0, height]])
    jitter = rng.uniform(-strength, strength, (4, 2)) * np.float32([width, height])
    return cv2.getPerspectiveTransform(corners, (corners + jitter).astype(np.float32))


def view(texture: np.ndarray, seed: int, strength: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """A perspective view of ``texture``: returns ((H, W) uint8 image, (3, 3) homography)."""
    height, width = texture.shape[:2]
    homography = random_homography(seed, (width, height), strength)
    warped = cv2.warpPerspective(texture, homography, (width, height), borderMode=cv2.BORDER_REFLECT)
    rng = np.random.default_rng(seed + 7919)
    gain = rng.uniform(0.85, 1.15)
    warped = np.clip(warped.astype(np.float32) * gain + rng.normal(0, 3, warped.shape), 0, 255)
    return warped.astype(np.uint8), homography


def sequence(texture: np.ndarray, seed: int, n: int) -> list[np.ndarray]:
    """``n`` views of one place, as a short walk of photos."""
    return [view(texture, seed + i)[0] for i in range(n)]


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buffer.tobytes()


def encode_png(image: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".png", image)
    assert ok
    return buffer.tobytes()


def with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """``jpeg`` with an EXIF APP1 segment right after SOI, as phones write it: one IFD0
    entry, Orientation (0x0112, SHORT) = ``orientation`` (6: turn 90 degrees clockwise to show)."""
    ifd = struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + b"MM\x00\x2a" + struct.pack(">I", 8) + ifd
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]
