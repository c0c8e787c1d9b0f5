"""Crafted uploads of the outside attack, built from images the tests make: files whose
header says one size and whose decoder would read another."""

from __future__ import annotations

import struct

import numpy as np

from tests.utils import scenes

__all__ = ["jpeg_segments", "with_frame_size", "hidden_frame_jpeg", "png_with_long_chunk", "lying_jpeg"]


def jpeg_segments(jpeg: bytes) -> tuple[list[tuple[int, bytes]], bytes]:
    """A JPEG from cv2 as its (marker, segment) list before SOS, and the bytes from SOS on."""
    pos, segments = 2, []
    while jpeg[pos + 1] != 0xDA:
        (length,) = struct.unpack(">H", jpeg[pos + 2 : pos + 4])
        segments.append((jpeg[pos + 1], jpeg[pos : pos + 2 + length]))
        pos += 2 + length
    return segments, jpeg[pos:]


def with_frame_size(segment: bytes, width: int, height: int) -> bytes:
    return segment[:5] + struct.pack(">HH", height, width) + segment[9:]


def hidden_frame_jpeg(width: int = 30000, height: int = 30000) -> bytes:
    """SOI; ``FF 00`` with a 'length' whose span hides a whole small JPEG (DQT, DHT, SOS and
    its data) under a ``width`` x ``height`` frame header; then a 100x100 frame header; EOI.
    libjpeg reads ``FF 00`` as stuffing, scans on and finds the hidden frame header."""
    segments, scan = jpeg_segments(scenes.encode_jpeg(np.full((64, 64), 90, np.uint8)))
    hidden = b"".join(with_frame_size(s, width, height) if m == 0xC0 else s for m, s in segments) + scan[:-2]
    decoy = next(with_frame_size(s, 100, 100) for m, s in segments if m == 0xC0)
    return b"\xff\xd8" + b"\xff\x00" + struct.pack(">H", 2 + len(hidden)) + hidden + decoy + b"\xff\xd9"


def png_with_long_chunk(length: int = 0x7FFFFFF0) -> bytes:
    """A 640x480 PNG with a text chunk after IHDR that declares ``length`` bytes and holds 100."""
    png = scenes.encode_png(scenes.place_texture(3, (640, 480)))
    return png[:33] + struct.pack(">I", length) + b"tEXt" + b"a" * 100 + png[33:]


def lying_jpeg(width: int, height: int, orientation: int | None = None) -> bytes:
    """A 1280x720 photo whose frame header claims ``width`` x ``height``."""
    jpeg = scenes.encode_jpeg(scenes.place_texture(4, (1280, 720)), quality=90)
    sof = jpeg.index(b"\xff\xc0")
    lie = jpeg[: sof + 5] + struct.pack(">HH", height, width) + jpeg[sof + 9 :]
    return lie if orientation is None else scenes.with_exif_orientation(lie, orientation)
