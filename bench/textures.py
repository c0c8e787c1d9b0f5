"""Seeded textures for rendered scenes: the tests' synthetic places and the corridor
world's walls (``bench.corridor_world``) share one generator."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["place_texture"]


def place_texture(seed: int, size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """A (H, W) uint8 textured scene unique to ``seed``; ``size`` is (width, height)."""
    rng = np.random.default_rng(seed)
    width, height = size
    image = np.full((height, width), int(rng.integers(60, 200)), np.uint8)
    for _ in range(60):
        kind = rng.integers(0, 3)
        colour = int(rng.integers(0, 256))
        if kind == 0:
            centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.circle(image, centre, int(rng.integers(4, 40)), colour, -1)
        elif kind == 1:
            p1 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            p2 = (p1[0] + int(rng.integers(8, 90)), p1[1] + int(rng.integers(8, 90)))
            cv2.rectangle(image, p1, p2, colour, -1)
        else:
            p1 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            p2 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.line(image, p1, p2, colour, int(rng.integers(1, 5)))
    noise = rng.normal(0, 6, image.shape)
    return np.clip(image.astype(np.float32) + noise, 0, 255).astype(np.uint8)
