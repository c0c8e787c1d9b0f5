"""decode: header probing, refusal of bad or huge uploads, bounded grayscale decoding.

Truth: the sizes of images we generate ourselves, hand-built PNG headers, and
OpenCV's full-resolution decode followed by a resize.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.errors import InvalidImage, PayloadTooLarge
from app.vision import decode
from tests.utils import crafted, scenes


def _texture(width: int, height: int, seed: int = 3) -> np.ndarray:
    return scenes.place_texture(seed, (width, height))


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF)


def _png_header_only(width: int, height: int) -> bytes:
    """A valid signature and IHDR (8-bit grayscale), a token IDAT and IEND: no real pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 16))
        + _png_chunk(b"IEND", b"")
    )


@pytest.mark.parametrize("width,height", [(333, 217), (640, 480), (97, 411)])
def test_probe_reads_jpeg_and_png_sizes_from_headers(width, height):
    image = _texture(width, height)
    assert decode.probe(scenes.encode_jpeg(image)) == decode.ImageInfo("jpeg", width, height)
    assert decode.probe(scenes.encode_png(image)) == decode.ImageInfo("png", width, height)


def test_probe_reads_progressive_jpeg_size():
    image = _texture(321, 123)
    ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    data = buffer.tobytes()
    assert 0xC2 in data[: data.index(b"\xff\xda")]  # really an SOF2 frame header
    assert decode.probe(data) == decode.ImageInfo("jpeg", 321, 123)


def test_probe_reads_a_hand_built_png_header():
    assert decode.probe(_png_header_only(1234, 567)) == decode.ImageInfo("png", 1234, 567)


def _bad_inputs() -> dict[str, bytes]:
    jpeg = scenes.encode_jpeg(_texture(320, 240))
    png = scenes.encode_png(_texture(320, 240))
    return {
        "empty": b"",
        "random": np.random.default_rng(11).integers(0, 256, 5000, dtype=np.uint8).tobytes(),
        "text": b"GET / HTTP/1.1\r\nHost: example\r\n\r\nhello, this is not an image",
        "jpeg_header_only": jpeg[:20],
        "jpeg_truncated_half": jpeg[: len(jpeg) // 2],
        "jpeg_truncated_end": jpeg[:-200],
        "png_signature_only": png[:8],
        "png_truncated_half": png[: len(png) // 2],
        "png_zero_width": _png_header_only(0, 10),
    }


@pytest.mark.parametrize("name", sorted(_bad_inputs()))
def test_undecodable_bytes_raise_invalid_image(name):
    data = _bad_inputs()[name]
    with pytest.raises(InvalidImage):
        decode.decode_gray(data)


@pytest.mark.parametrize(
    "name", ["empty", "random", "text", "jpeg_header_only", "png_signature_only", "png_zero_width"]
)
def test_probe_rejects_bad_headers(name):
    with pytest.raises(InvalidImage):
        decode.probe(_bad_inputs()[name])


def test_huge_png_header_is_refused_before_decoding(monkeypatch):
    data = _png_header_only(30000, 30000)
    assert decode.probe(data) == decode.ImageInfo("png", 30000, 30000)

    def must_not_decode(*args, **kwargs):
        raise AssertionError("imdecode was called for a decompression bomb")

    monkeypatch.setattr(cv2, "imdecode", must_not_decode)
    with pytest.raises(PayloadTooLarge):
        decode.decode_gray(data)


def test_pixel_limit_is_inclusive():
    image = _texture(100, 50)
    data = scenes.encode_png(image)
    assert decode.decode_gray(data, decode.DecodeConfig(max_pixels=5000)).shape == (50, 100)
    with pytest.raises(PayloadTooLarge):
        decode.decode_gray(data, decode.DecodeConfig(max_pixels=4999))


@pytest.mark.parametrize("width,height", [(1, 1), (31, 480), (40_000, 1)])
def test_a_side_under_the_minimum_is_not_a_photo(width, height):
    data = scenes.encode_png(np.full((height, width), 128, np.uint8))
    with pytest.raises(InvalidImage, match=f"image is {width}x{height} pixels; a photo needs at least 32"):
        decode.decode_gray(data)


def test_the_minimum_side_is_inclusive():
    assert decode.decode_gray(scenes.encode_png(_texture(32, 32))).shape == (32, 32)


def test_large_jpeg_is_decoded_reduced_to_exactly_the_long_side(monkeypatch):
    small = _texture(640, 480, seed=5)
    big = cv2.resize(small, (4000, 3000), interpolation=cv2.INTER_CUBIC)
    data = scenes.encode_jpeg(big, quality=92)

    flags: list[int] = []
    real_imdecode = cv2.imdecode

    def recording(buffer, flag):
        flags.append(flag)
        return real_imdecode(buffer, flag)

    monkeypatch.setattr(cv2, "imdecode", recording)
    gray = decode.decode_gray(data, decode.DecodeConfig(max_long_side=640))
    monkeypatch.undo()

    assert gray.dtype == np.uint8 and gray.ndim == 2
    assert gray.shape == (480, 640)
    # 4000 // 4 = 1000 >= 640 but 4000 // 8 = 500 < 640: libjpeg decodes at 1/4.
    assert flags == [cv2.IMREAD_REDUCED_GRAYSCALE_4]

    full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    expected = cv2.resize(full, (640, 480), interpolation=cv2.INTER_AREA)
    difference = np.abs(gray.astype(np.int16) - expected.astype(np.int16))
    assert difference.mean() < 2.0


def test_reduced_factor_choice():
    assert decode._reduced_flag(decode.ImageInfo("jpeg", 4000, 3000), 640) == (cv2.IMREAD_REDUCED_GRAYSCALE_4, 4)
    assert decode._reduced_flag(decode.ImageInfo("jpeg", 5120, 100), 640) == (cv2.IMREAD_REDUCED_GRAYSCALE_8, 8)
    assert decode._reduced_flag(decode.ImageInfo("jpeg", 1280, 960), 640) == (cv2.IMREAD_REDUCED_GRAYSCALE_2, 2)
    assert decode._reduced_flag(decode.ImageInfo("jpeg", 1279, 960), 640) == (cv2.IMREAD_GRAYSCALE, 1)
    # PNG has no reduced decoding.
    assert decode._reduced_flag(decode.ImageInfo("png", 4000, 3000), 640) == (cv2.IMREAD_GRAYSCALE, 1)


def test_large_png_is_resized_to_the_long_side():
    image = _texture(1000, 1500, seed=6)
    gray = decode.decode_gray(scenes.encode_png(image), decode.DecodeConfig(max_long_side=640))
    assert gray.shape == (640, round(1000 * 640 / 1500))
    expected = cv2.resize(image, (gray.shape[1], gray.shape[0]), interpolation=cv2.INTER_AREA)
    assert np.array_equal(gray, expected)


@pytest.mark.parametrize("encode", [scenes.encode_jpeg, scenes.encode_png])
def test_smaller_image_is_not_upscaled(encode):
    image = _texture(320, 200)
    gray = decode.decode_gray(encode(image), decode.DecodeConfig(max_long_side=640))
    assert gray.shape == (200, 320)
    assert gray.flags["C_CONTIGUOUS"]


def test_png_decodes_losslessly():
    image = _texture(300, 200)
    assert np.array_equal(decode.decode_gray(scenes.encode_png(image)), image)


def test_16_bit_png_decodes_to_uint8_gray():
    base = _texture(200, 150).astype(np.uint16)
    image16 = base * 257  # 0..65535, so the 8-bit value is exactly base
    gray = decode.decode_gray(scenes.encode_png(image16))
    assert gray.shape == (150, 200) and gray.dtype == np.uint8
    assert np.abs(gray.astype(np.int16) - base.astype(np.int16)).max() <= 1


def test_rgba_png_decodes_to_uint8_gray():
    rng = np.random.default_rng(8)
    bgr = np.stack([_texture(160, 120, seed=s) for s in (1, 2, 3)], axis=2)
    alpha = rng.integers(0, 256, (120, 160, 1), dtype=np.uint8)
    bgra = np.concatenate([bgr, alpha], axis=2)
    gray = decode.decode_gray(scenes.encode_png(bgra))
    assert gray.shape == (120, 160) and gray.dtype == np.uint8
    expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    assert np.abs(gray.astype(np.int16) - expected.astype(np.int16)).max() <= 1


def test_colour_jpeg_decodes_to_gray():
    bgr = np.stack([_texture(160, 120, seed=s) for s in (4, 5, 6)], axis=2)
    gray = decode.decode_gray(scenes.encode_jpeg(bgr, quality=98))
    assert gray.shape == (120, 160) and gray.dtype == np.uint8
    expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    assert np.abs(gray.astype(np.int16) - expected.astype(np.int16)).mean() < 4.0


@pytest.mark.parametrize("size", [(400, 300), (1280, 960)])  # decoded whole; decoded at 1/2 by libjpeg
@pytest.mark.parametrize("orientation,quarter_turns", [(3, 2), (6, -1), (8, 1)])
def test_a_phone_photo_is_analysed_the_way_up_its_exif_orientation_says(size, orientation, quarter_turns):
    # A phone held upright stores the sensor's landscape pixels and says in EXIF how to turn
    # them. Upright SIFT is not rotation invariant: a photo analysed on its side would match
    # none of the map's upright images.
    plain = scenes.encode_jpeg(_texture(*size, seed=9), quality=92)
    tagged = scenes.with_exif_orientation(plain, orientation)
    assert decode.probe(tagged) == decode.probe(plain)  # the header's size is the stored one
    config = decode.DecodeConfig(max_long_side=640)
    upright = decode.decode_gray(plain, config)
    turned = decode.decode_gray(tagged, config)
    assert np.array_equal(turned, np.rot90(upright, quarter_turns))
    assert turned.flags["C_CONTIGUOUS"]


def test_exif_orientation_1_leaves_the_photo_as_stored():
    plain = scenes.encode_jpeg(_texture(400, 300, seed=9), quality=92)
    assert np.array_equal(decode.decode_gray(scenes.with_exif_orientation(plain, 1)), decode.decode_gray(plain))


def test_a_png_cut_inside_its_header_is_an_invalid_image() -> None:
    """An upload cut off within the IHDR chunk, or whose first chunk is not IHDR, is a 422
    ``InvalidImage``, not a crash (``struct.error``) or a size read from other bytes."""
    png = scenes.encode_png(_texture(320, 240))
    assert png[12:16] == b"IHDR"
    for data in (png[:20], png[:23], png[:12] + b"IDAT" + png[16:]):
        with pytest.raises(InvalidImage, match="IHDR"):
            decode.probe(data)
        with pytest.raises(InvalidImage):
            decode.decode_gray(data)


def test_a_jpeg_frame_header_of_zero_width_is_refused() -> None:
    """The JPEG frame header's width of 0 is corrupt, as the PNG's is: ``probe`` (which the
    walk and archive uploads call before decoding) must not report a 0-pixel image."""
    jpeg = scenes.encode_jpeg(_texture(320, 240))
    sof = jpeg.index(b"\xff\xc0")
    assert struct.unpack(">HH", jpeg[sof + 5 : sof + 9]) == (240, 320)
    zero_width = jpeg[: sof + 7] + b"\x00\x00" + jpeg[sof + 9 :]
    with pytest.raises(InvalidImage, match="zero width or height"):
        decode.probe(zero_width)


# -- crafted files of the outside attack -------------------------------------------------


def test_a_stuffed_ff00_cannot_hide_a_huge_frame_header():
    data = crafted.hidden_frame_jpeg()
    assert len(data) < 4000
    with pytest.raises(InvalidImage, match="FF 00"):
        decode.probe(data)
    with pytest.raises(InvalidImage, match="FF 00"):
        decode.decode_gray(data)


def test_stray_bytes_between_jpeg_segments_are_refused():
    jpeg = scenes.encode_jpeg(_texture(320, 240))
    segments, _ = crafted.jpeg_segments(jpeg)
    after_first = 2 + len(segments[0][1])
    with pytest.raises(InvalidImage, match="not a marker"):
        decode.probe(jpeg[:after_first] + b"\x00\x00" + jpeg[after_first:])


def test_a_png_chunk_longer_than_the_file_is_refused():
    data = crafted.png_with_long_chunk()
    with pytest.raises(InvalidImage, match="declares 2147483632 bytes"):
        decode.probe(data)
    with pytest.raises(InvalidImage, match="tEXt"):
        decode.decode_gray(data)


_MEASURE = """
import resource, sys
from app.vision import decode
data = open(sys.argv[1], "rb").read()
if sys.argv[2] == "trust-probe":
    decode.probe = lambda _: decode.ImageInfo("jpeg", 100, 100)  # a probe that misreads, as it once did
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    decode.decode_gray(data)
    outcome = "decoded"
except Exception as exc:
    outcome = type(exc).__name__
print(outcome, (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
"""


def _decode_in_a_process(data: bytes, tmp_path, mode: str = "") -> tuple[str, int]:
    """(what decode_gray did, the growth of the peak RSS in MB) in a fresh interpreter."""
    path = tmp_path / "upload"
    path.write_bytes(data)
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}
    env["PYTHONPATH"] = str(Path(decode.__file__).resolve().parents[2])
    done = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(path), mode], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    outcome, grown = done.stdout.split()
    return outcome, int(grown)


@pytest.mark.parametrize("make", [crafted.hidden_frame_jpeg, crafted.png_with_long_chunk], ids=lambda f: f.__name__)
def test_a_crafted_upload_is_refused_without_its_memory(make, tmp_path):
    data = make()
    outcome, grown_mb = _decode_in_a_process(data, tmp_path)
    assert outcome == "InvalidImage"
    assert grown_mb < 50


def test_opencv_bounds_the_decode_when_the_probe_reads_another_size(tmp_path):
    # The probe is the first check; OpenCV's own, on libjpeg's header, holds without it.
    outcome, grown_mb = _decode_in_a_process(crafted.hidden_frame_jpeg(), tmp_path, "trust-probe")
    assert outcome == "PayloadTooLarge"
    assert grown_mb < 50


@pytest.mark.parametrize("orientation", [None, 3, 6, 8])
def test_a_frame_header_claiming_more_than_its_data_is_refused(orientation):
    data = crafted.lying_jpeg(7000, 7000, orientation)
    assert decode.probe(data) == decode.ImageInfo("jpeg", 7000, 7000)
    with pytest.raises(InvalidImage, match="ends before the 7000x7000 frame"):
        decode.decode_gray(data)
    with pytest.raises(InvalidImage, match="ends before the 1280x1440 frame"):
        decode.decode_gray(crafted.lying_jpeg(1280, 1440, orientation))


def test_a_flat_mid_gray_photo_is_still_decoded():
    # A blank photo is libjpeg's fill everywhere: a valid image, for the later checks to judge.
    blank = scenes.encode_jpeg(np.full((480, 640), 128, np.uint8))
    assert np.all(decode.decode_gray(blank) == 128)


def test_a_decoded_size_other_than_the_header_is_refused():
    with pytest.raises(InvalidImage, match="header says 50x40 but its data decodes as 100x80"):
        decode._check_decoded(np.zeros((80, 100), np.uint8), decode.ImageInfo("png", 50, 40), 1)
    # At 1/8 libjpeg rounds up; turned a quarter by EXIF orientation, it is the same image.
    decode._check_decoded(np.ones((5, 13), np.uint8), decode.ImageInfo("jpeg", 97, 33), 8)
    decode._check_decoded(np.ones((13, 5), np.uint8), decode.ImageInfo("jpeg", 97, 33), 8)
