"""Bytes to a grayscale image of bounded size.

The header is read before any pixel is decoded, so an upload that claims
50,000 x 50,000 pixels (a decompression bomb) is refused without allocating it.
Large JPEGs are decoded at 1/2, 1/4 or 1/8 scale directly by libjpeg
(``IMREAD_REDUCED_*``), so a 12 MP phone photo costs little more than a small one.
A JPEG's EXIF orientation is applied (``cv2.imdecode`` does it unless told
``IMREAD_IGNORE_ORIENTATION``): a phone held upright stores its sensor's pixels on their
side, and upright SIFT would match none of the map's images with them. ``probe`` reports
the stored size, before any turn.

The header is read along the path libjpeg takes (what it would only warn about and step
over is refused), PNG chunks must fit in the file, OpenCV's own pixel bound
(``OPENCV_IO_MAX_IMAGE_PIXELS``, set in ``app``) holds should the two readers still
disagree, and the decoded image must be the one the header declares.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from app.errors import InvalidImage, PayloadTooLarge

__all__ = ["ImageInfo", "probe", "decode_gray", "DecodeConfig", "JPEG_SIGNATURE", "PNG_SIGNATURE"]

_JPEG_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
#: The opening bytes of each format this module decodes.
JPEG_SIGNATURE = b"\xff\xd8\xff"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class DecodeConfig:
    """How large an image may be, how small, and how large it is analysed.

    ``min_side``: fewer pixels than this on a side is not a photo (a 1x1 tracking pixel,
    a 40000x1 strip): SIFT finds nothing in it, and as a map image it would count as
    covering its place."""

    max_long_side: int = 640
    max_pixels: int = 50_000_000
    min_side: int = 32


@dataclass(frozen=True)
class ImageInfo:
    format: str  # "jpeg" or "png"
    width: int
    height: int


def _probe_jpeg(data: bytes) -> tuple[int, int]:
    """The first frame header's (width, height), read along the path libjpeg takes.

    Anything libjpeg would step over with only a warning (``FF 00``, stray bytes before a
    marker) is refused: it would scan on for the next marker where this reader skipped a
    length, and the two would read different frame headers (a small one probed, a huge
    one decoded)."""
    pos = 2
    n = len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            raise InvalidImage(f"corrupt JPEG: byte {pos} is not a marker (stray bytes between segments)")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x00:
            raise InvalidImage(f"corrupt JPEG: a stuffed FF 00 at byte {pos}, outside the image data")
        if marker in (0xDA, 0xD9):
            raise InvalidImage("corrupt JPEG: image data or its end before any frame header")
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if length < 2:
            raise InvalidImage("corrupt JPEG: bad segment length")
        if marker in _JPEG_SOF_MARKERS:
            if pos + 9 > n:
                break
            height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
            if width == 0 or height == 0:
                raise InvalidImage("corrupt JPEG: zero width or height")
            return width, height
        pos += 2 + length
    raise InvalidImage("corrupt JPEG: no frame header found")


def _check_png_chunks(data: bytes) -> None:
    """Refuse a chunk that declares more bytes than the file holds: OpenCV's PNG reader
    allocates a chunk's declared length before reading it (a 200 KB file claiming a 2 GB
    text chunk cost 2 GB and 9 s)."""
    pos, n = 8, len(data)
    while pos + 8 <= n:
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > n:
            raise InvalidImage(
                f"corrupt PNG: chunk {kind!r} at byte {pos} declares {length} bytes; the file has {n - pos - 12} left"
            )
        if kind == b"IEND":
            return
        pos = end


def probe(data: bytes) -> ImageInfo:
    """Read format and size from the header only.

    Raises ``InvalidImage`` for empty, truncated or non-JPEG/PNG bytes.
    """
    if not data:
        raise InvalidImage("empty file")
    if data.startswith(JPEG_SIGNATURE):
        width, height = _probe_jpeg(data)
        return ImageInfo("jpeg", width, height)
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise InvalidImage("corrupt PNG: missing IHDR header")
        width, height = struct.unpack(">II", data[16:24])
        if width == 0 or height == 0:
            raise InvalidImage("corrupt PNG: zero width or height")
        _check_png_chunks(data)
        return ImageInfo("png", width, height)
    raise InvalidImage("not a JPEG or PNG image")


def _reduced_flag(info: ImageInfo, long_side: int) -> tuple[int, int]:
    """The cheapest libjpeg reduction that still leaves at least ``long_side`` pixels."""
    if info.format != "jpeg":
        return cv2.IMREAD_GRAYSCALE, 1
    source_long = max(info.width, info.height)
    for factor, flag in (
        (8, cv2.IMREAD_REDUCED_GRAYSCALE_8),
        (4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
        (2, cv2.IMREAD_REDUCED_GRAYSCALE_2),
    ):
        if source_long // factor >= long_side:
            return flag, factor
    return cv2.IMREAD_GRAYSCALE, 1


#: libjpeg's value for the blocks it fills in when the image data ends before the frame does.
_JPEG_FILL = 128


def _check_decoded(image: np.ndarray, info: ImageInfo, factor: int) -> None:
    """Refuse a decode that is not the image the header describes: another size (turned a
    quarter by EXIF orientation is the same one), or a JPEG whose data ran out before its
    frame and whose last rows are libjpeg's flat fill (a 1280x720 photo whose header claims
    7000x7000). A photo that is flat mid-gray everywhere is left to the later checks."""
    height, width = image.shape[:2]
    expected = (-(-info.height // factor), -(-info.width // factor))
    if (height, width) not in (expected, expected[::-1]):
        raise InvalidImage(
            f"corrupt {info.format.upper()}: its header says {info.width}x{info.height} "
            f"but its data decodes as {width * factor}x{height * factor}"
        )
    if info.format == "jpeg" and image.ndim == 2:
        # The stored last row is an outer row or column once EXIF orientation turned it.
        edges = []
        if (height, width) == expected:
            edges += [image[0], image[-1]]
        if (width, height) == expected:
            edges += [image[:, 0], image[:, -1]]
        if any(np.all(edge == _JPEG_FILL) for edge in edges) and not np.all(image == _JPEG_FILL):
            raise InvalidImage(
                f"corrupt JPEG: its image data ends before the {info.width}x{info.height} frame its header declares"
            )


def decode_gray(data: bytes, config: DecodeConfig = DecodeConfig()) -> np.ndarray:
    """Decode to grayscale with the long side at most ``config.max_long_side``.

    Returns an (H, W) uint8 array. Smaller images are not upscaled here.
    Raises ``InvalidImage`` for undecodable bytes or a side under ``config.min_side``,
    and ``PayloadTooLarge`` when the header's pixel count exceeds ``config.max_pixels``.
    """
    info = probe(data)
    if info.width * info.height > config.max_pixels:
        raise PayloadTooLarge(
            f"image is {info.width}x{info.height} = {info.width * info.height} pixels; the limit is {config.max_pixels}"
        )
    if min(info.width, info.height) < config.min_side:
        raise InvalidImage(
            f"image is {info.width}x{info.height} pixels; a photo needs at least {config.min_side} on each side"
        )
    flag, factor = _reduced_flag(info, config.max_long_side)
    buffer = np.frombuffer(data, dtype=np.uint8)
    try:
        image = cv2.imdecode(buffer, flag)
    except cv2.error as exc:
        # OpenCV's own bound (OPENCV_IO_MAX_IMAGE_PIXELS, set in ``app``), checked on the
        # decoder's header before it allocates: reached only when the probe read another size.
        if "CV_IO_MAX_IMAGE" in str(exc):
            raise PayloadTooLarge(
                f"the {info.format.upper()} decoder reads this image as over OpenCV's pixel limit "
                f"(OPENCV_IO_MAX_IMAGE_PIXELS); its header says {info.width}x{info.height}"
            ) from None
        raise InvalidImage(f"corrupt {info.format.upper()}: the image data could not be decoded") from None
    if image is None or image.size == 0:
        raise InvalidImage(f"corrupt {info.format.upper()}: the image data could not be decoded")
    _check_decoded(image, info, factor)
    if image.ndim == 3:  # 16-bit or palette PNGs can come back with channels
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(1, int(image.max())))
    height, width = image.shape[:2]
    long_side = max(height, width)
    if long_side > config.max_long_side:
        scale = config.max_long_side / long_side
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image)
