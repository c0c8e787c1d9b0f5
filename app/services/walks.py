"""Mapping from a walk-through: a video (or an ordered run of stills) becomes key frames.

This module is the request and the walks' records: ``create_walk`` validates cheaply,
stores the upload in ``walk_uploads`` and queues a ``walk`` job; nothing reaches the map
yet. The later stages each have a module:

- ``walk_job``: ``run_walk_job`` selects the key frames; a ``map`` walk (tagged) has them
  stored as images, all or none.
- ``walk_proposal``: a ``propose`` walk (``learn=propose``, untagged, on a trained
  building) has them localized into segments, with the odometry's proposed edges and
  layout, and kept (``walk_keyframes``) until the walk is confirmed or deleted.
- ``walk_confirm``: ``confirm_walk`` stores the segments the mapper confirms (creating
  new places in the graph if asked).

Times: a video frame's time is the decoder's presentation time; the i-th file of
a ``files`` walk is at ``i / WAYFINDER_WALK_FRAMES_FPS`` seconds. ``segments``
are ``[start_s, end_s)`` in those times. A walk's images get ``walk`` = its name and
``order`` = the frame's index in the sampled sequence (so the gaps between key
frames are kept for the sequence test and calibration).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any

import cv2
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import broken_reference, rowcount
from app.errors import Conflict, InvalidInput, NotFound, PayloadTooLarge, WayfinderError
from app.models import Job, Walk, WalkKeyframe, WalkUpload
from app.services import graph as graph_service
from app.services import images
from app.services.buildings import get_building
from app.services.jobs import JobRunner, active_job, create_job
from app.services.serving import IndexRegistry
from app.vision import decode, video
from app.vision.keyframes import KeyframeConfig

__all__ = [
    "WALK",
    "MODES",
    "KEYFRAMES",
    "VIDEO_SUFFIXES",
    "Segment",
    "Upload",
    "OdometryOptions",
    "WalkRequest",
    "parse_segments",
    "create_walk",
    "get_walk",
    "get_keyframe",
    "list_walks",
    "delete_walk",
]

WALK = "walk"
MODES = ("map", "propose")
# The containers a phone produces; FFmpeg sniffs the content anyway, the suffix only
# names the temporary file so the demuxer need not guess.
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".m4v", ".mkv", ".webm")
#: The key-frame selection every walk uses: MICA's threshold on video sampled at 2 frames a second.
KEYFRAMES = KeyframeConfig()


@dataclass(frozen=True)
class Segment:
    start_s: float
    end_s: float
    tag: str

    def to_dict(self) -> dict[str, Any]:
        return {"start_s": self.start_s, "end_s": self.end_s, "tag": self.tag}


@dataclass(frozen=True)
class Upload:
    filename: str
    data: bytes


# ---------------------------------------------------------------- request-time validation


def parse_segments(raw: str | None) -> list[Segment] | None:
    """The ``segments`` form field: a JSON list of ``{"start_s", "end_s", "tag"}``.

    Returns them sorted by start, or None for an absent/empty field. Raises
    ``InvalidInput`` naming the entry for bad JSON, bad numbers, ``end_s <= start_s``
    or overlaps.
    """
    if raw is None or not raw.strip():
        return None
    try:
        document = json.loads(raw)
    except ValueError as exc:
        raise InvalidInput(f"segments is not valid JSON: {exc}") from None
    except RecursionError:  # nesting deeper than the parser's stack
        raise InvalidInput(
            'segments is nested too deeply; send a flat JSON list of {"start_s", "end_s", "tag"}'
        ) from None
    if not isinstance(document, list) or not document:
        raise InvalidInput('segments must be a non-empty JSON list of {"start_s", "end_s", "tag"}')
    if len(document) > 1000:
        raise InvalidInput(f"segments has {len(document)} entries; the limit is 1000")
    parsed: list[tuple[int, Segment]] = []
    for i, entry in enumerate(document):
        if not isinstance(entry, dict) or set(entry) != {"start_s", "end_s", "tag"}:
            raise InvalidInput(f'segments[{i}] must be an object with exactly "start_s", "end_s" and "tag"')
        start, end, tag = entry["start_s"], entry["end_s"], entry["tag"]
        for key, value in (("start_s", start), ("end_s", end)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise InvalidInput(f"segments[{i}].{key} must be a finite number of seconds, got {value!r}")
        if start < 0:
            raise InvalidInput(f"segments[{i}].start_s must be >= 0, got {start}")
        if end <= start:
            raise InvalidInput(f"segments[{i}]: end_s ({end}) must be greater than start_s ({start})")
        if not isinstance(tag, str) or not tag.strip() or len(tag) > 200:
            raise InvalidInput(f"segments[{i}].tag must be a non-empty string of at most 200 characters")
        parsed.append((i, Segment(float(start), float(end), tag)))
    parsed.sort(key=lambda item: item[1].start_s)
    for (i, a), (j, b) in zip(parsed, parsed[1:]):
        if b.start_s < a.end_s:
            raise InvalidInput(
                f"segments[{i}] ({a.start_s}-{a.end_s} s) and segments[{j}] ({b.start_s}-{b.end_s} s) overlap"
            )
    return [segment for _, segment in parsed]


def _check_tags(session: Session, building_id: int, tag: str | None, segments: list[Segment] | None) -> None:
    known = set(graph_service.nodes_by_tag(session, building_id))
    if tag is not None and tag not in known:
        raise InvalidInput(
            f"tag {tag!r} is not a node of building {building_id}; PUT the graph first", extra={"tag": tag}
        )
    for i, segment in enumerate(segments or []):
        if segment.tag not in known:
            raise InvalidInput(
                f"segments[{i}].tag {segment.tag!r} is not a node of building {building_id}", extra={"tag": segment.tag}
            )


def video_config(settings: Settings) -> dict[str, Any]:
    return {
        "sample_fps": KEYFRAMES.sample_fps,
        "max_duration_s": settings.walk_max_duration_s,
        "max_frames": settings.walk_max_frames,
        "max_pixels": settings.max_image_pixels,
    }


class VideoFile:
    """The upload in a NamedTemporaryFile (VideoCapture reads paths), removed on exit."""

    def __init__(self, upload: Upload) -> None:
        suffix = PurePath(upload.filename).suffix.lower()
        self._suffix = suffix if suffix in VIDEO_SUFFIXES else ".bin"
        self._data = upload.data
        self.path = ""

    def __enter__(self) -> str:
        handle = tempfile.NamedTemporaryFile(prefix="wayfinder-walk-", suffix=self._suffix, delete=False)
        try:
            handle.write(self._data)
        finally:
            handle.close()
        self.path = handle.name
        return self.path

    def __exit__(self, *exc: object) -> None:
        try:
            os.unlink(self.path)
        except OSError:
            pass


def _probe_upload_video(settings: Settings, upload: Upload) -> float | None:
    """Duration in seconds (None if the container does not say). Refuses (422) a file
    that does not open or whose first frame does not decode, and (413) one whose
    metadata is over the duration or pixel limits; decodes one frame at most."""
    if not upload.data:
        raise InvalidInput("video: the file is empty")
    with VideoFile(upload) as path:
        try:
            info = video.probe_video(path)
            frames = video.sample_frames(path, **video_config(settings))
            try:
                next(frames)
            finally:
                frames.close()
        except WayfinderError as exc:
            raise images.named_error("video", exc) from exc
        except StopIteration:
            raise InvalidInput("video: the video has no decodable frames") from None
        except cv2.error as exc:
            raise InvalidInput(f"video: the video could not be decoded ({type(exc).__name__})") from None
    return info.duration_s


def _probe_files(settings: Settings, files: list[Upload]) -> None:
    if len(files) > settings.walk_max_frames:
        raise PayloadTooLarge(f"{len(files)} frames in one walk; the limit is {settings.walk_max_frames}")
    for upload in files:
        if len(upload.data) > settings.max_upload_bytes:
            raise PayloadTooLarge(
                f"{upload.filename}: file is {len(upload.data)} bytes; the limit is {settings.max_upload_bytes}"
            )
        try:
            info = decode.probe(upload.data)
        except WayfinderError as exc:
            raise images.named_error(upload.filename, exc) from exc
        if info.width * info.height > settings.max_image_pixels:
            raise PayloadTooLarge(
                f"{upload.filename}: {info.width}x{info.height} pixels; the limit is {settings.max_image_pixels}"
            )


@dataclass(frozen=True)
class OdometryOptions:
    """What the mapper tells about the walk for its proposed edges and layout (learn=propose).

    ``steps``: the pedometer's count for the whole walk. ``step_length_m``: metres a
    step. ``fov_degrees``: the camera's field of view across the frame's long side
    (default a phone's, ``OdometryConfig.fov_degrees``).
    """

    steps: int | None = None
    step_length_m: float | None = None
    fov_degrees: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"steps": self.steps, "step_length_m": self.step_length_m, "fov_degrees": self.fov_degrees}

    @property
    def given(self) -> bool:
        return any(value is not None for value in self.to_dict().values())


@dataclass(frozen=True)
class WalkRequest:
    """One walk upload: exactly one of ``video`` and ``files``; ``mode`` "map" (with
    ``tag`` and/or ``segments``) or "propose" (untagged, with optional ``odometry``)."""

    mode: str = "map"
    tag: str | None = None
    segments: list[Segment] | None = None
    name: str | None = None
    video: Upload | None = None
    files: list[Upload] | None = None
    odometry: OdometryOptions = OdometryOptions()


def _check_request(session: Session, registry: IndexRegistry, building_id: int, request: WalkRequest) -> None:
    """The request's own consistency and its tags; ``NotTrained`` for propose on an untrained building."""
    if request.mode not in MODES:
        raise InvalidInput(f"learn must be 'propose' or absent, got {request.mode!r}")
    if (request.video is None) == (not request.files):
        raise InvalidInput(
            "send either one 'video' file or an ordered 'files' sequence of JPEG/PNG frames, not "
            + ("both" if request.video is not None else "neither")
        )
    if request.mode == "map":
        if request.tag is None and not request.segments:
            raise InvalidInput(
                "a walk to map needs 'tag' (the place it shows) or 'segments'; "
                "for an untagged walk on a trained building send learn=propose"
            )
        if request.odometry.given:
            raise InvalidInput("steps, step_length_m and fov_degrees are for learn=propose walks only")
        _check_tags(session, building_id, request.tag, request.segments)
        return
    if request.tag is not None or request.segments:
        raise InvalidInput("learn=propose takes an untagged walk: leave out 'tag' and 'segments'")
    _check_odometry(request.odometry)
    registry.get(building_id)  # NotTrained / IndexUnavailable: nothing to localize against


def _check_odometry(options: OdometryOptions) -> None:
    if options.steps is not None and not 1 <= options.steps <= graph_service.MAX_STEPS:
        raise InvalidInput(f"steps must be within 1..{graph_service.MAX_STEPS}, got {options.steps}")
    if options.step_length_m is not None and not (
        math.isfinite(options.step_length_m) and 0.1 <= options.step_length_m <= 3.0
    ):
        raise InvalidInput(f"step_length_m must be within 0.1..3 metres, got {options.step_length_m}")
    if options.fov_degrees is not None and not (
        math.isfinite(options.fov_degrees) and 20 <= options.fov_degrees <= 150
    ):
        raise InvalidInput(f"fov_degrees must be within 20..150, got {options.fov_degrees}")


def _check_idle(session: Session, building_id: int) -> None:
    running = active_job(session, building_id, WALK)
    if running is not None:
        raise Conflict(
            f"building {building_id} is already processing a walk (job {running.id}, {running.state}); "
            "send the next one when it finishes",
            extra={"job_id": running.id},
        )


def _probe_sources(settings: Settings, request: WalkRequest) -> list[Upload]:
    """Decode-check the upload and check the segments against its length; the uploads in order."""
    files = request.files
    if request.video is not None:
        duration = _probe_upload_video(settings, request.video)
        uploads = [request.video]
    else:
        assert files is not None
        _probe_files(settings, files)
        duration = (len(files) - 1) / settings.walk_frames_fps
        uploads = files
    for i, segment in enumerate(request.segments or []):
        if duration is not None and segment.start_s > duration:
            raise InvalidInput(
                f"segments[{i}] starts at {segment.start_s} s, after the walk's end ({duration:.2f} s"
                + (f" = {len(files)} frames at {settings.walk_frames_fps:g} fps)" if files else ")")
            )
    return uploads


def _store_walk(
    session: Session, building_id: int, request: WalkRequest, uploads: list[Upload], runner: JobRunner | None
) -> Walk:
    """The walk row, its upload and its queued job."""
    name = request.name if request.name is not None and request.name.strip() else None
    walk = Walk(
        building_id=building_id,
        name=(name or "").strip() or "walk",
        mode=request.mode,
        source="video" if request.video is not None else "files",
        state="queued",
        tag=request.tag,
        segments=[s.to_dict() for s in request.segments] if request.segments else None,
    )
    session.add(walk)
    try:
        session.flush()
    except IntegrityError as exc:
        if broken_reference(exc):  # the building was deleted meanwhile
            raise NotFound(f"building {building_id} does not exist") from exc
        raise
    if name is None:
        walk.name = f"walk-{walk.id}"
    for position, upload in enumerate(uploads):
        session.add(WalkUpload(walk_id=walk.id, position=position, filename=upload.filename[:300], content=upload.data))
    params: dict[str, Any] = {"walk_id": walk.id}
    if request.mode == "propose":
        params["odometry"] = request.odometry.to_dict()
    job = create_job(session, WALK, building_id, params, runner=runner)
    walk.job_id = job.id
    session.flush()
    return walk


def create_walk(
    session: Session,
    settings: Settings,
    registry: IndexRegistry,
    building_id: int,
    request: WalkRequest,
    runner: JobRunner | None = None,
) -> Walk:
    """Validate, store the upload and queue the ``walk`` job (``walk.job_id``).

    Raises ``NotFound`` (building), ``InvalidInput`` (422: no or two sources, unknown
    tags, bad segments or odometry options, an undecodable video or image),
    ``PayloadTooLarge`` (413: too long, too many frames or pixels), ``NotTrained``
    (409, propose on an untrained building) and ``Conflict`` (409, a walk job already
    queued or running).
    """
    get_building(session, building_id)
    _check_request(session, registry, building_id, request)
    _check_idle(session, building_id)
    uploads = _probe_sources(settings, request)
    return _store_walk(session, building_id, request, uploads, runner)


def get_walk(session: Session, building_id: int, walk_id: int) -> Walk:
    get_building(session, building_id)
    walk = session.get(Walk, walk_id)
    if walk is None or walk.building_id != building_id:
        raise NotFound(f"walk {walk_id} does not exist in building {building_id}")
    return walk


def list_walks(session: Session, building_id: int) -> list[Walk]:
    get_building(session, building_id)
    return list(session.scalars(select(Walk).where(Walk.building_id == building_id).order_by(Walk.id)))


def get_keyframe(session: Session, building_id: int, walk_id: int, position: int) -> WalkKeyframe:
    """A proposed key frame (to look at before naming a new place)."""
    get_walk(session, building_id, walk_id)
    keyframe = session.scalar(
        select(WalkKeyframe).where(WalkKeyframe.walk_id == walk_id, WalkKeyframe.position == position)
    )
    if keyframe is None:
        raise NotFound(f"walk {walk_id} holds no proposed key frame {position}")
    return keyframe


def delete_walk(session: Session, building_id: int, walk_id: int) -> None:
    """Forget a walk and whatever it still holds (upload, proposed key frames).
    Images it already stored stay in the map. Refused (409) while its job is queued
    or running; a walk whose job died with the server (``recover`` marked it failed)
    is still "processing" and can be deleted."""
    walk = get_walk(session, building_id, walk_id)
    job = session.get(Job, walk.job_id) if walk.job_id is not None else None
    if walk.state in ("queued", "processing") and job is not None and job.state in ("queued", "running"):
        raise Conflict(f"walk {walk_id} is {walk.state} (job {walk.job_id}); delete it after the job finishes")
    # A statement, so that of two deletes at once the second is told, as for images.
    if rowcount(session, delete(Walk).where(Walk.id == walk.id)) == 0:
        raise NotFound(f"walk {walk_id} does not exist in building {building_id}")
