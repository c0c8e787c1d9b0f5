"""Match codes as earlier Wayfinder versions wrote them, for the backward-compatibility tests."""

from __future__ import annotations

import numpy as np


def older_int8_codes(descriptors: np.ndarray) -> np.ndarray:
    """(n, d) float rows -> (n, d) int8, each row scaled so its largest magnitude is 127
    (the int8 match codes of index format 2 before float16)."""
    x = np.asarray(descriptors, np.float32)
    peak = np.maximum(np.abs(x).max(axis=1, keepdims=True), 1e-12)
    return np.rint(x * (127.0 / peak)).astype(np.int8)
