"""Walk-through videos: sample frames at a fixed rate, with bounded cost.

OpenCV's ``VideoCapture`` reads from a file path, so the caller writes the upload
to a temporary file and passes its path; nothing here touches the network or
keeps the file open after the frames are read.

Container metadata (frame rate, frame count, size) is a claim, not a fact: it is
checked before decoding (so a video that says it is too long is refused at once)
and the limits are enforced again on what is actually decoded. Timestamps come
from the decoder's presentation times (``CAP_PROP_POS_MSEC``) when they advance by
a plausible step, else from the frame index at the metadata frame rate, else at
an assumed 30 frames a second.
"""

from __future__ import annotations

import math
import os
from collections.abc import Generator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from app.errors import InvalidInput, PayloadTooLarge
from app.vision.decode import JPEG_SIGNATURE, PNG_SIGNATURE

__all__ = ["VideoConfig", "VideoInfo", "probe_video", "sample_frames", "still_image_format"]

# Phones film at most 240 (slow motion 960) frames a second; a rate outside
# (0, 1000] in the header is a broken or hostile file, not a camera.
_MAX_FPS = 1000.0
_ASSUMED_FPS = 30.0
# Presentation times that step by less than 1 ms or more than 10 s between
# consecutive frames are not believed (a bogus time base, a corrupt packet).
_MIN_STEP_S = 1.0 / _MAX_FPS
_MAX_STEP_S = 10.0
_EPS_S = 1e-6


@dataclass(frozen=True)
class VideoConfig:
    """Limits of one walk-through video.

    ``sample_fps``: frames a second kept (see ``KeyframeConfig.sample_fps``).
    ``max_duration_s``: longer videos are refused (413); 10 minutes covers a floor.
    ``max_frames``: most sampled frames returned, then 413 (1200 = 10 min at 2 fps).
    ``max_pixels``: width x height limit of a frame (4K UHD).
    """

    sample_fps: float = 2.0
    max_duration_s: float = 600.0
    max_frames: int = 1200
    max_pixels: int = 3840 * 2160


_DEFAULT = VideoConfig()


@dataclass(frozen=True)
class VideoInfo:
    """What the container claims. ``fps``/``frame_count``/``duration_s`` are None
    when the claim is missing or implausible (0, NaN, negative, over 1000 fps)."""

    width: int
    height: int
    fps: float | None
    frame_count: int | None
    duration_s: float | None


def _open_capture(path: str) -> Any:
    """The capture object; a seam so tests can substitute a lying decoder."""
    # FFmpeg explicitly: the default backend list also tries the image-sequence
    # reader, which would treat "%d" in a name as a pattern.
    return cv2.VideoCapture(path, cv2.CAP_FFMPEG)


#: Opening bytes of still-image formats. FFmpeg's image demuxers open a single photo as a
#: one-frame "video", which would then be mapped as a walk.
_STILL_SIGNATURES = (
    (JPEG_SIGNATURE, "JPEG"),
    (PNG_SIGNATURE, "PNG"),
    (b"GIF87a", "GIF"),
    (b"GIF89a", "GIF"),
    (b"BM", "BMP"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
)


def still_image_format(head: bytes) -> str | None:
    """The still-image format a file's opening bytes ``head`` announce, or None."""
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WebP"
    return next((name for signature, name in _STILL_SIGNATURES if head.startswith(signature)), None)


def _open(path: str) -> tuple[Any, VideoInfo]:
    if not os.path.isfile(path):
        # The caller's own temp file is missing: a bug, not the client's fault.
        raise FileNotFoundError(path)
    if os.path.getsize(path) == 0:
        raise InvalidInput("the video file is empty")
    with open(path, "rb") as file:
        still = still_image_format(file.read(16))
    if still is not None:
        raise InvalidInput(f"the file is a {still} image, not a video; send a walk's photos as 'files'")
    capture = _open_capture(path)
    if not capture.isOpened():
        capture.release()
        raise InvalidInput("the video could not be opened: not a video, an unsupported codec, or a truncated file")
    return capture, _info(capture)


def _info(capture: Any) -> VideoInfo:
    def number(prop: int) -> float:
        try:
            return float(capture.get(prop))
        except (TypeError, ValueError):
            return float("nan")

    width, height = number(cv2.CAP_PROP_FRAME_WIDTH), number(cv2.CAP_PROP_FRAME_HEIGHT)
    fps, count = number(cv2.CAP_PROP_FPS), number(cv2.CAP_PROP_FRAME_COUNT)
    fps_ok = math.isfinite(fps) and 0.0 < fps <= _MAX_FPS
    count_ok = math.isfinite(count) and 0 < count < 1e12
    return VideoInfo(
        width=int(width) if math.isfinite(width) and width > 0 else 0,
        height=int(height) if math.isfinite(height) and height > 0 else 0,
        fps=fps if fps_ok else None,
        frame_count=int(round(count)) if count_ok else None,
        duration_s=count / fps if fps_ok and count_ok else None,
    )


def probe_video(path: str) -> VideoInfo:
    """Read the container's claims without decoding frames.

    Raises ``InvalidInput`` for an empty or unopenable file, ``FileNotFoundError``
    when ``path`` does not exist.
    """
    capture, info = _open(path)
    capture.release()
    return info


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise InvalidInput(f"{name} must be a positive number, got {value}")
    return value


def sample_frames(
    path: str,
    sample_fps: float = _DEFAULT.sample_fps,
    max_duration_s: float = _DEFAULT.max_duration_s,
    max_frames: int = _DEFAULT.max_frames,
    max_pixels: int = _DEFAULT.max_pixels,
) -> Generator[tuple[float, np.ndarray], None, None]:
    """Frames of the video at ``path`` about every ``1 / sample_fps`` seconds, in order.

    Yields ``(timestamp_s, frame)``: float seconds from the first frame (which is
    always yielded) and an (H, W, 3) BGR uint8 image. A frame is yielded when its
    timestamp reaches the next multiple of ``1 / sample_fps``, so a 30 fps video
    at ``sample_fps=10`` gives frames 0, 3, 6, ...; asking for more than the
    video's rate gives every frame.

    Checked when called (before the iterator is returned): ``InvalidInput`` for an
    empty, unopenable or undecodable file, a first frame that does not decode, or
    a non-positive parameter; ``PayloadTooLarge`` when the metadata's size exceeds
    ``max_pixels`` or its frame count / rate exceeds ``max_duration_s``.
    Raised while iterating (metadata can lie): ``PayloadTooLarge`` for a frame past
    ``max_duration_s``, over ``max_pixels`` or beyond ``max_frames`` samples;
    ``InvalidInput`` when decoding stops well short of the claimed frame count
    (a truncated file). The file is closed when the iterator ends or is closed.
    """
    sample_fps = _positive("sample_fps", sample_fps)
    max_duration_s = _positive("max_duration_s", max_duration_s)
    max_frames = int(_positive("max_frames", max_frames))
    max_pixels = int(_positive("max_pixels", max_pixels))
    capture, info = _open(path)
    try:
        if info.width * info.height > max_pixels:
            raise PayloadTooLarge(
                f"video frames are {info.width}x{info.height} = {info.width * info.height} pixels; "
                f"the limit is {max_pixels}"
            )
        if info.duration_s is not None and info.duration_s > max_duration_s:
            raise PayloadTooLarge(
                f"video is {info.duration_s:.1f} s long ({info.frame_count} frames at {info.fps:g} fps); "
                f"the limit is {max_duration_s:g} s"
            )
        if not capture.grab():
            raise InvalidInput("the video has no decodable frames")
    except BaseException:
        capture.release()
        raise
    return _frames(capture, info, sample_fps, max_duration_s, max_frames, max_pixels)


def _frames(
    capture: Any, info: VideoInfo, sample_fps: float, max_duration_s: float, max_frames: int, max_pixels: int
) -> Generator[tuple[float, np.ndarray], None, None]:
    """The reading loop; ``capture`` has already grabbed frame 0."""
    step_s = 1.0 / (info.fps or _ASSUMED_FPS)
    # However the timestamps behave, never decode more frames than max_duration_s
    # at the highest plausible rate: bounds the work on a file that lies everywhere.
    max_decoded = int(max_duration_s * _MAX_FPS) + 2
    origin: float | None = None
    last_pos: float | None = None
    timestamp = 0.0
    decoded = 0
    yielded = 0
    next_sample = 0
    try:
        grabbed = True
        while grabbed:
            decoded += 1
            if decoded > max_decoded:
                raise PayloadTooLarge(f"video has more than {max_decoded} frames; the limit is {max_duration_s:g} s")
            pos = float(capture.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
            if origin is None:
                origin = pos if math.isfinite(pos) and pos >= 0.0 else 0.0
                timestamp = 0.0
            elif last_pos is not None and math.isfinite(pos) and _MIN_STEP_S <= pos - last_pos <= _MAX_STEP_S:
                timestamp += pos - last_pos
            else:
                timestamp += step_s
            last_pos = pos if math.isfinite(pos) else None
            if timestamp > max_duration_s + _EPS_S:
                raise PayloadTooLarge(f"video is longer than the limit of {max_duration_s:g} s")
            if timestamp * sample_fps + _EPS_S >= next_sample:
                ok, frame = capture.retrieve()
                if not ok or frame is None:
                    raise InvalidInput(f"video frame {decoded - 1} could not be decoded")
                frame = _as_bgr(frame, decoded - 1)
                if frame.shape[0] * frame.shape[1] > max_pixels:
                    raise PayloadTooLarge(
                        f"video frame {decoded - 1} is {frame.shape[1]}x{frame.shape[0]} pixels; the limit is {max_pixels}"
                    )
                yielded += 1
                if yielded > max_frames:
                    raise PayloadTooLarge(f"video gives more than {max_frames} frames at {sample_fps:g} fps")
                # Next multiple of the sampling period after this frame: a gap in the
                # video does not turn into a burst of frames after it.
                next_sample = math.floor(timestamp * sample_fps + _EPS_S) + 1
                yield timestamp, frame
            grabbed = bool(capture.grab())
        claimed = info.frame_count
        # Containers estimate the count from the duration, so allow a small shortfall.
        if claimed is not None and decoded < 0.98 * claimed - 2 and not _lasted(timestamp + step_s, info, step_s):
            raise InvalidInput(f"the video stopped after {decoded} of {claimed} frames: truncated or corrupt")
    finally:
        capture.release()


def _lasted(seconds: float, info: VideoInfo, step_s: float) -> bool:
    """Whether frames that lasted ``seconds`` (by their presentation times) fill the
    container's duration, with the same small shortfall the frame count allows.

    Matroska and WebM store no frame count, so FFmpeg reports their duration times the
    rate it takes for the stream (the first frames' here): a variable-rate video (a phone
    slowing down in a dim corridor, a browser's recorder) has fewer frames than that, and
    is whole. A cut one ends early in time too. An MP4 counts its frames exactly and FFmpeg
    reports their mean rate, so a variable-rate MP4 is whole by its count, and a cut one
    (its index first, or it would not open) is short by both.
    Without usable presentation times ``seconds`` counts frames at the claimed rate, and
    this says what the frame count says.
    """
    return info.duration_s is not None and seconds >= 0.98 * info.duration_s - 2 * step_s


def _as_bgr(frame: np.ndarray, index: int) -> np.ndarray:
    if frame.dtype != np.uint8:
        raise InvalidInput(f"video frame {index} is not 8-bit")
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.ndim == 3 and frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise InvalidInput(f"video frame {index} has shape {frame.shape}")
    return frame
