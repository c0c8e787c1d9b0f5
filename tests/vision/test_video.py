"""video: sampling real files we write ourselves, refusing bad or long ones, lying metadata.

Truth: videos written here with ``cv2.VideoWriter`` (MJPG in .avi; mp4v in .mp4
when this OpenCV build can write it) from known frames at a known rate; AVI
headers patched by hand; and a fake capture that reports whatever metadata a
test wants, for claims no writer would produce (NaN rates, a lying frame count).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.errors import InvalidInput, PayloadTooLarge
from app.vision import keyframes, video
from tests.utils.matroska import retime
from tests.utils.mp4 import retime_fast_start
from tests.vision.test_keyframes import synthetic_walk

FPS = 10.0


def _write(path: Path, frames: list[np.ndarray], fps: float = FPS, fourcc: str = "MJPG") -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    if not writer.isOpened():
        pytest.skip(f"this OpenCV build cannot write {fourcc} to {path.suffix}")
    for frame in frames:
        writer.write(frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


@pytest.fixture(scope="module")
def walk() -> tuple[list[np.ndarray], np.ndarray]:
    return synthetic_walk()


@pytest.fixture(scope="module")
def walk_avi(walk, tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("video") / "walk.avi", walk[0])


class FakeCapture:
    """Decodes ``frames``; reports ``fps``, ``count`` and ``pos_ms(i)`` as told."""

    def __init__(self, frames, fps, count, pos_ms, size=None):
        self.frames, self.fps, self.count, self.pos_ms = frames, fps, count, pos_ms
        self.size = size or (frames[0].shape[1], frames[0].shape[0])
        self.index = -1
        self.released = False

    def isOpened(self):  # noqa: N802 (OpenCV's name)
        return True

    def get(self, prop):
        return {
            cv2.CAP_PROP_FPS: self.fps,
            cv2.CAP_PROP_FRAME_COUNT: self.count,
            cv2.CAP_PROP_FRAME_WIDTH: self.size[0],
            cv2.CAP_PROP_FRAME_HEIGHT: self.size[1],
            cv2.CAP_PROP_POS_MSEC: self.pos_ms(self.index),
        }[prop]

    def grab(self):
        self.index += 1
        return self.index < len(self.frames)

    def retrieve(self):
        return True, self.frames[self.index].copy()

    def release(self):
        self.released = True


@pytest.fixture
def fake(monkeypatch, tmp_path):
    """``fake(**kwargs) -> (path, capture)``: sample_frames on ``path`` reads ``capture``."""
    path = tmp_path / "fake.bin"
    path.write_bytes(b"not read")

    def make(n=40, fps=FPS, count=None, pos_ms=None, size=None, shape=(48, 64, 3)):
        frames = [np.full(shape, i % 256, np.uint8) for i in range(n)]
        capture = FakeCapture(frames, fps, n if count is None else count, pos_ms or (lambda i: 100.0 * i), size)
        monkeypatch.setattr(video, "_open_capture", lambda _: capture)
        return str(path), capture

    return make


def test_sampled_count_timestamps_and_content(walk, walk_avi):
    frames, moving = walk
    info = video.probe_video(str(walk_avi))
    assert (info.width, info.height, info.fps, info.frame_count) == (320, 240, FPS, len(frames))
    assert info.duration_s == pytest.approx(len(frames) / FPS)
    samples = list(video.sample_frames(str(walk_avi), sample_fps=2.0))
    # 110 frames at 10 fps = 11 s; every 0.5 s from 0 to 10.5 -> 22 frames: 0, 5, 10, ...
    assert len(samples) == 22
    np.testing.assert_allclose([t for t, _ in samples], 0.5 * np.arange(22), atol=1e-6)
    for k, (_, frame) in enumerate(samples):
        assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
        # MJPEG drops the sensor noise we added, so compare blurred images: the right
        # frame is close, and during a pan closer than its neighbours (6 px away).
        gray = cv2.GaussianBlur(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), (5, 5), 1.5).astype(np.float32)

        def error(i: int) -> float:
            return float(np.abs(gray - cv2.GaussianBlur(frames[i], (5, 5), 1.5)).mean())

        assert error(5 * k) < 2.5
        if moving[5 * k] and 0 < 5 * k < len(frames) - 1:
            assert error(5 * k) < min(error(5 * k - 1), error(5 * k + 1))


def test_uneven_rate_and_rates_above_the_videos(walk_avi):
    # At 3 fps the targets are k/3 s; the first frame at or after each: 0, .4, .7, 1.0, 1.4, ...
    times = [t for t, _ in video.sample_frames(str(walk_avi), sample_fps=3.0)]
    expected, target = [], 0.0
    for i in range(110):
        t = i / FPS
        if t + 1e-9 >= target:
            expected.append(t)
            target = (np.floor(t * 3.0 + 1e-6) + 1) / 3.0
    np.testing.assert_allclose(times, expected, atol=1e-6)
    assert len(list(video.sample_frames(str(walk_avi), sample_fps=100.0))) == 110


def test_mp4v_in_mp4(walk, tmp_path):
    path = _write(tmp_path / "walk.mp4", walk[0][:30], fourcc="mp4v")
    samples = list(video.sample_frames(str(path), sample_fps=5.0))
    assert len(samples) == 15
    np.testing.assert_allclose([t for t, _ in samples], 0.2 * np.arange(15), atol=1e-6)


def test_walk_video_keeps_fewer_key_frames_while_standing_still(walk, walk_avi):
    frames, moving = walk
    samples = list(video.sample_frames(str(walk_avi), sample_fps=FPS))
    assert len(samples) == len(frames)
    indices, descriptors = keyframes.select_keyframe_frames(frame for _, frame in samples)
    flags = np.zeros(len(frames), bool)
    flags[indices] = True
    assert descriptors.shape == (len(indices), 512)
    assert flags[0] and flags[~moving].sum() <= 3
    assert flags[moving].sum() >= 4 and flags[moving].mean() > 4 * flags[~moving].mean()


def test_empty_garbage_and_missing_files(tmp_path):
    empty = tmp_path / "empty.avi"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    for path in (empty, garbage):
        with pytest.raises(InvalidInput):
            video.sample_frames(str(path), 2.0)
    with pytest.raises(FileNotFoundError):
        video.sample_frames(str(tmp_path / "missing.avi"), 2.0)


@pytest.mark.parametrize("extension,named", [(".jpg", "JPEG"), (".png", "PNG"), (".bmp", "BMP"), (".tiff", "TIFF")])
def test_a_still_image_is_not_a_video(walk, tmp_path, extension, named):
    """FFmpeg opens a single photo as a one-frame video; it would have been mapped as a walk."""
    ok, encoded = cv2.imencode(extension, walk[0][0])
    assert ok
    path = tmp_path / "walk.mp4"
    path.write_bytes(encoded.tobytes())
    for read in (video.probe_video, lambda p: next(video.sample_frames(p, 2.0))):
        with pytest.raises(InvalidInput, match=f"the file is a {named} image, not a video"):
            read(str(path))


def test_still_image_formats_by_their_opening_bytes():
    assert video.still_image_format(b"RIFF\x10\x00\x00\x00WEBPVP8 ") == "WebP"
    assert video.still_image_format(b"GIF89a\x01\x00") == "GIF"
    assert video.still_image_format(b"RIFF\x10\x00\x00\x00AVI LIST") is None  # an AVI is RIFF too
    assert video.still_image_format(b"\x00\x00\x00\x18ftypmp42") is None
    assert video.still_image_format(b"") is None


def test_truncated_avi_and_mp4(walk, walk_avi, tmp_path):
    data = walk_avi.read_bytes()
    half = tmp_path / "half.avi"
    half.write_bytes(data[: len(data) // 2])
    # An AVI cut in half still opens (the header is intact) and decodes its first half;
    # the shortfall against the header's frame count is found at the end.
    with pytest.raises(InvalidInput, match="truncated"):
        list(video.sample_frames(str(half), 2.0))
    header_only = tmp_path / "header.avi"
    header_only.write_bytes(data[:4096])
    with pytest.raises(InvalidInput):
        list(video.sample_frames(str(header_only), 2.0))
    mp4 = _write(tmp_path / "walk.mp4", walk[0][:30], fourcc="mp4v")
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(mp4.read_bytes()[: os.path.getsize(mp4) // 2])
    with pytest.raises(InvalidInput):
        list(video.sample_frames(str(cut), 2.0))


def _slowing_mkv(walk, tmp_path: Path, name: str = "slowing.mkv") -> tuple[Path, list[float]]:
    """40 frames, the first 20 at 30 fps and the rest at 15 fps (a phone in a dim corridor),
    in Matroska, which has no frame count: ``(path, the frames' times in s)``."""
    times_ms = [round(1000 * i / 30) for i in range(20)] + [round(1000 * (19 / 30 + (j + 1) / 15)) for j in range(20)]
    written = _write(tmp_path / "even.mkv", walk[0][:40], fps=30.0)
    path = tmp_path / name
    path.write_bytes(retime(written.read_bytes(), times_ms))
    return path, [t / 1000 for t in times_ms]


def test_variable_rate_matroska_is_sampled_by_its_times(walk, tmp_path):
    path, times = _slowing_mkv(walk, tmp_path)
    info = video.probe_video(str(path))
    # The count FFmpeg reports is the duration at the first, faster rate: 61, over the 40
    # frames the file has. The file is whole all the same.
    assert info.fps == 30.0 and info.frame_count == 61
    samples = [t for t, _ in video.sample_frames(str(path), sample_fps=2.0)]
    expected = [next(t for t in times if t + 1e-3 >= k / 2) for k in range(4)]  # 0, .5, 1.0, 1.5 s
    # Read at the nominal rate, the 40 frames would end at 39 / 30 s, before the 1.5 s sample.
    np.testing.assert_allclose(samples, expected, atol=2e-3)


def test_truncated_matroska_even_or_variable(walk, tmp_path):
    # A cut file keeps its header's duration, which its times then fall short of.
    even = _write(tmp_path / "even.mkv", walk[0][:40], fps=10.0)
    slowing, _ = _slowing_mkv(walk, tmp_path)
    for whole in (even, slowing):
        data = whole.read_bytes()
        cut = tmp_path / f"cut-{whole.name}"
        cut.write_bytes(data[: len(data) // 2])
        with pytest.raises(InvalidInput, match="truncated"):
            list(video.sample_frames(str(cut), 2.0))


def _mp4(walk, tmp_path: Path, times: list[float], name: str) -> Path:
    written = _write(tmp_path / f"written-{name}", walk[0][: len(times)], fps=30.0, fourcc="mp4v")
    path = tmp_path / name
    path.write_bytes(retime_fast_start(written.read_bytes(), times))
    return path


SLOWING = [i / 30 for i in range(20)] + [19 / 30 + (j + 1) / 15 for j in range(20)]  # 30 fps, then 15


def test_variable_rate_mp4_is_whole_and_sampled_by_its_times(walk, tmp_path):
    """An MP4 counts its frames exactly and FFmpeg reports their mean rate, so a phone's
    slowing video is whole by its count, and sampled by its frames' times."""
    path = _mp4(walk, tmp_path, SLOWING, "slowing.mp4")
    info = video.probe_video(str(path))
    assert info.frame_count == 40 and info.fps == pytest.approx(40 / (SLOWING[-1] + 1 / 15))
    samples = [t for t, _ in video.sample_frames(str(path), sample_fps=2.0)]
    expected = [next(t for t in SLOWING if t + 1e-3 >= k / 2) for k in range(4)]  # 0, .5, 1.0, 1.5 s
    np.testing.assert_allclose(samples, expected, atol=2e-3)


@pytest.mark.parametrize("times", [[i / 30 for i in range(40)], SLOWING], ids=["even", "slowing"])
@pytest.mark.parametrize("kept", [0.5, 0.9])
def test_a_cut_fast_start_mp4_is_truncated_even_or_variable(walk, tmp_path, times, kept):
    """With its index (``moov``) first, a cut MP4 still opens and decodes its first frames; the
    shortfall against the count is found at the end. (Index last, it does not open.)"""
    data = _mp4(walk, tmp_path, times, "whole.mp4").read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * kept)])
    assert video.probe_video(str(cut)).frame_count == 40
    with pytest.raises(InvalidInput, match="truncated"):
        list(video.sample_frames(str(cut), 2.0))


def test_too_long_by_metadata_is_refused_before_decoding(walk_avi):
    with pytest.raises(PayloadTooLarge, match="11.0 s"):
        video.sample_frames(str(walk_avi), 2.0, max_duration_s=5.0)
    assert len(list(video.sample_frames(str(walk_avi), 2.0, max_duration_s=11.0))) == 22


def test_too_long_when_the_frame_count_lies(fake):
    path, capture = fake(n=100, count=10)  # claims 1 s, holds 10 s
    frames = video.sample_frames(path, 2.0, max_duration_s=5.0)
    with pytest.raises(PayloadTooLarge, match="longer"):
        list(frames)
    assert capture.released


def test_too_many_pixels_by_metadata_and_by_frame(walk_avi, fake):
    with pytest.raises(PayloadTooLarge, match="pixels"):
        video.sample_frames(str(walk_avi), 2.0, max_pixels=320 * 240 - 1)
    path, _ = fake(size=(16, 16))  # claims 16x16, decodes 64x48
    with pytest.raises(PayloadTooLarge, match="pixels"):
        list(video.sample_frames(path, 2.0, max_pixels=1000))


def test_too_many_sampled_frames(walk_avi):
    with pytest.raises(PayloadTooLarge, match="frames"):
        list(video.sample_frames(str(walk_avi), 2.0, max_frames=10))


@pytest.mark.parametrize("fps", [0.0, float("nan"), -5.0, 1e6])
def test_bogus_rate_uses_presentation_times(fake, fps):
    path, _ = fake(fps=fps, count=40)  # frames 100 ms apart by their timestamps
    times = [t for t, _ in video.sample_frames(path, 2.0)]
    np.testing.assert_allclose(times, 0.5 * np.arange(8), atol=1e-9)


@pytest.mark.parametrize("fps", [0.0, float("nan"), 1e6])
def test_bogus_rate_and_timestamps_assume_30_fps(fake, fps):
    path, _ = fake(n=60, fps=fps, pos_ms=lambda i: float("nan"))
    times = [t for t, _ in video.sample_frames(path, 5.0)]
    # 60 frames at an assumed 30 fps = 2 s; every 0.2 s -> frames 0, 6, 12, ...
    np.testing.assert_allclose(times, 0.2 * np.arange(10), atol=1e-9)


def test_good_rate_with_stuck_timestamps_uses_the_rate(fake):
    path, _ = fake(n=40, fps=20.0, pos_ms=lambda i: 0.0)
    times = [t for t, _ in video.sample_frames(path, 4.0)]
    np.testing.assert_allclose(times, 0.25 * np.arange(8), atol=1e-9)


def test_huge_rate_in_a_real_avi_header(walk_avi, tmp_path):
    # Patch the stream header to 100000 frames a second (and the main header's frame
    # period to 10 us): FFmpeg then reports 1e5 fps and timestamps 0.01 ms apart.
    data = bytearray(walk_avi.read_bytes())
    avih, strh = data.find(b"avih"), data.find(b"strh")
    data[avih + 8 : avih + 12] = struct.pack("<I", 10)
    data[strh + 8 + 20 : strh + 8 + 28] = struct.pack("<II", 1, 100000)
    path = tmp_path / "fast.avi"
    path.write_bytes(bytes(data))
    info = video.probe_video(str(path))
    assert info.fps is None and info.duration_s is None  # 1e5 fps is not believed
    times = [t for t, _ in video.sample_frames(str(path), 2.0)]
    # Neither the rate nor the 10 us steps are plausible: 30 fps is assumed.
    assert len(times) == len(np.arange(0, 110 / 30.0, 0.5))
    assert times[1] == pytest.approx(15 / 30.0)


def test_gray_decoder_output_becomes_bgr(fake):
    path, _ = fake(n=3, shape=(48, 64))
    (_, frame), *_ = list(video.sample_frames(path, 100.0))
    assert frame.shape == (48, 64, 3)


@pytest.mark.parametrize(
    "kwargs",
    [{"sample_fps": 0}, {"sample_fps": float("nan")}, {"max_frames": 0}, {"max_duration_s": -1}, {"max_pixels": 0}],
)
def test_bad_parameters(walk_avi, kwargs):
    with pytest.raises(InvalidInput):
        video.sample_frames(str(walk_avi), **{"sample_fps": 2.0, **kwargs})


def test_limits_are_inclusive(walk_avi):
    # A 320x240 video under a 320*240 pixel limit, and its 22 samples under a 22-frame
    # limit, are within the limits: only going over them is refused (413).
    assert len(list(video.sample_frames(str(walk_avi), 2.0, max_pixels=320 * 240))) == 22
    assert len(list(video.sample_frames(str(walk_avi), 2.0, max_frames=22))) == 22
    with pytest.raises(PayloadTooLarge, match="frames"):
        list(video.sample_frames(str(walk_avi), 2.0, max_frames=21))


def test_a_wild_timestamp_jump_is_not_believed(fake):
    # One corrupt packet puts frames 20.. an hour later; steps over 10 s are not believed,
    # so the 4 s video is neither refused as too long nor sampled with a hole.
    path, _ = fake(n=40, pos_ms=lambda i: 100.0 * i + (3_600_000.0 if i >= 20 else 0.0))
    times = [t for t, _ in video.sample_frames(path, 2.0)]
    np.testing.assert_allclose(times, 0.5 * np.arange(8), atol=1e-9)


def test_a_gap_in_time_does_not_turn_into_a_burst(fake):
    # Frames 0-9 every 0.1 s, then a believable 5 s gap (frame 10 at 6.0 s), then 0.1 s
    # again: after the gap sampling resumes every 0.5 s from 6.0 s, not with one frame for
    # each missed period.
    path, _ = fake(n=40, pos_ms=lambda i: 100.0 * i + (5_000.0 if i >= 10 else 0.0))
    times = [t for t, _ in video.sample_frames(path, 2.0)]
    np.testing.assert_allclose(times, [0.0, 0.5, 6.0, 6.5, 7.0, 7.5, 8.0, 8.5], atol=1e-9)


def test_bgra_decoder_output_becomes_bgr(fake):
    path, capture = fake(n=3, shape=(48, 64, 4))
    (_, frame), *_ = list(video.sample_frames(path, 100.0))
    assert frame.shape == (48, 64, 3)
    np.testing.assert_array_equal(frame, capture.frames[0][:, :, :3])


def test_no_decodable_frame_is_refused_when_called(fake):
    # The upload probe relies on sample_frames refusing at the call, before iteration.
    path, capture = fake(n=0, size=(64, 48))
    with pytest.raises(InvalidInput, match="no decodable frames"):
        video.sample_frames(path, 2.0)
    assert capture.released


@pytest.mark.parametrize(
    "fps,count,expected_fps,expected_count",
    [
        (1000.0, 40, 1000.0, 40),  # the top of the plausible range (0, 1000] is believed
        (10.0, 0, 10.0, None),  # a zero frame count is no claim
    ],
)
def test_metadata_claims_at_their_bounds(fake, fps, count, expected_fps, expected_count):
    path, _ = fake(n=40, fps=fps, count=count)
    info = video.probe_video(path)
    assert info.fps == expected_fps and info.frame_count == expected_count
    assert info.duration_s == (None if expected_count is None else pytest.approx(count / fps))
